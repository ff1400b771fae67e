"""A Pipeline is a Step with an ordered map of child steps (``[steps.<alias>]`` in TOML)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any, ClassVar

from ami3.stpipe.config import raise_problems, render_section, unknown_key, validate_params
from ami3.stpipe.params import Param
from ami3.stpipe.step import Step

#: Common parameters that mean nothing for a whole pipeline (its products are per step):
#: not shown in its section, refused in its configuration.
PIPELINE_HIDDEN = ("skip", "save_results", "suffix", "output_file")


class Pipeline(Step):
    """Runs its ``step_defs`` in order; a skipped step passes its input through."""

    step_defs: ClassVar[dict[str, type[Step]]] = {}

    def __init__(self, config: Mapping[str, Any] | None = None, **overrides: Any) -> None:
        config = dict(config or {})
        steps_cfg = config.pop("steps", {}) or {}
        problems = [unknown_key("steps", alias, self.step_defs, "step")
                    for alias in steps_cfg if alias not in self.step_defs]
        own_values = {**config, **overrides}
        problems += [f"{self.class_alias}.{key}: not a pipeline setting, products are per "
                     f"step (set steps.<step>.{key})" for key in PIPELINE_HIDDEN
                     if key in own_values]
        own, own_problems = validate_params(
            {k: v for k, v in own_values.items() if k not in PIPELINE_HIDDEN},
            self.own_spec(), self.class_alias)
        problems += own_problems
        for alias, cls in self.step_defs.items():
            _, p = validate_params(steps_cfg.get(alias, {}), cls.full_spec(), f"steps.{alias}")
            problems += p
        raise_problems(problems)
        super().__init__(own)
        self.steps: dict[str, Step] = {
            alias: cls(steps_cfg.get(alias, {}), parent=self)
            for alias, cls in self.step_defs.items()
        }

    @classmethod
    def own_spec(cls) -> tuple[Param, ...]:
        """The parameters a pipeline's own section takes (those of a whole pipeline)."""
        return tuple(p for p in cls.full_spec() if p.name not in PIPELINE_HIDDEN)

    def planned_outputs(self, input_name: str) -> list[tuple[Path, str]]:
        """Every file the steps (and the pipeline itself) would write for one input."""
        if self.skip:
            return []
        steps = [o for step in self.steps.values() for o in step.planned_outputs(input_name)]
        return steps + super().planned_outputs(input_name)

    def process(self, input: Any) -> Any:
        """Run each step in order, each on the product of the one before; returns the last."""
        product = input
        for step in self.steps.values():
            product = step.run(product)
        return product

    @classmethod
    def render_defaults(cls, header: str = "",
                        values: Mapping[str, Mapping[str, Any]] | None = None,
                        own: Mapping[str, Any] | None = None) -> str:
        """The complete default configuration as TOML, every parameter with its help.

        ``values`` maps a step alias to values that differ from the step class's defaults,
        ``own`` the pipeline's own parameters likewise.
        """
        values = values or {}
        parts = [header] if header else []
        parts.append(render_section(cls.class_alias, cls.own_spec(), own,
                                    doc="pipeline-wide settings"))
        for alias, step_cls in cls.step_defs.items():
            doc = (step_cls.__doc__ or alias).strip().splitlines()[0]
            parts.append(render_section(f"steps.{alias}", step_cls.full_spec(),
                                        values.get(alias), doc=doc))
        return "\n".join(parts)

    def render(self, header: str = "") -> str:
        """This pipeline's configuration as TOML (every value in effect), as render_defaults."""
        return self.render_defaults(header, {a: s.params for a, s in self.steps.items()},
                                    self.params)


__all__ = ["Pipeline", "Param"]

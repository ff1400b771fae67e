"""A Pipeline is a Step with an ordered map of child steps (``[steps.<alias>]`` in TOML)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any, ClassVar

from ami3.stpipe.config import raise_problems, render_section, validate_params
from ami3.stpipe.params import Param
from ami3.stpipe.step import Step

#: Common parameters that mean nothing for a whole pipeline (not shown in its section).
PIPELINE_HIDDEN = ("skip", "save_results", "suffix", "output_file")


class Pipeline(Step):
    """Runs its ``step_defs`` in order; a skipped step passes its input through."""

    step_defs: ClassVar[dict[str, type[Step]]] = {}

    def __init__(self, config: Mapping[str, Any] | None = None, **overrides: Any) -> None:
        config = dict(config or {})
        steps_cfg = config.pop("steps", {}) or {}
        problems = []
        unknown = sorted(set(steps_cfg) - set(self.step_defs))
        if unknown:
            problems.append(f"steps: unknown step(s) {', '.join(map(repr, unknown))}; valid: "
                            f"{', '.join(self.step_defs)}")
        own, own_problems = validate_params({**config, **overrides}, self.full_spec(),
                                            self.class_alias)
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

    def planned_outputs(self, input_name: str) -> list[tuple[Path, str]]:
        """Every file the steps (and the pipeline itself) would write for one input."""
        if self.skip:
            return []
        steps = [o for step in self.steps.values() for o in step.planned_outputs(input_name)]
        return steps + super().planned_outputs(input_name)

    def process(self, input: Any) -> Any:
        product = input
        for step in self.steps.values():
            product = step.run(product)
        return product

    @classmethod
    def render_defaults(cls, header: str = "",
                        values: Mapping[str, Mapping[str, Any]] | None = None) -> str:
        """The complete default configuration as TOML, every parameter with its help.

        ``values`` maps a step alias to defaults that differ from the step class's own.
        """
        values = values or {}
        parts = [header] if header else []
        own = [p for p in cls.full_spec() if p.name not in PIPELINE_HIDDEN]
        parts.append(render_section(cls.class_alias, own, doc="pipeline-wide settings"))
        for alias, step_cls in cls.step_defs.items():
            doc = (step_cls.__doc__ or alias).strip().splitlines()[0]
            parts.append(render_section(f"steps.{alias}", step_cls.full_spec(),
                                        values.get(alias), doc=doc))
        return "\n".join(parts)


__all__ = ["Pipeline", "Param"]

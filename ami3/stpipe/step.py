"""The Step base class: declared parameters, a fixed run sequence, provenance and saving.

``run()`` always does: resolve the input, log the parameters, honour ``skip``, call
``process()``, stamp provenance, save when ``save_results``. ``process()`` computes and
returns a product; it never writes files itself (``save_extra`` asks the framework to).

A product is any object with ``header`` (an astropy ``fits.Header``, the primary header),
``filename`` (the original input file name, used for naming) and
``write(path, overwrite=False)``.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import replace
from pathlib import Path
from typing import Any, ClassVar

from ami3.errors import ConfigError
from ami3.stpipe.config import load_toml, raise_problems, validate_params
from ami3.stpipe.params import COMMON_PARAMS, Param
from ami3.stpipe.progress import StepProgress, report
from ami3.stpipe.provenance import inherit, param_hash, stamp

_STEM_SUFFIXES = ("calints", "badpix", "crop", "rawoi", "oi", "caloi", "uncaloi", "rateints", "cal")


def product_stem(name: str | os.PathLike) -> str:
    """``jw..._nis_calints.fits`` -> ``jw..._nis`` (drops .fits/.oifits and a known suffix)."""
    stem = Path(name).name
    for ext in (".fits.gz", ".oifits", ".fits"):
        if stem.lower().endswith(ext):
            stem = stem[: -len(ext)]
            break
    for suffix in _STEM_SUFFIXES:
        if stem.endswith("_" + suffix):
            return stem[: -len(suffix) - 1]
    return stem


class Step:
    """Base class of every ami3 step; subclasses set ``class_alias``, ``spec``, ``process``."""

    class_alias: ClassVar[str] = "step"
    default_suffix: ClassVar[str] = ""
    spec: ClassVar[tuple[Param, ...]] = ()
    #: Defaults of common parameters that differ for this step, e.g. {"skip": True}.
    common_defaults: ClassVar[dict[str, Any]] = {}
    #: Reads a path given as input into the object ``process`` expects.
    input_loader: ClassVar[Callable[[str | os.PathLike], Any] | None] = None

    def __init__(self, config: Mapping[str, Any] | None = None, *,
                 parent: "Step | None" = None, **overrides: Any) -> None:
        values = dict(config or {})
        values.update(overrides)
        params, problems = validate_params(values, self.full_spec(), f"steps.{self.class_alias}")
        raise_problems(problems)
        self.params: dict[str, Any] = params
        self.parent = parent
        self.log = logging.getLogger(f"ami3.step.{self.class_alias}")
        self.input_name: str | None = None

    def __getattr__(self, name: str) -> Any:
        params = self.__dict__.get("params")
        if params is not None and name in params:
            return params[name]
        raise AttributeError(f"{type(self).__name__} has no attribute {name!r}")

    @classmethod
    def full_spec(cls) -> tuple[Param, ...]:
        """Common parameters (with ``common_defaults`` applied) followed by the step's own."""
        common = tuple(replace(p, default=cls.common_defaults[p.name])
                       if p.name in cls.common_defaults else p for p in COMMON_PARAMS)
        return common + tuple(cls.spec)

    @classmethod
    def defaults(cls) -> dict[str, Any]:
        return {p.name: p.default for p in cls.full_spec()}

    @classmethod
    def call(cls, input: Any, config: str | os.PathLike | Mapping[str, Any] | None = None,
             **overrides: Any) -> Any:
        """Build the step from defaults < config (dict or TOML file) < overrides and run it."""
        if isinstance(config, (str, os.PathLike)):
            data = load_toml(config)
            config = data.get("steps", {}).get(cls.class_alias, data)
        return cls(config, **overrides).run(input)

    # -- the fixed run sequence -------------------------------------------------------
    def run(self, input: Any) -> Any:
        """Resolve the input, skip or process, stamp provenance, save; return the product."""
        obj = self.resolve_input(input)
        if self.skip:
            self.log.info("%s: skipped", self.class_alias)
            self._stamp(obj, "SKIPPED")
            return obj
        self.log.info("%s on %s", self.class_alias, self.input_name)
        self.log.debug("%s parameters: %s", self.class_alias, self.params)
        t0 = time.perf_counter()
        self._report(0, 0, "start")
        product = self.process(obj)
        self._report(0, 0, "end")
        self.log.info("%s done in %.2f s", self.class_alias, time.perf_counter() - t0)
        inherit(getattr(obj, "header", None), getattr(product, "header", None))
        self._stamp(product, "COMPLETE")
        if self.save_results:
            self.save_product(product)
        return product

    def process(self, input: Any) -> Any:  # pragma: no cover - abstract
        raise NotImplementedError(f"{type(self).__name__}.process")

    def progress(self, done: int, total: int) -> None:
        """Report ``done`` of ``total`` integrations of the input processed (per chunk)."""
        self._report(done, total, "chunk")

    def _report(self, done: int, total: int, state: str) -> None:
        report(StepProgress(self.class_alias, self.input_name or "input", int(done),
                            int(total), state))

    def resolve_input(self, input: Any) -> Any:
        """A path is read with ``input_loader``; an object passes as it is.

        Override to accept composite inputs (``calibrate`` takes a target and calibrators).
        """
        if isinstance(input, (str, os.PathLike)):
            self.input_name = Path(input).name
            if self.input_loader is None:
                raise ConfigError(f"step {self.class_alias} cannot read files; pass an object")
            return type(self).input_loader(input)
        self.input_name = getattr(input, "filename", None) or self.input_name or "input"
        return input

    def _stamp(self, product: Any, status: str) -> None:
        header = getattr(product, "header", None)
        if header is not None:
            stamp(header, self.class_alias, status, param_hash(self.params))

    # -- saving ---------------------------------------------------------------------
    @property
    def resolved_output_dir(self) -> Path:
        """This step's output_dir, else the parent pipeline's, else the current folder."""
        if self.output_dir:
            return Path(self.output_dir)
        if self.parent is not None:
            return self.parent.resolved_output_dir
        return Path(".")

    def output_path(self, product: Any, suffix: str | None = None) -> Path:
        """Where a product is written: output_file, else <output_dir>/<stem>_<suffix>.fits."""
        suffix = suffix or self.suffix or self.default_suffix or self.class_alias
        if self.output_file and suffix == (self.suffix or self.default_suffix):
            return self.resolved_output_dir / self.output_file
        name = getattr(product, "filename", None) or self.input_name or "product"
        return self.resolved_output_dir / f"{product_stem(name)}_{suffix}.fits"

    def save_product(self, product: Any, suffix: str | None = None) -> Path:
        """Write ``product`` atomically (replacing an earlier product of the same name)."""
        path = self.output_path(product, suffix)
        path.parent.mkdir(parents=True, exist_ok=True)
        if path.exists():
            self.log.info("replacing earlier product %s", path)
        product.write(path, overwrite=True)
        self.log.info("saved %s", path)
        return path

    def save_extra(self, product: Any, suffix: str) -> Path | None:
        """Save a secondary product (e.g. extract's ``oi``) when save_results is on."""
        self._stamp(product, "COMPLETE")
        return self.save_product(product, suffix) if self.save_results else None

    def plot_path(self, name: str) -> Path:
        """``<output_dir>/<stem>_<name>.png`` for a diagnostic plot (folder created)."""
        out = self.resolved_output_dir
        out.mkdir(parents=True, exist_ok=True)
        return out / f"{product_stem(self.input_name or 'product')}_{name}.png"

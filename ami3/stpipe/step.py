"""The Step base class: declared parameters, a fixed run sequence, provenance and saving.

``run()`` always does: resolve the input, log the parameters, honour ``skip``, check
that nothing it would write lands on an input or on another of its outputs, call
``process()``, stamp provenance, save when ``save_results``. ``process()`` computes and
returns a product; it never writes files itself (``save_extra`` asks the framework to).
A step declares what else it writes (``extra_suffixes``, ``plot_names``) so that the
check, and a batch run's plan, know every file before anything is written.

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
from typing import Any, ClassVar, Protocol

from ami3.errors import ConfigError, os_error
from ami3.stpipe.config import absolute_paths, load_toml, raise_problems, validate_params
from ami3.stpipe.outputs import file_key, output_clashes, refuse_clashes
from ami3.stpipe.params import COMMON_PARAMS, Param
from ami3.stpipe.progress import StepProgress, report
from ami3.stpipe.provenance import data_params, inherit, param_hash, stamp

_STEM_SUFFIXES = ("calints", "badpix", "crop", "rawoi", "oi", "caloi", "uncaloi", "kp", "calkp",
                  "uncalkp", "rateints", "cal")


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


class SaveHook(Protocol):
    """What a caller (a batch run) attaches to a step or pipeline to take part in saving.

    ``before_save`` may add header cards to the product about to be written;
    ``after_save`` learns where it went. Hooks of a step's parents apply too.
    """

    def before_save(self, step: "Step", product: Any) -> None:
        """Called with the ``product`` ``step`` is about to write (header cards may be added)."""

    def after_save(self, step: "Step", path: Path) -> None:
        """Called with the ``path`` ``step`` has just written."""


class Step:
    """Base class of every ami3 step; subclasses set ``class_alias``, ``spec``, ``process``."""

    class_alias: ClassVar[str] = "step"
    default_suffix: ClassVar[str] = ""
    spec: ClassVar[tuple[Param, ...]] = ()
    #: Defaults of common parameters that differ for this step, e.g. {"skip": True}.
    common_defaults: ClassVar[dict[str, Any]] = {}
    #: Parameters holding paths: relative ones in a TOML file resolve against its folder.
    path_params: ClassVar[tuple[str, ...]] = ("output_dir",)
    #: Reads a path given as input into the object ``process`` expects (steps name theirs
    #: with ``ami3._lazy.lazy_function`` so that astropy stays off the start-up path).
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
        #: files this run was given by path (never written over; see protected_inputs)
        self.input_paths: tuple[Path, ...] = ()
        #: hooks called around every save of this step (and, for a pipeline, its steps')
        self.save_hooks: list[SaveHook] = []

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
        """Every parameter's default (common ones included), by name."""
        return {p.name: p.default for p in cls.full_spec()}

    @classmethod
    def call(cls, input: Any, config: str | os.PathLike | Mapping[str, Any] | None = None,
             **overrides: Any) -> Any:
        """Build the step from defaults < config (dict or TOML file) < overrides and run it.

        Relative paths in a TOML file resolve against its folder, those in ``overrides``
        against the current folder.
        """
        if isinstance(config, (str, os.PathLike)):
            data = load_toml(config)
            base = Path(config).resolve().parent
            config = dict(data.get("steps", {}).get(cls.class_alias, data))
            for name in cls.path_params:
                if name in config:
                    config[name] = absolute_paths(config[name], base)
        return cls(config, **overrides).run(input)

    # -- the fixed run sequence -------------------------------------------------------
    def run(self, input: Any) -> Any:
        """Resolve the input, skip or process, stamp provenance, save; return the product.

        Before processing, the files the step would write are checked against its inputs
        and each other (:meth:`check_outputs`).
        """
        self.input_paths = ()
        obj = self.resolve_input(input)
        if self.skip:
            self.log.info("%s: skipped", self.class_alias)
            self._stamp(obj, "SKIPPED")
            return obj
        self.check_outputs(self.input_name or "input")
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
            t0 = time.perf_counter()
            self.save_product(product)
            self.log.info("%s wrote its product in %.2f s", self.class_alias,
                          time.perf_counter() - t0)
        return product

    def process(self, input: Any) -> Any:  # pragma: no cover - abstract
        """The step's work on one input (read already); returns the product. Subclasses implement
        it; the framework saves the product (``process`` saves only extras and plots)."""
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
            self.input_paths += (Path(input),)
            if self.input_loader is None:
                raise ConfigError(f"step {self.class_alias} cannot read files; pass an object")
            return type(self).input_loader(input)
        self.input_name = getattr(input, "filename", None) or self.input_name or "input"
        return input

    def _stamp(self, product: Any, status: str) -> None:
        header = getattr(product, "header", None)
        if header is not None:
            # what is saved where leaves the products alone (intermediates on or off)
            stamp(header, self.class_alias, status, param_hash(data_params(self.params)))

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

    def protected_inputs(self) -> tuple[Path, ...]:
        """The input files of this run and of the parent's: never written over."""
        parent = self.parent.protected_inputs() if self.parent is not None else ()
        return self.input_paths + parent

    def extra_suffixes(self) -> tuple[str, ...]:
        """Suffixes of the products ``process`` saves with ``save_extra`` (override)."""
        return ()

    def plot_names(self) -> tuple[str, ...]:
        """Names (``*`` where an index goes) of the plots ``process`` writes (override)."""
        return ()

    def planned_outputs(self, input_name: str) -> list[tuple[Path, str]]:
        """(path, "steps.<alias>") of every file this step would write for an input
        named ``input_name``: product, extras, plots."""
        if self.skip:
            return []
        named, who = NamedInput(input_name), f"steps.{self.class_alias}"
        out = [self.plot_file(name, input_name) for name in self.plot_names()]
        if self.save_results:
            out += [self.output_path(named)]
            out += [self.output_path(named, s) for s in self.extra_suffixes()]
        return [(p, who) for p in out]

    def check_outputs(self, input_name: str) -> None:
        """ConfigError, before anything is written, when an output of this run would land
        on one of its inputs or two outputs on one file."""
        refuse_clashes(output_clashes(self.planned_outputs(input_name),
                                      self.protected_inputs()))

    def active_save_hooks(self) -> list[SaveHook]:
        """This step's save hooks, then its parents'."""
        parent = self.parent.active_save_hooks() if self.parent is not None else []
        return self.save_hooks + parent

    def save_product(self, product: Any, suffix: str | None = None) -> Path:
        """Write ``product`` atomically (replacing an earlier product of the same name).

        Never over an input of the run (:meth:`protected_inputs`): ConfigError. The
        :meth:`active_save_hooks` see the product before and its path after the write.
        """
        hooks = self.active_save_hooks()
        for hook in hooks:
            hook.before_save(self, product)
        path = self.output_path(product, suffix)
        key = file_key(path)
        for source in self.protected_inputs():
            if file_key(source) == key:
                raise ConfigError(f"{path}: steps.{self.class_alias} would write over its "
                                  "input; choose another output_dir or suffix")
        make_folder(path.parent)
        if path.exists():
            self.log.info("replacing earlier product %s", path)
        product.write(path, overwrite=True)
        self.log.info("saved %s", path)
        for hook in hooks:
            hook.after_save(self, path)
        return path

    def save_extra(self, product: Any, suffix: str) -> Path | None:
        """Save a secondary product (e.g. extract's ``oi``) when save_results is on."""
        self._stamp(product, "COMPLETE")
        return self.save_product(product, suffix) if self.save_results else None

    def plot_path(self, name: str) -> Path:
        """``<output_dir>/<stem>_<name>.png`` for a diagnostic plot (folder created)."""
        path = self.plot_file(name, self.input_name or "product")
        make_folder(path.parent)
        return path

    def plot_file(self, name: str, input_name: str) -> Path:
        """``<output_dir>/<stem>_<name>.png`` (nothing created)."""
        return self.resolved_output_dir / f"{product_stem(input_name)}_{name}.png"


def make_folder(folder: Path) -> None:
    """``mkdir -p folder``; an OSError becomes one line naming the folder."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise os_error(exc, folder, "create the output folder") from None


class NamedInput:
    """Stands in for a product when asking where a step would save it (``header``: the
    cards a step's naming may read, e.g. CALSTAT)."""

    def __init__(self, filename: str, header: Any = None) -> None:
        self.filename = filename
        self.header = header

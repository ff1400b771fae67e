"""``ami3 step NAME INPUT [--param value ...]``: one pipeline step on one input, like
jwst's ``strun``.

The step's parameters come from its spec: defaults < ``--config FILE.toml``
(its ``[steps.NAME]`` table, or its top-level keys when it has no ``[steps]``) < the
command line (``--window-radius 30`` or ``--window_radius 30``; values are TOML literals:
``true``, ``[1, 2]``; a list option also takes several words). The product is written
with the step's suffix into ``--output-dir`` (default: the current folder), never over
an input. ``ami3 step NAME --help`` lists the parameters with their defaults.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from types import SimpleNamespace
from typing import Any

from ami3.errors import ConfigError

#: Common parameters with no meaning for a single step run from the command line.
HIDDEN = ("skip", "save_results")


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``ami3 step NAME INPUT [options]`` with ``sub`` (the step's own parser reads
    the options)."""
    p = sub.add_parser("step", add_help=False, help="run one step on one input (like strun)",
                       description=__doc__.split("\n\n")[1] if __doc__ else None,
                       usage="ami3 step NAME INPUT [--PARAM VALUE ...] [--config FILE.toml] "
                       "[--output-dir DIR]")
    p.add_argument("-h", "--help", action="store_true", help="show the step's parameters")
    p.add_argument("step_name", nargs="?", metavar="NAME", help="step alias or class name")
    p.add_argument("step_args", nargs=argparse.REMAINDER, metavar="...",
                   help="the input and the step's options")


def step_classes() -> dict[str, type]:
    """{alias: Step class} of the pipeline's steps, in pipeline order."""
    from ami3.pipeline import Ami3Pipeline

    return dict(Ami3Pipeline.step_defs)


def find_step(name: str) -> type:
    """The step class by alias (``badpix``) or class name (``BadPixStep``), any case."""
    for alias, cls in step_classes().items():
        if name.lower() in (alias, cls.__name__.lower()):
            return cls
    raise ConfigError(f"no step {name!r}; steps: {', '.join(step_classes())}")


def _step_list() -> str:
    lines = ["steps (ami3 step NAME --help lists a step's parameters):"]
    for alias, cls in step_classes().items():
        doc = (cls.__doc__ or "").strip().splitlines()
        lines.append(f"  {alias:10s} {doc[0] if doc else ''}")
    return "\n".join(lines)


def cli_value(param, words: list[str] | str) -> Any:
    """A parameter's value from its command-line word(s); Param.check validates it later."""
    from ami3.stpipe.config import parse_value

    if param.kind is list:
        words = [words] if isinstance(words, str) else words
        if len(words) == 1 and words[0].lstrip().startswith("["):
            return parse_value(words[0])
        return [w if param.item in (str, None) else parse_value(w) for w in words]
    if param.kind is str:
        return words
    if param.kind is bool:
        return {"true": True, "false": False}.get(words.strip().lower(), words)
    return parse_value(words)


def step_parser(cls) -> argparse.ArgumentParser:
    """The parser of ``ami3 step <alias>``: its input and one option per parameter."""
    from ami3.stpipe.config import toml_value

    alias = cls.class_alias
    doc = (cls.__doc__ or alias).strip()
    p = argparse.ArgumentParser(prog=f"ami3 step {alias}", description=doc)
    p.add_argument("input", help="input file (calibrate: the target's _oi.fits; give its "
                   "calibrators with --calibrators)")
    p.add_argument("--config", metavar="FILE.toml",
                   help=f"read the parameters of [steps.{alias}] of this TOML first")
    p.add_argument("-v", "--verbose", action="count", default=0, help="more logging")
    group = p.add_argument_group(f"parameters of {alias} (TOML values; a list takes "
                                 "several words)")
    for param in cls.full_spec():
        if param.name in HIDDEN:
            continue
        flags = [f"--{param.name.replace('_', '-')}"]
        if "_" in param.name:
            flags.append(f"--{param.name}")
        helptext = (f"{param.help} ({param.rule()}; default {toml_value(param.default)})"
                    if param.name != "output_dir"
                    else "folder for the product (default: the current folder)")
        extra: dict[str, Any] = {}
        if param.kind is list:
            extra["nargs"] = "+"
        elif param.kind is bool:
            extra.update(nargs="?", const="true")
        group.add_argument(*flags, dest=param.name, default=argparse.SUPPRESS,
                           metavar=param.name.upper(), help=helptext.replace("%", "%%"),
                           **extra)
    return p


def _config_section(path: str, alias: str) -> dict[str, Any]:
    from ami3.stpipe.config import load_toml

    data = load_toml(path)
    if "steps" in data:
        section = data["steps"].get(alias, {}) if isinstance(data["steps"], dict) else None
    else:
        section = data
    if not isinstance(section, dict):
        raise ConfigError(f"{path}: [steps.{alias}] is not a table")
    return section


def _guard_inputs(step, inputs: list[Path], written: list[Path]) -> None:
    """Make the step refuse to save over any of ``inputs`` (checked now for the product
    named after the input, and again at each save); record what it saves."""
    protected = {p.resolve() for p in inputs}

    def check(path: Path) -> Path:
        if path.resolve() in protected:
            raise ConfigError(f"{path}: is an input of this step; not overwritten (use "
                              "--output-dir or --suffix)")
        return path

    check(step.output_path(SimpleNamespace(filename=inputs[0].name)))
    original = step.save_product

    def save(product, suffix=None):
        check(step.output_path(product, suffix))
        saved = original(product, suffix)
        written.append(Path(saved))
        return saved

    step.save_product = save


def run(args: argparse.Namespace) -> int:
    """Run one step on one input with the given options and print the files it wrote; without
    a step name, list the steps (exit status 2 unless ``--help``)."""
    if args.step_name is None:
        print(_step_list(), file=sys.stdout if args.help else sys.stderr)
        return 0 if args.help else 2
    cls = find_step(args.step_name)
    ns = step_parser(cls).parse_args(list(args.step_args) + (["--help"] if args.help else []))
    if ns.verbose:
        logging.getLogger().setLevel(logging.DEBUG)
    spec = {p.name: p for p in cls.full_spec()}
    values = _config_section(ns.config, cls.class_alias) if ns.config else {}
    values.update(skip=False, save_results=True)
    values.update({name: cli_value(spec[name], getattr(ns, name)) for name in spec
                   if name not in HIDDEN and hasattr(ns, name)})
    step = cls(values)  # ConfigError naming every bad parameter
    inputs = [Path(ns.input)] + [Path(c) for c in values.get("calibrators", []) or []]
    missing = [str(p) for p in inputs if not p.is_file()]
    if missing:
        raise ConfigError(f"{', '.join(missing)}: no such input file")
    written: list[Path] = []
    _guard_inputs(step, inputs, written)
    step.run(ns.input)
    for path in written:
        print(f"wrote {path}")
    return 0

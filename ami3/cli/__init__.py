"""The ``ami3`` command line: one sub-command module per verb.

Each module named in ``COMMANDS`` provides ``add_parser(subparsers)`` and
``run(args) -> int``. Errors derived from :class:`ami3.Ami3Error` become one-line messages
with their exit code (2 usage/config, 1 data/processing); ``-v`` adds the traceback.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
import traceback

from ami3 import __version__
from ami3.errors import Ami3Error

COMMANDS: tuple[str, ...] = ("run", "config", "info", "demo", "fit", "simulate", "plan", "compare")

log = logging.getLogger("ami3")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ami3",
        description="Stage-3 pipeline for JWST NIRISS Aperture Masking Interferometry.",
    )
    parser.add_argument("--version", action="version", version=f"ami3 {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0,
                        help="more logging; -v also shows tracebacks on errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        importlib.import_module(f"ami3.cli.{name}").add_parser(sub)
    return parser


def _setup_logging(verbosity: int) -> None:
    level = logging.DEBUG if verbosity > 1 else logging.INFO
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s",
                        datefmt="%H:%M:%S", stream=sys.stderr)
    logging.getLogger("matplotlib").setLevel(logging.WARNING)


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``ami3`` command; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    verbose = args.verbose + getattr(args, "sub_verbose", 0)
    _setup_logging(verbose)
    try:
        return int(importlib.import_module(f"ami3.cli.{args.command}").run(args) or 0)
    except Ami3Error as exc:
        if verbose:
            traceback.print_exc()
        print(f"ami3 {args.command}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except OSError as exc:  # a file ami3 could not read or write: one line naming it
        if verbose:
            traceback.print_exc()
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"ami3 {args.command}: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"ami3 {args.command}: interrupted", file=sys.stderr)
        return 130


def add_verbose(parser: argparse.ArgumentParser) -> None:
    """Let ``-v`` follow the sub-command too (``ami3 run cfg.toml -v``)."""
    parser.add_argument("-v", "--verbose", dest="sub_verbose", action="count", default=0,
                        help="more logging; shows tracebacks on errors")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

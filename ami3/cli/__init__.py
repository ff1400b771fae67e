"""The ``ami3`` command line: one sub-command module per verb.

Each module named in ``COMMANDS`` provides ``add_parser(subparsers)`` and
``run(args) -> int``. Errors derived from :class:`ami3.Ami3Error` become one-line messages
with their exit code (2 usage/config, 1 data/processing); ``-v`` adds the traceback.
SIGINT and SIGTERM stop a command cleanly: one line, exit status 130 or 143.

Logging is quiet by default: warnings and errors only (results go to stdout). ``-v``
adds what each step did (INFO), ``-vv`` debugging detail, ``-q`` leaves errors only.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import signal
import sys
import threading
import traceback
from collections.abc import Iterator
from contextlib import contextmanager

from ami3 import __version__
from ami3.errors import Ami3Error, Interrupted

COMMANDS: tuple[str, ...] = ("run", "step", "config", "info", "demo", "fit", "simulate", "plan",
                             "compare")
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)

log = logging.getLogger("ami3")


def build_parser() -> argparse.ArgumentParser:
    """The ``ami3`` argument parser: global options and one sub-command per name in COMMANDS."""
    parser = argparse.ArgumentParser(
        prog="ami3",
        description="Stage-3 pipeline for JWST NIRISS Aperture Masking Interferometry.",
    )
    parser.add_argument("--version", action="version", version=f"ami3 {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0,
                        help="more logging (-v: what each step did, -vv: debugging); "
                        "-v also shows tracebacks on errors")
    parser.add_argument("-q", "--quiet", action="store_true",
                        help="errors only: no warnings, no progress")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        importlib.import_module(f"ami3.cli.{name}").add_parser(sub)
    return parser


def log_level(verbosity: int, quiet: bool = False) -> int:
    """ERROR with ``quiet``, else WARNING, INFO (-v) or DEBUG (-vv)."""
    if quiet:
        return logging.ERROR
    return (logging.WARNING, logging.INFO)[verbosity] if verbosity < 2 else logging.DEBUG


def _setup_logging(level: int) -> None:
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s",
                        datefmt="%H:%M:%S", stream=sys.stderr)
    log.setLevel(level)  # ami3's own loggers, also where the root already has handlers
    logging.getLogger("matplotlib").setLevel(logging.WARNING)


@contextmanager
def stopping_on_signals() -> Iterator[None]:
    """Within the block SIGINT and SIGTERM raise :class:`Interrupted` in the main thread,
    so that every ``with``/``finally`` cleans up. Only the first: later ones are ignored
    while that cleanup (bounded: workers are killed, not waited for) runs."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def stop(signum: int, frame) -> None:
        for sig in STOP_SIGNALS:
            signal.signal(sig, signal.SIG_IGN)
        raise Interrupted(signum)

    saved = {sig: signal.signal(sig, stop) for sig in STOP_SIGNALS}
    try:
        yield
    finally:
        for sig, handler in saved.items():
            signal.signal(sig, handler)


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``ami3`` command; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    verbose = args.verbose + getattr(args, "sub_verbose", 0)
    args.quiet = args.quiet or getattr(args, "sub_quiet", False)
    before = log.level
    _setup_logging(log_level(verbose, args.quiet))
    try:
        with stopping_on_signals():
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
    except KeyboardInterrupt as exc:
        print(f"ami3 {args.command}: {getattr(exc, 'message', 'interrupted')}",
              file=sys.stderr, flush=True)
        return getattr(exc, "exit_code", 128 + signal.SIGINT)
    finally:
        log.setLevel(before)  # main() called in-process (tests) leaves no trace


def add_verbose(parser: argparse.ArgumentParser) -> None:
    """Let ``-v`` and ``-q`` follow the sub-command too (``ami3 run cfg.toml -v``)."""
    parser.add_argument("-v", "--verbose", dest="sub_verbose", action="count", default=0,
                        help="more logging (-v: what each step did, -vv: debugging); "
                        "shows tracebacks on errors")
    parser.add_argument("-q", "--quiet", dest="sub_quiet", action="store_true",
                        help="errors only: no warnings, no progress")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

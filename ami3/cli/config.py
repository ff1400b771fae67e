"""``ami3 config show`` and ``ami3 config validate``."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``ami3 config show`` and ``ami3 config validate`` with ``sub``."""
    p = sub.add_parser("config", help="show or validate configurations",
                       description="Show the complete configuration (the default, or the one "
                       "in effect for a file) or validate one.")
    verbs = p.add_subparsers(dest="verb", metavar="VERB", required=True)
    show = verbs.add_parser("show", help="print the complete configuration as TOML",
                            description="Print every section and key with its help: the "
                            "shipped default, or with CONFIG.toml (and --set) the "
                            "configuration a run of it uses.")
    show.add_argument("name", nargs="?", default="ami3",
                      help="a run configuration TOML file, or a pipeline name (default: ami3)")
    _add_sets(show)
    val = verbs.add_parser("validate", help="check a configuration; exit 0 or list problems",
                           description="Check every section and key as `ami3 run` does "
                           "before it writes anything; exit 2 listing every problem.")
    val.add_argument("config", help="run configuration TOML file")
    _add_sets(val)


def _add_sets(p: argparse.ArgumentParser) -> None:
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                   help="override a setting, as for `ami3 run` (repeatable)")


def run(args: argparse.Namespace) -> int:
    """Print the complete configuration as TOML (``show``) or check a run configuration
    (``validate``; a ConfigError lists every problem); returns 0."""
    from ami3.pipeline import default_config_text, render_effective_config, validate_config

    if args.verb == "show":
        is_file = args.name.endswith(".toml") or Path(args.name).is_file()
        if is_file or args.sets:
            print(render_effective_config(args.name if is_file else None, args.sets), end="")
        else:
            print(default_config_text(args.name), end="")
        return 0
    validate_config(args.config, args.sets)
    print(f"{args.config}: OK")
    return 0

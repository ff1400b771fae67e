"""``ami3 config show`` and ``ami3 config validate``."""

from __future__ import annotations

import argparse


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("config", help="show or validate configurations",
                       description="Show the complete default configuration or validate one.")
    verbs = p.add_subparsers(dest="verb", metavar="VERB", required=True)
    show = verbs.add_parser("show", help="print the complete default TOML configuration")
    show.add_argument("name", nargs="?", default="ami3", help="pipeline name (default: ami3)")
    val = verbs.add_parser("validate", help="check a configuration; exit 0 or list problems")
    val.add_argument("config", help="run configuration TOML file")


def run(args: argparse.Namespace) -> int:
    from ami3.pipeline import default_config_text, validate_config

    if args.verb == "show":
        print(default_config_text(args.name), end="")
        return 0
    validate_config(args.config)
    print(f"{args.config}: OK")
    return 0

"""``ami3 run CONFIG.toml``: the whole pipeline over the configured exposures."""

from __future__ import annotations

import argparse
import sys

from ami3.cli import add_verbose
from ami3.errors import ConfigError


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="run the pipeline on the inputs of a configuration",
                       description="Run badpix -> crop -> extract -> clip -> calibrate (-> fit) "
                       "on the [inputs] of CONFIG.toml and print a summary table.")
    p.add_argument("config", help="run configuration (see `ami3 config show`)")
    p.add_argument("--output-dir", help="folder for all products (overrides [pipeline])")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                   help="override a setting, e.g. --set steps.extract.window=30 (repeatable)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    add_verbose(p)


def summary_table(result) -> str:
    rows = [("file", "filter", "frames", "CP rms (deg)", "calibrators", "product")]
    for s in result.science:
        rows.append((s.path.name, s.filter, s.frames,
                     "-" if s.error else f"{s.cp_rms_deg:.3f}",
                     str(len(s.calibrators)), str(s.product_path or s.error or "(not saved)")))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths)) for r in rows)


def run(args: argparse.Namespace) -> int:
    from ami3.pipeline import build_pipeline
    from ami3.runconfig import load_run_config

    cfg = load_run_config(args.config, args.sets, args.output_dir)
    if not cfg.science:
        raise ConfigError(f"{args.config}: no science exposures; set [inputs] science "
                          "(files or globs) or association")
    pipe = build_pipeline(cfg.pipeline)
    result = pipe.run_inputs(cfg.science, cfg.calibrators,
                             progress=not args.no_progress and sys.stderr.isatty())
    print(summary_table(result))
    for line in result.failed:
        print(f"FAILED {line}", file=sys.stderr)
    return 1 if result.failed else 0

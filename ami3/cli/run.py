"""``ami3 run CONFIG.toml``: the whole pipeline over the configured exposures.

The run goes through the batch runner (``ami3.batch``): science exposures are grouped
with their calibrators from the headers, products that are up to date are skipped, the
output folder is locked, and a run report records what happened: each run's own
``run-report-<UTC time>-<pid>.json`` (kept) and ``run-report.json``, a copy of the latest.
Progress goes to stderr (a bar on a terminal, plain lines otherwise; none with ``-q`` or
``--no-progress``), the summary table to stdout.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import sys

from ami3.cli import add_verbose
from ami3.cli.progress import RunProgress
from ami3.errors import ConfigError


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="run the pipeline on the inputs of a configuration",
                       description="Run badpix -> crop -> extract -> clip -> calibrate (-> fit) "
                       "on the [inputs] of CONFIG.toml and print a summary table. Products "
                       "that are up to date (same inputs, configuration and ami3 version) "
                       "are skipped; run-report-<UTC time>-<pid>.json in the output folder (and "
                       "run-report.json, a copy of the latest) lists what was "
                       "processed, skipped and failed. Exit status 1 when anything failed, "
                       "3 when another run holds the output folder.")
    p.add_argument("config", help="run configuration (see `ami3 config show`)")
    p.add_argument("--output-dir", help="folder for all products (overrides [pipeline])")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                   help="override a setting, e.g. --set steps.extract.window_radius=30 "
                   "(repeatable)")
    p.add_argument("--no-progress", action="store_true",
                   help="no progress (a bar on a terminal, else one line per finished "
                   "exposure or group)")
    p.add_argument("--dry-run", action="store_true",
                   help="print the plan (groups, products, what would be skipped) and stop")
    p.add_argument("--force", action="store_true",
                   help="redo every product, even those that are up to date")
    p.add_argument("--jobs", "-j", type=int, default=None, metavar="N",
                   help="local worker processes (default: [execution] jobs, else 1)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="run the tasks on the Dask distributed scheduler at ADDRESS "
                   "(e.g. tcp://10.0.0.1:8786); same as [execution] backend = \"dask\"")
    add_verbose(p)


def summary_table(result) -> str:
    rows = [("file", "filter", "frames", "CP rms (deg)", "calibrators", "product")]
    for s in result.science:
        rows.append((s.path.name, s.filter, s.frames,
                     "-" if s.error else f"{s.cp_rms_deg:.3f}",
                     str(len(s.calibrators)), str(s.product_path or s.error or "(not saved)")))
    return _table(rows)


def _table(rows: list[tuple[str, ...]]) -> str:
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ("  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)) for r in rows)
    return "\n".join(line.rstrip() for line in lines)


def batch_table(result) -> str:
    """One row per science group of a batch run: status, filter, CP rms, product."""
    rows = [("file", "status", "filter", "frames", "CP rms (deg)", "calibrators", "product")]
    for item in (i for i in result.items if i.kind == "group"):
        rms = item.summary.get("cp_rms_deg")
        rows.append((item.name, item.status, str(item.summary.get("filter", "-")),
                     str(item.summary.get("frames", "-")),
                     "-" if rms is None else f"{rms:.3f}", str(len(item.calibrators)),
                     item.products[0] if item.products else item.reason))
    return _table(rows)


@contextlib.contextmanager
def _logging_beside(shown: RunProgress | None):
    """Log records printed above the progress bar, not through it."""
    if shown is None or not shown.tty:
        yield
        return
    from tqdm.contrib.logging import logging_redirect_tqdm

    with logging_redirect_tqdm(loggers=[logging.getLogger()]):
        yield


def run(args: argparse.Namespace) -> int:
    from ami3.batch import BatchOptions, format_plan, run_batch
    from ami3.batch.tasks import default_adapter
    from ami3.runconfig import load_run_config

    cfg = load_run_config(args.config, args.sets, args.output_dir)
    if not cfg.science and not cfg.calibrators:
        raise ConfigError(f"{args.config}: no science exposures; set [inputs] science "
                          "(files or globs) or association")
    if args.jobs is not None and args.jobs < 1:
        raise ConfigError(f"--jobs {args.jobs}: must be 1 or more")
    options = BatchOptions(jobs=args.jobs, scheduler=args.scheduler, force=args.force,
                           dry_run=args.dry_run, adapter=default_adapter())
    quiet = getattr(args, "quiet", False)
    shown = None if args.no_progress or quiet or args.dry_run else RunProgress()
    if shown is not None:
        options.progress, options.on_progress = shown.finished, shown.step
        options.on_phase = shown.phase
    try:
        with _logging_beside(shown):
            result = run_batch(cfg, options)
    finally:
        if shown is not None:
            shown.close()
    if args.dry_run:
        print(format_plan(result.plan))
        return 0
    if not result.plan.groups and not result.failed:
        raise ConfigError(f"{args.config}: no science exposures among the inputs (all are "
                          "calibrators: IS_PSF or [inputs] calibrator_targets)")
    print(batch_table(result))
    print(f"{len(result.processed)} processed, {len(result.skipped)} up to date, "
          f"{len(result.failed)} failed in {result.seconds:.1f} s on {result.engine}; "
          f"report: {result.report_path}")
    for item in result.failed:
        print(f"FAILED {item.line()}", file=sys.stderr)
    return 1 if result.failed else 0

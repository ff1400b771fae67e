"""``ami3 run CONFIG.toml``: the whole pipeline over the configured exposures.

The run goes through the batch runner (``ami3.batch``): science exposures are grouped
with their calibrators from the headers, products that are up to date are skipped, the
output folder is locked, and a run report records what happened: each run's own
``run-report-<UTC time>-<pid>.json`` (kept) and ``run-report.json``, a copy of the latest.
Progress goes to stderr (a bar on a terminal, plain lines otherwise; none with ``-q`` or
``--no-progress``), the summary table to stdout.

Exit status: 0 every science exposure calibrated; 1 something failed; 2 usage or
configuration error (nothing written); 3 another run holds the output folder; 4 finished,
but some science products are UNCALIBRATED (``--allow-uncalibrated`` or ``[execution]
allow_uncalibrated = true``: 0 then); 130/143 stopped by SIGINT/SIGTERM.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import sys

from ami3.cli import add_verbose
from ami3.cli.progress import RunProgress
from ami3.errors import ConfigError

#: ``ami3 run``'s exit status when it finished but some science products are UNCALIBRATED.
EXIT_UNCALIBRATED = 4


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``ami3 run CONFIG`` and its overrides, engine and progress options."""
    p = sub.add_parser("run", help="run the pipeline on the inputs of a configuration",
                       description="Run badpix -> crop -> extract -> clip -> calibrate (-> fit) "
                       "on the [inputs] of CONFIG.toml and print a summary table. Products "
                       "that are up to date (same inputs, configuration and ami3 version) "
                       "are skipped; run-report-<UTC time>-<pid>.json in the output folder "
                       "(and run-report.json, a copy of the latest) lists what was "
                       "processed, skipped and failed, and every input's role. Exit status: "
                       "0 all science calibrated; 1 anything failed; 2 usage or configuration "
                       "error; 3 another run holds the output folder; 4 finished, but some "
                       "science products are UNCALIBRATED (no usable calibrator; written as "
                       "_uncaloi.fits), unless --allow-uncalibrated; 130/143 stopped by "
                       "SIGINT/SIGTERM (the workers stop, the lock and scratch are removed; "
                       "rerun to resume).")
    p.add_argument("config", help="run configuration TOML (see `ami3 config show`), or a "
                   "jwst association *_asn.json: its science and psf members with the "
                   "default settings, products in the current folder unless --output-dir")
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
    p.add_argument("--allow-uncalibrated", action="store_true", default=None,
                   help="exit 0 even when some science products are UNCALIBRATED (same as "
                   "[execution] allow_uncalibrated = true)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="run the tasks on the Dask distributed scheduler at ADDRESS "
                   "(e.g. tcp://10.0.0.1:8786); same as [execution] backend = \"dask\"")
    add_verbose(p)


def _calibrators(used: int | None, given: int) -> str:
    """"used/given" (NCALUSED of the product header over those given), or "given"."""
    return str(given) if used is None or used == given else f"{used}/{given}"


def _table(rows: list[tuple[str, ...]]) -> str:
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ("  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)) for r in rows)
    return "\n".join(line.rstrip() for line in lines)


def outcome(item) -> str:
    """What came of one input, in a word or two (the summary table's "status")."""
    if item.status == "failed":
        return "FAILED"
    word = ("UNCALIBRATED" if item.uncalibrated else "calibrated") if item.kind == "group" \
        else "done"
    return f"{word} (up to date)" if item.status == "skipped" else word


def batch_table(result) -> str:
    """One row per input of a batch run (its science group's where it has one): role,
    outcome, filter, CP rms, the calibrators the product's header says were used (NCALUSED,
    "/given" when fewer), its pointing status (CALPOINT), product (or why there is none)."""
    rows = [("file", "role", "status", "filter", "frames", "CP rms (deg)", "calibrators",
             "pointing", "product")]
    by_name: dict[str, object] = {}
    for item in result.items:  # a group's row wins over its exposure's
        if item.kind == "group" or item.name not in by_name:
            by_name[item.name] = item
    records = {r.name: r for r in getattr(result.plan, "records", [])}
    for name in sorted(by_name, key=lambda n: (records[n].role != "science", n)
                       if n in records else (True, n)):
        item = by_name[name]
        rms = item.summary.get("cp_rms_deg")
        role = records[name].role if name in records else item.role
        rows.append((name, role or "-", outcome(item), str(item.summary.get("filter", "-")),
                     str(item.summary.get("frames", "-")),
                     "-" if rms is None else f"{rms:.3f}",
                     _calibrators(item.summary.get("used"), len(item.calibrators))
                     if item.kind == "group" else "-",
                     (item.summary.get("pointing") or item.pointing.upper() or "-")
                     if item.kind == "group" else "-",
                     item.reason if item.status == "failed" or not item.products
                     else item.products[0]))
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
    """Run the batch of a run configuration (or only show its plan with ``--dry-run``);
    returns 0, 1 when a task failed, EXIT_UNCALIBRATED when a product is UNCALIBRATED
    (and that is not allowed)."""
    from ami3.batch import BatchOptions, format_plan, run_batch
    from ami3.batch.tasks import default_adapter, load_adapter
    from ami3.pipeline import validate_config
    from ami3.runconfig import is_association

    adapter = default_adapter()
    cfg = validate_config(args.config, args.sets, args.output_dir,
                          build=load_adapter(adapter).build_pipeline)
    if not cfg.science and not cfg.calibrators:
        raise ConfigError(f"{args.config}: no science exposures; " + (
            'no member has exptype "science" or "psf"' if is_association(args.config)
            else "set [inputs] science (files or globs) or association"))
    if args.jobs is not None and args.jobs < 1:
        raise ConfigError(f"--jobs {args.jobs}: must be 1 or more")
    options = BatchOptions(jobs=args.jobs, scheduler=args.scheduler, force=args.force,
                           dry_run=args.dry_run, adapter=adapter,
                           allow_uncalibrated=args.allow_uncalibrated)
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
    print(batch_table(result))
    uncal = result.uncalibrated
    print(f"{len(result.processed)} processed, {len(result.skipped)} up to date, "
          f"{len(result.failed)} failed, {len(uncal)} UNCALIBRATED in {result.seconds:.1f} s "
          f"on {result.engine}; report: {result.report_path}")
    for item in result.failed:
        print(f"FAILED {item.line()}", file=sys.stderr)
    for item in uncal:
        print(f"UNCALIBRATED {item.name}: {item.uncalibrated}", file=sys.stderr)
    if result.failed:
        return 1
    return EXIT_UNCALIBRATED if uncal and not result.allow_uncalibrated else 0

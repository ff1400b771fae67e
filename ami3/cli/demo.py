"""``ami3 demo``: the default pipeline end to end on real or simulated data.

With the program-1093 commissioning data at hand (``../shared/data/jwst-1093`` or
``$AMI3_DEMO_DATA``) it calibrates AB Dor by HD 37093 in F480M, F430M and F380M; otherwise
it first simulates a binary and a calibrator of one visit and runs on those. The demo
writes the run configuration ``ami3-demo.toml`` into its output folder and runs it as
``ami3 run`` would: same runner, products, report and exit status.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from ami3.cli import add_verbose

REAL_SCIENCE = "corr_jw01093012001_0310[234]_00001_nis_calints.fits"
REAL_CALIBRATORS = "corr_jw01093015001_0310[234]_00001_nis_calints.fits"
#: The run configuration the demo writes into its output folder and runs.
DEMO_CONFIG = "ami3-demo.toml"
#: How the demo's configuration shows turning on the intermediates the default leaves out.
INTERMEDIATES_HELP = """
# The default saves each exposure's _oi.fits and the calibrated _caloi.fits. Every step can
# also write its own product: uncomment a table (or run with e.g.
# --set steps.badpix.save_results=true) to keep the bad-pixel corrected cube (_badpix),
# the cut-outs (_crop) or the per-integration observables (_rawoi).
# [steps.badpix]
# save_results = true
# [steps.crop]
# save_results = true
# [steps.extract]
# save_results = true
"""


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``ami3 demo`` with ``sub``."""
    p = sub.add_parser("demo", help="run the default pipeline end to end on demo data",
                       description=__doc__.split("\n\n")[1] if __doc__ else None)
    p.add_argument("--output-dir", default="demo-output", help="where products go")
    p.add_argument("--simulated", action="store_true",
                   help="use simulated data even when the real commissioning data are present")
    add_verbose(p)


def find_real_data() -> Path | None:
    """The commissioning data folder, if present."""
    for cand in (os.environ.get("AMI3_DEMO_DATA"), "../shared/data/jwst-1093",
                 Path(__file__).resolve().parents[3] / "shared/data/jwst-1093"):
        if cand and Path(cand, REAL_SCIENCE.replace("0310[234]", "03102")).is_file():
            return Path(cand).resolve()
    return None


def simulate_inputs(folder: Path) -> tuple[list[Path], list[Path]]:
    """A binary (150 mas, dmag 3) and a point-source calibrator of one visit, F480M."""
    from ami3.simulate import SimParams, simulate_exposure

    folder.mkdir(parents=True, exist_ok=True)
    common = dict(filter="F480M", nints=30, photons=2e6, visit_seed=7, piston_rms_nm=10.0,
                  roll_deg=120.0)
    sci = folder / "jw09999001001_01101_00001_nis_calints.fits"
    cal = folder / "jw09999002001_01101_00001_nis_calints.fits"
    if not sci.exists():
        simulate_exposure(SimParams(scene="binary", sep_mas=150.0, pa_deg=45.0, dmag=3.0,
                                    seed=1, target_name="DEMO-BINARY", **common)).write(sci)
    if not cal.exists():
        simulate_exposure(SimParams(scene="point", seed=2, target_name="DEMO-CAL", is_psf=True,
                                    **common)).write(cal)
    return [sci], [cal]


def write_run_config(path: Path, science: list[Path], calibrators: list[Path],
                     output_dir: Path) -> Path:
    """The demo's run configuration (absolute paths): rerun it with ``ami3 run``."""
    from ami3.stpipe.config import toml_value

    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(
        "# written by `ami3 demo`; the same run: ami3 run " + path.name + "\n"
        "[inputs]\n"
        f"science = {toml_value([str(p) for p in science])}\n"
        f"calibrators = {toml_value([str(p) for p in calibrators])}\n\n"
        "[pipeline]\n"
        f"output_dir = {toml_value(str(output_dir))}\n"
        f"{INTERMEDIATES_HELP}")
    return path


def run(args: argparse.Namespace) -> int:
    """Run the default pipeline on the commissioning data (AB Dor, HD 37093) when present, else
    on a simulated binary and calibrator; returns ``ami3 run``'s exit status."""
    from ami3.cli import build_parser
    from ami3.cli import run as run_command

    out = Path(args.output_dir).resolve()
    real = None if args.simulated else find_real_data()
    if real is not None:
        science = sorted(real.glob(REAL_SCIENCE))
        calibrators = sorted(real.glob(REAL_CALIBRATORS))
        print(f"ami3 demo: AB Dor calibrated by HD 37093 from {real}")
    else:
        science, calibrators = simulate_inputs(out / "simulated-inputs")
        why = "--simulated" if args.simulated else "no commissioning data found"
        print(f"ami3 demo: {why}; simulated a binary and a calibrator in {out}")
    config = write_run_config(out / DEMO_CONFIG, science, calibrators, out)
    print(f"ami3 demo: ami3 run {config}")
    # exactly what `ami3 run CONFIG` does: the same parser defaults, runner and exit status
    status = run_command.run(build_parser().parse_args(["run", str(config)]))
    print(f"ami3 demo: products are in {out}")
    return status

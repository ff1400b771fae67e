"""Regenerate the CI reference products in ``tests/reference/`` (``make reference``).

Simulates fixed-seed inputs (a binary and a point-source calibrator of one visit, few
integrations), runs the default pipeline on them through the batch runner, and keeps
the OIFITS products (``KEEP``; with SOURCE_DATE_EPOCH fixed, so a regeneration without a code change
gives byte-identical files). The regression test (tests/test_batch_reference.py) makes
the same inputs, runs the same configuration and ``ami3 compare``s with these files.

Usage: ``python -m ami3.batch.make_reference [--out tests/reference]``. A change of the
reference products must be explained in CHANGELOG.md.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
from pathlib import Path

#: SOURCE_DATE_EPOCH used for the reference products (2026-01-01T00:00:00Z).
EPOCH = "1767225600"
SCIENCE = "jw09990001001_01101_00001_nis_calints.fits"
CALIBRATOR = "jw09990002001_01101_00001_nis_calints.fits"
#: Products kept as references: the observables (image products are large; the
#: regression test still checks them across engines).
KEEP = ("*_oi.fits", "*_caloi.fits")
#: Tolerances the regression test uses: ``NSIGMA`` for the observables and their errors
#: (in units of the error), correlations, z-scores and frame metrics (in units of their
#: scatter); ``RTOL`` for other numbers. Another CPU or thread count moves these numbers
#: by < 1e-3 of their error (float32 sums in another order), 10 x inside NSIGMA.
NSIGMA = 0.01
RTOL = 1e-5


def simulate_inputs(folder: Path) -> list[Path]:
    """The fixed-seed calints inputs: binary (150 mas, dmag 2) and calibrator, F480M."""
    from ami3.simulate import SimParams, simulate_exposure

    folder.mkdir(parents=True, exist_ok=True)
    common = dict(filter="F480M", nints=4, photons=2e6, visit_seed=7, piston_rms_nm=10.0,
                  roll_deg=120.0, n_wavelengths=5, program="09990", date_obs="2026-01-01")
    specs = {SCIENCE: dict(scene="binary", sep_mas=150.0, pa_deg=45.0, dmag=2.0, seed=1,
                           target_name="REF-BINARY", observation="001",
                           time_obs="01:00:00.000"),
             CALIBRATOR: dict(scene="point", seed=2, target_name="REF-CAL", is_psf=True,
                              observation="002", time_obs="02:00:00.000")}
    paths = []
    for name, spec in specs.items():
        path = folder / name
        simulate_exposure(SimParams(**common, **spec)).write(path)
        paths.append(path)
    return paths


def run_reference(inputs: Path, out: Path, *, jobs: int = 1):
    """Run the default pipeline over ``inputs`` into ``out``; returns the BatchResult."""
    from ami3.batch import BatchOptions, run_batch
    from ami3.runconfig import RunConfig

    files = sorted(inputs.glob("*_calints.fits"))
    cfg = RunConfig(science=files, calibrators=[], pipeline={"output_dir": str(out)})
    return run_batch(cfg, BatchOptions(jobs=jobs, force=True))


def main(argv: list[str] | None = None) -> int:
    """Command line entry: simulate the inputs, run them and copy the kept products to
    ``--out``; returns the exit status (1 when a task failed)."""
    parser = argparse.ArgumentParser(prog="python -m ami3.batch.make_reference",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="tests/reference", help="reference folder")
    args = parser.parse_args(argv)
    out = Path(args.out)
    os.environ["SOURCE_DATE_EPOCH"] = EPOCH
    with tempfile.TemporaryDirectory() as tmp:
        inputs = simulate_inputs(Path(tmp) / "inputs")
        result = run_reference(inputs[0].parent, Path(tmp) / "products")
        if result.failed:
            for item in result.failed:
                print(f"FAILED {item.line()}", file=sys.stderr)  # noqa: T201 (a script)
            return 1
        out.mkdir(parents=True, exist_ok=True)
        for old in out.glob("*.fits"):
            old.unlink()
        kept = {p for pattern in KEEP for p in (Path(tmp) / "products").glob(pattern)}
        for product in sorted(kept):
            shutil.copy(product, out / product.name)
            print(f"wrote {out / product.name}")  # noqa: T201 (a script)
    return 0


if __name__ == "__main__":
    sys.exit(main())

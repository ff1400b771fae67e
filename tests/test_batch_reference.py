"""The default pipeline on fixed-seed simulated inputs, through the batch runner.

- its calibrated closure phases agree with the simulated binary (independent truth);
- the products match tests/reference/ (``ami3 compare``; regenerate with
  ``make reference`` = ``python -m ami3.batch.make_reference``, explained in CHANGELOG.md);
- a Dask LocalCluster run gives byte-identical products (SOURCE_DATE_EPOCH set).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from astropy.io import fits

from ami3.batch import BatchOptions, run_batch
from ami3.batch.compare import compare, format_report
from ami3.batch.make_reference import (
    EPOCH,
    NSIGMA,
    RTOL,
    SCIENCE,
    run_reference,
    simulate_inputs,
)
from ami3.runconfig import RunConfig

REFERENCE = Path(__file__).resolve().parent / "reference"
MAS = np.pi / 180 / 3600e3


def binary_cp(path: Path, truth) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(measured CP, its error, model CP of the true binary), deg, from OI_T3."""
    t3 = fits.getdata(path, "OI_T3")
    lam = float(fits.getdata(path, "OI_WAVELENGTH")["EFF_WAVE"][0])
    comp = next(s for s in truth.sources if s.sep_mas > 0)
    ratio = 10 ** (-0.4 * comp.dmag)
    dra = comp.sep_mas * MAS * np.sin(np.radians(comp.pa_deg))
    ddec = comp.sep_mas * MAS * np.cos(np.radians(comp.pa_deg))

    def vis(u, v):
        return 1 + ratio * np.exp(-2j * np.pi * (u * dra + v * ddec) / lam)

    u1, v1, u2, v2 = (np.asarray(t3[c], float) for c in ("U1COORD", "V1COORD", "U2COORD",
                                                          "V2COORD"))
    model = np.degrees(np.angle(vis(u1, v1) * vis(u2, v2) * np.conj(vis(u1 + u2, v1 + v2))))
    return np.asarray(t3["T3PHI"], float), np.asarray(t3["T3PHIERR"], float), model


def test_pipeline_matches_truth_reference_and_engines(tmp_path, monkeypatch):
    from ami3.simulate import read_truth

    distributed = pytest.importorskip("distributed")
    monkeypatch.setenv("SOURCE_DATE_EPOCH", EPOCH)
    inputs = simulate_inputs(tmp_path / "inputs")
    result = run_reference(inputs[0].parent, tmp_path / "products")
    assert not result.failed, [i.line() for i in result.failed]

    caloi = tmp_path / "products" / SCIENCE.replace("calints", "caloi")
    cp, err, model = binary_cp(caloi, read_truth(inputs[0]))
    z = ((cp - model + 180) % 360 - 180) / err
    assert np.sqrt(np.mean(model ** 2)) > 10 * np.median(err)  # a real signal to find
    assert np.sqrt(np.mean(z ** 2)) < 3.0 and np.corrcoef(cp, model)[0, 1] > 0.99

    if not list(REFERENCE.glob("*.fits")):
        pytest.fail(f"{REFERENCE} holds no reference products; run `make reference`")
    comparisons = compare(tmp_path / "products", REFERENCE, nsigma=NSIGMA, rtol=RTOL)
    assert all(c.ok for c in comparisons), format_report(comparisons)

    cfg = RunConfig(science=inputs, calibrators=[],
                    pipeline={"output_dir": str(tmp_path / "dask")})
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=False,
                                  dashboard_address=None) as cluster:
        dask = run_batch(cfg, BatchOptions(scheduler=cluster.scheduler_address))
    assert not dask.failed
    for product in sorted((tmp_path / "products").glob("*.fits")):
        assert (tmp_path / "dask" / product.name).read_bytes() == product.read_bytes()

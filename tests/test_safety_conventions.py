"""Conventions a jwst user expects: associations, ``ami3 step``, one code path for the
demo, engine-independent products, and the cards third-party OIFITS loaders read.

The fake steps (tests/batch_fakes.py) make each exposure's "closure phases" the known
block values of its SCI cube, so calibrated products have an independent truth.
"""

from __future__ import annotations

import json
from pathlib import Path

import batch_fakes as bf
import numpy as np
import pytest
from astropy.io import fits

from ami3.cli import main


@pytest.fixture
def fakes(monkeypatch):
    """Point ``ami3 run`` at the fake steps."""
    import ami3.batch.tasks as tasks

    monkeypatch.setattr(tasks, "DEFAULT_ADAPTER", "batch_fakes")
    return "batch_fakes"


def _visit(folder: Path) -> dict[str, np.ndarray]:
    """A science exposure and its calibrator (F380M); {file name: block values}."""
    return {"jw01sci_calints.fits": bf.write_calints(folder / "jw01sci_calints.fits", seed=11,
                                                     target="SCI"),
            "jw02cal_calints.fits": bf.write_calints(folder / "jw02cal_calints.fits", seed=22,
                                                     target="CAL", is_psf=True,
                                                     mjd=60000.01, observation="002")}


def _asn(path: Path, members: list[tuple[str, str]]) -> Path:
    """A jwst stage-3 association (the layout of jwst's asn_from_list / calwebb_ami3)."""
    path.write_text(json.dumps({
        "asn_type": "ami3", "asn_rule": "DMS_Level3_Base", "program": "01093",
        "asn_pool": "none", "version_id": None, "code_version": "1.0",
        "products": [{"name": "jw01093-o012_t001_niriss_f380m-nrm",
                      "members": [{"expname": n, "exptype": t} for n, t in members]}]}))
    return path


# -- ami3 run x_asn.json ------------------------------------------------------------------
def test_run_takes_a_jwst_association_directly_and_from_a_toml(tmp_path, fakes, monkeypatch):
    truth = _visit(tmp_path / "data")
    asn = _asn(tmp_path / "data" / "x_asn.json", [("jw01sci_calints.fits", "science"),
                                                   ("jw02cal_calints.fits", "psf")])
    monkeypatch.chdir(tmp_path)
    assert main(["run", str(asn), "--output-dir", "direct", "--no-progress"]) == 0
    expected = truth["jw01sci_calints.fits"] - truth["jw02cal_calints.fits"]
    np.testing.assert_allclose(bf.read_fake(tmp_path / "direct" / "jw01sci_caloi.fits").cp,
                               expected, atol=1e-4)
    # no --output-dir: products go to the current folder
    (tmp_path / "here").mkdir()
    monkeypatch.chdir(tmp_path / "here")
    assert main(["run", str(asn), "--no-progress"]) == 0
    assert (tmp_path / "here" / "jw01sci_caloi.fits").is_file()
    # a TOML naming the association (relative to the TOML)
    cfg = tmp_path / "run.toml"
    cfg.write_text('[inputs]\nassociation = "data/x_asn.json"\n[pipeline]\noutput_dir = "t"\n')
    assert main(["run", str(cfg), "--no-progress"]) == 0
    np.testing.assert_allclose(bf.read_fake(tmp_path / "t" / "jw01sci_caloi.fits").cp,
                               expected, atol=1e-4)


@pytest.mark.parametrize("text, why", [
    ("{not json", "not valid JSON"),
    ('{"asn_type": "ami3"}', '"products"'),
    ('{"products": [{"name": "p"}]}', '"members"'),
    ('{"products": [{"members": [{"expname": "gone_calints.fits", "exptype": "science"}]}]}',
     "gone_calints.fits"),
])
def test_bad_association_is_one_line_naming_the_file(tmp_path, capsys, text, why):
    asn = tmp_path / "bad_asn.json"
    asn.write_text(text)
    out = tmp_path / "out"
    assert main(["run", str(asn), "--output-dir", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(asn) in err[0] and why in err[0], err
    assert not out.exists()


# -- Dask workers get the run's SOURCE_DATE_EPOCH ----------------------------------------
@pytest.mark.slow
def test_dask_workers_get_source_date_epoch_products_byte_identical(tmp_path, fakes,
                                                                     monkeypatch):
    distributed = pytest.importorskip("distributed")
    from ami3.batch import BatchOptions, run_batch
    from ami3.runconfig import load_run_config

    _visit(tmp_path / "in")
    cfg = tmp_path / "run.toml"
    cfg.write_text('[inputs]\nscience = ["in"]\n')
    monkeypatch.delenv("SOURCE_DATE_EPOCH", raising=False)
    # worker processes started without it, as on a cluster started beforehand
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        monkeypatch.setenv("SOURCE_DATE_EPOCH", "1700000000")  # 2023-11-14T22:13:20
        local = run_batch(load_run_config(cfg, output_dir=str(tmp_path / "local")),
                          BatchOptions(jobs=1, adapter=fakes))
        dask = run_batch(load_run_config(cfg, output_dir=str(tmp_path / "dask")),
                         BatchOptions(scheduler=cluster.scheduler_address, adapter=fakes))
    assert not local.failed and not dask.failed and dask.engine.startswith("dask")
    names = sorted(p.name for p in (tmp_path / "local").glob("*.fits"))
    assert len(names) == 3  # the oi of each exposure and the caloi
    for name in names:
        assert fits.getheader(tmp_path / "dask" / name)["DATE"] == "2023-11-14T22:13:20"
        assert (tmp_path / "dask" / name).read_bytes() == (tmp_path / "local" / name).read_bytes()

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
    # dashboard_address ":0": a free port (None still serves on 8787, which may be taken)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=":0") as cluster:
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


# -- ami3 demo runs what ami3 run runs; products carry FILT --------------------------------
@pytest.fixture(scope="module")
def demo_and_run(tmp_path_factory):
    """Products of ``ami3 demo --simulated`` and of ``ami3 run`` on the same inputs and
    configuration (small fixed-seed inputs: ami3.batch.make_reference's); the run also
    keeps the extraction's ``_rawoi`` (off by default)."""
    from ami3.batch.make_reference import EPOCH, simulate_inputs
    from ami3.cli import demo

    tmp = tmp_path_factory.mktemp("demo")
    mp = pytest.MonkeyPatch()
    mp.setenv("SOURCE_DATE_EPOCH", EPOCH)
    sci, cal = simulate_inputs(tmp / "inputs")
    mp.setattr(demo, "simulate_inputs", lambda folder: ([sci], [cal]))
    try:
        assert main(["demo", "--simulated", "--output-dir", str(tmp / "demo")]) == 0
        cfg = tmp / "run.toml"
        cfg.write_text(f'[inputs]\nscience = ["{sci}"]\ncalibrators = ["{cal}"]\n'
                       '[steps.extract]\nsave_results = true\n')
        assert main(["run", str(cfg), "--output-dir", str(tmp / "run"), "--no-progress"]) == 0
    finally:
        mp.undo()
    return tmp / "demo", tmp / "run", sci


@pytest.mark.slow
def test_demo_products_equal_run_products(demo_and_run):
    demo_dir, run_dir, _ = demo_and_run
    names = sorted(p.name for p in demo_dir.glob("*.fits"))
    extra = {p.name for p in run_dir.glob("*.fits")} - set(names)
    assert names and {n.rsplit("_", 1)[1] for n in extra} == {"rawoi.fits"}
    for name in names:
        with fits.open(demo_dir / name) as a, fits.open(run_dir / name) as b:
            assert [h.name for h in a] == [h.name for h in b], name
            for ha, hb in zip(a, b, strict=True):
                assert list(ha.header.keys()) == list(hb.header.keys()), (name, ha.name)
                if isinstance(ha, fits.BinTableHDU):
                    assert ha.data.tobytes() == hb.data.tobytes(), (name, ha.name)
                elif ha.data is not None:
                    np.testing.assert_array_equal(ha.data, hb.data)


@pytest.mark.slow
def test_oifits_products_carry_filt_for_amical(demo_and_run):
    _, run_dir, sci = demo_and_run
    products = sorted(run_dir.glob("*oi.fits"))  # rawoi, oi, caloi
    assert {p.name.rsplit("_", 1)[1] for p in products} >= {"rawoi.fits", "oi.fits",
                                                             "caloi.fits"}
    for path in products:
        assert fits.getval(path, "CONTENT") == "OIFITS2"
        assert fits.getval(path, "FILT") == "F480M" == fits.getval(sci, "FILTER"), path.name


# -- ami3 step NAME INPUT [--param value] ------------------------------------------------
def _names(run_dir: Path) -> tuple[Path, Path]:
    """(science, calibrator) stems of the run products."""
    return (run_dir / "jw09990001001_01101_00001_nis", run_dir / "jw09990002001_01101_00001_nis")


@pytest.mark.slow
def test_step_calibrate_takes_target_and_calibrators(demo_and_run, tmp_path, capsys):
    _, run_dir, _ = demo_and_run
    sci, cal = _names(run_dir)
    assert main(["step", "calibrate", f"{sci}_oi.fits", "--calibrators", f"{cal}_oi.fits",
                 "--scatter", "none", "--clip-sigma", "7", "--output-dir", str(tmp_path)]) == 0
    product = tmp_path / f"{sci.name}_caloi.fits"
    assert str(product) in capsys.readouterr().out
    head = fits.getheader(product)
    assert head["CALSTAT"] == "CALIBRATED" and head["NCALUSED"] == 1
    assert head["CALFILE1"] == f"{cal.name}_oi.fits" and head["CALSCAT"] == "none"
    # one calibrator: closure phases subtract, squared visibilities divide
    t3 = [fits.getdata(p, "OI_T3") for p in (product, f"{sci}_oi.fits", f"{cal}_oi.fits")]
    dcp = (t3[1]["T3PHI"] - t3[2]["T3PHI"] + 180) % 360 - 180
    np.testing.assert_allclose((t3[0]["T3PHI"] - dcp + 180) % 360 - 180, 0, atol=1e-9)
    v2 = [fits.getdata(p, "OI_VIS2") for p in (product, f"{sci}_oi.fits", f"{cal}_oi.fits")]
    np.testing.assert_allclose(v2[0]["VIS2DATA"], v2[1]["VIS2DATA"] / v2[2]["VIS2DATA"],
                               rtol=1e-12)


@pytest.mark.slow
def test_step_parameters_typed_from_cli_and_config(demo_and_run, tmp_path, monkeypatch,
                                                   capsys):
    _, run_dir, _ = demo_and_run
    sci, _ = _names(run_dir)
    monkeypatch.chdir(tmp_path)  # the default output folder
    assert main(["step", "clip", f"{sci}_rawoi.fits", "--clip-sigma", "3.5",
                 "--observables", "cp", "v2", "--save-plots", "false"]) == 0
    assert fits.getval(tmp_path / f"{sci.name}_oi.fits", "AMI3CLPS") == 3.5
    (tmp_path / "u").mkdir()
    assert main(["step", "clip", f"{sci}_rawoi.fits", "--clip_sigma", "3.25",
                 "--output-dir", "u"]) == 0
    assert fits.getval(tmp_path / "u" / f"{sci.name}_oi.fits", "AMI3CLPS") == 3.25
    cfg = tmp_path / "c.toml"
    cfg.write_text("[steps.clip]\nclip_sigma = 3.0\nmax_iter = 2\n")
    assert main(["step", "clip", f"{sci}_rawoi.fits", "--config", str(cfg),
                 "--output-dir", "c"]) == 0
    assert fits.getval(tmp_path / "c" / f"{sci.name}_oi.fits", "AMI3CLPS") == 3.0
    assert main(["step", "clip", f"{sci}_rawoi.fits", "--config", str(cfg),
                 "--clip-sigma", "5.5", "--output-dir", "d"]) == 0
    assert fits.getval(tmp_path / "d" / f"{sci.name}_oi.fits", "AMI3CLPS") == 5.5
    capsys.readouterr()
    assert main(["step", "clip", f"{sci}_rawoi.fits", "--clip-sigma", "abc"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "clip_sigma" in err[0] and "'abc'" in err[0]
    with pytest.raises(SystemExit) as info:
        main(["step", "clip", "--help"])
    out = capsys.readouterr().out
    assert info.value.code == 0 and "--clip-sigma" in out and "default 4.5" in out


@pytest.mark.slow
def test_step_never_writes_over_its_input(demo_and_run, tmp_path, capsys):
    _, run_dir, _ = demo_and_run
    sci, _ = _names(run_dir)
    rawoi = tmp_path / f"{sci.name}_rawoi.fits"
    rawoi.write_bytes(Path(f"{sci}_rawoi.fits").read_bytes())
    before = rawoi.read_bytes()
    assert main(["step", "clip", str(rawoi), "--suffix", "rawoi",
                 "--output-dir", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "input" in err[0] and str(rawoi) in err[0]
    assert rawoi.read_bytes() == before and sorted(tmp_path.iterdir()) == [rawoi]
    assert main(["step", "nosuch", str(rawoi)]) == 2
    names = capsys.readouterr().err.split("steps:")[-1]
    assert {"badpix", "crop", "extract", "clip", "calibrate", "kpextract", "kpcalibrate",
            "fit"} == {n.strip() for n in names.split(",")}

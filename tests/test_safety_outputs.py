"""Safe outputs: no output over an input, OSErrors as one line, every product readable,
one rule for relative paths, every batch product under the locked folder.

Batch runs use the fake steps of tests/batch_fakes.py (fast, known truth); the products
read back are those of the real steps on small simulated exposures in both input
layouts (the jwst extensions, and the cube in a PRIMARY named SCI as program 1093's
commissioning files have it).
"""

from __future__ import annotations

import errno
import hashlib
import logging
import os
import re
from pathlib import Path

import batch_fakes as bf
import numpy as np
import pytest
from astropy.io import fits

from ami3.batch import BatchOptions, run_batch
from ami3.cli import main
from ami3.datamodels.calints import open_calints, read_calints
from ami3.datamodels.oifits import read_oifits
from ami3.errors import ConfigError, ProcessingError
from ami3.runconfig import load_run_config
from ami3.stpipe import Step


@pytest.fixture
def fakes(monkeypatch):
    """Point ``ami3 run`` at the fake steps."""
    import ami3.batch.tasks as tasks

    monkeypatch.setattr(tasks, "DEFAULT_ADAPTER", "batch_fakes")
    return "batch_fakes"


def fake_inputs(folder: Path) -> list[Path]:
    """A science exposure and its calibrator (fake calints)."""
    sci, cal = folder / "jw01sci_calints.fits", folder / "jw01cal_calints.fits"
    bf.write_calints(sci, seed=1, target="SCI", mjd=60000.0)
    bf.write_calints(cal, seed=2, target="CAL", is_psf=True, mjd=60000.01, observation="002")
    return [sci, cal]


def digest(folder: Path) -> dict[str, str]:
    """{name: sha256} of every file in ``folder`` (hidden ones included)."""
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.iterdir()) if p.is_file()}


def write_cfg(path: Path, science: str, out: str = "out", extra: str = "") -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(f'[inputs]\nscience = ["{science}"]\n[pipeline]\noutput_dir = "{out}"\n'
                    f'{extra}')
    return path


def one_error_line(err: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


# -- never write over an input -------------------------------------------------------------
def test_output_folder_on_the_inputs_with_their_suffix_is_refused(fakes, tmp_path, capsys):
    inp = tmp_path / "in"
    inp.mkdir()
    fake_inputs(inp)
    before = digest(inp)
    cfg = write_cfg(tmp_path / "run.toml", str(inp / "*_calints.fits"))
    rc = main(["run", str(cfg), "--output-dir", str(inp), "--set", "steps.badpix.suffix=calints",
               "--set", "steps.badpix.save_results=true"])  # as the shipped defaults have it
    line = one_error_line(capsys.readouterr().err)
    assert rc == 2
    assert "steps.badpix" in line and "would write over the input" in line
    assert digest(inp) == before  # nothing written, not even the lock or a report


def test_the_shipped_pipeline_refuses_too(tmp_path, capsys):
    """The case as a user meets it: ``ami3 run`` with the default steps (the clip step
    saves the per-exposure ``_oi``), refused before badpix reads anything."""
    inp = tmp_path / "in"
    inp.mkdir()
    fake_inputs(inp)
    before = digest(inp)
    cfg = write_cfg(tmp_path / "run.toml", "in/*_calints.fits")
    rc = main(["run", str(cfg), "--output-dir", str(inp), "--set", "steps.clip.suffix=calints"])
    line = one_error_line(capsys.readouterr().err)
    assert rc == 2 and "steps.clip" in line and "would write over the input" in line
    assert digest(inp) == before


def test_two_steps_with_one_suffix_are_refused(fakes, tmp_path, capsys):
    fake_inputs(tmp_path)
    cfg = write_cfg(tmp_path / "run.toml", "*_calints.fits")
    rc = main(["run", str(cfg), "--set", "steps.crop.suffix=badpix",
               "--set", "steps.crop.save_results=true", "--set", "steps.badpix.save_results=true"])
    line = one_error_line(capsys.readouterr().err)
    assert rc == 2 and "steps.badpix" in line and "steps.crop" in line
    assert "would both write" in line
    assert not (tmp_path / "out").exists()


class _Echo(Step):
    """Reads a file, writes it back as it is (a step with a loader and a product)."""

    class_alias = "echo"
    default_suffix = "echo"
    input_loader = staticmethod(lambda p: bf.FakeObs(np.zeros(3), np.ones(3), "F380M",
                                                     fits.Header(), Path(p).name))

    def process(self, obs):
        return obs


def test_a_step_run_alone_never_writes_over_its_input(tmp_path):
    from ami3.steps.badpix import BadPixStep

    path = fake_inputs(tmp_path)[0]
    (tmp_path / "sub").symlink_to(tmp_path)  # the same folder by another path
    before = digest(tmp_path)
    for step in (_Echo, BadPixStep):
        for out in (tmp_path, tmp_path / "sub"):
            with pytest.raises(ConfigError, match=f"steps.{step.class_alias} would write over"):
                step.call(str(path), save_results=True, output_dir=str(out), suffix="calints")
    assert digest(tmp_path) == before


def test_the_real_pipeline_refuses_before_reading(tmp_path):
    """``process_exposure`` (what a batch worker runs) checks every step's outputs first."""
    from ami3.pipeline import build_pipeline

    path = fake_inputs(tmp_path)[0]
    before = digest(tmp_path)
    pipe = build_pipeline({"output_dir": str(tmp_path),
                           "steps": {"crop": {"suffix": "calints", "save_results": True}}})
    with pytest.raises(ConfigError, match="steps.crop would write over the input"):
        pipe.process_exposure(path)
    assert digest(tmp_path) == before


def test_the_same_file_listed_twice_is_processed_once(fakes, tmp_path, caplog):
    sci, cal = fake_inputs(tmp_path / "in")
    (tmp_path / "in" / "jw01copy_calints.fits").symlink_to(sci)
    cfg = load_run_config(write_cfg(tmp_path / "run.toml", "in/*_calints.fits"),
                          sets=[f'inputs.calibrators=["{tmp_path}/in/../in/{cal.name}"]'])
    with caplog.at_level(logging.WARNING):
        result = run_batch(cfg, BatchOptions(adapter="batch_fakes"))
    names = sorted(e.record.name for e in result.plan.exposures)  # the first listed is kept
    assert names == ["jw01cal_calints.fits", "jw01copy_calints.fits"]
    assert not result.failed and len(result.plan.groups) == 1
    assert sum("the same file as" in r.getMessage() for r in caplog.records) == 2


# -- every OSError in one line --------------------------------------------------------------
def test_output_folder_that_cannot_be_made_is_one_line(fakes, tmp_path, capsys):
    fake_inputs(tmp_path)
    (tmp_path / "afile").write_text("not a folder")
    cfg = write_cfg(tmp_path / "run.toml", "*_calints.fits", out="afile/sub")
    rc = main(["run", str(cfg)])
    line = one_error_line(capsys.readouterr().err)
    assert rc == 1 and str(tmp_path / "afile" / "sub") in line


def test_read_only_output_folder_is_one_line(fakes, tmp_path, capsys, monkeypatch):
    """(as root chmod stops nothing: the lock file's creation is refused instead)"""
    fake_inputs(tmp_path)
    cfg = write_cfg(tmp_path / "run.toml", "*_calints.fits")
    real_open = os.open

    def read_only(path, flags, *args):
        if flags & os.O_CREAT:
            raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(path))
        return real_open(path, flags, *args)

    monkeypatch.setattr(os, "open", read_only)
    rc = main(["run", str(cfg)])
    line = one_error_line(capsys.readouterr().err)
    assert rc == 1 and str(tmp_path / "out" / ".ami3-run.lock") in line
    assert "Permission denied" in line


def test_disk_full_is_one_line_naming_the_file(fakes, tmp_path, capsys, monkeypatch):
    fake_inputs(tmp_path)
    cfg = write_cfg(tmp_path / "run.toml", "*_calints.fits")

    def full(src, dst):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(os, "replace", full)
    rc = main(["run", str(cfg), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 1 and "Traceback" not in err and "internal error" not in err
    last = err.strip().splitlines()[-1]
    assert re.search(r"run-report[-\w]*\.json: cannot write: No space left on device", last)
    assert not [p for p in (tmp_path / "out").iterdir() if p.suffix in (".fits", ".tmp")]


def test_disk_full_in_a_step_names_the_product(tmp_path, monkeypatch):
    path = fake_inputs(tmp_path)[0]
    monkeypatch.setattr(os, "replace", lambda s, d: (_ for _ in ()).throw(
        OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))))
    with pytest.raises(ProcessingError, match=r"jw01sci_echo\.fits: cannot write: No space"):
        _Echo.call(str(path), save_results=True, output_dir=str(tmp_path / "o"))


def test_unreadable_configuration_is_one_line(tmp_path, capsys):
    rc = main(["run", str(tmp_path)])  # a folder, not a file
    line = one_error_line(capsys.readouterr().err)
    assert rc == 2 and str(tmp_path) in line


# -- relative paths ---------------------------------------------------------------------------
def test_paths_in_the_file_resolve_against_its_folder(fakes, tmp_path, monkeypatch):
    project = tmp_path / "project"
    fake_inputs(project / "data")
    cfg = write_cfg(project / "run.toml", "data/*_calints.fits", out="out",
                    extra='[steps.crop]\noutput_dir = "out/crops"\nsave_results = true\n')
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    rc = main(["run", str(cfg), "--no-progress"])
    assert rc == 0
    assert (project / "out" / "crops" / "jw01sci_crop.fits").is_file()
    assert (project / "out" / "jw01sci_caloi.fits").is_file()
    assert not any(elsewhere.iterdir())


def test_paths_on_the_command_line_resolve_against_the_current_folder(tmp_path, monkeypatch):
    project = tmp_path / "project"
    data = fake_inputs(project / "data")
    cfg = write_cfg(project / "run.toml", "data/*_calints.fits")
    here = tmp_path / "here"
    (here / "mine").mkdir(parents=True)
    monkeypatch.chdir(here)
    loaded = load_run_config(cfg, sets=["pipeline.output_dir=o", "steps.crop.output_dir=o/c",
                                        'inputs.calibrators=["mine/*.fits"]'],
                             check_files=False)
    assert loaded.pipeline["output_dir"] == str(here / "o")
    assert loaded.pipeline["steps"]["crop"]["output_dir"] == str(here / "o" / "c")
    (here / "mine" / data[1].name).write_bytes(data[1].read_bytes())
    loaded = load_run_config(cfg, sets=['inputs.calibrators=["mine/*.fits"]'])
    assert loaded.calibrators == [here / "mine" / data[1].name]
    assert load_run_config(cfg, output_dir="o2").pipeline["output_dir"] == str(here / "o2")


def test_a_step_configuration_file_resolves_its_paths_against_its_folder(tmp_path,
                                                                          monkeypatch):
    cfg = tmp_path / "conf" / "echo.toml"
    cfg.parent.mkdir()
    cfg.write_text('output_dir = "products"\nsave_results = true\n')
    monkeypatch.chdir(tmp_path)
    path = fake_inputs(tmp_path)[0]
    _Echo.call(str(path), config=cfg)
    assert (tmp_path / "conf" / "products" / "jw01sci_echo.fits").is_file()


# -- every product under the locked folder ------------------------------------------------------
def test_a_step_folder_outside_the_run_folder_is_refused(fakes, tmp_path, capsys):
    fake_inputs(tmp_path)
    cfg = write_cfg(tmp_path / "run.toml", "*_calints.fits",
                    extra=f'[steps.crop]\noutput_dir = "{tmp_path / "elsewhere"}"\n')
    rc = main(["run", str(cfg)])
    line = one_error_line(capsys.readouterr().err)
    assert rc == 2 and "steps.crop.output_dir" in line and "outside the run's output" in line
    assert not (tmp_path / "out").exists() and not (tmp_path / "elsewhere").exists()


# -- ami3 reads every product it writes -----------------------------------------------------
def _single_hdu(src: Path, dst: Path) -> Path:
    """``src`` rewritten as program 1093 wrote its calints: the cube in a PRIMARY named
    SCI, primary and SCI headers merged, no ERR or DQ."""
    with fits.open(src) as hdul:
        header = hdul[0].header.copy()
        header.extend(hdul["SCI"].header, unique=True, update=True)
        hdu = fits.PrimaryHDU(np.array(hdul["SCI"].data, np.float32), header=header)
    hdu.header["EXTNAME"] = "SCI"
    hdu.writeto(dst)
    return dst


@pytest.fixture(scope="module", params=[pytest.param("extensions", marks=pytest.mark.slow),
                                        "single-hdu"])
def layout_inputs(request, tmp_path_factory):
    """(science, calibrator) small simulated calints files in one layout."""
    from ami3.simulate import SimParams, simulate_exposure

    folder = tmp_path_factory.mktemp(request.param)
    paths = []
    for name, params in (("jw1sci_nis", dict(seed=1)), ("jw1cal_nis", dict(seed=2,
                                                                          is_psf=True))):
        path = folder / f"{name}_calints.fits"
        simulate_exposure(SimParams(nints=4, photons=1e6, n_wavelengths=3, visit_seed=3,
                                    **params)).write(path)
        if request.param == "single-hdu":
            path = _single_hdu(path, folder / f"{name}1_calints.fits")
        paths.append(path)
    assert read_calints(paths[0]).meta.layout == request.param
    return paths


def test_every_step_product_reads_back(layout_inputs, tmp_path):
    from ami3.steps.badpix import BadPixStep
    from ami3.steps.calibrate import CalibrateStep, load_observables
    from ami3.steps.clip import ClipStep, load_raw
    from ami3.steps.crop import CropStep
    from ami3.steps.extract import ExtractStep
    from ami3.steps.fit import FitStep

    saved = dict(save_results=True)
    oi = []
    for path in layout_inputs:
        stem = path.name.replace("_calints.fits", "")
        bp = BadPixStep.call(str(path), output_dir=str(tmp_path / "b"), **saved)
        bp_file = tmp_path / "b" / f"{stem}_badpix.fits"
        for read in (read_calints, lambda p: open_calints(p).load()):
            back = read(bp_file)
            assert back.meta.layout == "extensions" and back.nints == 4
            assert np.array_equal(back.sci, bp.sci, equal_nan=True)
            assert np.array_equal(back.dq, bp.dq) and "BADPIX" in back.tables
        with fits.open(bp_file) as hdul:
            assert [h.name for h in hdul].count("SCI") == 1
        crop = CropStep.call(str(bp_file), output_dir=str(tmp_path / "c"), **saved)
        crop_file = tmp_path / "c" / f"{stem}_crop.fits"
        back = read_calints(crop_file)
        assert back.origin == crop.origin and np.array_equal(back.sci, crop.sci)
        assert "CENTRES" in back.tables and "BADPIX" in back.tables
        raw = ExtractStep.call(str(crop_file), output_dir=str(tmp_path / "e"), save_oi=True,
                               **saved)
        raw_back = load_raw(str(tmp_path / "e" / f"{stem}_rawoi.fits"))
        assert np.allclose(raw_back.cp, raw.cp)
        mean_back = load_observables(str(tmp_path / "e" / f"{stem}_oi.fits"))
        assert mean_back.cp.shape == (35,)
        clipped = ClipStep.call(str(tmp_path / "e" / f"{stem}_rawoi.fits"),
                                output_dir=str(tmp_path / "k"), **saved)
        clip_file = tmp_path / "k" / f"{stem}_oi.fits"
        assert np.allclose(load_observables(str(clip_file)).cp, clipped.cp)
        oi.append(clip_file)
    cal = CalibrateStep.call(str(oi[0]), calibrators=[str(oi[1])],
                             output_dir=str(tmp_path / "x"), **saved)
    caloi = tmp_path / "x" / oi[0].name.replace("_oi.fits", "_caloi.fits")
    assert np.allclose(FitStep.input_loader(caloi).t3[0]["T3PHI"].ravel(), cal.cp)
    assert np.allclose(load_observables(str(caloi)).cp, cal.cp)
    assert read_oifits(caloi).primary["CALSTAT"] == "CALIBRATED"

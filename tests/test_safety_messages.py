"""Messages and progress of a run: clear one-line messages for inputs that cannot give
observables, quiet logging by default, progress within each exposure and step (also from
worker processes), plain progress lines without a terminal, one report per run."""

from __future__ import annotations

import contextlib
import io
import json
import logging
from pathlib import Path

import batch_fakes as bf
import numpy as np
import pytest
from astropy.io import fits

from ami3.datamodels.calints import open_calints, read_calints
from ami3.errors import InputDataError

INFO_LOGGERS = "ami3"


def write_cube(path: Path, sci: np.ndarray) -> Path:
    """A minimal NIRISS AMI calints file holding ``sci`` (nints, ny, nx)."""
    h = fits.Header({"INSTRUME": "NIRISS", "EXP_TYPE": "NIS_AMI", "PUPIL": "NRM",
                     "FILTER": "F480M", "NINTS": sci.shape[0], "ROLL_REF": 10.0,
                     "TARGPROP": "STAR", "DATE-OBS": "2022-06-05", "TIME-OBS": "12:00:00",
                     "V3I_YANG": -0.57, "VPARITY": -1})
    fits.HDUList([fits.PrimaryHDU(header=h), fits.ImageHDU(sci, name="SCI"),
                  fits.ImageHDU(np.full(sci.shape, 0.1, np.float32), name="ERR"),
                  fits.ImageHDU(np.zeros(sci.shape, np.uint32), name="DQ")]).writeto(path)
    return path


@pytest.mark.parametrize("read", [read_calints, open_calints])
def test_zero_integrations_is_one_clear_error(tmp_path, read):
    path = write_cube(tmp_path / "empty_calints.fits", np.zeros((0, 80, 80), np.float32))
    with pytest.raises(InputDataError) as exc:
        read(path)
    msg = str(exc.value)
    assert str(path) in msg and "no integrations" in msg and "NaN" not in msg
    assert "\n" not in msg


@pytest.mark.parametrize("read", [read_calints, open_calints])
def test_all_zero_frames_are_one_clear_error(tmp_path, read):
    path = write_cube(tmp_path / "zeros_calints.fits", np.zeros((3, 80, 80), np.float32))
    with pytest.raises(InputDataError, match="zero in every integration") as exc:
        read(path)
    assert str(path) in str(exc.value)


def test_one_all_zero_frame_is_one_warning_naming_file_and_frame(tmp_path, caplog):
    sci = np.random.default_rng(1).normal(10.0, 1.0, (4, 80, 80)).astype(np.float32)
    sci[2] = 0.0
    path = write_cube(tmp_path / "gap_calints.fits", sci)
    with caplog.at_level(logging.WARNING, logger="ami3"):
        read_calints(path)
    lines = [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(lines) == 1, lines
    assert "gap_calints.fits" in lines[0] and "1 of 4 integrations" in lines[0]
    assert "(all zero or NaN: 2)" in lines[0]


def test_one_integration_is_refused_for_its_errors_not_for_clipping(tmp_path):
    """One frame: the observables' errors are the scatter between integrations, so one
    cannot give honest errors; the message says so (not that clipping rejected it)."""
    from ami3.pipeline import build_pipeline
    from ami3.simulate import SimParams, simulate_exposure

    path = tmp_path / "one_calints.fits"
    simulate_exposure(SimParams(filter="F480M", nints=1, photons=1e6, seed=3)).write(path)
    quiet = {a: {"save_results": False} for a in ("badpix", "crop", "extract", "clip")}
    pipe = build_pipeline({"output_dir": str(tmp_path / "out"), "steps": quiet})
    with pytest.raises(InputDataError) as exc:
        pipe.process_exposure(path)
    msg = str(exc.value)
    assert msg.startswith("one_calints.fits: only 1 integration;")
    assert "at least 2" in msg and "clipping" not in msg


def test_streaming_steps_report_progress_per_chunk(tmp_path):
    """badpix, crop and extract report each chunk of 2 of 6 integrations, in order."""
    from ami3.pipeline import build_pipeline
    from ami3.simulate import SimParams, simulate_exposure
    from ami3.stpipe.progress import progress_hook

    path = tmp_path / "six_calints.fits"
    simulate_exposure(SimParams(filter="F480M", nints=6, photons=1e6, seed=4)).write(path)
    steps = {a: {"save_results": False, "chunk": 2} for a in ("badpix", "crop", "extract")}
    steps["clip"] = {"save_results": False}
    pipe = build_pipeline({"output_dir": str(tmp_path / "out"), "steps": steps})
    events = []
    with progress_hook(events.append):
        pipe.process_exposure(path)
    for alias in ("badpix", "crop", "extract"):
        mine = [e for e in events if e.step == alias]
        assert mine[0].state == "start" and mine[-1].state == "end"
        chunks = [(e.done, e.total) for e in mine if e.state == "chunk"]
        assert chunks[:3] == [(2, 6), (4, 6), (6, 6)], (alias, chunks)
        done = [d for d, _ in chunks]
        assert done == sorted(done)
    assert [e.state for e in events if e.step == "clip"] == ["start", "end"]


def test_a_failing_progress_hook_never_fails_the_step():
    from ami3.stpipe.progress import StepProgress, progress_hook, report

    def broken(event):
        raise RuntimeError("display gone")

    with progress_hook(broken):
        report(StepProgress("badpix", "x", 1, 2))  # no exception


@pytest.fixture
def archive(tmp_path, monkeypatch):
    """Two science and two calibrator fake exposures of 3 integrations; a run config."""
    import ami3.batch.tasks as tasks

    monkeypatch.setattr(tasks, "DEFAULT_ADAPTER", "progress_fakes")
    for t in range(2):
        bf.write_calints(tmp_path / "in" / f"jw0{t}sci_calints.fits", seed=10 + t,
                         target=f"SCI{t}", mjd=60000.0 + t)
        bf.write_calints(tmp_path / "in" / f"jw0{t}cal_calints.fits", seed=20 + t,
                         target=f"CAL{t}", is_psf=True, mjd=60000.01 + t,
                         observation=f"00{t + 2}")
    cfg = tmp_path / "run.toml"
    cfg.write_text(f'[inputs]\nscience = ["{tmp_path / "in"}"]\n[pipeline]\n'
                   f'output_dir = "{tmp_path / "out"}"\n')
    return cfg


@pytest.mark.parametrize("jobs,backend", [(1, None), (2, None),
                                          pytest.param(2, "dask", marks=pytest.mark.slow)])
def test_task_progress_reaches_the_parent_per_integration(archive, jobs, backend):
    """Each exposure's extract reports 1, 2, 3 of 3 integrations to the run's callback,
    also from worker processes (--jobs 2, a Dask LocalCluster), with the task's fraction
    never going back."""
    from ami3.batch import BatchOptions, run_batch
    from ami3.runconfig import load_run_config

    if backend == "dask":
        pytest.importorskip("distributed")
    events = []
    result = run_batch(load_run_config(archive), BatchOptions(
        jobs=jobs, backend=backend, adapter="progress_fakes", on_progress=events.append))
    assert not result.failed
    names = {i.name for i in result.items if i.kind == "exposure"}
    assert len(names) == 4
    for name in names:
        mine = [e for e in events if e.kind == "exposure" and e.name == name]
        counts = [(e.done, e.total) for e in mine if e.step == "extract" and e.total]
        assert counts == [(1, 3), (2, 3), (3, 3)], (name, counts)
        fractions = [e.fraction for e in mine]
        assert fractions == sorted(fractions) and 0 <= fractions[0] and fractions[-1] == 1.0


def _main(argv: list[str]) -> tuple[int, str, str]:
    from ami3.cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(argv)
    return rc, out.getvalue(), err.getvalue()


def _info_records(caplog) -> list[logging.LogRecord]:
    return [r for r in caplog.records
            if r.levelno == logging.INFO and r.name.startswith(INFO_LOGGERS)]


def test_default_run_logs_no_info_and_prints_plain_progress_lines(archive, caplog):
    """Quiet by default (no INFO), one summary table on stdout, and without a terminal
    one plain line per finished exposure and group on stderr; -v brings the INFO back,
    -q and --no-progress silence the progress."""
    with caplog.at_level(logging.DEBUG):
        rc, out, err = _main(["run", str(archive)])
    assert rc == 0
    assert _info_records(caplog) == []
    assert out.count("CP rms (deg)") == 1  # one summary table
    done = [line for line in err.splitlines() if line.strip().endswith("]")
            and ": done (" in line]
    assert len([d for d in done if d.strip().startswith("exposure ")]) == 4
    assert len([d for d in done if d.strip().startswith("group ")]) == 2
    caplog.clear()
    with caplog.at_level(logging.DEBUG):
        rc, _, err = _main(["run", str(archive), "--force", "-v"])
    assert rc == 0 and len(_info_records(caplog)) > 10
    for flag in ("-q", "--no-progress"):
        rc, out, err = _main(["run", str(archive), "--force", flag])
        assert rc == 0 and ": done (" not in err and "CP rms (deg)" in out


def test_two_runs_keep_two_reports_and_the_latest(archive):
    out = archive.parent / "out"
    rc1, out1, _ = _main(["run", str(archive), "--no-progress"])
    rc2, out2, _ = _main(["run", str(archive), "--no-progress", "--force"])
    assert rc1 == rc2 == 0
    runs = sorted(out.glob("run-report-*.json"))
    assert len(runs) == 2
    named = [Path(o.rsplit("report: ", 1)[1].strip()) for o in (out1, out2)]
    assert sorted(named) == runs
    assert all(json.loads(p.read_text())["counts"]["processed"] == 6 for p in runs)
    assert (out / "run-report.json").read_bytes() == named[1].read_bytes()

"""Batch runs (ami3.batch) with small fake steps: grouping, skip/redo, failures, locks.

The fake steps (tests/batch_fakes.py) make each exposure's "closure phases" the known
block values written into its SCI cube, so every product has an independent truth.
"""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import time
from pathlib import Path

import batch_fakes as bf
import numpy as np
import pytest
from astropy.io import fits

from ami3.batch import BatchOptions, RunLock, RunLockedError, run_batch
from ami3.batch.grouping import make_groups, parse_overrides
from ami3.batch.inventory import InputRecord
from ami3.batch.provenance import Provenance, product_status
from ami3.cli import main
from ami3.errors import ConfigError
from ami3.runconfig import load_run_config

TESTS = Path(__file__).resolve().parent
REPO = TESTS.parent


@pytest.fixture
def fakes(monkeypatch):
    """Point ``ami3 run`` at the fake steps."""
    import ami3.batch.tasks as tasks

    monkeypatch.setattr(tasks, "DEFAULT_ADAPTER", "batch_fakes")
    return "batch_fakes"


def make_archive(folder: Path, nints: int = 2) -> dict[str, np.ndarray]:
    """12 exposures: 3 science targets and 3 calibrators, each in F380M and F480M.

    Each science target t is observed at MJD 60000 + t, its calibrator 0.01 d later (so
    the nearest calibrator of SCI<t> is CAL<t>). Returns {file name: block values}.
    """
    truth = {}
    for f, filt in enumerate(("F380M", "F480M")):
        for t in range(3):
            name = f"jw0{t}sci_{filt}_calints.fits"
            truth[name] = bf.write_calints(folder / name, seed=100 + 10 * t + f,
                                           target=f"SCI{t}", filter=filt, mjd=60000.0 + t,
                                           nints=nints)
            name = f"jw0{t}cal_{filt}_calints.fits"
            truth[name] = bf.write_calints(folder / name, seed=200 + 10 * t + f,
                                           target=f"CAL{t}", filter=filt, is_psf=True,
                                           mjd=60000.01 + t, observation=f"00{t + 2}",
                                           nints=nints)
    return truth


def write_config(path: Path, inputs: str, out: str, delay: float = 0.0, extra: str = "") -> Path:
    path.write_text(f'[inputs]\nscience = ["{inputs}"]\n{extra}\n[pipeline]\n'
                    f'output_dir = "{out}"\n[steps.extract]\ndelay = {delay}\n')
    return path


def calibrated_truth(truth: dict, name: str) -> np.ndarray:
    cal = name.replace("sci_", "cal_")
    return truth[name] - truth[cal]


def read_cp(path: Path) -> np.ndarray:
    return bf.read_fake(path).cp


# -- grouping ---------------------------------------------------------------------------
def _rec(name, role, filt="F380M", target="T", program="1", mjd=0.0, obs="1", error=None):
    return InputRecord(Path(name), role, filt, "NRM", target, role == "calibrator",
                       program, obs, mjd, "0" * 64, error)


def test_grouping_same_filter_program_nearest_visit(caplog):
    records = [_rec("s1", "science", mjd=10.0), _rec("s2", "science", "F480M", mjd=10.0),
               _rec("c_far", "calibrator", target="A", mjd=9.0),
               _rec("c_near1", "calibrator", target="B", obs="2", mjd=10.2),
               _rec("c_near2", "calibrator", target="B", obs="2", mjd=10.3),
               _rec("c_prog", "calibrator", target="C", program="2", mjd=10.0),
               _rec("c_480", "calibrator", "F480M", target="D", mjd=50.0),
               _rec("c_bad", "calibrator", target="E", mjd=10.0, error="broken")]
    _, groups = make_groups(records)
    by = {g.science.name: g for g in groups}
    assert [c.name for c in by["s1"].calibrators] == ["c_near1", "c_near2"]
    assert [c.name for c in by["s2"].calibrators] == ["c_480"]
    # no calibrator of its filter -> an uncalibrated product, said loudly, no failure
    with caplog.at_level(logging.WARNING):
        lonely = make_groups([_rec("s3", "science", "F430M")] + records[2:])[1][0]
    assert lonely.error is None and not lonely.calibrators
    assert "F430M" in caplog.text and "UNCALIBRATED" in caplog.text


def test_grouping_overrides_and_bad_override():
    records = [_rec("sa", "science", mjd=0.0), _rec("x", "science", mjd=0.0),
               _rec("ca", "calibrator", target="A", mjd=0.0),
               _rec("cb", "calibrator", target="B", mjd=5.0)]
    overrides = parse_overrides([{"science": "s*", "calibrators": ["x", "cb"]}])
    records2, groups = make_groups(records, overrides)
    assert {r.name: r.role for r in records2}["x"] == "calibrator"
    (g,) = groups
    assert g.how == "override" and [c.name for c in g.calibrators] == ["cb", "x"]
    with pytest.raises(ConfigError, match="matches no input"):
        make_groups(records, parse_overrides([{"science": "nope*", "calibrators": "ca"}]))
    with pytest.raises(ConfigError, match="unknown key"):
        parse_overrides([{"science": "s", "calibrators": "c", "cal": 1}])


def test_calibrator_targets_and_header_roles(tmp_path, fakes):
    bf.write_calints(tmp_path / "in/a_calints.fits", seed=1, target="HD 1", mjd=1.0)
    bf.write_calints(tmp_path / "in/b_calints.fits", seed=2, target="SCI", mjd=1.0)
    cfg_path = write_config(tmp_path / "run.toml", "in", "out",
                            extra='calibrator_targets = ["hd 1"]')
    plan = run_batch(load_run_config(cfg_path), BatchOptions(dry_run=True, adapter=fakes)).plan
    roles = {e.record.name: e.record.role for e in plan.exposures}
    assert roles == {"a_calints.fits": "calibrator", "b_calints.fits": "science"}
    assert [c.name for c in plan.groups[0].group.calibrators] == ["a_calints.fits"]


# -- provenance and locks -----------------------------------------------------------------
def test_provenance_cards_round_trip(tmp_path):
    from astropy.io import fits

    prov = Provenance((("a.fits", "1" * 64), ("b.fits", "2" * 64)), "abc", "9.9")
    header = fits.Header()
    prov.stamp(header)
    assert prov.mismatch(header) is None
    path = tmp_path / "p.fits"
    fits.PrimaryHDU(header=header).writeto(path)
    assert product_status(path, prov) is None
    changed = Provenance((("a.fits", "1" * 64), ("b.fits", "3" * 64)), "abc", "9.9")
    assert product_status(path, changed) == "inputs changed: b.fits"
    assert "configuration" in Provenance(prov.inputs, "xyz", "9.9").mismatch(header)
    assert "version" in Provenance(prov.inputs, "abc", "10.0").mismatch(header)
    assert product_status(tmp_path / "none.fits", prov) == "no product yet"
    path.write_bytes(path.read_bytes()[:1000])
    assert "damaged" in product_status(path, prov)


def test_lock_refuses_second_run_and_takes_over_a_dead_ones(tmp_path):
    with RunLock(tmp_path):
        with pytest.raises(RunLockedError, match=f"pid {os.getpid()}") as err:
            RunLock(tmp_path).acquire()
        assert err.value.exit_code == 3
    assert not (tmp_path / ".ami3-run.lock").exists()
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True).stdout.strip()
    (tmp_path / ".ami3-run.lock").write_text(json.dumps({"pid": int(dead), "host": "x"}))
    lock = RunLock(tmp_path)
    lock.acquire()
    assert lock.previous["pid"] == int(dead)
    lock.release()


def test_locked_output_folder_gives_clear_message(tmp_path, fakes, capsys):
    make_archive(tmp_path / "in")
    cfg = write_config(tmp_path / "run.toml", "in", "out")
    with RunLock(tmp_path / "out"):
        assert main(["run", str(cfg)]) == 3
    assert "another ami3 run" in capsys.readouterr().err


# -- a batch of 12, jobs 2, skip, touch ---------------------------------------------------
@pytest.mark.slow
def test_batch_jobs2_products_skip_and_redo(tmp_path, fakes):
    truth = make_archive(tmp_path / "in")
    cfg = load_run_config(write_config(tmp_path / "run.toml", "in", "out", delay=0.3))
    first = run_batch(cfg, BatchOptions(jobs=2, adapter=fakes))
    assert not first.failed and len(first.processed) == 12 + 6
    out = tmp_path / "out"
    for name in truth:
        np.testing.assert_allclose(read_cp(out / name.replace("calints", "oi")), truth[name],
                                   atol=1e-4)
    groups = {i.name: i for i in first.items if i.kind == "group"}
    for name in (n for n in truth if "sci_" in n):
        assert groups[name].calibrators == [name.replace("sci_", "cal_")]
        np.testing.assert_allclose(read_cp(out / name.replace("calints", "caloi")),
                                   calibrated_truth(truth, name), atol=1e-4)
    report = json.loads((out / "run-report.json").read_text())
    assert report["counts"] == {"processed": 18, "skipped": 0, "failed": 0}

    def identities():
        return {p.name: (p.stat().st_ino, p.stat().st_mtime_ns) for p in out.glob("*.fits")}

    before = identities()
    second = run_batch(cfg, BatchOptions(jobs=2, adapter=fakes))
    assert len(second.skipped) == 18 and not second.processed and not second.failed
    assert identities() == before  # nothing rewritten: the skip did no work

    # a touched but unchanged file is unchanged (checksums, not dates, decide)
    os.utime(tmp_path / "in" / "jw00sci_F380M_calints.fits", (time.time() + 60,) * 2)
    assert len(run_batch(cfg, BatchOptions(jobs=2, adapter=fakes)).skipped) == 18
    # another configuration redoes everything
    plan = run_batch(load_run_config(tmp_path / "run.toml", ["steps.extract.delay=0.0"]),
                     BatchOptions(adapter=fakes, dry_run=True)).plan
    assert {(p.action, p.reason) for p in plan.exposures + plan.groups} == {
        ("run", "configuration changed")}

    # change one calibrator: only it and the group it calibrates are redone
    changed = "jw01cal_F480M_calints.fits"
    truth[changed] = bf.write_calints(tmp_path / "in" / changed, seed=999, target="CAL1",
                                      filter="F480M", is_psf=True, mjd=60001.01,
                                      observation="003", nints=2)
    third = run_batch(cfg, BatchOptions(jobs=1, adapter=fakes))
    redone = sorted((i.kind, i.name) for i in third.processed)
    assert redone == [("exposure", changed), ("group", "jw01sci_F480M_calints.fits")]
    np.testing.assert_allclose(read_cp(out / "jw01sci_F480M_caloi.fits"),
                               calibrated_truth(truth, "jw01sci_F480M_calints.fits"), atol=1e-4)
    forced = run_batch(cfg, BatchOptions(adapter=fakes, force=True, dry_run=True)).plan
    assert all(p.action == "run" for p in forced.exposures + forced.groups)


def test_execution_section_is_checked(tmp_path, fakes):
    make_archive(tmp_path / "in")
    cfg = write_config(tmp_path / "run.toml", "in", "out")
    with pytest.raises(ConfigError, match="execution.backend"):
        run_batch(load_run_config(cfg, ["execution.backend=spark"]), BatchOptions(adapter=fakes))
    assert main(["run", str(cfg), "--jobs", "0"]) == 2


def test_dry_run_prints_plan_and_writes_nothing(tmp_path, fakes, capsys):
    make_archive(tmp_path / "in")
    cfg = write_config(tmp_path / "run.toml", "in", "out")
    assert main(["run", str(cfg), "--dry-run"]) == 0
    text = capsys.readouterr().out
    assert "exposures: 12 (12 to run, 0 up to date)" in text
    assert "science groups: 6 (6 to run)" in text
    assert "jw02sci_F380M_calints.fits  F380M  calibrators (auto): jw02cal_F380M_calints" in text
    assert not (tmp_path / "out").exists()


# -- a truncated file and a wrong-mode file -------------------------------------------------
def test_bad_inputs_are_reported_and_the_rest_processed(tmp_path, fakes, capsys):
    truth = make_archive(tmp_path / "in")
    src = tmp_path / "in" / "jw00sci_F380M_calints.fits"
    trunc = tmp_path / "in" / "jw09trunc_F380M_calints.fits"
    trunc.write_bytes(src.read_bytes()[: src.stat().st_size // 2])
    bf.write_calints(tmp_path / "in" / "jw09clear_F380M_calints.fits", seed=5,
                     target="SCI0", pupil="GR700XD")
    cfg = write_config(tmp_path / "run.toml", "in", "out")
    assert main(["run", str(cfg), "--jobs", "2"]) == 1
    err = capsys.readouterr().err
    failed = [line for line in err.splitlines() if line.startswith("FAILED")]
    assert len(failed) == 2, err
    assert any("jw09clear" in line and "PUPIL is 'GR700XD'" in line for line in failed)
    assert any("jw09trunc" in line and "not a readable FITS file" in line for line in failed)
    report = json.loads((tmp_path / "out/run-report.json").read_text())
    assert report["counts"] == {"processed": 18, "skipped": 0, "failed": 2}
    for name in (n for n in truth if "sci_" in n):
        np.testing.assert_allclose(
            read_cp(tmp_path / "out" / name.replace("calints", "caloi")),
            calibrated_truth(truth, name), atol=1e-4)


@pytest.mark.slow
def test_a_dead_worker_fails_only_its_tasks(tmp_path, fakes):
    """A worker killed mid-run (as by the OOM killer) fails the tasks it held; this
    process runs the rest, and a rerun completes the batch with the right products."""
    truth = make_archive(tmp_path / "in")
    cfg = load_run_config(write_config(tmp_path / "run.toml", "in", "out", delay=0.3), [],
                          None)
    cfg.pipeline.setdefault("steps", {}).setdefault("extract", {})["die_outside"] = os.getpid()
    first = run_batch(cfg, BatchOptions(jobs=2, adapter=fakes))
    died = [i for i in first.failed if i.kind == "exposure"]
    assert 1 <= len(died) <= 2, [i.line() for i in first.failed]  # those the worker held
    assert all("worker process died" in i.reason for i in died)
    # the only other failures: groups left with no calibrator
    assert all("every calibrator failed" in i.reason for i in first.failed if i not in died)
    # every exposure has an item; a science exposure that failed has no group item
    lost_science = sum("sci_" in i.name for i in died)
    assert len(first.processed) + len(first.failed) == 18 - lost_science
    second = run_batch(load_run_config(tmp_path / "run.toml", [], None),
                       BatchOptions(jobs=2, adapter=fakes))
    assert not second.failed and len(second.processed) >= len(died)
    for name in (n for n in truth if "sci_" in n):
        np.testing.assert_allclose(
            read_cp(tmp_path / "out" / name.replace("calints", "caloi")),
            calibrated_truth(truth, name), atol=1e-4)


# -- SIGKILL halfway, rerun ----------------------------------------------------------------
LAUNCH = ("import sys; sys.path.insert(0, {tests!r}); import ami3.batch.tasks as t; "
          "t.DEFAULT_ADAPTER = 'batch_fakes'; from ami3.cli import main; "
          "sys.exit(main(sys.argv[1:]))")


def _cli(args, cwd) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": f"{REPO}{os.pathsep}{TESTS}"}
    return subprocess.Popen([sys.executable, "-c", LAUNCH.format(tests=str(TESTS)), *args],
                            cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            start_new_session=True)


@pytest.mark.slow
def test_sigkill_halfway_then_rerun_completes(tmp_path, fakes):
    from astropy.io import fits

    truth = make_archive(tmp_path / "in")
    cfg = write_config(tmp_path / "run.toml", "in", "out", delay=0.5)
    proc = _cli(["run", str(cfg), "--jobs", "2"], tmp_path)
    out = tmp_path / "out"
    deadline = time.time() + 120
    while time.time() < deadline and len(list(out.glob("*_oi.fits"))) < 4:
        time.sleep(0.05)
    os.killpg(proc.pid, 9)
    proc.communicate()
    done_before = sorted(p.name for p in out.glob("*.fits"))
    assert 4 <= len(done_before) < 18, done_before
    for p in out.glob("*.fits"):  # whatever is there is complete
        with fits.open(p, checksum=True) as hdul:
            hdul.verify("exception")
    rerun = _cli(["run", str(cfg), "--jobs", "2"], tmp_path)
    stdout, stderr = rerun.communicate(timeout=180)
    assert rerun.returncode == 0, stderr.decode()
    report = json.loads((out / "run-report.json").read_text())
    assert report["counts"]["skipped"] >= 4 and report["counts"]["failed"] == 0
    assert not list(out.glob(".*.tmp")) and not (out / ".ami3-run.lock").exists()
    for name in (n for n in truth if "sci_" in n):
        np.testing.assert_allclose(read_cp(out / name.replace("calints", "caloi")),
                                   calibrated_truth(truth, name), atol=1e-4)


# -- Dask LocalCluster == --jobs 1 ----------------------------------------------------------
@pytest.mark.slow
def test_dask_local_cluster_matches_jobs1_bit_for_bit(tmp_path, fakes, monkeypatch):
    distributed = pytest.importorskip("distributed")
    from ami3.batch.compare import compare

    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1700000000")
    make_archive(tmp_path / "in")
    cfg = write_config(tmp_path / "run.toml", "in", "out")
    serial = run_batch(load_run_config(cfg, output_dir=str(tmp_path / "serial")),
                       BatchOptions(jobs=1, adapter=fakes))
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=False,
                                  dashboard_address=None) as cluster:
        assert main(["run", str(cfg), "--output-dir", str(tmp_path / "dask"),
                     "--scheduler", cluster.scheduler_address]) == 0
    report = json.loads((tmp_path / "dask" / "run-report.json").read_text())
    assert not serial.failed and report["engine"].startswith("dask")
    assert report["counts"] == {"processed": 18, "skipped": 0, "failed": 0}
    assert all(c.ok for c in compare(tmp_path / "dask", tmp_path / "serial", nsigma=0, rtol=0))
    names = sorted(p.name for p in (tmp_path / "serial").glob("*.fits"))
    assert len(names) == 18
    for name in names:
        assert (tmp_path / "dask" / name).read_bytes() == (tmp_path / "serial" / name).read_bytes()


def test_a_batch_run_stamps_through_save_hooks_never_patching_a_step(tmp_path, fakes,
                                                                    monkeypatch):
    """The batch takes part in saving through the framework's save hooks: no step's
    ``save_product`` is replaced, yet every product carries the run's provenance."""
    from ami3.batch.provenance import CONFIG_KEY, DIGEST_KEY
    from ami3.stpipe import Step

    patched = []
    original_setattr = Step.__setattr__

    def guarded(self, name, value):
        if name in ("save_product", "save_extra", "output_path"):
            patched.append((type(self).__name__, name))
        original_setattr(self, name, value)

    monkeypatch.setattr(Step, "__setattr__", guarded)
    truth = make_archive(tmp_path / "in")
    cfg = load_run_config(write_config(tmp_path / "run.toml", "in", "out"))
    result = run_batch(cfg, BatchOptions(jobs=1, adapter=fakes))
    assert not result.failed and len(result.processed) == 18
    assert patched == []
    for name in truth:
        for suffix in ("oi", "caloi") if "sci_" in name else ("oi",):
            header = fits.getheader(tmp_path / "out" / name.replace("calints", suffix))
            assert header[CONFIG_KEY] and header[DIGEST_KEY]

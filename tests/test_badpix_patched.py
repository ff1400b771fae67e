"""The badpix step on a file-backed exposure: its corrections are patches on the input
cubes (no temporary cube files), equal bit for bit to the in-memory step; the correction
runs on one CPU thread."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import ami3.steps.badpix as badpix_step
from ami3.core.badpix import BadPixCorrector
from ami3.datamodels.calints import open_calints, read_calints
from ami3.datamodels.streaming import PatchedCube, WindowCube
from ami3.instrument import DQ
from ami3.simulate import SimParams, simulate_exposure
from ami3.steps.badpix import BadPixStep


@pytest.fixture(scope="module")
def calints(tmp_path_factory):
    """Flagged bad pixels, unflagged hits and one integration that cannot be corrected."""
    p = SimParams(scene="binary", nints=11, photons=1e7, seed=23, bad_pixels=10,
                  unflagged_cosmic_rays=12, cosmic_ray_e=20000.0, defect_radius_px=15.0)
    sim = simulate_exposure(p)
    sim.sci[7, 33:47, 33:47] = np.nan
    sim.dq[7, 33:47, 33:47] |= np.uint32(DQ.DO_NOT_USE)
    path = tmp_path_factory.mktemp("patched") / "sim_nis_calints.fits"
    sim.write(path)
    return path


def _run(exposure, out, keep_err=True):
    step = BadPixStep(chunk=4, output_dir=str(out))
    step.keep_err = keep_err
    return step.run(exposure)


def _bits(a) -> bytes:
    return np.ascontiguousarray(np.asarray(a)).tobytes()


@pytest.mark.parametrize("budget", [badpix_step.PATCH_BUDGET, 0])
def test_file_backed_step_equals_in_memory(calints, tmp_path, monkeypatch, budget):
    """Patched (or, past the budget, spilled) cubes read as the in-memory step's arrays,
    whole, by sections and by columns; only the spilled ones leave files."""
    monkeypatch.setattr(badpix_step, "PATCH_BUDGET", budget)
    ref = _run(read_calints(calints), tmp_path / "mem")
    lazy_in = open_calints(calints)
    lazy = _run(lazy_in, tmp_path / "lazy")
    assert not np.asarray(ref.tables["BADPIX"]["USABLE"]).all()  # the unusable one
    assert int(np.asarray(ref.tables["BADPIX"]["N_CORRECTED"]).sum()) > 0
    for name in ("sci", "err", "dq"):
        a, b = getattr(ref, name), getattr(lazy, name)
        assert _bits(b) == _bits(a), name
        assert _bits(b.section(3, 9, slice(20, 61), slice(5, 70))) == _bits(a[3:9, 20:61, 5:70])
        assert _bits(b.columns(64, 200)) == _bits(a.reshape(len(a), -1)[:, 64:200])
    assert np.isnan(np.asarray(lazy.sci)[7]).all()
    spilled = sorted(p.name for p in tmp_path.rglob(".ami3_*"))
    assert bool(spilled) == (budget == 0), spilled
    assert isinstance(lazy.sci, PatchedCube) == (budget > 0)
    lazy.close()
    lazy_in.close()


def test_without_err_no_err_cube(calints, tmp_path):
    lazy = _run(open_calints(calints), tmp_path, keep_err=False)
    ref = _run(read_calints(calints), tmp_path, keep_err=False)
    assert lazy.err is None and ref.err is None
    assert _bits(lazy.sci) == _bits(ref.sci) and _bits(lazy.dq) == _bits(ref.dq)


def test_correction_runs_on_one_cpu_thread(calints, tmp_path, monkeypatch):
    """Many small tensor operations: threads spin against each other on shared CPUs."""
    seen = []
    call = BadPixCorrector.__call__

    def spy(self, *args):
        seen.append(torch.get_num_threads())
        return call(self, *args)

    monkeypatch.setattr(BadPixCorrector, "__call__", spy)
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        _run(open_calints(calints), tmp_path)
        assert seen and set(seen) == {1}
        assert torch.get_num_threads() == 2  # restored
    finally:
        torch.set_num_threads(before)


def test_patched_cube_applies_its_patches():
    """Reads equal the base with the patches applied by hand (set, then whole frames)."""
    rng = np.random.default_rng(5)
    base = rng.normal(size=(6, 5, 7)).astype(np.float32)
    cube = PatchedCube(base, "set", np.nan)
    truth = base.copy()
    pos = [np.array([0, 34], np.uint16), np.array([], np.uint16), np.array([8], np.uint16)]
    for i, p in enumerate(pos):
        truth[i].flat[p] = 100.0 + i
    truth[4] = np.nan
    cube.add(np.array([2, 0, 1]), np.concatenate(pos), np.array([100, 100, 102], np.float32),
             np.zeros(3, bool))
    cube.add(np.array([0, 0, 0]), np.array([], np.uint16), np.array([], np.float32),
             np.array([False, True, False]))
    assert _bits(cube[:]) == _bits(truth)
    assert _bits(cube.section(0, 3, slice(1, 5), slice(2, 7))) == _bits(truth[:3, 1:5, 2:7])
    assert _bits(cube[2]) == _bits(truth[2])
    assert _bits(base) != _bits(truth)  # the base is not written

    dq = np.arange(2 * 3 * 4, dtype=np.uint32).reshape(2, 3, 4)
    flags = PatchedCube(dq, "or", DQ.DO_NOT_USE)
    flags.add(np.array([1, 0]), np.array([5], np.uint16), np.array([16], np.uint32),
              np.array([False, True]))
    want = dq.copy()
    want[0].flat[5] |= 16
    want[1] |= np.uint32(DQ.DO_NOT_USE)
    assert _bits(flags[:]) == _bits(want)
    with pytest.raises(ValueError, match="beyond"):
        flags.add(np.array([0]), np.array([], np.uint16), np.array([], np.uint32),
                  np.array([False]))


def test_window_cube_reads_the_window():
    base = np.arange(4 * 6 * 7, dtype=np.float32).reshape(4, 6, 7)
    patched = PatchedCube(base, "set", np.nan)  # a cube with section(), nothing patched
    patched.add(np.zeros(4, int), np.array([], np.uint16), np.array([], np.float32),
                np.zeros(4, bool))
    cube = WindowCube(patched, slice(1, 5), slice(2, 6))
    assert cube.shape == (4, 4, 4)
    assert _bits(cube[1:3]) == _bits(base[1:3, 1:5, 2:6])
    assert _bits(np.asarray(cube)) == _bits(base[:, 1:5, 2:6])

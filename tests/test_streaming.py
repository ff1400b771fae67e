"""The streamed per-exposure chain (file-backed cubes, chunk by chunk) equals the in-memory
steps bit for bit, and its memory does not grow with NINTS."""

from __future__ import annotations

import filecmp
import tracemalloc

import numpy as np
import pytest
import torch

from ami3.core.centring import find_centres
from ami3.datamodels.calints import open_calints, read_calints
from ami3.datamodels.streaming import SpillCube
from ami3.instrument import DQ
from ami3.pipeline import EXPOSURE_STEPS, build_pipeline
from ami3.simulate import SimParams, simulate_exposure

EPOCH = "1767225600"


def _write(path, nints: int, seed: int = 21, defects: bool = True):
    p = SimParams(scene="binary", nints=nints, photons=1e7, seed=seed, jitter_px=0.02,
                  **(dict(bad_pixels=10, cosmic_rays=5, unflagged_cosmic_rays=6,
                          cosmic_ray_e=20000.0, defect_radius_px=15.0) if defects else {}))
    sim = simulate_exposure(p)
    if defects:
        sim.sci[3, 33:47, 33:47] = np.nan  # too many bad pixels: integration 3 unusable
        sim.dq[3, 33:47, 33:47] |= np.uint32(DQ.DO_NOT_USE)
        sim.sci[[5, 17, 18], 78, 2] = np.nan  # outside the badpix window: crop fills them
    sim.write(path)
    return path


@pytest.fixture(scope="module")
def calints(tmp_path_factory):
    return _write(tmp_path_factory.mktemp("stream") / "jw_sim_nis_calints.fits", 30)


def _config(out, chunk: int | None) -> dict:
    steps = {a: {"save_results": True} | ({} if chunk is None else {"chunk": chunk})
             for a in ("badpix", "crop", "extract")}  # every intermediate, to compare
    return {"output_dir": str(out), "steps": steps}


@pytest.mark.slow
@pytest.mark.parametrize("chunk", [7, None])
def test_streamed_chain_equals_in_memory_steps(calints, tmp_path, monkeypatch, chunk):
    """Every product (badpix, crop, rawoi, oi) byte-identical; no temporary file left."""
    monkeypatch.setenv("SOURCE_DATE_EPOCH", EPOCH)
    streamed, memory = tmp_path / "streamed", tmp_path / "memory"
    build_pipeline(_config(streamed, chunk)).process_exposure(calints)
    pipe = build_pipeline(_config(memory, chunk))
    product = read_calints(calints)
    for alias in EXPOSURE_STEPS:
        product = pipe.steps[alias].run(product)
    names = sorted(p.name for p in memory.iterdir())
    assert names == ["jw_sim_nis_badpix.fits", "jw_sim_nis_crop.fits", "jw_sim_nis_oi.fits",
                     "jw_sim_nis_rawoi.fits"]
    assert sorted(p.name for p in streamed.iterdir()) == names  # spill files removed
    for name in names:
        assert filecmp.cmp(streamed / name, memory / name, shallow=False), name
    from astropy.io import fits

    table = fits.getdata(memory / "jw_sim_nis_badpix.fits", "BADPIX")
    assert not table["USABLE"][3] and table["USABLE"].sum() == 29  # the bad paths ran
    assert table["N_NEW"].sum() > 0


def test_open_calints_reads_what_read_calints_reads(calints):
    whole, lazy = read_calints(calints), open_calints(calints)
    assert lazy.is_lazy and lazy.origin == whole.origin
    assert list(lazy.tables) == list(whole.tables) and len(whole.tables) > 0
    for name, table in whole.tables.items():  # read on first use, as read_calints reads it
        got = lazy.tables[name]
        assert got.meta == table.meta and got.colnames == table.colnames
        for c in table.colnames:  # masked entries (TRUTH's NaN) and values alike
            a, b = np.ma.getdata(got[c]), np.ma.getdata(table[c])
            assert np.array_equal(np.ma.getmaskarray(got[c]), np.ma.getmaskarray(table[c]))
            assert np.array_equal(a, b, equal_nan=a.dtype.kind == "f") and a.dtype == b.dtype
        assert lazy.tables[name] is got  # read once
    assert repr(lazy.meta) == repr(whole.meta) and lazy.meta.header == whole.meta.header
    for name in ("sci", "err", "dq"):
        a, b = getattr(whole, name), getattr(lazy, name)
        assert b.shape == a.shape and b.dtype == a.dtype
        assert np.array_equal(np.asarray(b[4:19]), a[4:19], equal_nan=True)
    assert np.array_equal(lazy.sci.columns(128, 700), whole.sci.reshape(30, -1)[:, 128:700],
                          equal_nan=True)
    assert np.array_equal(lazy.load().dq, whole.dq)


def test_streamed_crop_product_is_byte_identical(calints, tmp_path, monkeypatch):
    """crop straight on the file-backed exposure (as vs_amical runs it): cut read by
    windows, tables read on first use (when written), same product bytes."""
    from ami3.datamodels.calints import FileTables
    from ami3.steps.crop import CropStep

    monkeypatch.setenv("SOURCE_DATE_EPOCH", EPOCH)
    lazy, whole = CropStep.call(open_calints(calints)), CropStep.call(read_calints(calints))
    assert isinstance(lazy.tables, FileTables) and list(lazy.tables) == list(whole.tables)
    lazy.write(tmp_path / "a.fits")
    whole.write(tmp_path / "b.fits")
    assert filecmp.cmp(tmp_path / "a.fits", tmp_path / "b.fits", shallow=False)


def test_streamed_write_is_byte_identical(calints, tmp_path, monkeypatch):
    monkeypatch.setenv("SOURCE_DATE_EPOCH", EPOCH)
    whole = read_calints(calints)
    sci = SpillCube(whole.sci.shape, np.float32, tmp_path)
    dq = SpillCube(whole.dq.shape, np.uint32, tmp_path)
    for lo in range(0, 30, 7):
        sci.append(whole.sci[lo:lo + 7])
        dq.append(whole.dq[lo:lo + 7].copy(), consume=True)
    whole.write(tmp_path / "a.fits")
    whole.replace(sci=sci, dq=dq).write(tmp_path / "b.fits")
    open_calints(calints).write(tmp_path / "c.fits")
    assert filecmp.cmp(tmp_path / "a.fits", tmp_path / "b.fits", shallow=False)
    assert filecmp.cmp(tmp_path / "a.fits", tmp_path / "c.fits", shallow=False)
    sci.close()
    assert not sci.path.exists()


def test_file_backed_centres_equal_in_memory_with_filled_frames(calints):
    """All-NaN and partly NaN frames: median fill and mirror fill, band by band."""
    whole, lazy = read_calints(calints), open_calints(calints)
    kw = dict(filter_name="F480M", pixel_scale_mas=whole.meta.pixel_scale, chunk=7)
    a, b = find_centres(whole.sci, **kw), find_centres(lazy.sci, **kw)
    assert a.n_filled == b.n_filled > 14 * 14
    for name in ("x", "y", "converged"):
        assert np.array_equal(getattr(a, name), getattr(b, name))


def test_file_backed_centres_equal_in_memory_with_dead_rows(tmp_path):
    """Only pixels bad in every integration (the reference rows): zero fill without a
    median, the mean frame from the one scan, same bits as the array; that mean is the
    filled blocks' sum, and the mean of the filled cube."""
    from dataclasses import replace

    from ami3.core.centring import FilledCube, plan_fill
    from ami3.core.cubes import SUM_BLOCK

    path = _write(tmp_path / "dead_nis_calints.fits", 40, seed=5, defects=False)
    whole, lazy = read_calints(path), open_calints(path)
    kw = dict(filter_name="F480M", pixel_scale_mas=whole.meta.pixel_scale, chunk=7)
    a, b = find_centres(whole.sci, **kw), find_centres(lazy.sci, **kw)
    assert a.n_filled == b.n_filled == 40 * 4 * 80  # the reference rows only
    for name in ("x", "y", "converged"):
        assert np.array_equal(getattr(a, name), getattr(b, name))
    fill = plan_fill(lazy.sci)
    assert fill.value is None and fill.total is not None
    assert np.array_equal(fill.total, plan_fill(whole.sci).total)
    mean = FilledCube(lazy.sci, fill, 2 * SUM_BLOCK).mean()
    blocks = FilledCube(lazy.sci, replace(fill, total=None), 2 * SUM_BLOCK).mean()
    assert torch.equal(mean, blocks)
    truth = np.where(np.isfinite(whole.sci), whole.sci, 0.0).astype(np.float64).mean(axis=0)
    # float32 partial sums of SUM_BLOCK frames and a float32 result
    np.testing.assert_allclose(mean[0].numpy(), truth, rtol=1e-6, atol=1e-6 * np.abs(truth).max())


def _traced_peak(path, out) -> int:
    pipe = build_pipeline(_config(out, 8))
    for alias in ("extract", "clip"):  # per-integration tables: O(NINTS) by nature
        pipe.steps[alias].params["save_results"] = False
    pipe.process_exposure(path)  # warm up caches
    tracemalloc.start()
    try:
        pipe.process_exposure(path)
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


@pytest.mark.slow
def test_memory_does_not_grow_with_nints(tmp_path, monkeypatch):
    """4x the integrations: the traced peak grows by far less than the cube (12 MB/160).

    The bounded buffers (bands of pixels for the whole-exposure medians and means,
    ``BAND_BYTES``; blocks of the product writer, ``STREAM_CHUNK``) are made small here so
    that both sizes fill them.
    """
    import ami3.core.cubes
    import ami3.datamodels.io

    monkeypatch.setattr(ami3.core.cubes, "BAND_BYTES", 1 << 20)
    monkeypatch.setattr(ami3.datamodels.io, "STREAM_CHUNK", 8)
    small = _write(tmp_path / "a_nis_calints.fits", 40, seed=3, defects=False)
    large = _write(tmp_path / "b_nis_calints.fits", 160, seed=3, defects=False)
    peak_small = _traced_peak(small, tmp_path / "out_a")
    peak_large = _traced_peak(large, tmp_path / "out_b")
    cube_growth = (160 - 40) * 80 * 80 * (4 + 4 + 4)  # SCI + ERR + DQ bytes
    assert peak_large - peak_small < 0.1 * cube_growth, (peak_small, peak_large)

"""The ``badpix`` step: Fourier-power-minimisation bad-pixel correction (Ireland 2013).

Works on a square working window around the star (so the SUB80 edges and reference rows
play no part); pixels outside it are passed through. Output DQ: newly found outliers get
OUTLIER (16); corrected pixels keep their input bits (SCI is finite there); integrations
that cannot be corrected get DO_NOT_USE and NaN everywhere (the jwst convention) and
USABLE = False in ``BADPIX``, for frame selection downstream.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np

from ami3._lazy import lazy_function
from ami3.core.cubes import band_map, chunks, nanmedian_frame
from ami3.core.robust import nanmedian0, nanmedian_sq0
from ami3.datamodels.streaming import PatchedCube, SpillCube, WindowCube, is_lazy
from ami3.errors import InputDataError
from ami3.instrument import DQ, GAIN, READ_NOISE_E, SUB80_REFERENCE_ROWS
from ami3.instrument.detector import AMI_BAD_BITS
from ami3.stpipe import Param, Step, torch_device, unknown_value

if TYPE_CHECKING:  # the science (torch, scipy) is imported when a step runs
    from astropy.table import Table

    from ami3.core.badpix import BadPixOptions, BadPixResult
    from ami3.datamodels.calints import Exposure

_DQ_NAMES = tuple(m.name for m in DQ)


def window_slices(image: np.ndarray, size: int, first_row: int) -> tuple[slice, slice]:
    """Square window of side ``size`` round the brightest (5x5-smoothed) spot of ``image``.

    Rows below ``first_row`` (reference pixels) are excluded; the window is shifted to fit
    and shrunk when the frame is smaller.
    """
    from scipy.ndimage import uniform_filter

    ny, nx = image.shape
    size = min(size, ny - first_row, nx)
    smooth = uniform_filter(np.nan_to_num(image, nan=0.0), 5)
    smooth[:first_row] = -np.inf
    yc, xc = np.unravel_index(int(np.argmax(smooth)), smooth.shape)
    y0 = int(np.clip(yc - size // 2, first_row, ny - size))
    x0 = int(np.clip(xc - size // 2, 0, nx - size))
    return slice(y0, y0 + size), slice(x0, x0 + size)


def _window_median(cube, win: tuple[slice, slice], median) -> np.ndarray:
    """``median`` (a per-pixel reduction over integrations, (n, ...) -> (...)) of the
    window ``win`` of ``cube``, (wy, wx) (file-backed: band by band)."""
    if is_lazy(cube):
        return band_map(WindowCube(cube, *win), lambda b, p0, p1: median(b))
    return median(cube[(slice(None),) + win])


def _finite_median(sci: np.ndarray) -> np.ndarray:
    """nanmedian0 of ``sci`` with its non-finite values left out, float64."""
    return nanmedian0(np.where(np.isfinite(sci), sci, np.nan).astype(sci.dtype, copy=False))


def expected_noise(exposure: Exposure, win: tuple[slice, slice]) -> np.ndarray:
    """Per-pixel noise (ny, nx) DN/s in the window: median ERR, else a Poisson+read model.

    Missing ERR values (bad pixels) take the largest value of their 5x5 neighbourhood.
    """
    if exposure.err is not None:
        var = _window_median(exposure.err, win, nanmedian_sq0)
    else:
        t = max(exposure.meta.ngroups, 1) * exposure.meta.tframe * GAIN
        level = _window_median(exposure.sci, win, _finite_median)
        var = np.maximum(np.nan_to_num(level), 0.0) / t + (READ_NOISE_E / t) ** 2
    sigma = np.sqrt(var)
    missing = ~np.isfinite(sigma)
    if missing.any():
        from scipy.ndimage import maximum_filter

        near = maximum_filter(np.where(missing, 0.0, sigma), 5)
        fill = float(np.median(sigma[~missing])) if (~missing).any() else 1.0
        sigma = np.where(missing, np.where(near > 0, near, fill), sigma)
    return sigma


@dataclass
class BadPixCounts:
    """Per-integration counts of a corrected exposure, gathered chunk by chunk.

    n_flagged, n_corrected, n_new : (nints,) int; usable : (nints,) bool
    """

    n_flagged: list = field(default_factory=list)
    n_corrected: list = field(default_factory=list)
    n_new: list = field(default_factory=list)
    usable: list = field(default_factory=list)

    def add(self, result: BadPixResult) -> None:
        """Append one block's per-integration counts and usability."""
        for name in ("n_flagged", "n_corrected", "n_new", "usable"):
            getattr(self, name).append(getattr(result, name))

    def array(self, name: str) -> np.ndarray:
        """The named count over every block so far, (nints,) int (``usable``: bool)."""
        parts = getattr(self, name)
        return np.concatenate(parts) if parts else np.zeros(0, bool if name == "usable" else int)


def badpix_table(counts: BadPixCounts, win: tuple[slice, slice], origin: tuple[int, int],
                 options: BadPixOptions, noise_scale: float, n_iter: int) -> Table:
    """The BADPIX table: per-integration counts and usability."""
    from astropy.table import Table

    usable = counts.array("usable")
    table = Table()
    table["INT"] = np.arange(len(usable), dtype=np.int32)
    table["N_FLAGGED"] = counts.array("n_flagged").astype(np.int32)
    table["N_CORRECTED"] = counts.array("n_corrected").astype(np.int32)
    table["N_NEW"] = counts.array("n_new").astype(np.int32)
    table["USABLE"] = usable.astype(bool)
    table.meta.update({"WINX0": win[1].start + origin[0], "WINY0": win[0].start + origin[1],
                       "WINSIZE": win[0].stop - win[0].start, "NSIGMA": options.n_sigma,
                       "NOISESCL": round(float(noise_scale), 4), "NITER": n_iter})
    return table


def apply_correction(sci: np.ndarray, err: np.ndarray | None, dq: np.ndarray,
                     result: BadPixResult, win: tuple[slice, slice], sigma: np.ndarray) -> None:
    """Write a chunk's correction into its (m, ny, nx) SCI, ERR, DQ in place.

    Corrected window pixels replace SCI; new outliers get OUTLIER; unusable integrations
    get DO_NOT_USE and NaN SCI/ERR; ERR of corrected pixels is ``sigma`` x inflation.
    """
    cube = (slice(None),) + win
    sci[cube] = result.images
    dq[cube][result.new] |= np.uint32(DQ.OUTLIER)
    dq[~result.usable] |= np.uint32(DQ.DO_NOT_USE)
    sci[~result.usable] = np.nan  # DO_NOT_USE pixels are NaN (jwst convention)
    if err is not None:
        ii, yy, xx = np.nonzero((result.bad | result.new) & result.usable[:, None, None])
        err[cube][ii, yy, xx] = sigma[yy, xx] * result.inflation[ii, yy, xx]  # float64 product
        err[~result.usable] = np.nan


#: Patched pixels (SCI, ERR and DQ together) a file-backed exposure's corrections may
#: hold in memory (a few bytes each); beyond, the corrected cubes go to temporary files.
PATCH_BUDGET = 1 << 20


class _Sink:
    """Where the corrected chunks go: arrays for an in-memory exposure; for a file-backed
    one, patches on the input cubes (``PatchedCube``: the corrections are a few pixels of
    the window and the unusable integrations, so no cube is written), or temporary files
    (``SpillCube``) once the patches pass ``PATCH_BUDGET`` pixels."""

    def __init__(self, exposure: Exposure, folder, keep_err: bool = True,
                 budget: int | None = None) -> None:
        self.mode = "patch" if exposure.is_lazy else "memory"
        self.exposure, self.folder = exposure, folder
        self.budget = PATCH_BUDGET if budget is None else budget
        self.names = [n for n in ("sci", "err", "dq") if getattr(exposure, n) is not None
                      and (n != "err" or keep_err)]
        self.out: dict = {"sci": None, "err": None, "dq": None}
        shape = exposure.sci.shape
        for name in self.names:
            if self.mode == "memory":
                self.out[name] = np.empty(shape, _KINDS[name])
            else:
                self.out[name] = PatchedCube(getattr(exposure, name), "or" if name == "dq"
                                             else "set", _WHOLE[name])
        self._arrays: dict[str, np.ndarray | None] = {}

    def read(self, sl: slice, win: tuple[slice, slice]) -> tuple[np.ndarray, np.ndarray]:
        """SCI and DQ of the window ``win`` in integrations ``sl`` (views of the whole
        frames, kept for :meth:`write`, unless patching)."""
        e = self.exposure
        if self.mode == "patch":
            return _section(e.sci, sl, win), _section(e.dq, sl, win)

        def get(a):
            if a is None:
                return None
            return np.asarray(a[sl]) if is_lazy(a) else np.array(a[sl])
        sci = get(e.sci)
        dq = e.dq.block(sl, sci) if hasattr(e.dq, "block") else get(e.dq)
        err = get(e.err) if self.out["err"] is not None else None
        self._arrays = {"sci": sci, "err": err, "dq": dq}
        cube = (slice(None),) + win
        return sci[cube], dq[cube]

    def write(self, sl: slice, window: np.ndarray, result: BadPixResult,
              win: tuple[slice, slice], sigma: np.ndarray) -> None:
        """Store the correction ``result`` of integrations ``sl`` (``window``: their input
        SCI window, as :meth:`read` gave it)."""
        if self.mode == "patch":
            self._patch(window, result, win, sigma)
            if sum(self.out[n].n_patched for n in self.names) > self.budget:
                self._spill()
            return
        a = self._arrays
        apply_correction(a["sci"], a["err"], a["dq"], result, win, sigma)
        for name in self.names:
            if self.mode == "spill":
                self.out[name].append(a[name], consume=True)
            else:
                self.out[name][sl] = a[name]
        self._arrays = {}

    def _patch(self, window: np.ndarray, result: BadPixResult, win: tuple[slice, slice],
               sigma: np.ndarray) -> None:
        """The patches of one chunk, as :func:`apply_correction` would change the arrays."""
        m, nx = len(window), self.exposure.sci.shape[2]
        usable = result.usable
        frame_index = ((np.arange(win[0].start, win[0].stop)[:, None] * nx)
                       + np.arange(win[1].start, win[1].stop)[None, :]).ravel()
        per_frame = frame_index.size

        def where(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            """(integration, window pixel) of the True values of ``mask`` (m, wy, wx)."""
            return np.divmod(np.flatnonzero(mask), per_frame)

        def patch(name: str, ii: np.ndarray, pp: np.ndarray, vals: np.ndarray) -> None:
            self.out[name].add(np.bincount(ii, minlength=m), frame_index[pp], vals, ~usable)

        changed = result.images.view(np.uint32) != window.view(np.uint32)
        changed &= usable[:, None, None]
        ii, pp = where(changed)
        patch("sci", ii, pp, result.images.reshape(m, -1)[ii, pp])
        if self.out["err"] is not None:
            ii, pp = where((result.bad | result.new) & usable[:, None, None])
            vals = np.empty(len(ii), np.float32)
            vals[:] = sigma.ravel()[pp] * result.inflation.reshape(m, -1)[ii, pp]  # float64
            patch("err", ii, pp, vals)
        ii, pp = where(result.new)
        patch("dq", ii, pp, np.full(len(ii), DQ.OUTLIER, np.uint32))

    def _spill(self) -> None:
        """Write what is patched so far to temporary files and go on there."""
        for name in self.names:
            patched = self.out[name]
            spill = SpillCube(patched.shape, _KINDS[name], self.folder,
                              prefix=f".ami3_badpix_{name}_")
            for sl in chunks(patched.written, 256):
                spill.append(patched[sl], consume=True)
            self.out[name] = spill
        self.mode = "spill"


def _section(cube, sl: slice, win: tuple[slice, slice]) -> np.ndarray:
    """``cube[sl, win]`` as a new array (a file-backed cube reads only the window)."""
    if hasattr(cube, "section"):
        return cube.section(sl.start, sl.stop, *win)
    return np.array(cube[(sl,) + win])


_KINDS = {"sci": np.float32, "err": np.float32, "dq": np.uint32}
#: What an unusable integration's pixels become (DQ: OR-ed in).
_WHOLE = {"sci": np.nan, "err": np.nan, "dq": int(DQ.DO_NOT_USE)}


def _dq_bits(names: list[str]) -> int:
    """The DQ mask of flag names (any case; the spec has checked them)."""
    bits = 0
    for name in names:
        bits |= int(DQ[str(name).strip().upper()])
    return bits


def _dq_problem(names: list[str]) -> str | None:
    """The parameter check of ``dq_bits``: every name a JWST DQ flag (any case)."""
    for name in names:
        if str(name).strip().upper() not in _DQ_NAMES:
            return unknown_value(name, _DQ_NAMES, "DQ flag")
    return None


class BadPixStep(Step):
    """Correct flagged bad pixels and find unflagged ones by Fourier power minimisation."""

    class_alias = "badpix"
    default_suffix = "badpix"
    input_loader = staticmethod(lazy_function("ami3.datamodels.calints:read_calints"))
    #: Whether the product keeps the corrected ERR. The pipeline drops it when neither
    #: this product nor the crop's is saved and no later step declares ``reads_err``.
    keep_err = True
    spec = (
        Param("dq_bits", list, [m.name for m in DQ if m & AMI_BAD_BITS], "JWST DQ flag "
              "names that mark a pixel bad (NaN pixels are always bad)", item=str,
              validator=_dq_problem),
        Param("threshold", float, 1e-3, "MTF level below which Fourier pixels are the null "
              "region", bounds=(1e-8, 0.5)),
        Param("dilate", int, 0, "grow the MTF support by this many Fourier pixels",
              bounds=(0, 10)),
        Param("n_sigma", float, 5.0, "detection threshold for new outliers, robust sigmas "
              "of the noise-normalised high-pass residual", bounds=(2.0, 1000.0)),
        Param("max_iter", int, 10, "detection / re-solve rounds at most (0: no detection)",
              bounds=(0, 100)),
        Param("window", int, 69, "side of the working window around the star, pixels",
              bounds=(16, 80)),
        Param("device", str, "cpu", "torch device (cpu, cuda, cuda:1, ...)",
              validator=torch_device("cpu", "cuda")),
        Param("chunk", int, 256, "integrations corrected together: memory grows with it, "
              "not with NINTS (the outlier threshold is set on the first chunk)",
              bounds=(1, 100000)),
        Param("save_plots", bool, False, "write a before/after PNG of one integration"),
    )

    def plot_names(self) -> tuple[str, ...]:
        """``badpix_int*`` (one integration's before/after PNG) with ``save_plots``, else none."""
        return ("badpix_int*",) if self.save_plots else ()

    def process(self, exposure: Exposure) -> Exposure:
        """Find and correct the bad pixels of ``exposure`` in a window around the PSF, block by
        block; returns the corrected exposure with its BADPIX table.

        On the CPU the correction runs on one torch/BLAS thread: it is many small tensor
        operations, and several threads spin against each other on a shared machine.
        """
        import torch

        from ami3.core.badpix import BadPixCorrector, BadPixOptions, bad_pixel_mask, null_region
        from ami3.threads import cpu_threads

        name = exposure.meta.filename
        if not exposure.meta.filter:
            raise InputDataError(f"{name}: FILTER keyword absent; the null region needs it")
        first_row = max(0, SUB80_REFERENCE_ROWS - exposure.origin[1])
        win = window_slices(nanmedian_frame(exposure.sci), self.window, first_row)
        region = null_region((win[0].stop - win[0].start, win[1].stop - win[1].start),
                             exposure.meta.pixel_scale, exposure.meta.filter,
                             threshold=self.threshold, dilate=self.dilate,
                             pupil=exposure.meta.pupil or "NRM")
        options = BadPixOptions(n_sigma=self.n_sigma, max_iter=self.max_iter,
                                detect=self.max_iter > 0, chunk=self.chunk)
        bits = _dq_bits(self.dq_bits)
        sigma = expected_noise(exposure, win)
        corrector = BadPixCorrector(region, sigma, options, device=torch.device(self.device))
        folder = self.resolved_output_dir
        if exposure.is_lazy:
            folder.mkdir(parents=True, exist_ok=True)
        sink, counts, pick = _Sink(exposure, folder, self.keep_err), BadPixCounts(), _PlotPick()
        with cpu_threads(1 if torch.device(self.device).type == "cpu" else None):
            for sl in chunks(exposure.nints, self.chunk):
                window, dq = sink.read(sl, win)
                result = corrector(window, bad_pixel_mask(window, dq, bits))
                counts.add(result)
                if self.save_plots:
                    pick.offer(sl.start, window, result)
                sink.write(sl, window, result, win, sigma)
                self.progress(sl.stop, exposure.nints)
        meta = replace(exposure.meta, header=exposure.meta.header.copy(),
                       sci_header=exposure.meta.sci_header.copy())
        tables = exposure.tables | {"BADPIX": badpix_table(  # leaves unread tables unread
            counts, win, exposure.origin, options, corrector.noise_scale, corrector.n_iter)}
        product = exposure.replace(meta=meta, tables=tables, **sink.out)
        usable = counts.array("usable")
        self.log.info("%s: %d-pixel window at (%d, %d); |Z| = %.1f %% of the plane; "
                      "%d flagged, %d new, %d/%d integrations usable", name,
                      win[0].stop - win[0].start, win[1].start, win[0].start,
                      100 * region.fraction, int(counts.array("n_flagged").sum()),
                      int(counts.array("n_new").sum()), int(usable.sum()), len(usable))
        if self.save_plots:
            self._plot(pick, name)
        return product

    def _plot(self, pick: "_PlotPick", name: str) -> None:
        from ami3.plotting.badpix import plot_badpix

        i = pick.index
        path = plot_badpix(pick.window, pick.images, pick.bad, pick.new,
                           self.plot_path(f"badpix_int{i}"), title=f"{name}: integration {i}")
        self.log.info("wrote %s", path)


class _PlotPick:
    """The integration with the most corrected pixels (the first such; 0 if none)."""

    def __init__(self) -> None:
        self.best, self.index = -1, 0
        self.window = self.images = self.bad = self.new = None

    def offer(self, start: int, window: np.ndarray, result: BadPixResult) -> None:
        counts = (result.bad | result.new).sum(axis=(1, 2)) * result.usable
        k = int(np.argmax(counts))
        if counts[k] > self.best and (counts[k] > 0 or self.best < 0):
            self.best, self.index = int(counts[k]), start + k
            self.window, self.images = window[k].copy(), result.images[k].copy()
            self.bad, self.new = result.bad[k].copy(), result.new[k].copy()

"""Frame selection and robust sigma clipping of per-integration observables.

Two kinds of test decide which integrations of an exposure enter the mean:

- *frame metrics* (one number per integration): total flux (two-sided), mean fringe
  power (low side: blurred or mis-pointed frames lose fringe contrast), centring offset
  from the median position, fraction of bad pixels, and the extract/badpix ``usable``
  flag. Each metric is compared with its median over the kept frames in units of a
  robust sigma (1.4826 x MAD), floored by a tolerance so that photon-noise-limited
  metrics do not reject harmless percent-level variations;
- *observables* (closure phases, V2, optionally closure amplitudes): each column is
  clipped across integrations at ``clip_sigma`` robust sigmas (phases wrapped about their
  median). A frame with any clipped value is rejected as a whole, so every mean and the
  closure-phase covariance use one common set of frames.

Each metric and each observable column is clipped iteratively on its own survivors,
independently of the other tests, so one noisy statistic cannot cascade through the
selection. Round 1 removes gross outliers against the median and MAD; later rounds judge
each value by its studentized deleted residual (its distance from the mean of the *other*
survivors in units of their standard deviation), with thresholds matched to the
Student-t tail of ``clip_sigma`` Gaussian sigmas, so the false-rejection rate stays at
its design value (~4e-4 per frame for 56 observables at 4.5 sigma) for 8 frames as for
1000. Optionally only the best ``keep_fraction`` of all integrations (by fringe power)
is kept at the end.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

#: Rejection criteria, in the order they are tested and reported.
CRITERIA = ("unusable", "bad_pixels", "flux", "fringe_power", "offset", "cp", "v2", "ca",
            "keep_fraction")
#: Observables the clipper knows.
OBSERVABLES = ("cp", "v2", "ca")
MAD_TO_SIGMA = 1.4826


@dataclass(frozen=True)
class ClipOptions:
    """Thresholds of the frame selection (sigmas are robust, 1.4826 x MAD).

    flux_sigma, flux_floor : reject |flux / median - 1| beyond flux_sigma robust sigmas,
        the sigma floored at flux_floor (a fraction of the median)
    power_sigma, power_floor : the same, low side only, for the mean fringe power
    offset_sigma, offset_floor_px : reject centring offsets from the median position beyond
        offset_sigma robust sigmas (per-axis sigma from the median radius), floored (pixels)
    max_bad_fraction : reject frames with more bad pixels than this fraction
    clip_sigma : per-observable clipping threshold, robust sigmas
    observables : which observables are clipped, from OBSERVABLES
    max_iter : rounds of the iterated selection
    keep_fraction : keep at most this fraction of all integrations (best fringe power);
        None keeps every frame that passes
    """

    flux_sigma: float = 5.0
    flux_floor: float = 0.01
    power_sigma: float = 5.0
    power_floor: float = 0.01
    offset_sigma: float = 5.0
    offset_floor_px: float = 0.02
    max_bad_fraction: float = 0.05
    clip_sigma: float = 4.5
    observables: tuple[str, ...] = ("cp", "v2")
    max_iter: int = 10
    keep_fraction: float | None = None

    def __post_init__(self) -> None:
        unknown = sorted(set(self.observables) - set(OBSERVABLES))
        if unknown:
            raise ValueError(f"unknown observables {unknown}; known: {', '.join(OBSERVABLES)}")
        if self.keep_fraction is not None and not 0 < self.keep_fraction <= 1:
            raise ValueError(f"keep_fraction must be in (0, 1], got {self.keep_fraction}")


@dataclass
class FrameMetrics:
    """Per-integration metrics (all (nints,)).

    flux : DN/s; fringe_power : mean V2; dx, dy : PSF centre offsets, pixels;
    bad_fraction : fraction of bad pixels; usable : bool, False where an earlier step
    marked the integration unusable
    """

    flux: np.ndarray
    fringe_power: np.ndarray
    dx: np.ndarray
    dy: np.ndarray
    bad_fraction: np.ndarray
    usable: np.ndarray

    @property
    def nints(self) -> int:
        """Number of integrations."""
        return int(np.asarray(self.flux).shape[0])


@dataclass
class FrameSelection:
    """Which integrations survive, and why the others did not.

    keep : (nints,) bool
    rejected : (nints, len(CRITERIA)) bool, column c true where criterion CRITERIA[c]
        rejects the frame (a frame may fail several)
    flux_z, power_z, offset_z : (nints,) robust z-scores of the metrics (signed for flux
        and power, >= 0 for the offset) against the final survivors of each test
    offset : (nints,) pixels from the median centre of the surviving frames
    max_obs_z : (nints,) largest |z| of any clipped observable; n_outliers : (nints,) int,
        how many observable values exceed clip_sigma
    metrics : the input metrics; options : the thresholds; n_iter : most rounds any test used
    """

    keep: np.ndarray
    rejected: np.ndarray
    flux_z: np.ndarray
    power_z: np.ndarray
    offset_z: np.ndarray
    offset: np.ndarray
    max_obs_z: np.ndarray
    n_outliers: np.ndarray
    metrics: FrameMetrics
    options: ClipOptions = field(default_factory=ClipOptions)
    n_iter: int = 0

    @property
    def n_kept(self) -> int:
        """Number of integrations kept."""
        return int(self.keep.sum())

    def reasons(self) -> list[str]:
        """Per integration, the failed criteria joined by ',' ('' when kept)."""
        return [",".join(c for c, r in zip(CRITERIA, row) if r) for row in self.rejected]

    def counts(self) -> dict[str, int]:
        """Number of frames each criterion rejects (a frame can count more than once)."""
        return {c: int(n) for c, n in zip(CRITERIA, self.rejected.sum(axis=0)) if n}


def robust_sigma(x: np.ndarray, axis: int = 0) -> np.ndarray:
    """1.4826 x median absolute deviation from the median along ``axis`` (NaN ignored)."""
    med = np.nanmedian(x, axis=axis, keepdims=True)
    return MAD_TO_SIGMA * np.nanmedian(np.abs(x - med), axis=axis)


def wrap_deg(x: np.ndarray) -> np.ndarray:
    """Angles wrapped to [-180, 180) degrees."""
    return (np.asarray(x) + 180.0) % 360.0 - 180.0


def t_threshold(threshold: float, dof: np.ndarray | float) -> np.ndarray:
    """The Student-t threshold with the tail probability of ``threshold`` Gaussian sigmas.

    A value judged against a sigma estimated from few frames follows a t distribution;
    matching the tail keeps the false-rejection rate at the Gaussian design value
    whatever NINTS is (4.5 sigma -> 7.1 for 16 frames, 5.1 for 50, 4.6 for 400).
    Evaluated once per distinct ``dof``.
    """
    from scipy.special import ndtr, stdtrit

    dof = np.maximum(np.asarray(dof, dtype=float), 1.0)
    values, inverse = np.unique(dof, return_inverse=True)
    return stdtrit(values, ndtr(threshold))[inverse].reshape(dof.shape)


def gaussian_equivalent(tstat: np.ndarray, dof: np.ndarray) -> np.ndarray:
    """Signed Gaussian z with the same tail probability as a t statistic of ``dof``."""
    from scipy.special import ndtri, stdtr

    p = stdtr(np.maximum(dof, 1.0), -np.abs(tstat))
    return np.sign(tstat) * -ndtri(np.clip(p, 1e-300, 0.5))


@dataclass
class ColumnClip:
    """Result of ``clip_columns``: t statistics (nints, k), their thresholds and dof."""

    t: np.ndarray
    threshold: np.ndarray
    dof: np.ndarray
    rounds: int

    def outliers(self, side: str = "both") -> np.ndarray:
        """(nints, k) bool, values beyond the threshold (low side only for 'low')."""
        if side == "low":
            return self.t < -self.threshold
        return np.abs(self.t) > self.threshold

    def z(self) -> np.ndarray:
        """Gaussian-equivalent signed z (nints, k) of every value."""
        return gaussian_equivalent(self.t, self.dof)


def _deleted_stats(x: np.ndarray, use: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean, std and count (nints, k) of each column's survivors *other than* each value."""
    m = use.sum(axis=0).astype(float)
    xs = np.where(use, x, 0.0)
    s1, s2 = xs.sum(axis=0), (xs ** 2).sum(axis=0)
    own = use.astype(float)
    cnt = m[None, :] - own
    mean = (s1[None, :] - own * x) / np.maximum(cnt, 1)
    var = (s2[None, :] - own * x ** 2 - cnt * mean ** 2) / np.maximum(cnt - 1, 1)
    return mean, np.sqrt(np.maximum(var, 0.0)), cnt


def clip_columns(x: np.ndarray, ok: np.ndarray, threshold: float, *, max_iter: int = 10,
                 side: str = "both", floor_rel: float = 0.0) -> ColumnClip:
    """Iterated robust sigma clipping of each column of x (nints, k) independently.

    Round 1 removes gross outliers against the median and 1.4826 MAD of the rows ``ok``
    (nints,). Later rounds judge every value by its *studentized deleted residual*: the
    distance from the mean of the column's other survivors in units of their standard
    deviation (times sqrt(1 + 1/m)), so an outlier cannot hide itself by inflating the
    scatter. Thresholds follow ``t_threshold`` (the same tail probability as
    ``threshold`` Gaussian sigmas). Sigma is floored at ``floor_rel`` x |median|.
    ``side`` is 'both' or 'low' (only low values are outliers).
    """
    x = np.asarray(x, dtype=float)
    n = int(ok.sum())
    med = np.nanmedian(np.where(ok[:, None], x, np.nan), axis=0)
    floor = floor_rel * np.abs(med)
    mad = MAD_TO_SIGMA * np.nanmedian(np.abs(np.where(ok[:, None], x - med, np.nan)), axis=0)
    scale = np.maximum(mad, floor)
    dof = np.full(x.shape, 0.37 * (n - 1))  # the MAD is ~2.7x less efficient than the std
    res = ColumnClip((x - med) / np.where(scale > 0, scale, np.inf), t_threshold(threshold, dof),
                     dof, 1)
    use = ok[:, None] & ~res.outliers(side)
    for rounds in range(2, max_iter + 2):
        mean, std, cnt = _deleted_stats(x, use)
        sigma = np.maximum(std * np.sqrt(1 + 1 / np.maximum(cnt, 1)), floor[None, :])
        dof = np.maximum(cnt - 1, 1)
        res = ColumnClip((x - mean) / np.where(sigma > 0, sigma, np.inf),
                         t_threshold(threshold, dof), dof, rounds)
        new_use = ok[:, None] & ~res.outliers(side)
        if np.array_equal(new_use, use) or (new_use.sum(axis=0) < 3).any():
            break
        use = new_use
    return res


def clip_offsets(dx: np.ndarray, dy: np.ndarray, ok: np.ndarray, threshold: float, *,
                 max_iter: int = 10, floor_px: float = 0.0) -> tuple[np.ndarray, np.ndarray, int]:
    """Iterated clipping of 2-D centring offsets: distance (pixels) of each frame from the
    median centre of the survivors, its z and the rounds used.

    The per-axis sigma is the rms distance of the *other* survivors over sqrt(2) (round 1:
    the median distance over sqrt(2 ln 2)), floored at floor_px; z is the distance in
    those sigmas, mapped to the Gaussian-equivalent tail of a Rayleigh distance judged
    against an estimated sigma (an F(2, 2(m - 1)) statistic).
    """
    from scipy.special import fdtrc  # F(2, d) survival function (= scipy.stats.f.sf)

    dx, dy = np.asarray(dx, float), np.asarray(dy, float)
    use = ok.copy()
    for rounds in range(1, max_iter + 1):
        d = np.hypot(dx - np.median(dx[use]), dy - np.median(dy[use]))
        m = int(use.sum())
        if rounds == 1:
            sigma = np.full(d.shape, np.median(d[use]) / np.sqrt(2 * np.log(2)))
            dof = 0.37 * (m - 1)
        else:
            others = (np.sum(d[use] ** 2) - use * d ** 2) / np.maximum(m - use, 1)
            sigma, dof = np.sqrt(others / 2), m - 1.0
        ratio = (d / np.maximum(np.maximum(sigma, floor_px), 1e-300)) ** 2 / 2
        tail = fdtrc(2, 2 * max(dof, 1.0), ratio)
        z = np.sqrt(2 * np.log(1 / np.clip(tail, 1e-300, 1.0)))  # Rayleigh-equivalent
        new_use = ok & (z <= threshold)
        if np.array_equal(new_use, use) or new_use.sum() < 3:
            break
        use = new_use
    return d, z, rounds


def _centre_angles(cp: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """Closure phases (deg) wrapped about each column's circular mean over ``ok``."""
    centre = np.angle(np.mean(np.exp(1j * np.deg2rad(cp[ok])), axis=0), deg=True)
    return wrap_deg(cp - centre)


def _observable_tests(obs: dict[str, np.ndarray | None], ok: np.ndarray, opts: ClipOptions,
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Per-criterion rejections (nints, 3) for cp, v2, ca; max |z|; outlier counts; rounds."""
    n = len(ok)
    rej = np.zeros((n, len(OBSERVABLES)), dtype=bool)
    max_z, count, rounds = np.zeros(n), np.zeros(n, dtype=int), 0
    for k, name in enumerate(OBSERVABLES):
        if name not in opts.observables or obs.get(name) is None:
            continue
        values = np.asarray(obs[name], dtype=float)
        if name == "cp":
            values = _centre_angles(values, ok)
        elif name == "ca":
            values = np.log(np.abs(values))
        res = clip_columns(values, ok, opts.clip_sigma, max_iter=opts.max_iter)
        over = res.outliers() & ok[:, None]
        rej[:, k] = over.any(axis=1)
        ratio = np.abs(res.t) / res.threshold
        j = np.argmax(ratio, axis=1)  # the most significant value of each frame
        rows = np.arange(n)
        z = np.abs(gaussian_equivalent(res.t[rows, j], res.dof[rows, j]))
        max_z, count = np.maximum(max_z, z), count + over.sum(axis=1)
        rounds = max(rounds, res.rounds)
    return rej, max_z, count, rounds


def select_frames(metrics: FrameMetrics, *, cp: np.ndarray | None = None,
                  v2: np.ndarray | None = None, ca: np.ndarray | None = None,
                  options: ClipOptions | None = None) -> FrameSelection:
    """Robust frame selection on metrics and observables.

    Every test (each metric, each observable column) is clipped iteratively on its own
    survivors, independently of the others, so one noisy statistic cannot cascade into
    the rest; a frame is kept when it passes all of them.

    Parameters
    ----------
    metrics : FrameMetrics of nints integrations
    cp : (nints, ntri) float, deg, per-integration closure phases
    v2 : (nints, nbl) float, per-integration squared visibilities
    ca : (nints, nquad) float, per-integration closure amplitudes
    options : ClipOptions

    Returns
    -------
    FrameSelection (raises ValueError when no integration is usable at all)
    """
    opts = options or ClipOptions()
    n = metrics.nints
    flux = np.asarray(metrics.flux, float)
    power = np.asarray(metrics.fringe_power, float)
    rejected = np.zeros((n, len(CRITERIA)), dtype=bool)
    finite = np.isfinite(flux) & np.isfinite(power)
    for arr in (cp, v2, ca):
        if arr is not None:
            finite &= np.isfinite(np.asarray(arr, float)).all(axis=1)
    rejected[:, 0] = ~np.asarray(metrics.usable, bool) | ~finite
    rejected[:, 1] = ~(np.asarray(metrics.bad_fraction, float) <= opts.max_bad_fraction)
    ok = ~rejected[:, :2].any(axis=1)
    if not ok.any():
        raise ValueError(f"no usable integration among {n}")
    it = opts.max_iter
    flux_clip = clip_columns(flux[:, None], ok, opts.flux_sigma, max_iter=it,
                             floor_rel=opts.flux_floor)
    power_clip = clip_columns(power[:, None], ok, opts.power_sigma, max_iter=it, side="low",
                              floor_rel=opts.power_floor)
    offset, offset_z, r3 = clip_offsets(metrics.dx, metrics.dy, ok, opts.offset_sigma,
                                        max_iter=it, floor_px=opts.offset_floor_px)
    rejected[:, 2] = ok & flux_clip.outliers()[:, 0]
    rejected[:, 3] = ok & power_clip.outliers("low")[:, 0]
    rejected[:, 4] = ok & (offset_z > opts.offset_sigma)
    rejected[:, 5:8], max_z, count, r4 = _observable_tests({"cp": cp, "v2": v2, "ca": ca},
                                                           ok, opts)
    keep = ~rejected.any(axis=1)
    if opts.keep_fraction is not None:
        rejected[:, -1] = _beyond_fraction(power, keep, opts.keep_fraction)
        keep &= ~rejected[:, -1]
    return FrameSelection(keep=keep, rejected=rejected, flux_z=flux_clip.z()[:, 0],
                          power_z=power_clip.z()[:, 0], offset_z=offset_z, offset=offset,
                          max_obs_z=max_z, n_outliers=count, metrics=metrics, options=opts,
                          n_iter=max(flux_clip.rounds, power_clip.rounds, r3, r4))


def _beyond_fraction(power: np.ndarray, keep: np.ndarray, fraction: float) -> np.ndarray:
    """Kept frames beyond the best ceil(fraction x nints) by fringe power."""
    n_max = max(int(np.ceil(fraction * len(power))), 1)
    idx = np.flatnonzero(keep)
    if len(idx) <= n_max:
        return np.zeros(len(power), dtype=bool)
    order = idx[np.argsort(-power[idx], kind="stable")]
    out = np.zeros(len(power), dtype=bool)
    out[order[n_max:]] = True
    return out

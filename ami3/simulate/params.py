"""Parameters of one simulated exposure (`SimParams`) and their validation."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Mapping

from ami3.errors import ConfigError
from ami3.instrument import (
    FILTERS,
    GAIN,
    HOLE_FLAT_TO_FLAT_M,
    NIRISS_V3I_YANG_DEG,
    PIXEL_SCALE_MAS,
    READ_NOISE_E,
    TFRAME_SUB80,
)
from ami3.simulate.constants import (
    NIRISS_INTRAPIXEL_EDGE,
    NIRISS_IPC_DIAGONAL,
    NIRISS_IPC_EDGE,
    NIRISS_MIGRATION_STRENGTH,
)
from ami3.simulate.detector import FLAT_MARGIN
from ami3.simulate.scene import SCENE_KINDS

__all__ = ["PUPILS", "SimParams", "NIRISS_IPC_EDGE", "NIRISS_IPC_DIAGONAL",
           "NIRISS_INTRAPIXEL_EDGE", "NIRISS_MIGRATION_STRENGTH"]

#: Pupil-wheel elements the simulator knows.
PUPILS = ("NRM", "CLEARP")



@dataclass(frozen=True)
class SimParams:
    """Everything that defines one simulated SUB80 AMI exposure (all defaults sensible).

    Scene
        ``photons``: photons per integration from the whole scene entering the mask holes
        (the array catches ~93-97 % of them; the 4 reference rows none). ``scene``: one of
        point, binary, multiple, disk, gaussian, ring. A binary adds the companion
        (``sep_mas``, ``pa_deg`` east of north, ``dmag``); ``companions`` adds any number of
        (sep_mas, pa_deg, dmag) point sources to any scene (required for 'multiple').
        disk/gaussian/ring make the primary extended: uniform disk of diameter
        ``size_mas``, Gaussian of FWHM ``size_mas``, annulus of outer diameter
        ``size_mas`` and width ``ring_width_mas`` (0 = thin ring).
    Pointing
        ``roll_deg`` (ROLL_REF), ``v3i_yang_deg``; ``offset_px`` (dx, dy) of the primary
        from the nominal pixel centre (40, 40) (0-based x = column, y = row);
        ``jitter_px``: rms per axis of a Gaussian per-integration pointing jitter.
    Wavefront (nm)
        ``piston_rms_nm`` and ``tilt_rms_nm`` (tilt = wavefront at a hole's flat edge) are
        static per ``visit_seed``; ``drift_rms_nm`` is a per-exposure piston drift drawn
        from ``seed`` (None: 10 % of ``piston_rms_nm``).
    Seeds
        ``seed`` drives everything of this exposure (noise, jitter, drift, defects);
        ``visit_seed`` (None: = ``seed``) the static wavefront and the flat-field error,
        so a target and its calibrators sharing a visit seed share them.
    Detector
        ``read_noise_e`` (e- per pixel per integration), ``background_e`` (e- per pixel per
        integration), ``flat_error`` (rms of a static multiplicative pixel pattern),
        ``gain`` (e-/DN), ``ngroups`` and ``tframe`` (s): SCI = electrons / gain /
        (ngroups * tframe), in DN/s. ``noiseless``: no Poisson or read noise (the flat
        error and the detector physics below, being deterministic, still apply).
    Defects
        ``bad_pixels`` (NaN in SCI, DO_NOT_USE), ``cosmic_rays`` (``cosmic_ray_e`` x
        U(0.5, 1.5) e- added in one integration, flagged JUMP_DET), and, unflagged,
        ``hot_pixels`` (``hot_pixel_e`` x U(0.5, 1.5) e- in every integration) and
        ``unflagged_cosmic_rays``. ``defect_radius_px``: put defects within this radius of
        the primary (None: anywhere in the illuminated rows).
    Pupil
        ``pupil``: 'NRM' (the 7-hole mask) or 'CLEARP' (the full JWST pupil with the
        pupil alignment reference's obscuration, :mod:`ami3.instrument.clearp`; for kernel
        phase). With CLEARP, ``photons`` counts the photons entering the full pupil, the
        wavefront errors are per segment (18), ``pupil_samples`` * 4 cells span the 6.8 m
        pupil grid, and ``flat_to_flat_m`` / ``distortion`` do not apply.
    Optics
        ``n_wavelengths`` (>= 11 recommended), ``oversample`` (>= 2; 4 default),
        ``pupil_samples`` (tile points per hole), ``mask_rotation_deg``,
        ``flat_to_flat_m``, ``distortion`` (commissioning affine map of the holes),
        ``pixel_scale_mas`` (x, y).
    Detector physics (each off by default, so a plain simulation is the ideal detector;
    switched on, the strengths default to NIRISS-like values)
        ``charge_migration`` with ``migration_strength``: the brighter-fatter effect up the
        ramp over ``ngroups`` (model in :mod:`ami3.simulate.detector`): a pixel holding Q
        e- deflects ``migration_strength * Q / 30000 e-`` (at most 0.5) of its new charge
        to its 4 edge neighbours. The default 0.02 makes the brightest pixel of an F480M
        point source peaking at 30,000 e- lose 0.8 % of its charge with 5 groups (0.7 %
        with 13; F380M 1.0 %), the seed paper's "below 1 % at a 30,000 e- peak"; at
        AB Dor's 62,000 e- (13 groups) it loses 1.4 %. ``ipc`` with
        ``ipc_edge`` (to each edge neighbour, default 0.6 %) and ``ipc_diagonal`` (to each
        corner, default 0.06 %): a 3 x 3 kernel summing to 1, on the collected charge
        (so it correlates the photon noise). ``intrapixel`` with ``intrapixel_edge``
        (default 3 %): separable response ``1 - a (2u)^2`` across the pixel, normalised
        to mean 1 (see :mod:`ami3.simulate.optics`). ``flat_seed`` (None: the visit seed)
        seeds the ``flat_error`` map, which is fixed on the detector: give all exposures
        one ``flat_seed`` and move the star across the map with ``pointing_arcsec``.
    Pointing offset
        ``pointing_arcsec`` (x, y): the telescope offset written as XOFFSET/YOFFSET; the
        star moves by ``pointing_arcsec * 1000 / pixel_scale_mas`` pixels along the
        detector x (column) and y (row) axes (on top of ``offset_px``), over the fixed
        flat-field map. ``recentre``: cut the cube around the star, as program 1093's
        uploaded cubes were: the window follows the whole-pixel part of the pointing (the
        flat map moves under it, within 24 pixels), the star keeps only its sub-pixel part.
    Header
        target_name, target_ra, target_dec (deg), is_psf, date_obs, time_obs, program,
        observation, visit, pi_name.
    """

    filter: str = "F480M"
    pupil: str = "NRM"
    nints: int = 50
    photons: float = 1e7
    scene: str = "point"
    sep_mas: float = 200.0
    pa_deg: float = 45.0
    dmag: float = 3.0
    companions: tuple[tuple[float, float, float], ...] = ()
    size_mas: float = 40.0
    ring_width_mas: float = 0.0
    roll_deg: float = 0.0
    v3i_yang_deg: float = NIRISS_V3I_YANG_DEG
    offset_px: tuple[float, float] = (0.0, 0.0)
    jitter_px: float = 0.0
    piston_rms_nm: float = 0.0
    tilt_rms_nm: float = 0.0
    drift_rms_nm: float | None = None
    visit_seed: int | None = None
    seed: int = 0
    bad_pixels: int = 0
    hot_pixels: int = 0
    cosmic_rays: int = 0
    unflagged_cosmic_rays: int = 0
    hot_pixel_e: float = 2000.0
    cosmic_ray_e: float = 5000.0
    defect_radius_px: float | None = None
    n_wavelengths: int = 11
    oversample: int = 4
    pupil_samples: int = 64
    read_noise_e: float = READ_NOISE_E
    background_e: float = 0.0
    flat_error: float = 0.0
    gain: float = GAIN
    ngroups: int = 5
    tframe: float = TFRAME_SUB80
    noiseless: bool = False
    mask_rotation_deg: float = 0.0
    flat_to_flat_m: float = HOLE_FLAT_TO_FLAT_M
    distortion: bool = False
    pixel_scale_mas: tuple[float, float] = field(default=PIXEL_SCALE_MAS)
    charge_migration: bool = False
    migration_strength: float = NIRISS_MIGRATION_STRENGTH
    ipc: bool = False
    ipc_edge: float = NIRISS_IPC_EDGE
    ipc_diagonal: float = NIRISS_IPC_DIAGONAL
    intrapixel: bool = False
    intrapixel_edge: float = NIRISS_INTRAPIXEL_EDGE
    flat_seed: int | None = None
    pointing_arcsec: tuple[float, float] = (0.0, 0.0)
    recentre: bool = False
    target_name: str = "SIM-TARGET"
    target_ra: float = 82.18735
    target_dec: float = -65.44798
    is_psf: bool = False
    date_obs: str = "2023-01-01"
    time_obs: str = "00:00:00.000"
    program: str = "99999"
    observation: str = "001"
    visit: str = "001"
    pi_name: str = "ami3 simulator"

    def __post_init__(self) -> None:
        object.__setattr__(self, "filter", str(self.filter).strip().upper())
        object.__setattr__(self, "scene", str(self.scene).strip().lower())
        object.__setattr__(self, "pupil", str(self.pupil).strip().upper())
        object.__setattr__(self, "offset_px", tuple(float(v) for v in self.offset_px))
        object.__setattr__(self, "pixel_scale_mas", tuple(float(v) for v in self.pixel_scale_mas))
        object.__setattr__(self, "pointing_arcsec", tuple(float(v) for v in self.pointing_arcsec))
        object.__setattr__(self, "companions",
                           tuple(tuple(float(v) for v in c) for c in self.companions))
        problems = _problems(self)
        if problems:
            raise ConfigError("simulation parameters: " + "; ".join(problems))

    # -- derived values ------------------------------------------------------------
    @property
    def integration_time(self) -> float:
        """Effective integration time NGROUPS * TFRAME, seconds."""
        return self.ngroups * self.tframe

    @property
    def effective_visit_seed(self) -> int:
        """The seed of the static wavefront and flat error: ``visit_seed``, else ``seed``."""
        return self.seed if self.visit_seed is None else int(self.visit_seed)

    @property
    def effective_flat_seed(self) -> int:
        """The seed of the flat-field error map: ``flat_seed``, else the visit seed."""
        return self.effective_visit_seed if self.flat_seed is None else int(self.flat_seed)

    @property
    def pointing_px(self) -> tuple[float, float]:
        """The pointing offset in detector pixels (dx, dy)."""
        return (self.pointing_arcsec[0] * 1000.0 / self.pixel_scale_mas[0],
                self.pointing_arcsec[1] * 1000.0 / self.pixel_scale_mas[1])

    @property
    def window_origin_px(self) -> tuple[int, int]:
        """Where the output cube sits on the detector (x, y) whole pixels: the rounded
        pointing with ``recentre``, else (0, 0)."""
        if not self.recentre:
            return 0, 0
        return int(round(self.pointing_px[0])), int(round(self.pointing_px[1]))

    @property
    def star_offset_px(self) -> tuple[float, float]:
        """The primary's offset from the cube's nominal pixel: ``offset_px`` plus the
        pointing (less the window's move with ``recentre``)."""
        ox, oy = self.window_origin_px
        return (self.offset_px[0] + self.pointing_px[0] - ox,
                self.offset_px[1] + self.pointing_px[1] - oy)

    @property
    def effective_drift_nm(self) -> float:
        """Per-exposure piston drift rms, nm: ``drift_rms_nm``, else 10 % of ``piston_rms_nm``."""
        return 0.1 * self.piston_rms_nm if self.drift_rms_nm is None else float(self.drift_rms_nm)

    @property
    def all_companions(self) -> tuple[tuple[float, float, float], ...]:
        """(sep_mas, pa_deg, dmag) of every companion: the binary's, then ``companions``."""
        own = ((self.sep_mas, self.pa_deg, self.dmag),) if self.scene == "binary" else ()
        return own + self.companions

    def replace(self, **changes: Any) -> "SimParams":
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """Plain dict of every field (tuples become lists), e.g. for JSON."""
        out = dataclasses.asdict(self)
        for k, v in out.items():
            if isinstance(v, tuple):
                out[k] = [list(c) if isinstance(c, tuple) else c for c in v]
        return out

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any], *, source: str = "parameters") -> "SimParams":
        """Build from a mapping (TOML table, JSON); ConfigError naming every unknown key."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - names)
        if unknown:
            raise ConfigError(f"{source}: unknown simulation key(s) {', '.join(unknown)}; "
                              f"known: {', '.join(sorted(names))}")
        try:
            return cls(**dict(values))
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"{source}: {exc}") from None


def _problems(p: SimParams) -> list[str]:
    out = []
    if p.filter not in FILTERS:
        out.append(f"filter {p.filter!r} not one of {', '.join(FILTERS)}")
    if p.pupil not in PUPILS:
        out.append(f"pupil {p.pupil!r} not one of {', '.join(PUPILS)}")
    if p.scene not in SCENE_KINDS:
        out.append(f"scene {p.scene!r} not one of {', '.join(sorted(SCENE_KINDS))}")
    if p.scene == "multiple" and not p.companions:
        out.append("scene 'multiple' needs a non-empty companions list")
    checks = [
        (p.nints >= 1, "nints must be >= 1"), (p.photons >= 0, "photons must be >= 0"),
        (p.size_mas > 0, "size_mas must be > 0"),
        (p.ring_width_mas >= 0, "ring_width_mas must be >= 0"),
        (p.sep_mas >= 0, "sep_mas must be >= 0"),
        (0 <= p.jitter_px <= 3, "jitter_px must be in [0, 3]"),
        (min(p.piston_rms_nm, p.tilt_rms_nm) >= 0, "piston/tilt rms must be >= 0"),
        (min(p.bad_pixels, p.hot_pixels, p.cosmic_rays, p.unflagged_cosmic_rays) >= 0,
         "defect counts must be >= 0"),
        (p.n_wavelengths >= 1, "n_wavelengths must be >= 1"),
        (p.oversample >= 2, "oversample must be >= 2"),
        (p.pupil_samples >= 16, "pupil_samples must be >= 16"),
        (min(p.read_noise_e, p.background_e, p.flat_error) >= 0,
         "read_noise_e, background_e, flat_error must be >= 0"),
        (p.gain > 0 and p.tframe > 0 and p.ngroups >= 1, "gain, tframe must be > 0, ngroups >= 1"),
        (p.flat_to_flat_m > 0, "flat_to_flat_m must be > 0"),
        (len(p.offset_px) == 2 and max(map(abs, p.offset_px or (0,))) <= 20,
         "offset_px must be (dx, dy) within 20 px"),
        (len(p.pixel_scale_mas) == 2 and min(p.pixel_scale_mas) > 0,
         "pixel_scale_mas must be (x, y) > 0"),
        (len(p.pointing_arcsec) == 2 and len(p.offset_px) == 2
         and max(map(abs, p.star_offset_px)) <= 20
         and max(map(abs, p.window_origin_px)) <= FLAT_MARGIN,
         "pointing_arcsec must be (x, y), the star (offset_px plus pointing) within 20 px "
         f"(with recentre: the pointing within {FLAT_MARGIN} px)"),
        (0 <= p.migration_strength <= 1, "migration_strength must be in [0, 1]"),
        (min(p.ipc_edge, p.ipc_diagonal) >= 0 and 4 * (p.ipc_edge + p.ipc_diagonal) < 1,
         "ipc_edge, ipc_diagonal must be >= 0 with 4 (edge + diagonal) < 1"),
        (0 <= p.intrapixel_edge < 1, "intrapixel_edge must be in [0, 1)"),
        (all(len(c) == 3 for c in p.companions),
         "companions must be (sep_mas, pa_deg, dmag) triples"),
    ]
    out += [msg for ok, msg in checks if not ok]
    return out

"""The instrument model: learnable optics and detector parameters, and the image they make.

Every parameter is stored as a dimensionless raw tensor ``r`` with physical value
``init + scale * r`` (:data:`PARAMETERS` gives the unit, the scale and the meaning), so
that an optimiser sees steps of order one for every part of the model. Shared
(instrument) parameters describe the mask as built, the bandpass, the pixel grid and the
detector; per-exposure parameters are the pupil phases.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ami3.forward import detector as det
from ami3.forward.optics import FLAT_TO_FLAT_M, Grid, band_nodes, nominal_holes, optical_intensity
from ami3.instrument import GAIN, PIXEL_SCALE_MAS

__all__ = ["PARAMETERS", "ParamSpec", "InstrumentModel", "SHARED", "PER_EXPOSURE"]


@dataclass(frozen=True)
class ParamSpec:
    """One parameter family: unit, step scale and what it means."""

    unit: str
    scale: float
    doc: str


PARAMETERS: dict[str, ParamSpec] = {
    "hole_offset": ParamSpec("m", 1e-3, "hole centre offsets (7, 2) from the design, detector "
                             "frame; mean removed"),
    "hole_width": ParamSpec("m", 1e-3, "hole flat-to-flat widths (7,)"),
    "hole_amp": ParamSpec("", 1e-2, "log amplitude transmission (7,), mean removed"),
    "band": ParamSpec("", 0.1, "log photon weight of each wavelength node (nwl,)"),
    "pixel_scale": ParamSpec("mas", 0.05, "pixel scale (x, y)"),
    "rotation": ParamSpec("deg", 0.05, "mask rotation, counter-clockwise"),
    "jitter": ParamSpec("pixel", 0.01, "rms of the Gaussian pointing blur per axis (|value|)"),
    "ipc": ParamSpec("", 1e-3, "inter-pixel coupling (x edge, y edge, diagonal)"),
    "intrapixel": ParamSpec("", 1e-2, "intra-pixel edge loss (x, y): response (1 - a (2u)^2) "
                            "/ (1 - a / 3) across the pixel"),
    "cm": ParamSpec("", 1e-3, "charge-migration strength (x, y): fraction of new charge a "
                    "pixel holding 30000 e- deflects to its neighbours, up the ramp"),
    "flat": ParamSpec("", 1e-3, "flat-field error map of the padded box (n, n)"),
    "piston": ParamSpec("nm", 1.0, "per-exposure hole pistons (nexp, 7); the part linear in "
                     "the hole position (an image shift) is removed"),
    "tilt": ParamSpec("nm", 1.0, "per-exposure hole tip/tilt at the flat edge (nexp, 7, 2), "
                      "mean removed"),
}
SHARED = ("hole_offset", "hole_width", "hole_amp", "band", "pixel_scale", "rotation",
          "jitter", "ipc", "intrapixel", "cm", "flat")
PER_EXPOSURE = ("piston", "tilt")


class InstrumentModel(torch.nn.Module):
    """A NIRISS AMI point-source image model for one filter.

    Parameters
    ----------
    filter_name : str
    n_exposures : int, number of pupil-phase sets
    n_wavelengths : int, wavelength nodes across the filter's band
    oversample : int, sub-pixel samples per axis (odd: one sits at each pixel centre)
    pad : int, pixels computed around the data box (blur, migration, IPC edges)
    flat_size : int, side of the flat-field map (0: no flat-field term)
    pixel_scale_mas : (2,), starting pixel scale
    """

    def __init__(self, filter_name: str, *, n_exposures: int = 1, n_wavelengths: int = 5,
                 oversample: int = 3, pad: int = 3, flat_size: int = 0,
                 pixel_scale_mas: tuple[float, float] = PIXEL_SCALE_MAS,
                 dtype: torch.dtype = torch.float64, device: torch.device | str = "cpu"):
        super().__init__()
        self.filter_name = str(filter_name).upper()
        self.pupil = "NRM"
        if int(oversample) % 2 != 1 or int(oversample) < 3:
            raise ValueError(f"oversample must be odd and >= 3, got {oversample}")
        self.oversample, self.pad, self.flat_size = int(oversample), int(pad), int(flat_size)
        wl, w = band_nodes(self.filter_name, n_wavelengths)
        kw = dict(dtype=dtype, device=device)
        self.register_buffer("wavelengths", torch.tensor(wl, **kw))
        inits = {
            "hole_offset": np.zeros((7, 2)),
            "hole_width": np.full(7, FLAT_TO_FLAT_M),
            "hole_amp": np.zeros(7),
            "band": np.log(w),
            "pixel_scale": np.array(pixel_scale_mas, float),
            "rotation": np.zeros(()),
            "jitter": np.zeros(()),
            "ipc": np.zeros(3),
            "intrapixel": np.zeros(2),
            "cm": np.zeros(2),
            "flat": np.zeros((self.flat_size, self.flat_size)),
            "piston": np.zeros((n_exposures, 7)),
            "tilt": np.zeros((n_exposures, 7, 2)),
        }
        holes0 = nominal_holes()
        self.register_buffer("_holes0", torch.tensor(holes0, **kw))
        # pistons linear in the hole position only move the image (the centre is free):
        # they are projected out, which leaves the 4 pistons a point source's image fixes
        a = np.c_[np.ones(len(holes0)), holes0]
        self.register_buffer("_piston_proj",
                             torch.tensor(np.eye(len(holes0)) - a @ np.linalg.pinv(a), **kw))
        self.inits = {k: torch.tensor(v, **kw) for k, v in inits.items()}
        self.raw = torch.nn.ParameterDict(
            {k: torch.nn.Parameter(torch.zeros_like(v), requires_grad=False)
             for k, v in self.inits.items()})
        self.nominal_pixel_scale = tuple(float(s) for s in pixel_scale_mas)

    @property
    def n_exposures(self) -> int:
        """Number of exposures the model holds pupil phases for."""
        return int(self.raw["piston"].shape[0])

    def value(self, name: str) -> torch.Tensor:
        """Physical value of a parameter family (see :data:`PARAMETERS`)."""
        return self.inits[name].to(self.raw[name]) + PARAMETERS[name].scale * self.raw[name]

    def set_value(self, name: str, value: np.ndarray | torch.Tensor) -> None:
        """Set a parameter family from its physical value."""
        v = torch.as_tensor(value, dtype=self.raw[name].dtype, device=self.raw[name].device)
        with torch.no_grad():
            self.raw[name].copy_((v - self.inits[name]) / PARAMETERS[name].scale)

    def optics(self, exposure: int | None, *, pistons: bool = True) -> dict[str, torch.Tensor]:
        """The optical parameters of one exposure, as :func:`optical_intensity` takes them
        (``exposure`` None: the instrument itself, without pupil pistons and with the
        training exposures' mean hole tilts)."""
        off = self.value("hole_offset")
        amp = self.value("hole_amp")
        if exposure is None:
            pist, tilt = torch.zeros_like(self.value("piston")[0]), self.value("tilt").mean(0)
        else:
            pist = self.value("piston")[exposure] * float(pistons)
            tilt = self.value("tilt")[exposure]
        return dict(
            holes=self._holes0 + off - off.mean(0), widths=self.value("hole_width"),
            amplitudes=torch.exp(amp - amp.mean()), pistons_nm=self._piston_proj @ pist,
            tilts_nm=tilt - tilt.mean(0), pixel_scale_mas=self.value("pixel_scale"),
            rotation=torch.deg2rad(self.value("rotation")),
        )

    def render(self, grid: Grid, centre: torch.Tensor, fluxes: torch.Tensor, *,
               exposure: int | None = 0, shifts: torch.Tensor | None = None,
               electrons_per_unit: float = 1.0, ngroups: int = 1) -> torch.Tensor:
        """Model images (b, n, n) of the data box ``grid`` (its oversample is the model's).

        centre : (2,) source position (x, y) pixels of the exposure
        fluxes : (b,) photons through the holes per image, in the data's unit
        shifts : (b, 2) per-image offsets (dx, dy) pixels from ``centre`` (exact
            band-limited shifts of the intensity); None: no shift
        electrons_per_unit : e- per data unit at the end of an integration (GAIN x
            NGROUPS x TFRAME for DN/s), for the charge-migration law
        ngroups : groups per integration (charge migration up the ramp)
        """
        img = self.collected(grid, centre, fluxes, exposure=exposure, shifts=shifts)
        q = img * electrons_per_unit
        img = det.charge_migration(q, self.value("cm"), ngroups) / electrons_per_unit
        return self.readout(img)[:, self.pad:self.pad + grid.n, self.pad:self.pad + grid.n]

    def readout(self, img: torch.Tensor) -> torch.Tensor:
        """The read image (b, N, N) of collected charge (b, N, N): IPC."""
        return det.ipc(img, self.value("ipc"))

    def collected(self, grid: Grid, centre: torch.Tensor, fluxes: torch.Tensor, *,
                  exposure: int | None = 0, shifts: torch.Tensor | None = None,
                  pistons: bool = True) -> torch.Tensor:
        """Charge (b, N, N) collected before migration, data units, on the box padded by
        ``pad`` pixels (N = n + 2 pad): optics, jitter, pixel response, flat field.
        Arguments as :meth:`render`; ``pistons`` False drops the exposure's pupil phases."""
        p, os_ = self.pad, self.oversample
        big = Grid(grid.x0 - p, grid.y0 - p, grid.n + 2 * p, os_)
        band = self.value("band")
        inten = optical_intensity(big, centre, self.wavelengths, torch.exp(band - band.max()),
                                  **self.optics(exposure, pistons=pistons))
        f, transfer = self.sample_transfer(inten.shape[0], inten.dtype, inten.device)
        spec = torch.fft.fft2(inten) * transfer
        if shifts is not None:
            ry = torch.exp(-2j * np.pi * shifts[:, 1, None] * f[None, :])
            rx = torch.exp(-2j * np.pi * shifts[:, 0, None] * f[None, :])
            spec = spec[None] * ry[:, :, None] * rx[:, None, :]
        else:
            spec = spec[None]
        return self.pixels(spec, big) * fluxes[:, None, None]

    def sample_transfer(self, n_samples: int, dtype: torch.dtype, device
                        ) -> tuple[torch.Tensor, torch.Tensor]:
        """FFT frequencies (ns,) cycles/pixel of the sample grid and the transfer (ns, ns)
        of the pixel response and the jitter blur on it."""
        f = torch.fft.fftfreq(n_samples, d=1.0 / self.oversample, dtype=dtype, device=device)
        ip = self.value("intrapixel")
        return f, (det.pixel_transfer(f, ip[1])[:, None] * det.pixel_transfer(f, ip[0])[None, :]
                   * det.gaussian_transfer(f, f, self.value("jitter")))

    def pixels(self, spec: torch.Tensor, big: Grid) -> torch.Tensor:
        """Pixel values (b, N, N) of filtered sample spectra (b, N os, N os): the
        band-limited image at each pixel's central sample, times the flat field."""
        mid = self.oversample // 2
        img = torch.fft.ifft2(spec).real[:, mid::self.oversample, mid::self.oversample]
        if self.flat_size:
            img = img * (1.0 + self._flat_on(big))
        return img

    def _flat_on(self, big: Grid) -> torch.Tensor:
        """The flat-field error map on the padded box (its size must match)."""
        flat = self.value("flat")
        if flat.shape[0] != big.n:
            raise ValueError(f"flat-field map is {flat.shape[0]} pixels; the box is {big.n}")
        return flat - flat.mean()

    def metadata(self) -> dict[str, object]:
        """What a model file records about what the model is for."""
        return dict(filter=self.filter_name, pupil=self.pupil,
                    pixel_scale=self.nominal_pixel_scale, n_wavelengths=len(self.wavelengths),
                    oversample=self.oversample, pad=self.pad, flat_size=self.flat_size,
                    n_exposures=self.n_exposures, gain=GAIN)

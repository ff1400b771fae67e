"""The image-plane extraction's fringe basis built from a learned instrument model.

The plain ``fringe`` extraction (:mod:`ami3.core.fringes`) fits each integration with 45
images of an ideal mask: the envelope E, the 21 cosine and 21 sine fringes C_b, S_b and
two envelope gradients. Here the same 45 images come from the instrument model as built
(hole positions, sizes and transmissions, tilts, bandpass, pixel scale and rotation,
jitter, pixel response, flat field, IPC), without the calibrators' pupil pistons (the
phases the extraction measures), and through the charge migration linearised at the
science's own count level: with Q0 the science's expected charge (its flux times the
model's point source, e-), M the migration up its ramp and J its Jacobian at Q0,

    data ~ IPC(M(Q0 + delta)) ~ IPC(J (sum_j theta_j B_j)) + IPC(M(Q0) - J Q0),

so the basis images are IPC(J B_j) and the constant second term (``offset``, data units)
is subtracted from every integration before the linear fit. Point sources stay at
V = 1 (the model's point source is E + sum C_b), so calibration works as before.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ami3.errors import InputDataError
from ami3.forward import detector as det
from ami3.forward.model import InstrumentModel
from ami3.forward.optics import Grid, optical_terms
from ami3.instrument import baseline_pairs

__all__ = ["BASIS_PAD", "ModelBasis", "fringe_basis"]

#: Pixels computed around the cut when building a basis (at least; the model's pad if more).
BASIS_PAD = 6


@dataclass(frozen=True)
class ModelBasis:
    """What the fringe extraction takes from a model, in a cut of n x n pixels.

    basis : (45, n, n) unit-flux images E, C_1..C_21, S_1..S_21, dE/dcx, dE/dcy (per
        pixel of source motion); gradient : (2, n, n) of the point source E + sum C_b;
    offset : (n, n) data units, the second-order charge-migration image to subtract;
    point_source : (N, N) the unit point source centred on the padded grid of side N
        (for the response maps).
    """

    basis: np.ndarray
    gradient: np.ndarray
    offset: np.ndarray
    point_source: np.ndarray


def _detect(model: InstrumentModel, spec: torch.Tensor, big: Grid, level_e: torch.Tensor,
            electrons_per_unit: float, ngroups: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Detected images (b, N, N) of filtered sample spectra (b, ...), linearised around
    the collected charge ``level_e`` (N, N) e-, and the offset (N, N) data units,
    IPC(M(Q0) - J Q0) / electrons_per_unit."""
    img = model.pixels(spec, big)
    s = model.value("cm").detach()
    jv = det.charge_migration(level_e.expand_as(img), s, ngroups, tangent=img)[1]
    m0, j0 = det.charge_migration(level_e[None], s, ngroups, tangent=level_e[None])
    return model.readout(jv), model.readout((m0 - j0) / electrons_per_unit)[0]


@torch.no_grad()
def fringe_basis(model: InstrumentModel, n: int, centre: tuple[float, float], *,
                 image_sum: float, electrons_per_unit: float, ngroups: int,
                 padded_n: int) -> ModelBasis:
    """The model's fringe basis for a square cut of ``n`` pixels with the source at
    ``centre`` (cx, cy) pixels from the cut's centre.

    image_sum : the science's mean image summed over the cut, data units (DN/s): with the
    model's point source it gives the science's flux, hence its count level;
    electrons_per_unit : GAIN x NGROUPS x TFRAME; ngroups : the science's groups (the
    count level and ramp of the charge-migration linearisation); padded_n : side of the
    padded grid of the response maps (the point source is centred on it).
    """
    # a wider margin than the fit's: the FFT filtering wraps the light at the box edge
    # (7e-4 of the envelope's peak in its gradients at 3 pixels, 2e-4 at 6)
    p = model.pad if model.flat_size else max(model.pad, BASIS_PAD)
    big = Grid(-p, -p, n + 2 * p, model.oversample)
    c = torch.tensor([(n - 1) / 2.0 + centre[0], (n - 1) / 2.0 + centre[1]], dtype=torch.float64)
    pairs = baseline_pairs(7)
    band = model.value("band")
    weights = torch.exp(band - band.max())
    opt = model.optics(None)
    env, cross = optical_terms(big, c, model.wavelengths, weights, pairs=pairs, **opt)
    psf = env + 2.0 * cross.real.sum(0)
    f, tr = model.sample_transfer(env.shape[0], env.dtype, env.device)
    stack = torch.cat([env[None], 2.0 * cross.real, -2.0 * cross.imag, env[None], psf[None],
                       env[None], psf[None], psf[None]])
    spec = torch.fft.fft2(stack) * tr
    # d/dc of I(x - c) is -dI/dx: the spectrum times -2 pi i f
    dx = (-2j * np.pi * f)[None, :]
    dy = (-2j * np.pi * f)[:, None]
    spec[43] *= dx
    spec[44] *= dx
    spec[45] *= dy
    spec[46] *= dy
    unit = model.pixels(spec[47:48], big)[0]
    flux = float(image_sum) / max(float(unit[p:p + n, p:p + n].sum()), 1e-30)
    level = unit * (flux * electrons_per_unit)
    out, offset = _detect(model, spec[:47], big, level, electrons_per_unit, ngroups)
    crop = (slice(None), slice(p, p + n), slice(p, p + n))
    out = out[crop].numpy()
    basis = np.concatenate([out[:43], out[[43, 45]]])
    gradient = out[[44, 46]]
    # the response maps' point source: centred on the padded grid, through the same
    # detector (a companion's light sees the star's migration Jacobian, to first order)
    pc = torch.full((2,), (padded_n - 1) / 2.0, dtype=torch.float64)
    pre = model.collected(Grid(0, 0, padded_n, model.oversample), pc,
                          torch.ones(1, dtype=torch.float64), exposure=None)
    jv = det.charge_migration(pre * (flux * electrons_per_unit), model.value("cm").detach(),
                              ngroups, tangent=pre)[1]
    q = model.pad
    ps = model.readout(jv)[0, q:q + padded_n, q:q + padded_n].numpy()
    return ModelBasis(basis, gradient, offset[p:p + n, p:p + n].numpy(), ps)


def exposure_basis_builder(path: str, exposure):
    """``basis_builder`` for :func:`ami3.core.extraction.extract_raw`: the model in
    ``path`` (refused, one line, when made for another filter, pupil or pixel scale),
    built at the extraction's window centre with the exposure's count level and ramp."""
    from ami3.core.response import padded_shape
    from ami3.forward.fit import electrons_per_unit
    from ami3.forward.model_file import check_model_for, load_model

    meta = exposure.meta
    model = load_model(path)
    check_model_for(model, path, filter_name=meta.filter, pupil=meta.pupil,
                    pixel_scale=meta.pixel_scale, data_name=meta.filename)
    epu = electrons_per_unit(exposure)

    def build(centre: tuple[float, float], mean: np.ndarray) -> ModelBasis:
        ny, nx = mean.shape
        if ny != nx:
            raise InputDataError(f"{meta.filename}: the instrument model needs a square cut, "
                             f"got {ny} x {nx}")
        return fringe_basis(model, nx, centre, image_sum=float(np.sum(mean)),
                            electrons_per_unit=epu, ngroups=int(meta.ngroups),
                            padded_n=padded_shape((ny, nx))[0])

    return build

"""The differentiable instrument model (ami3.forward) against independent truths."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ami3.errors import InputDataError
from ami3.forward import Grid, InstrumentModel, hexagon_ft
from ami3.forward.fit import ImageSet, fit_model, images_from_exposure
from ami3.forward.model_file import check_model_for, load_model, save_model
from ami3.forward.optics import hexagon_ft_grid
from ami3.instrument import DQ, get_filter

F64 = torch.float64


def t(x):
    return torch.as_tensor(np.asarray(x, float), dtype=F64)


def test_hexagon_transform_is_the_area_integral():
    """The analytic hexagon transform equals a brute-force sum over points inside it."""
    w = 0.82
    n = 801
    s = (np.arange(n) - (n - 1) / 2) * (1.2 * w / n)
    xx, yy = np.meshgrid(s, s)
    inside = np.ones_like(xx, bool)
    for ang in (90.0, 30.0, -30.0):
        a = np.deg2rad(ang)
        inside &= np.abs(np.cos(a) * xx + np.sin(a) * yy) <= w / 2
    da = (s[1] - s[0]) ** 2
    u = np.array([0.0, 0.3, 1.1, -0.7, 2.0])
    v = np.array([0.0, 0.2, -0.9, 1.5, 0.4])
    brute = np.array([(np.cos(2 * np.pi * (a * xx + b * yy)) * inside).sum() * da
                      for a, b in zip(u, v)])
    ours = hexagon_ft(t(u), t(v), torch.tensor(w, dtype=F64)).numpy()
    # the point grid resolves the edges to ~(pitch / w) of the area
    np.testing.assert_allclose(ours, brute, atol=3e-3 * np.sqrt(3) / 2 * w * w)
    np.testing.assert_allclose(ours[0], np.sqrt(3) / 2 * w * w, rtol=1e-12)
    # the grid form (angle addition) equals the broadcast form
    ux, uy = t(np.linspace(-3, 3, 13))[None], t(np.linspace(-2, 2.5, 11))[None]
    g = hexagon_ft_grid(ux, uy, t([w]), 0.2)[0]
    b = hexagon_ft(ux[0][None, :], uy[0][:, None], torch.tensor(w, dtype=F64), 0.2)
    np.testing.assert_allclose(g.numpy(), b.numpy(), rtol=1e-10, atol=1e-14)


@pytest.mark.parametrize("filt", ["F480M", "F380M"])
def test_optics_match_the_simulator(filt):
    """A perfect mask's point source: our analytic-hexagon MFT against the simulator's
    drawn-tile MFT. Tolerance 3e-4 of the peak: the simulator's own 64- and 128-sample
    tiles differ by 9e-5 of the peak (its hexagon is drawn, ours is exact)."""
    from ami3.simulate import psf

    wl, w = get_filter(filt).transmission(5)
    m = InstrumentModel(filt, n_wavelengths=5, oversample=3)
    img = m.render(Grid(18, 18, 45, 3), t([40.3, 39.8]), t([1.0]))[0].detach().numpy()
    ref = psf(wl, w, offset=(0.3, -0.2), oversample=4)[18:63, 18:63]
    assert np.abs(img - ref).max() < 3e-4 * ref.max()
    assert abs(img.sum() / ref.sum() - 1) < 1e-3


def _small_set(model, data, var, grid, r):
    yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
    w = t((yy**2 + xx**2 <= r * r) / var.numpy())
    return ImageSet("constructed", data, var, w, grid, 0, 1.61 * 0.68, model.filter_name)


def test_gradients_match_finite_differences():
    """Autograd gradient of the chi-square against central differences, every family."""
    m = InstrumentModel("F380M", n_wavelengths=2, oversample=3, pad=2, flat_size=13)
    rng = np.random.default_rng(3)
    with torch.no_grad():
        for p in m.raw.values():
            p.copy_(t(rng.normal(0, 1, p.shape)))
    g = Grid(36, 36, 9, 3)
    c = t([40.2, 39.7])
    flux = t([2e5])
    with torch.no_grad():
        data = m.render(g, c, flux * 1.01, electrons_per_unit=1.1, ngroups=4) + 1.0
    var = data.clamp_min(1.0)
    w = 1.0 / var
    for p in m.raw.values():
        p.requires_grad_(True)

    def chi2():
        r = data - m.render(g, c, flux, electrons_per_unit=1.1, ngroups=4)
        return (w * r * r).sum()

    loss = chi2()
    loss.backward()
    loss = float(loss.detach())
    h = 1e-3  # raw steps: O(1) per parameter scale; smaller steps lose to round-off
    for name, p in m.raw.items():
        grad = p.grad.reshape(-1)
        for i in range(min(3, p.numel())):
            flat = p.data.view(-1)
            with torch.no_grad():
                flat[i] += h
                up = float(chi2())
                flat[i] -= 2 * h
                down = float(chi2())
                flat[i] += h
            fd = (up - down) / (2 * h)
            assert abs(fd - float(grad[i])) <= 1e-5 * max(abs(fd), 1e-3 * loss), name


@pytest.mark.slow
def test_fit_recovers_injected_pistons_ipc_jitter():
    """Self-consistency: pistons, IPC and jitter injected in a model image come back."""
    truth = InstrumentModel("F480M", n_wavelengths=3, oversample=3)
    pist = np.array([20.0, -15, 5, 30, -10, 0, -30])
    truth.set_value("piston", pist[None])
    truth.set_value("ipc", [0.012, 0.008, 0.001])
    truth.set_value("jitter", 0.15)
    r = 15
    g = Grid(40 - r, 40 - r, 2 * r + 1, 3)
    with torch.no_grad():
        data = truth.render(g, t([40.2, 39.9]), t([3e6]), electrons_per_unit=1.1)
    var = data.clamp_min(10.0) / 1.1 / 60
    s = _small_set(truth, data, var, g, r)  # noiseless data, photon-noise weights
    m = InstrumentModel("F480M", n_wavelengths=3, oversample=3)
    before, _ = fit_model(m, [s], free=())
    res, nuis = fit_model(m, [s], free=("piston", "ipc", "jitter"), max_iter=400,
                          max_seconds=900, prior=0.0)
    assert before.chi2_red > 100 and res.chi2_red < 1e-3
    proj = m._piston_proj.numpy()
    np.testing.assert_allclose(proj @ m.value("piston").detach().numpy()[0], proj @ pist,
                               atol=0.2)
    np.testing.assert_allclose(m.value("ipc").detach().numpy(), [0.012, 0.008, 0.001],
                               atol=5e-4)
    assert abs(abs(float(m.value("jitter"))) - 0.15) < 0.01
    np.testing.assert_allclose(nuis[0].centre.detach().numpy(), [40.2, 39.9], atol=2e-3)


@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    """A simulated calibrator (ami3.simulate: independent optics, photon and read noise)."""
    from ami3.datamodels.calints import read_calints
    from ami3.simulate import SimParams, simulate_exposure

    p = SimParams(filter="F480M", nints=20, photons=2e6, piston_rms_nm=15.0, seed=4,
                  visit_seed=4, offset_px=(0.2, -0.1), n_wavelengths=5, is_psf=True)
    path = tmp_path_factory.mktemp("fwd") / "sim_calints.fits"
    simulate_exposure(p).write(path)
    return read_calints(path)


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="chi2_red 1.46 (converged), 0.3 above the ~1.12 that "
                   "20-frame variance estimates give: an unexplained model-simulator mismatch")
def test_fit_to_simulated_calints_reaches_the_noise(simulated):
    """Fitting pupil pistons to an independent simulation leaves noise-level residuals."""
    m = InstrumentModel("F480M", n_wavelengths=5, oversample=3)
    s = images_from_exposure(simulated, m, radius=16)
    before, _ = fit_model(m, [s], free=())
    after, _ = fit_model(m, [s], free=("piston", "tilt"), max_iter=100, max_seconds=200)
    assert before.chi2_red > 3.0
    # the variance is estimated from 20 integrations: chi2_red scatters by ~sqrt(2/19)
    assert 0.7 < after.chi2_red < 1.4


def test_bad_input_one_line(simulated):
    m = InstrumentModel("F480M", oversample=3)
    few = simulated.replace(sci=simulated.sci[:3], dq=simulated.dq[:3])
    with pytest.raises(InputDataError, match="only 3 integration") as e:
        images_from_exposure(few, m)
    assert "\n" not in str(e.value)
    with pytest.raises(InputDataError, match="FILTER is F480M but the instrument model is "
                       "for F380M"):
        images_from_exposure(simulated, InstrumentModel("F380M", oversample=3))
    dq = simulated.dq.copy()
    dq[:, 40, 40] |= np.uint32(DQ.SATURATED)
    with pytest.raises(InputDataError, match="SATURATED"):
        images_from_exposure(simulated.replace(dq=dq), m)
    s = images_from_exposure(simulated, m, radius=8)
    with pytest.raises(InputDataError, match="one pointing cannot constrain a flat"):
        fit_model(InstrumentModel("F480M", oversample=3, flat_size=8), [s], free=("flat",))


def test_model_file_round_trip_and_refusal(tmp_path):
    m = InstrumentModel("F480M", n_wavelengths=3, oversample=3)
    m.set_value("piston", [[1.0, 2, 3, 4, 5, 6, 7]])
    m.set_value("ipc", [0.01, 0.02, 0.003])
    path = save_model(m, tmp_path / "a_instmodel.fits", inputs=("x_calints.fits",),
                      chi2_red=(5.0, 1.1))
    back = load_model(path)
    for name in m.raw:
        np.testing.assert_allclose(back.value(name).numpy(), m.value(name).numpy(), rtol=1e-12)
    check_model_for(back, path, filter_name="F480M", pupil="NRM",
                    pixel_scale=m.nominal_pixel_scale)
    for kw, msg in (({"filter_name": "F380M"}, "is for F480M, not F380M"),
                    ({"pupil": "CLEARP"}, "pupil NRM, not CLEARP"),
                    ({"pixel_scale": (65.0, 65.7226)}, "pixel scale")):
        args = dict(filter_name="F480M", pupil="NRM", pixel_scale=m.nominal_pixel_scale) | kw
        with pytest.raises(InputDataError, match=msg) as e:
            check_model_for(back, path, **args)
        assert "\n" not in str(e.value)
    (tmp_path / "junk.fits").write_bytes(b"not fits")
    with pytest.raises(InputDataError, match="junk.fits"):
        load_model(tmp_path / "junk.fits")


@pytest.mark.parametrize("ngroups", [1, 5, 13])
def test_charge_migration_is_the_simulators_law(ngroups):
    """Up-the-ramp migration against the simulator's own implementation (away from the
    array edge, below its cap), and the charge is conserved."""
    from ami3.forward.detector import charge_migration
    from ami3.simulate import psf
    from ami3.simulate.detector import migrate_charge

    wl, w = get_filter("F480M").transmission(3)
    img = psf(wl, w, offset=(0.2, -0.1), oversample=3)
    q = img / img.max() * 60000.0
    ref = migrate_charge(q, ngroups, 0.02)[20:61, 20:61]
    ours = charge_migration(t(q[None]), t([0.02, 0.02]), ngroups)[0].numpy()[20:61, 20:61]
    np.testing.assert_allclose(ours, ref, rtol=1e-12, atol=1e-9 * q.max())
    assert abs(ours.sum() / q[20:61, 20:61].sum() - 1) < 1e-4
    # the brightest pixel loses more with fewer groups at the same total (the slope)
    assert ours.max() < q.max()


def _noiseless_sim(**kw):
    from ami3.simulate import SimParams, simulate_exposure

    p = SimParams(filter="F480M", nints=1, piston_rms_nm=10.0, seed=2, visit_seed=2,
                  n_wavelengths=3, noiseless=True, offset_px=(0.15, -0.2), **kw)
    return p, simulate_exposure(p)


def _sim_set(p, sim, index: int, r: int, nints: int) -> ImageSet:
    """ImageSet of a noiseless simulation weighted as the mean of ``nints`` frames."""
    conv = p.gain * p.integration_time
    data = t(sim.sci[:, 40 - r:41 + r, 40 - r:41 + r].astype(float))
    var = (data * conv + p.read_noise_e**2) / conv**2 / nints
    yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
    w = t((yy**2 + xx**2 <= r * r)[None] / var.numpy())
    return ImageSet(f"sim{index}", data, var, w, Grid(40 - r, 40 - r, 2 * r + 1, 3), index,
                    conv, "F480M", ngroups=p.ngroups)


@pytest.mark.slow
def test_fit_recovers_simulated_detector_physics():
    """Two noiseless simulations (ami3.simulate, independent optics) with charge migration
    up the ramp and IPC on, a 5-group one peaking at 31,000 e- and a 13-group one at
    62,000 e- (as AB Dor's two F480M exposures), weighted as 60-frame means: the joint fit
    recovers the simulator's IPC and migration strengths. (At one count level migration
    and IPC are nearly degenerate; several levels separate them. The intra-pixel
    response changes the pixel transfer at order f^2 like IPC: left off here.)"""
    r = 12
    sets = []
    for i, (photons, ngroups) in enumerate(((2e6, 5), (4e6, 13))):
        p, sim = _noiseless_sim(charge_migration=True, ipc=True, photons=photons,
                                ngroups=ngroups)
        sets.append(_sim_set(p, sim, i, r, 60))
    m = InstrumentModel("F480M", n_exposures=2, n_wavelengths=3, oversample=3)
    res, _ = fit_model(m, sets, free=("piston", "tilt", "ipc", "cm"), max_iter=400,
                       max_seconds=1200, prior=0.0)
    # noiseless: what is left is the simulator's drawn hexagons (3e-4 of the peak, see
    # test_optics_match_the_simulator; 0.4 sigma of a 60-frame mean there): 0.16 measured
    assert res.chi2_red < 0.3
    ipc = m.value("ipc").detach().numpy()
    np.testing.assert_allclose(ipc, [p.ipc_edge, p.ipc_edge, p.ipc_diagonal], atol=3e-4)
    cm = m.value("cm").detach().numpy()
    np.testing.assert_allclose(cm, [p.migration_strength] * 2, rtol=0.1)


def _cut_sim(tmp, name, photons, ngroups, noiseless, nints):
    from ami3.datamodels.calints import read_calints
    from ami3.simulate import SimParams, simulate_exposure

    p = SimParams(filter="F480M", nints=nints, photons=photons, ngroups=ngroups,
                  piston_rms_nm=20.0, visit_seed=7, seed=1 if name == "sci" else 2,
                  noiseless=noiseless, charge_migration=True, n_wavelengths=5)
    e = read_calints(simulate_exposure(p).write(tmp / f"{name}_{noiseless}_calints.fits"))
    cut = (slice(None), slice(7, 74), slice(7, 74))
    return e.replace(sci=e.sci[cut], dq=e.dq[cut], err=e.err[cut], origin=(7, 7))


def _calibrated(sci, cal, **kw):
    from ami3.steps.extract import ExtractStep

    out = []
    for e in (sci, cal):
        s = ExtractStep(method="fringe", save_oi=False, **kw)
        s.run(e)
        out.append(s.mean)
    v2 = out[0].v2 / out[1].v2
    v2_err = v2 * np.hypot(out[0].v2_err / out[0].v2, out[1].v2_err / out[1].v2)
    return v2, out[0].cp - out[1].cp, v2_err, np.hypot(out[0].cp_err, out[1].cp_err)


@pytest.mark.slow
def test_model_basis_removes_the_charge_migration_bias(tmp_path):
    """A 13-group science at 62,000 e- calibrated by a 5-group calibrator at 25,000 e-
    (ami3.simulate, charge migration on, point sources, shared pupil phases): the plain
    fringe fit's calibrated V2 is biased by several sigma; through a model with the
    simulator's migration strength, linearised at each exposure's own level, the bias
    of V2 and CP is below 0.2 sigma (sigma from noisy twins, 20 integrations)."""
    from ami3.forward.model_file import save_model

    truth = InstrumentModel("F480M", n_wavelengths=5)
    truth.set_value("cm", [0.02, 0.02])
    path = save_model(truth, tmp_path / "cm_instmodel.fits")
    ideal = save_model(InstrumentModel("F480M", n_wavelengths=5),
                       tmp_path / "ideal_instmodel.fits")
    quiet = [_cut_sim(tmp_path, n, f, g, True, 2) for n, f, g in
             (("sci", 4e6, 13), ("cal", 1.6e6, 5))]
    noisy = [_cut_sim(tmp_path, n, f, g, False, 20) for n, f, g in
             (("sci", 4e6, 13), ("cal", 1.6e6, 5))]
    v2_plain, cp_plain, *_ = _calibrated(*quiet)
    v2_ideal, cp_ideal, *_ = _calibrated(*quiet, instrument_model=str(ideal))
    v2_model, cp_model, *_ = _calibrated(*quiet, instrument_model=str(path))
    _, _, v2_err, cp_err = _calibrated(*noisy, instrument_model=str(path))
    # an ideal model's basis is the built-in one (to its band sampling)
    np.testing.assert_allclose(v2_ideal, v2_plain, atol=1e-4)
    np.testing.assert_allclose(cp_ideal, cp_plain, atol=1e-3)
    assert np.max(np.abs(v2_plain - 1) / v2_err) > 2.0
    assert np.max(np.abs(v2_model - 1) / v2_err) < 0.2
    assert np.max(np.abs(cp_model) / cp_err) < 0.2


def test_extract_refuses_a_model_for_other_data(tmp_path):
    from ami3.errors import ConfigError
    from ami3.forward.model_file import save_model
    from ami3.steps.extract import ExtractStep

    sci = _cut_sim(tmp_path, "sci", 1e6, 5, False, 5)
    other = save_model(InstrumentModel("F380M"), tmp_path / "f380m_instmodel.fits")
    with pytest.raises(InputDataError, match="instrument model is for F380M, not F480M") as e:
        ExtractStep(method="fringe", save_oi=False, instrument_model=str(other)).run(sci)
    assert "\n" not in str(e.value) and "f380m_instmodel.fits" in str(e.value)
    with pytest.raises(ConfigError, match='instrument_model needs method = "fringe"'):
        ExtractStep(save_oi=False, instrument_model=str(other)).run(sci)
    (tmp_path / "junk_instmodel.fits").write_bytes(b"junk")
    with pytest.raises(InputDataError, match="junk_instmodel.fits"):
        ExtractStep(method="fringe", save_oi=False,
                    instrument_model=str(tmp_path / "junk_instmodel.fits")).run(sci)


@pytest.mark.parametrize("ngroups", [1, 2, 9])
def test_charge_migration_tangent_is_its_derivative(ngroups):
    """The migration's Jacobian-vector product (the extraction's linearisation) against
    central differences of the migration itself."""
    from ami3.forward.detector import charge_migration

    rng = np.random.default_rng(5)
    q = t(rng.uniform(0, 6e4, (1, 9, 9)))
    v = t(rng.normal(0, 1e3, (1, 9, 9)))
    s = t([0.03, 0.015])
    m0, jv = charge_migration(q, s, ngroups, tangent=v)
    np.testing.assert_allclose(m0.numpy(), charge_migration(q, s, ngroups).numpy(), rtol=1e-14)
    h = 1e-3
    up, down = charge_migration(q + h * v, s, ngroups), charge_migration(q - h * v, s, ngroups)
    np.testing.assert_allclose(jv.numpy(), ((up - down) / (2 * h)).numpy(), rtol=1e-7,
                               atol=1e-7 * float(v.abs().max()))


def test_learn_refuses_mixed_filters_and_nothing(tmp_path):
    from ami3.forward.learn import learn_model
    from ami3.simulate import SimParams, simulate_exposure

    paths = []
    for f in ("F480M", "F380M"):
        p = SimParams(filter=f, nints=5, photons=1e6, seed=1)
        paths.append(simulate_exposure(p).write(tmp_path / f"{f}_calints.fits"))
    with pytest.raises(InputDataError, match="F380M_calints.fits: FILTER F380M differs") as e:
        learn_model(paths)
    assert "\n" not in str(e.value)
    with pytest.raises(InputDataError, match="no calibrator exposures"):
        learn_model([])


def test_instmodel_figure():
    from ami3.forward.learn import parameter_rows
    from ami3.plotting.instmodel import plot_instmodel

    rng = np.random.default_rng(0)
    data = rng.uniform(1, 2, (9, 9))
    rows = parameter_rows(InstrumentModel("F480M"))
    assert [r[0] for r in rows][:2] == ["hole_offset", "hole_width"]
    fig = plot_instmodel(data, data * 0.9, data * 0.99, np.full((9, 9), 0.1), rows,
                         title="x", chi2=(10.0, 1.1))
    assert len(fig.axes) == 7  # three images, their colour bars, the table


def test_ideal_model_basis_is_the_built_in_basis():
    """The basis of a model with the designed mask and an ideal detector against
    ami3.core.fringes' (independent code: band interpolation, its own hexagon): all 45
    images to 4e-4 of the envelope's peak (the two sample the band differently, and the
    model's FFT filtering wraps the light at its box edge, ``pad`` pixels out)."""
    from ami3.core.fringes import centred_point_source, psf_gradient, shifted_basis
    from ami3.core.response import padded_shape
    from ami3.core.splodges import splodge_geometry
    from ami3.forward.basis import fringe_basis

    n, c = 21, (0.2, -0.1)
    geom = splodge_geometry((n, n), (65.3249, 65.7226), "F480M")
    m = InstrumentModel("F480M", n_wavelengths=5)
    mb = fringe_basis(m, n, c, image_sum=1.0, electrons_per_unit=1.0, ngroups=5,
                      padded_n=padded_shape((n, n))[0])
    ref = shifted_basis(geom, c)
    peak = np.abs(ref[0]).max()
    assert np.abs(mb.basis - ref).max() < 4e-4 * peak
    grad = psf_gradient(geom, c)  # the derivative weights the highest fringe frequencies,
    # where the two band samplings differ most: 5e-4 of its peak measured
    assert np.abs(mb.gradient - grad).max() < 1e-3 * np.abs(grad).max()
    ps = centred_point_source(geom)
    assert np.abs(mb.point_source - ps).max() < 4e-4 * ps.max()
    assert np.all(mb.offset == 0)  # no migration, nothing to subtract


def test_cli_instmodel_refuses_a_bad_name(tmp_path, capsys):
    from ami3.cli import main

    assert main(["instmodel", "x_calints.fits", "-o", str(tmp_path / "model.fits")]) == 2
    assert "_instmodel.fits" in capsys.readouterr().err

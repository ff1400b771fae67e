"""Helpers for the modelling tests (no tests here): synthetic NIRISS-like OIFITS objects
made from an independent, brute-force analytic model, and a reader shim."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
from astropy.io import fits
from astropy.table import Table

from ami3.instrument.mask import HOLE_CENTRES_M, baseline_pairs, closure_triangles

MAS = np.pi / 180 / 3.6e6
F480M = (4.817e-6, 0.063 * 4.817e-6)  # pivot and half-power width (ami-facts)
F430M = (4.286e-6, 0.050 * 4.286e-6)
F380M = (3.828e-6, 0.054 * 3.828e-6)


def read_oifits_any(path):
    """ami3's reader when present, else a minimal astropy shim with the same contract."""
    try:
        from ami3.datamodels.oifits import read_oifits
    except ImportError:
        return _shim(path)
    return read_oifits(path)


def _shim(path):
    with fits.open(path) as h:
        ns = SimpleNamespace(primary=h[0].header.copy(), target=None, array=None,
                             wavelength={}, vis=[], vis2=[], t3=[], flux=[], corr=[], q4=[],
                             version=1)
        for x in h[1:]:
            t = Table(x.data)
            t.meta.update(dict(x.header))
            if x.name == "OI_TARGET":
                ns.target = t
            elif x.name == "OI_WAVELENGTH":
                ns.wavelength[x.header["INSNAME"]] = t
            elif x.name in ("OI_VIS2", "OI_T3", "OI_CORR"):
                for c in ("VIS2DATA", "VIS2ERR", "T3PHI", "T3PHIERR", "FLAG"):
                    if c in t.colnames and t[c].ndim == 1:
                        t[c] = t[c].reshape(-1, 1)
                {"OI_VIS2": ns.vis2, "OI_T3": ns.t3, "OI_CORR": ns.corr}[x.name].append(t)
    return ns


def true_vis(u, v, wave, band, comps, nsub=201):
    """Brute-force band average (top hat in wavenumber) of point-source visibilities.

    comps: list of (dra_mas, ddec_mas, flux_ratio); primary is a unit point at 0.
    """
    sig = 1 / wave + (band / wave**2) * (np.arange(nsub) + 0.5 - nsub / 2) / nsub
    num = np.ones(sig.shape + np.shape(u), complex)
    tot = 1.0
    for dra, ddec, f in comps:
        num = num + f * np.exp(-2j * np.pi * np.multiply.outer(sig, (u * dra + v * ddec) * MAS))
        tot += f
    return num.mean(axis=0) / tot


def niriss_uv(rot_deg=0.0):
    """Baseline (u, v) (21,) m and T3 legs for the NIRISS mask rotated by ``rot_deg``."""
    t = np.deg2rad(rot_deg)
    rot = np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
    xy = HOLE_CENTRES_M @ rot.T
    pairs = np.array(baseline_pairs(7))
    bl = xy[pairs[:, 1]] - xy[pairs[:, 0]]
    tri = np.array(closure_triangles(7))
    leg1 = xy[tri[:, 1]] - xy[tri[:, 0]]
    leg2 = xy[tri[:, 2]] - xy[tri[:, 1]]
    return pairs, bl, tri, leg1, leg2


def closure_operator(tri, pairs=None):
    """(ntri, nbl) operator T of closure phases: phi_ij + phi_jk - phi_ik (T T^T: the
    CP covariance of unit independent baseline-phase noise)."""
    pairs = np.array(baseline_pairs(7)) if pairs is None else pairs
    index = {tuple(p): k for k, p in enumerate(pairs.tolist())}
    op = np.zeros((len(tri), len(pairs)))
    for t, (i, j, k) in enumerate(tri.tolist()):
        op[t, index[(i, j)]] += 1
        op[t, index[(j, k)]] += 1
        op[t, index[(i, k)]] -= 1
    return op


def synthetic_oifits(comps, *, filt=F480M, sigma_v2=0.01, sigma_cp_deg=0.5, rng=None,
                     noise="diagonal", write_corr=False, rot_deg=0.0, header=None,
                     sigma_lca=None):
    """OIFits-like object of one NIRISS snapshot: 21 V2 + 35 CP with Gaussian noise.

    noise: "diagonal" (independent CP errors, covariance sigma^2 I) or "baseline"
    (independent baseline phase noise sigma_b = sigma_cp / sqrt(3), so the CP covariance
    is sigma_b^2 T T^T); ``write_corr`` adds the exact correlation as OI_CORR.
    """
    rng = np.random.default_rng(0) if rng is None else rng
    wave, band = filt
    pairs, bl, tri, leg1, leg2 = niriss_uv(rot_deg)
    v2 = np.abs(true_vis(bl[:, 0], bl[:, 1], wave, band, comps)) ** 2
    b = (true_vis(leg1[:, 0], leg1[:, 1], wave, band, comps)
         * true_vis(leg2[:, 0], leg2[:, 1], wave, band, comps)
         * true_vis(-(leg1 + leg2)[:, 0], -(leg1 + leg2)[:, 1], wave, band, comps))
    cp = np.rad2deg(np.angle(b))
    v2n = v2 + sigma_v2 * rng.standard_normal(v2.size)
    # noise drawn through an explicit factor of its covariance (not multivariate_normal,
    # whose eigenvectors of the rank-15 baseline covariance differ between LAPACK builds):
    # the same realisation on every CPU
    if noise == "diagonal":
        cov = np.eye(len(tri)) * sigma_cp_deg**2
        cpn = cp + sigma_cp_deg * rng.standard_normal(len(tri))
    else:
        op = closure_operator(tri, pairs)
        cov = op @ op.T * sigma_cp_deg**2 / 3.0
        cpn = cp + sigma_cp_deg / np.sqrt(3.0) * (op @ rng.standard_normal(len(pairs)))
    oif = _assemble(bl, pairs, leg1, leg2, tri, wave, band, v2n, sigma_v2, cpn, cov,
                    write_corr, header)
    if sigma_lca is not None:
        oif.q4 = [_q4_table(comps, wave, band, sigma_lca, rng, rot_deg)]
    return oif


def _q4_table(comps, wave, band, sigma, rng, rot_deg):
    """OI_Q4 (non-standard, ami3 contract): |V12||V34| / (|V13||V24|), legs 1->2->3->4."""
    from ami3.instrument.mask import closure_quads

    t = np.deg2rad(rot_deg)
    xy = HOLE_CENTRES_M @ np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]]).T
    q = np.array(closure_quads(7))
    legs = np.stack([xy[q[:, k + 1]] - xy[q[:, k]] for k in range(3)], axis=1)

    def amp(b):
        return np.abs(true_vis(b[:, 0], b[:, 1], wave, band, comps))

    ca = (amp(legs[:, 0]) * amp(legs[:, 2])
          / (amp(legs[:, 0] + legs[:, 1]) * amp(legs[:, 1] + legs[:, 2])))
    a = ca * np.exp(sigma * rng.standard_normal(len(q)))
    n = len(q)
    tab = Table({"TARGET_ID": np.ones(n, int), "MJD": np.full(n, 60000.0),
                 "U1COORD": legs[:, 0, 0], "V1COORD": legs[:, 0, 1], "U2COORD": legs[:, 1, 0],
                 "V2COORD": legs[:, 1, 1], "U3COORD": legs[:, 2, 0], "V3COORD": legs[:, 2, 1],
                 "STA_INDEX": q + 1, "Q4AMP": a[:, None], "Q4AMPERR": (sigma * a)[:, None],
                 "FLAG": np.zeros((n, 1), bool)})
    tab.meta["INSNAME"] = "NIRISS"
    return tab


def _assemble(bl, pairs, leg1, leg2, tri, wave, band, v2, sv2, cp, cov, write_corr, header):
    n2, n3 = len(bl), len(tri)
    vis2 = Table({"TARGET_ID": np.ones(n2, int), "MJD": np.full(n2, 60000.0),
                  "UCOORD": bl[:, 0], "VCOORD": bl[:, 1], "STA_INDEX": pairs + 1,
                  "VIS2DATA": v2[:, None], "VIS2ERR": np.full((n2, 1), sv2),
                  "FLAG": np.zeros((n2, 1), bool)})
    t3 = Table({"TARGET_ID": np.ones(n3, int), "MJD": np.full(n3, 60000.0),
                "U1COORD": leg1[:, 0], "V1COORD": leg1[:, 1], "U2COORD": leg2[:, 0],
                "V2COORD": leg2[:, 1], "STA_INDEX": tri + 1, "T3PHI": cp[:, None],
                "T3PHIERR": np.sqrt(np.diag(cov))[:, None], "FLAG": np.zeros((n3, 1), bool)})
    for t in (vis2, t3):
        t.meta["INSNAME"] = "NIRISS"
    corr = []
    if write_corr:
        d = np.sqrt(np.diag(cov))
        c = cov / np.outer(d, d)
        i, j = np.triu_indices(n3, 1)
        ct = Table({"IINDX": i + 1, "JINDX": j + 1, "CORR": c[i, j]})
        ct.meta.update({"CORRNAME": "SYNTH", "NDATA": n3})
        corr = [ct]
        t3["CORRINDX_T3PHI"] = np.arange(n3) + 1
    wl = Table({"EFF_WAVE": [wave], "EFF_BAND": [band]})
    hdr = fits.Header(header or {})
    return SimpleNamespace(primary=hdr, target=Table({"TARGET_ID": [1], "TARGET": ["SYN"]}),
                           array=None, wavelength={"NIRISS": wl}, vis=[], vis2=[vis2],
                           t3=[t3], flux=[], corr=corr, q4=[], version=2)

"""Independent analytic truths for the simulator tests (no ami3.simulate code here).

The hexagon transform comes from the divergence theorem for a polygon:
int_P exp(-2 pi i q.r) dA = i / (2 pi |q|^2) sum_edges (q.n) L exp(-2 pi i q.m) sinc(q.d)
with n the outward normal, L the length, m the midpoint and d the vector of each edge.
"""

from __future__ import annotations

import numpy as np

MAS = np.pi / (180.0 * 3600.0 * 1000.0)
#: ami-facts pixel scale (mas/pixel), x and y.
SCALE = (65.3249, 65.7226)
#: ami-facts hole table (V2-V3, metres); the detector frame is its point reflection.
HOLES_V2V3 = np.array([[0.0, -2.64], [-2.28631, 0.0], [2.28631, -1.32], [-2.28631, 1.32],
                       [-1.14315, 1.98], [2.28631, 1.32], [1.14315, 1.98]])
HOLES_DET = -HOLES_V2V3


def hex_vertices(f2f: float, rot_deg: float = 0.0) -> np.ndarray:
    """Counter-clockwise vertices of a hexagon with flat top and bottom (rot 0)."""
    r = f2f / np.sqrt(3.0)
    a = np.deg2rad(np.arange(6) * 60.0 + rot_deg)
    return np.stack([r * np.cos(a), r * np.sin(a)], 1)


def polygon_ft(u: np.ndarray, v: np.ndarray, verts: np.ndarray) -> np.ndarray:
    """Fourier transform of a convex polygon's indicator at (u, v) != 0 (cycles/m)."""
    q2 = u * u + v * v
    acc = np.zeros(np.broadcast(u, v).shape, complex)
    for j in range(len(verts)):
        a, b = verts[j], verts[(j + 1) % len(verts)]
        d = b - a
        length = np.hypot(*d)
        nrm = np.array([d[1], -d[0]]) / length
        m = 0.5 * (a + b)
        acc += ((u * nrm[0] + v * nrm[1]) * length * np.exp(-2j * np.pi * (u * m[0] + v * m[1]))
                * np.sinc(u * d[0] + v * d[1]))
    return 1j / (2 * np.pi * q2) * acc


def nrm_intensity(tx, ty, wl, centres, f2f=0.82, rot=0.0):
    """Monochromatic intensity per steradian, normalised to unit total flux."""
    u, v = tx / wl, ty / wl
    h = polygon_ft(u, v, hex_vertices(f2f, rot))
    s = sum(np.exp(-2j * np.pi * (u * c[0] + v * c[1])) for c in centres)
    area = np.sqrt(3.0) / 2.0 * f2f**2
    return np.abs(h * s) ** 2 / (wl * wl * len(centres) * area)


def pixel_integrated(xs, ys, x0, y0, wls, ws, centres, *, f2f=0.82, scale=SCALE, nodes=4, rot=0.0):
    """Photon fraction in pixels (len(ys), len(xs)) centred at integer xs, ys (Gauss-Legendre)."""
    g, gw = np.polynomial.legendre.leggauss(nodes)
    sx, sy = scale[0] * MAS, scale[1] * MAS
    xx, yy = np.meshgrid(np.asarray(xs, float), np.asarray(ys, float))
    out = np.zeros(xx.shape)
    for wl, w in zip(wls, ws, strict=True):
        for a, wa in zip(g, gw, strict=True):
            for b, wb in zip(g, gw, strict=True):
                tx = (xx + a / 2 - x0) * sx + 1e-13  # never exactly q = 0
                ty = (yy + b / 2 - y0) * sy + 1.3e-13
                out += w * wa * wb / 4 * nrm_intensity(tx, ty, wl, centres, f2f, rot)
    return out * sx * sy


def gaussian_centroid(img: np.ndarray, start: tuple[float, float], sigma: float = 4.0,
                      iters: int = 50) -> tuple[float, float]:
    """Iterated Gaussian-weighted centroid (x, y): converges to a symmetry centre."""
    yy, xx = np.mgrid[0:img.shape[0], 0:img.shape[1]]
    img = np.nan_to_num(img)
    x, y = start
    for _ in range(iters):
        w = img * np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * sigma**2))
        x, y = (w * xx).sum() / w.sum(), (w * yy).sum() / w.sum()
    return float(x), float(y)


# -- checks of the truths themselves -------------------------------------------------------

def test_polygon_ft_tends_to_area_and_matches_brute_force():
    verts = hex_vertices(0.82, 10.0)
    area = np.sqrt(3.0) / 2.0 * 0.82**2
    assert abs(polygon_ft(np.array(1e-6), np.array(2e-6), verts).real / area - 1) < 1e-9
    # brute force on a fine grid of the indicator (half-plane tests)
    n = 1200
    c = (np.arange(n) + 0.5) / n * 1.0 - 0.5
    xx, yy = np.meshgrid(c, c)
    inside = np.ones(xx.shape, bool)
    for j in range(6):
        a, b = verts[j], verts[(j + 1) % 6]
        inside &= (b[0] - a[0]) * (yy - a[1]) - (b[1] - a[1]) * (xx - a[0]) >= 0
    u, v = 1.3, -0.7
    brute = (inside * np.exp(-2j * np.pi * (u * xx + v * yy))).sum() / n**2
    assert abs(polygon_ft(np.array(u), np.array(v), verts) - brute) < 2e-3 * area


def test_gaussian_centroid_finds_symmetry_centre():
    yy, xx = np.mgrid[0:60, 0:60]
    img = np.exp(-((xx - 31.37) ** 2 + (yy - 28.81) ** 2) / 8.0)
    x, y = gaussian_centroid(img, (30.0, 30.0))
    assert abs(x - 31.37) < 1e-6 and abs(y - 28.81) < 1e-6

"""Instrument model against the published mask facts and geometry identities."""

import numpy as np
import pytest

from ami3.instrument import (
    FILTERS,
    Mask,
    baseline_pairs,
    cd_matrix,
    closure_quads,
    closure_triangles,
    detector_to_sky,
    pa_from_cd,
    sky_to_detector,
)
from ami3.instrument.mask import (
    closure_amplitude_operator,
    closure_phase_operator,
    independent_quads,
    independent_triangles,
)
from ami3.instrument.orientation import radec_to_sep_pa, sep_pa_to_radec

# Rows quoted from Sivaramakrishnan et al. 2023 (ami-facts): holes (1-based), length m, deg.
PAPER_ROWS = [((1, 2), 3.492, -40.89), ((2, 4), 1.320, 0.00), ((3, 4), 5.280, -60.00)]


@pytest.mark.parametrize("holes,length,angle", PAPER_ROWS)
def test_paper_baseline_rows(holes, length, angle):
    m = Mask()
    b = baseline_pairs().index((holes[0] - 1, holes[1] - 1))
    assert m.baseline_lengths[b] == pytest.approx(length, abs=1e-3)
    assert m.baseline_angles_deg[b] == pytest.approx(angle, abs=0.01)


def test_baseline_lengths_follow_the_hexagonal_lattice():
    # Holes sit on a lattice of pitch a = 1.14315 m in x and 0.66 m in y (ami-facts), so
    # every baseline is (i a, j 0.66) with integers i, j; the paper's range is 1.320-5.280 m.
    m = Mask()
    ij = m.baselines / np.array([1.14315, 0.66])
    assert np.allclose(ij, np.round(ij), atol=1e-4)
    assert m.baseline_lengths.min() == pytest.approx(1.320, abs=1e-3)
    assert m.baseline_lengths.max() == pytest.approx(5.280, abs=1e-3)
    # non-redundant: no two baselines share a vector (or its opposite)
    v = np.round(np.concatenate([m.baselines, -m.baselines]), 4)
    assert len(np.unique(v, axis=0)) == 42


def test_counts_and_independent_subsets():
    assert len(baseline_pairs()) == 21
    assert len(closure_triangles()) == 35
    assert len(closure_quads()) == 35
    assert len(independent_triangles()) == 15 == np.linalg.matrix_rank(closure_phase_operator())
    assert len(independent_quads()) == 14 == np.linalg.matrix_rank(closure_amplitude_operator())


def test_closure_phase_cancels_hole_pistons():
    rng = np.random.default_rng(1)
    piston = rng.normal(size=7)
    phase = np.array([piston[n] - piston[m] for m, n in baseline_pairs()])
    assert np.allclose(closure_phase_operator() @ phase, 0.0)
    gain = rng.normal(size=7)  # log hole gains
    logamp = np.array([gain[m] + gain[n] for m, n in baseline_pairs()])
    assert np.allclose(closure_amplitude_operator() @ logamp, 0.0)


def test_filters_are_ordered_and_transmission_normalised():
    for f in FILTERS.values():
        wl, w = f.transmission(11)
        assert f.wl_min < f.pivot < f.wl_max
        assert np.isclose(w.sum(), 1.0) and wl.min() > f.wl_min and wl.max() < f.wl_max


def test_mirage_header_orientation():
    # ami-facts: ROLL_REF 158.478 + V3I_YANG 0.570 = 159.05 deg; the real CD matrix puts +y
    # at PA 159.06 and +x at 68.8 deg.
    cd = cd_matrix(158.4777 + 0.56987)
    assert pa_from_cd(cd, 0, 1) == pytest.approx(159.05, abs=0.02)
    assert pa_from_cd(cd, 1, 0) == pytest.approx(69.05, abs=0.02)


@pytest.mark.parametrize("roll", [0.0, 90.0, 171.8, 300.0])
def test_sky_round_trip_and_facts_formula(roll):
    pa_aper = roll + 0.5613
    for sep, pa in [(150.0, 30.0), (300.0, 200.0)]:
        dra, ddec = sep_pa_to_radec(sep, pa)
        dx, dy = sky_to_detector(dra, ddec, pa_aper)
        # facts: theta_det = atan2(-dx, dy) in scaled pixels; PA = theta_det + PA_APER
        theta = np.rad2deg(np.arctan2(-dx * 65.3249, dy * 65.7226))
        assert np.mod(theta + pa_aper - pa + 180, 360) - 180 == pytest.approx(0, abs=1e-9)
        back = radec_to_sep_pa(*detector_to_sky(dx, dy, pa_aper))
        assert back[0] == pytest.approx(sep) and back[1] == pytest.approx(pa)
        # the CD matrix says the same thing
        cd = cd_matrix(pa_aper)
        dra2, ddec2 = cd @ np.array([dx, dy]) * 3.6e6
        assert dra2 == pytest.approx(dra) and ddec2 == pytest.approx(ddec)

"""Force fields: Eq. 13 against Biot–Savart quadrature, divergence, temporal laws, wind law."""

import math

import numpy as np
import pytest

from featherfall.fields import ForceField, SpacetimeVortex, Wind


def biot_savart_segment(p1, p2, omega, x, n=20000):
    """Independent truth: midpoint quadrature of omega/(4 pi) * integral dl x (x - l) / |x - l|^3."""
    p1, p2 = np.asarray(p1, float), np.asarray(p2, float)
    s = (np.arange(n) + 0.5) / n
    l = p1 + s[:, None] * (p2 - p1)
    dl = (p2 - p1) / n
    r = x[None, :] - l
    return omega / (4 * math.pi) * np.sum(np.cross(dl, r) / np.linalg.norm(r, axis=1)[:, None] ** 3, axis=0)


def test_eq13_matches_biot_savart_of_a_straight_vortex_segment():
    rng = np.random.default_rng(3)
    v = SpacetimeVortex((0.5, 1.0, 0.2), (1.5, 2.0, 1.2), strength=2.7)
    pts = rng.uniform(-1, 3, size=(20, 3))
    got = v.evaluate(pts, 0.0)
    for p, g in zip(pts, got):
        ref = biot_savart_segment(v.p1, v.p2, v.strength, p)
        assert np.linalg.norm(g - ref) <= 1e-6 * max(np.linalg.norm(ref), 1e-3)


def test_eq13_formula_transcription():
    """The packed numba kernel agrees with a direct transcription of Eq. 13 (rc = 0)."""
    rng = np.random.default_rng(4)
    p1, p2, om = np.array([1.0, 0.0, 0.5]), np.array([0.2, 1.0, 2.0]), -1.3
    v = SpacetimeVortex(tuple(p1), tuple(p2), om)
    x = rng.uniform(-2, 2, (50, 3))
    r0, r1, r2 = p2 - p1, x - p1, x - p2
    c = np.cross(r1, r2)
    num = (r1 @ r0) / np.linalg.norm(r1, axis=1) - (r2 @ r0) / np.linalg.norm(r2, axis=1)
    ref = om * num[:, None] / (4 * np.pi * np.sum(c * c, axis=1)[:, None]) * c
    np.testing.assert_allclose(v.evaluate(x, 0.0), ref, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("core", [0.0, 0.3])
def test_vortex_is_divergence_free_away_from_axis(core):
    v = SpacetimeVortex((1.0, 1.0, 1.0), (2.0, 1.5, 2.5), strength=3.0, core_radius=core)
    rng = np.random.default_rng(5)
    pts = rng.uniform(0, 3, (200, 3))
    # distance to the axis line at least 0.2 m
    a = v.axis
    rel = pts - np.asarray(v.p1)
    d = np.linalg.norm(rel - (rel @ a)[:, None] * a, axis=1)
    pts = pts[d > 0.2]
    h = 1e-4
    div = np.zeros(len(pts))
    scale = np.zeros(len(pts))
    for k in range(3):
        e = np.zeros(3)
        e[k] = h
        fp, fm = v.evaluate(pts + e, 0.0), v.evaluate(pts - e, 0.0)
        div += (fp[:, k] - fm[:, k]) / (2 * h)
        scale = np.maximum(scale, np.abs(fp - fm).max(1) / (2 * h))
    assert np.all(np.abs(div) <= 1e-5 * np.maximum(scale, 1e-6)), np.max(np.abs(div) / scale)


def test_vortex_temporal_gaussian_fwhm():
    v = SpacetimeVortex((0, 0, 0), (0, 1, 0), 1.0, t0=2.0, duration=4.0)
    x = np.array([[0.5, 0.5, 0.0]])
    peak = v.evaluate(x, 2.0)
    np.testing.assert_allclose(v.evaluate(x, 0.0), 0.5 * peak, rtol=1e-12)
    np.testing.assert_allclose(v.evaluate(x, 4.0), 0.5 * peak, rtol=1e-12)
    assert np.linalg.norm(v.evaluate(x, 20.0)) < 1e-10 * np.linalg.norm(peak)


def test_coincident_poles_rejected():
    with pytest.raises(ValueError, match="coincide"):
        SpacetimeVortex((1, 2, 3), (1, 2, 3), 1.0)


def test_wind_law():
    w = Wind((3.0, 0.0, 4.0), strength=2.0, centre=(1.0, 1.0, 1.0), radius=0.5, t0=1.0, decay=2.0, ramp=0.25)
    assert w.direction == pytest.approx((0.6, 0.0, 0.8))
    c = np.array([[1.0, 1.0, 1.0]])
    assert np.all(w.evaluate(c, 0.99) == 0.0)  # before onset
    np.testing.assert_allclose(w.evaluate(c, 1.25), [[1.2 * math.exp(-0.125), 0, 1.6 * math.exp(-0.125)]],
                               rtol=1e-12)
    # half-way up the ramp
    np.testing.assert_allclose(np.linalg.norm(w.evaluate(c, 1.125)), 2.0 * 0.5 * math.exp(-0.0625), rtol=1e-12)
    # Gaussian decay in space: one radius away, factor exp(-1/2)
    far = np.array([[1.5, 1.0, 1.0]])
    np.testing.assert_allclose(w.evaluate(far, 1.25), w.evaluate(c, 1.25) * math.exp(-0.5), rtol=1e-12)
    # all vectors parallel
    pts = np.random.default_rng(0).uniform(0, 2, (30, 3))
    f = w.evaluate(pts, 2.0)
    np.testing.assert_allclose(np.cross(f, np.asarray(w.direction)), 0.0, atol=1e-15)


def test_force_field_superposes_and_round_trips():
    ff = ForceField([SpacetimeVortex((0, 0, 0), (0, 1, 0), 1.0, 0.5, 3.0, 0.1)],
                    [Wind((1, 0, 0), 0.5, (1, 1, 1), 1.0, 0.0, 3.0)])
    pts = np.random.default_rng(1).uniform(0, 2, (10, 3))
    total = ff.evaluate(pts, 0.7)
    np.testing.assert_allclose(total, ff.vortices[0].evaluate(pts, 0.7) + ff.winds[0].evaluate(pts, 0.7))
    back = ForceField.from_dict(ff.to_dict())
    np.testing.assert_array_equal(back.evaluate(pts, 0.7), total)

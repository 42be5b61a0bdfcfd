"""Tests for featherfall.database.compress (§3.2 canonical frame and SVD)."""

import numpy as np
import pytest
from scipy.spatial.distance import pdist

from featherfall.database.compress import SegmentBasis, canonicalize, uncanonicalize


def _random_walk(rng, L=40):
    return np.cumsum(rng.normal(scale=0.02, size=(L, 3)), axis=0) + rng.normal(size=3)


@pytest.mark.parametrize("seed", range(5))
def test_canonicalize_is_rigid_about_y(seed):
    rng = np.random.default_rng(seed)
    seg = _random_walk(rng)
    can, R, yaw = canonicalize(seg)
    np.testing.assert_allclose(can[0], 0.0, atol=1e-15)
    np.testing.assert_allclose(pdist(can), pdist(seg), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-14)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(R[1], [0, 1, 0], atol=1e-15)
    np.testing.assert_allclose(R[:, 1], [0, 1, 0], atol=1e-15)
    # heights relative to the start are unchanged
    np.testing.assert_allclose(can[:, 1], seg[:, 1] - seg[0, 1], atol=1e-14)
    # chord's horizontal part along +X
    chord = seg[-1] - seg[0]
    assert can[-1, 2] == pytest.approx(0.0, abs=1e-14)
    assert can[-1, 0] == pytest.approx(np.hypot(chord[0], chord[2]))
    assert yaw == pytest.approx(np.arctan2(chord[2], chord[0]))
    np.testing.assert_allclose(can, (seg - seg[0]) @ R.T)
    np.testing.assert_allclose(uncanonicalize(can, R, seg[0]), seg, atol=1e-14)


def test_canonicalize_vertical_chord_and_no_rotate():
    rng = np.random.default_rng(9)
    seg = _random_walk(rng)
    seg[-1, [0, 2]] = seg[0, [0, 2]]  # start and end on one vertical line
    can, R, yaw = canonicalize(seg)
    np.testing.assert_array_equal(R, np.eye(3))
    assert yaw == 0.0
    np.testing.assert_allclose(can, seg - seg[0])
    can2, R2, yaw2 = canonicalize(_random_walk(rng), rotate=False)
    np.testing.assert_array_equal(R2, np.eye(3))
    assert yaw2 == 0.0


def test_canonicalize_other_vertical_axis():
    rng = np.random.default_rng(10)
    seg = _random_walk(rng)
    can, R, _ = canonicalize(seg, vertical_axis=2)
    np.testing.assert_allclose(can[:, 2], seg[:, 2] - seg[0, 2], atol=1e-14)
    assert can[-1, 1] == pytest.approx(0.0, abs=1e-14) and can[-1, 0] > 0


def _low_rank(rng, n=150, L=30, r=4, noise=1e-6):
    """n segments from a known rank-r linear model plus tiny noise; returns
    data (n, L, 3), the true basis (r, 3L) and the mean (3L,)."""
    mean = rng.normal(size=3 * L)
    B = np.linalg.qr(rng.normal(size=(3 * L, r)))[0].T
    scales = np.geomspace(1.0, 0.1, r)
    coef = rng.normal(size=(n, r)) * scales
    D = mean + coef @ B + rng.normal(scale=noise, size=(n, 3 * L))
    return D.reshape(n, L, 3), B, mean


@pytest.mark.parametrize("r", [1, 3, 6])
def test_svd_recovers_known_rank_and_residual(r):
    rng = np.random.default_rng(r)
    X, B, _ = _low_rank(rng, r=r)
    n, L, _ = X.shape
    basis = SegmentBasis(energy=0.999).fit(X)
    assert basis.rank_ == r
    assert basis.basis_.shape == (r, 3 * L) and basis.coeffs_.shape == (n, r)
    np.testing.assert_allclose(basis.basis_ @ basis.basis_.T, np.eye(r), atol=1e-12)
    assert basis.energy_kept_ >= 0.999
    # direct residual: project the centred data onto the span of the kept rows
    D = X.reshape(n, -1)
    C = D - D.mean(axis=0)
    Q = np.linalg.qr(basis.basis_.T)[0]
    res = (C - C @ Q @ Q.T).reshape(n, L, 3)
    d = np.linalg.norm(res, axis=2)
    assert basis.reconstruction_error_m_["rms"] == pytest.approx(np.sqrt(np.mean(d**2)), rel=1e-6)
    assert basis.reconstruction_error_m_["max"] == pytest.approx(d.max(), rel=1e-6)
    # and it is no worse than projecting onto the true generating subspace
    Qt = np.linalg.qr(B.T)[0]
    d_true = np.linalg.norm((C - C @ Qt @ Qt.T).reshape(n, L, 3), axis=2)
    assert basis.reconstruction_error_m_["rms"] <= np.sqrt(np.mean(d_true**2)) * (1 + 1e-9)
    # noise level: per-point error ~ sqrt(3) * 1e-6 m
    assert basis.reconstruction_error_m_["rms"] < 3e-6
    np.testing.assert_allclose(basis.inverse_transform(basis.transform(X)), X, atol=2e-5)


def test_energy_kept_and_monotone_error():
    rng = np.random.default_rng(11)
    X = np.stack([canonicalize(_random_walk(rng, L=25))[0] for _ in range(120)])
    errors, ranks = [], []
    for e in [0.5, 0.8, 0.9, 0.95, 0.99, 0.999, 1.0]:
        b = SegmentBasis(energy=e).fit(X)
        assert b.energy_kept_ >= e - 1e-12
        errors.append(b.reconstruction_error_m_["rms"])
        ranks.append(b.rank_)
    assert all(a >= c for a, c in zip(errors, errors[1:]))
    assert all(a <= c for a, c in zip(ranks, ranks[1:]))
    assert errors[-1] < 1e-12
    capped = SegmentBasis(energy=0.999, max_rank=2).fit(X)
    assert capped.rank_ == 2 and capped.energy_kept_ < 0.999


def test_single_and_identical_segments_rank_zero():
    rng = np.random.default_rng(12)
    seg = canonicalize(_random_walk(rng))[0]
    for X in (seg[None], np.repeat(seg[None], 5, axis=0)):
        b = SegmentBasis().fit(X)
        assert b.rank_ == 0 and b.coeffs_.shape == (len(X), 0)
        assert b.energy_kept_ == 1.0
        assert b.reconstruction_error_m_["max"] < 1e-12
        np.testing.assert_allclose(b.inverse_transform(b.transform(X)), X, atol=1e-12)


def test_transform_new_data_and_round_trip():
    rng = np.random.default_rng(13)
    X, _, _ = _low_rank(rng, n=80, L=20, r=3)
    b = SegmentBasis().fit(X[:60])
    c = b.transform(X[60:])
    assert c.shape == (20, b.rank_)
    assert b.transform(X[60]).shape == (b.rank_,)
    assert b.inverse_transform(c[0]).shape == (20, 3)
    assert b.reconstruction_error(X[60:])["rms"] < 1e-5
    b2 = SegmentBasis.from_arrays({k: np.asarray(v) for k, v in b.to_arrays().items()})
    np.testing.assert_array_equal(b2.transform(X[60:]), c)
    assert b2.rank_ == b.rank_ and b2.reconstruction_error_m_ == b.reconstruction_error_m_

"""Eq. 1 connection costs: exact fits, PCA against Kabsch, rigid invariance, vertical-only fits."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from featherfall.database.connect import connection_cost, connection_table, fit_kabsch, fit_pca


def random_rigid(rng, vertical=False):
    if vertical:
        th = rng.uniform(-np.pi, np.pi)
        r = Rotation.from_rotvec([0, th, 0]).as_matrix()
    else:
        r = Rotation.random(random_state=rng.integers(1 << 31)).as_matrix()
    return r, rng.normal(size=3)


def window(rng, w=6):
    """A smooth curved window like a trajectory piece (distinct principal axes)."""
    t = np.linspace(0, 1, w)
    base = np.stack([0.5 * t, -0.3 * t ** 2 + 0.05 * np.sin(3 * t), 0.1 * t ** 3], 1)
    return base + 0.01 * rng.normal(size=base.shape)


@pytest.mark.parametrize("method", ["pca", "kabsch"])
def test_exact_copy_is_recovered(method):
    rng = np.random.default_rng(0)
    for _ in range(20):
        a = window(rng)
        r, t = random_rigid(rng)
        b = (a - t) @ r  # so that r @ b + t = a
        rr, tt, cost = connection_cost(a, b, method=method)
        assert cost < 1e-9
        np.testing.assert_allclose(b @ rr.T + tt, a, atol=1e-9)


def test_kabsch_is_optimal_against_perturbations():
    rng = np.random.default_rng(1)
    a, b = window(rng), window(rng)
    r, t, c = fit_kabsch(a, b)
    for _ in range(200):
        dr = Rotation.from_rotvec(0.05 * rng.normal(size=3)).as_matrix()
        rr, tt = dr @ r, t + 0.02 * rng.normal(size=3)
        res = a - (b @ rr.T + tt)
        assert np.sqrt(np.mean(np.sum(res ** 2, 1))) >= c - 1e-12


def test_pca_within_tolerance_of_kabsch_on_random_windows():
    """Stated tolerance: over 500 random pairs of curved windows (~0.5 m long, exact cost ~0.02 m),
    the PCA cost is never below the exact optimum, and in 95 % of pairs it exceeds it by at most
    2 mm and 10 % (measured: 0.7 mm and 3.5 %; median 0.14 mm)."""
    rng = np.random.default_rng(2)
    excess = []
    for _ in range(500):
        a = window(rng)
        r, t = random_rigid(rng)
        b = (window(rng) - t) @ r
        c_pca = fit_pca(a, b)[2]
        c_exact = fit_kabsch(a, b)[2]
        assert c_pca >= c_exact - 1e-12
        excess.append((c_pca - c_exact, c_pca / c_exact))
    excess = np.array(excess)
    assert np.quantile(excess[:, 0], 0.95) <= 0.002
    assert np.quantile(excess[:, 1], 0.95) <= 1.10


@pytest.mark.parametrize("method", ["pca", "kabsch"])
@pytest.mark.parametrize("vertical", [False, True])
def test_cost_invariant_under_common_rigid_transform(method, vertical):
    rng = np.random.default_rng(3)
    for _ in range(30):
        a, b = window(rng), window(rng)
        c0 = connection_cost(a, b, method=method, vertical_only=vertical)[2]
        r, t = random_rigid(rng, vertical=vertical)
        c1 = connection_cost(a @ r.T + t, b @ r.T + t, method=method, vertical_only=vertical)[2]
        assert c1 == pytest.approx(c0, rel=1e-9, abs=1e-12)
        # and moving only the second window rigidly (about Y when vertical) does not change it either
        c2 = connection_cost(a, b @ r.T + t, method=method, vertical_only=vertical)[2]
        assert c2 == pytest.approx(c0, rel=1e-7, abs=1e-10)


def test_vertical_only_matches_brute_force_yaw_search():
    rng = np.random.default_rng(4)
    for _ in range(10):
        a, b = window(rng), window(rng)
        r, t, c = fit_kabsch(a, b, vertical_only=True)
        assert np.allclose(r[1], [0, 1, 0]) and np.allclose(r[:, 1], [0, 1, 0])
        th = np.linspace(-np.pi, np.pi, 20001)
        rr = Rotation.from_rotvec(np.stack([0 * th, th, 0 * th], 1)).as_matrix()  # (m, 3, 3)
        pa, pb = a - a.mean(0), b - b.mean(0)
        res = pa[None] - np.einsum("mij,wj->mwi", rr, pb)
        best = np.sqrt(np.mean(np.sum(res ** 2, 2), 1)).min()
        assert c <= best + 1e-9 and c >= best - 1e-5
        assert fit_pca(a, b, vertical_only=True)[2] >= c - 1e-12


def test_table_marks_not_connectible():
    rng = np.random.default_rng(5)
    segs = [np.cumsum(0.05 * rng.normal(size=(20, 3)), 0) for _ in range(5)]
    cost, rot, trans = connection_table(segs, 5, threshold=0.02)
    assert cost.shape == (5, 5) and rot.shape == (5, 5, 3, 3)
    finite = np.isfinite(cost)
    assert np.all(cost[finite] <= 0.02)
    full, _, _ = connection_table(segs, 5)
    assert np.array_equal(np.isfinite(cost), full <= 0.02)
    for i in range(5):
        for j in range(5):
            np.testing.assert_allclose(segs[j][:5] @ rot[i, j].T + trans[i, j] - segs[i][-5:],
                                       0, atol=3 * full[i, j] * np.sqrt(5) + 1e-12)

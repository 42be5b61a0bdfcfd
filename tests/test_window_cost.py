"""The window-local cost the solver sweeps with (§5: a subset of the variables at a time):
its changes are exactly the changes of the full E, its gradient is the full gradient's rows,
and both agree with finite differences; the projected forward sweep; the wind lattice."""

import numpy as np
import pytest

from featherfall.planning import plan_scene, write_plan
from featherfall.scene import parse_scene
from featherfall.spacetime.constraints import ConstraintSet, PathInfluence
from featherfall.spacetime.problem import OptimisationProblem
from featherfall.spacetime.solver import Objective, OptimiseOptions, external_field
from featherfall.spacetime.windfit import WindGrid, fit_wind

from test_solver import SMALL


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    scene = parse_scene(SMALL)
    npz, _ = write_plan(plan_scene(scene), tmp_path_factory.mktemp("w"))
    prob = OptimisationProblem.from_plan(scene, npz, gas_spacing=1.0, particles_per_object=3)
    rng = np.random.default_rng(3)
    X = prob.X0 + 0.01 * rng.normal(size=prob.X0.shape)
    V = prob.V0 + 0.05 * rng.normal(size=prob.V0.shape)
    obj = Objective(prob, OptimiseOptions(), None, cache_frames=4)
    obj.refresh_neighbours(X)
    return prob, obj, X, V


@pytest.mark.parametrize("a,b", [(0, 5), (7, 12), (18, 23)])
def test_a_change_inside_a_window_changes_e_by_exactly_the_window_cost_change(small, a, b):
    prob, obj, X, V = small
    rng = np.random.default_rng(a)
    e_full, gX, gV, _ = obj(X, V)
    wc = obj.window(X, V, a, b)
    e0, gXw, gVw, _ = wc.evaluate(X[a:b + 1], V[a:b + 1])
    np.testing.assert_allclose(gXw, gX[a:b + 1], rtol=1e-10, atol=1e-12 * np.abs(gX).max())
    np.testing.assert_allclose(gVw, gV[a:b + 1], rtol=1e-10, atol=1e-12 * np.abs(gV).max())
    Xn, Vn = X.copy(), V.copy()
    Xn[a:b + 1] += 0.003 * rng.normal(size=Xn[a:b + 1].shape)
    Vn[a:b + 1] += 0.02 * rng.normal(size=Vn[a:b + 1].shape)
    e1 = wc.evaluate(Xn[a:b + 1], Vn[a:b + 1], grad=False)[0]
    e_full_new = obj(Xn, Vn)[0]
    assert e_full_new - e_full == pytest.approx(e1 - e0, rel=1e-9, abs=1e-9 * e_full)


def test_window_gradient_matches_finite_differences(small):
    prob, obj, X, V = small
    a, b = 8, 11
    wc = obj.window(X, V, a, b)
    Xw, Vw = X[a:b + 1].copy(), V[a:b + 1].copy()
    _, gX, gV, _ = wc.evaluate(Xw, Vw)
    rng = np.random.default_rng(1)
    obj_part = prob.members[0][0]
    for arr, g in ((Xw, gX), (Vw, gV)):
        for particle in (obj_part, 0, 5):
            idx = (int(rng.integers(0, len(arr))), particle, int(rng.integers(0, 3)))
            old = arr[idx]
            eps = 1e-6
            arr[idx] = old + eps
            fp = wc.evaluate(Xw, Vw, grad=False)[0]
            arr[idx] = old - eps
            fm = wc.evaluate(Xw, Vw, grad=False)[0]
            arr[idx] = old
            assert g[idx] == pytest.approx((fp - fm) / (2 * eps), rel=2e-5, abs=1e-6 * np.abs(g).max())


def test_the_forward_sweep_meets_the_constraints_and_zeroes_the_free_transitions(small):
    prob, obj, X, V = small
    hard = prob.constraints
    pinned = {(b.object, b.frame) for b in hard.balls if b.kind == "position"}
    cs = ConstraintSet(PathInfluence(prob.planned).balls(0, skip=pinned) + hard.balls, hard.members, hard.weights)
    X0, V0 = cs.project(X, V)
    a, b = 4, 15
    wc = obj.window(X0, V0, a, b)
    Xr, Vr = wc.rollout(X0[a:b + 1], V0[a:b + 1], cs)
    Xf, Vf = X0.copy(), V0.copy()
    Xf[a:b + 1], Vf[a:b + 1] = Xr, Vr
    for v in cs.violations(Xf, Vf):
        assert v["excess"] <= 1e-9, v
    gas = prob.kind == 0
    for j in range(a, b + 1):  # the gas carries no constraint: it follows SPH exactly
        xt, vt = obj.predictor(Xf[j - 1], Vf[j - 1], j)
        np.testing.assert_allclose(Xf[j][gas], xt[gas], atol=1e-12)
        np.testing.assert_allclose(Vf[j][gas], vt[gas], atol=1e-12)


def test_window_projection_is_the_full_projection_restricted(small):
    prob, obj, X, V = small
    cs = prob.constraints
    Xp, Vp = cs.project(X, V)
    a = 20
    Xw, Vw = cs.project(X[a:], V[a:], first=a)
    np.testing.assert_array_equal(Xw, Xp[a:])
    np.testing.assert_array_equal(Vw, Vp[a:])


def test_a_field_linear_in_space_and_time_is_recovered_exactly_by_the_wind_lattice():
    rng = np.random.default_rng(0)
    dt, F, n = 1 / 30, 21, 400
    domain = ((0.0, 0.0, 0.0), (4.0, 4.0, 4.0))
    X = rng.uniform(0, 4, size=(F, n, 3))
    A = rng.normal(size=(3, 3))

    def truth(x, t):
        return x @ A.T + np.array([1.0, -2.0, 0.5]) * (1 + t)

    forces = np.zeros_like(X)
    for j in range(1, F):
        forces[j] = truth(X[j - 1], (j - 1) * dt)
    w = fit_wind(X, forces, dt, domain, nodes=5, frames_per_node=5, smoothness=1e-2, rtol=1e-12)
    q = rng.uniform(0, 4, size=(50, 3))
    for t in (0.0, 0.31, 0.6):
        np.testing.assert_allclose(w.evaluate(q, t), truth(q, t), atol=1e-6)
    ext = external_field([], X, dt, w)
    np.testing.assert_allclose(ext[7], truth(X[6], 6 * dt), atol=1e-6)
    # one system (band built once) fits two force sets: each is recovered on its own
    from featherfall.spacetime.windfit import WindSystem

    system = WindSystem(X, dt, domain, nodes=5, frames_per_node=5, smoothness=1e-2)
    B = rng.normal(size=(3, 3))
    other = np.zeros_like(X)
    for j in range(1, F):
        other[j] = X[j - 1] @ B.T - 0.7 * (j - 1) * dt
    w2, w1 = system.fit(other, rtol=1e-12), system.fit(forces, rtol=1e-12)
    for t in (0.0, 0.31, 0.6):
        np.testing.assert_allclose(w1.evaluate(q, t), truth(q, t), atol=1e-6)
        np.testing.assert_allclose(w2.evaluate(q, t), q @ B.T - 0.7 * t, atol=1e-6)


def test_wind_lattice_interpolates_its_nodes():
    g = WindGrid(np.zeros(3), np.full(3, 2.0), np.array([0.0, 1.0]), np.random.default_rng(1).normal(size=(2, 3, 3, 3, 3)))
    np.testing.assert_allclose(g.evaluate(np.array([[1.0, 0.0, 2.0]]), 1.0)[0], g.values[1, 1, 0, 2])
    mid = g.evaluate(np.array([[0.5, 0.0, 0.0]]), 0.5)[0]
    np.testing.assert_allclose(mid, 0.25 * (g.values[0, 0, 0, 0] + g.values[0, 1, 0, 0]
                                            + g.values[1, 0, 0, 0] + g.values[1, 1, 0, 0]))


def test_wind_normal_matrix_matches_the_design_matrix_and_the_solve_matches_a_direct_one():
    """The banded accumulation of the wind fit's normal matrix (corner-pair codes, CSR built slot
    by slot) equals WᵀW of the explicit design matrix, on a lattice with 2, 3 and 4 nodes along its
    axes; the block conjugate gradients agree with a direct sparse solve."""
    import scipy.sparse as sp
    from scipy.sparse.linalg import spsolve

    from featherfall.spacetime import windfit

    rng = np.random.default_rng(11)
    for nodes, nt in ((2, 2), (3, 4), (4, 3)):
        grid = WindGrid(np.zeros(3), np.full(3, 2.0), np.linspace(0.0, 1.0, nt), np.zeros((nt, nodes, nodes, nodes, 3)))
        shape = grid.shape
        ncoef = int(np.prod(shape))
        band = np.zeros((81, ncoef))
        rhs = np.zeros((ncoef, 3))
        rows, cols, vals, f_all = [], [], [], []
        for k, t in enumerate(rng.uniform(0.0, 1.0, size=6)):
            pts = rng.uniform(-0.2, 2.2, size=(40, 3))  # some outside the lattice (clamped)
            idx, w = grid.weights(pts, t)
            f = rng.normal(size=(40, 3))
            windfit._accumulate_slots(idx, w, windfit._corner_codes(), band)
            windfit._accumulate_rhs(idx, w, f, rhs)
            rows.append(np.repeat(np.arange(40) + 40 * k, 16))
            cols.append(idx.ravel())
            vals.append(w.ravel())
            f_all.append(f)
        W = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(240, ncoef))
        f_all = np.concatenate(f_all)
        kept = band.copy()
        np.testing.assert_allclose(windfit._band_matrix(band, shape).toarray(), (W.T @ W).toarray(), atol=1e-12)
        np.testing.assert_array_equal(band, kept)  # the band is read, not consumed
        np.testing.assert_allclose(rhs, W.T @ f_all, atol=1e-12)
        pen = 1e-2 * sp.identity(ncoef, format="csr")
        x = windfit._block_cg([windfit._band_matrix(band, shape), pen], rhs, rtol=1e-12, maxiter=5000)
        direct = np.stack([spsolve((W.T @ W + pen).tocsc(), rhs[:, c]) for c in range(3)], axis=1)
        assert np.abs(x - direct).max() <= 1e-8 * np.abs(direct).max(), (nodes, nt, np.abs(x - direct).max())


def test_the_matrix_free_normal_operator_equals_the_assembled_matrices():
    """``_NormalOperator`` (band product plus second-difference penalty, in parallel) against the
    band's CSR matrix plus λ DᵀD + ελ I assembled by SciPy, on lattices with axes of 2 to 5 nodes;
    its diagonal too."""
    import scipy.sparse as sp

    from featherfall.spacetime import windfit

    rng = np.random.default_rng(12)
    for nt, nodes in ((2, 2), (4, 3), (5, 4), (3, 5)):
        grid = WindGrid(np.zeros(3), np.full(3, 2.0), np.linspace(0.0, 1.0, nt), np.zeros((nt, nodes, nodes, nodes, 3)))
        shape = grid.shape
        ncoef = int(np.prod(shape))
        band = np.zeros((81, ncoef))
        for t in rng.uniform(0.0, 1.0, size=5):
            idx, w = grid.weights(rng.uniform(-0.2, 2.2, size=(50, 3)), t)
            windfit._accumulate_slots(idx, w, windfit._corner_codes(), band)
        lam = 0.37
        D = windfit._second_differences(shape)
        M = windfit._band_matrix(band, shape) + lam * (D.T @ D) + 1e-6 * lam * sp.identity(ncoef)
        op = windfit._NormalOperator(band, shape, lam)
        x = rng.normal(size=(ncoef, 3))
        np.testing.assert_allclose(op @ x, M @ x, rtol=0, atol=1e-12 * np.abs(M @ x).max())
        np.testing.assert_allclose(op @ x[:, :1], M @ x[:, :1], rtol=0, atol=1e-12 * np.abs(M @ x).max())
        np.testing.assert_allclose(op.diagonal(), M.diagonal(), rtol=1e-14, atol=1e-14)


def test_lattice_weights_equal_the_numpy_reference():
    """The Numba hat weights against the NumPy formulas, bit for bit, points inside and outside
    the lattice, times inside and beyond the time nodes, a single time node too."""
    rng = np.random.default_rng(13)
    for nt in (1, 2, 7):
        g = WindGrid(np.array([0.0, -1.0, 0.5]), np.array([2.0, 3.0, 1.5]), np.linspace(0.0, 1.0, nt),
                     np.zeros((nt, 4, 5, 3, 3)))
        pts = rng.uniform(-1.0, 4.0, size=(200, 3))
        for t in (-0.3, 0.0, 0.37, 1.0, 2.5):
            idx, w = g.weights(pts, t)
            ridx, rw = g._weights_reference(pts, t)
            np.testing.assert_array_equal(idx, ridx)
            np.testing.assert_array_equal(w, rw)
            np.testing.assert_allclose(w.sum(axis=1), 1.0, rtol=1e-12)

"""Cost terms of Eq. 2–4: exact gradients against central finite differences, zero cost on
motions that already obey the predictor, weights and the smoothness operators."""

import numpy as np
import pytest

from featherfall.spacetime import (SmoothnessTerm, WeightedCost, dynamics_terms, spatial_mean_operator,
                                   temporal_mean_operator)

DT = 1 / 30
G = np.array([0.0, -9.81, 0.0])


class NonlinearPredictor:
    """A test double with a known Jacobian: x~ = x + dt v + dt^2/2 a(x), v~ = v + dt a(x),
    a(x) = -k x + c sin(x) + g (elementwise), so both Jacobian blocks are non-trivial."""

    k, c = 2.0, 0.7

    def acc(self, x):
        return -self.k * x + self.c * np.sin(x) + G

    def dacc(self, x):
        return -self.k + self.c * np.cos(x)

    def __call__(self, x, v, frame):
        a = self.acc(x)
        return x + DT * v + 0.5 * DT ** 2 * a, v + DT * a

    def vjp(self, x, v, frame, gx, gv):
        d = self.dacc(x)
        return gx * (1 + 0.5 * DT ** 2 * d) + gv * DT * d, gx * DT + gv


def random_state(rng, frames=6, n=4):
    return rng.normal(size=(frames, n, 3)), rng.normal(size=(frames, n, 3))


def fd_check(f, X, V, gx, gv, rng, eps=1e-6, samples=25):
    for arr, g in ((X, gx), (V, gv)):
        for _ in range(samples):
            idx = tuple(rng.integers(0, s) for s in arr.shape)
            old = arr[idx]
            arr[idx] = old + eps
            fp = f(X, V)
            arr[idx] = old - eps
            fm = f(X, V)
            arr[idx] = old
            num = (fp - fm) / (2 * eps)
            assert g[idx] == pytest.approx(num, rel=1e-6, abs=1e-7), idx


def test_dynamics_terms_gradient_matches_finite_differences():
    rng = np.random.default_rng(0)
    X, V = random_state(rng)
    P = NonlinearPredictor()
    ex, ev = dynamics_terms(X, V, P)
    fd_check(lambda X, V: dynamics_terms(X, V, P)[0].value, X, V, ex.grad_x, ex.grad_v, rng)
    fd_check(lambda X, V: dynamics_terms(X, V, P)[1].value, X, V, ev.grad_x, ev.grad_v, rng)


def test_motion_that_obeys_the_predictor_costs_nothing():
    rng = np.random.default_rng(1)
    P = NonlinearPredictor()
    X, V = np.zeros((8, 3, 3)), np.zeros((8, 3, 3))
    X[0], V[0] = rng.normal(size=(3, 3)), rng.normal(size=(3, 3))
    for j in range(1, 8):
        X[j], V[j] = P(X[j - 1], V[j - 1], j)
    ex, ev = dynamics_terms(X, V, P)
    assert ex.value < 1e-28 and ev.value < 1e-28
    assert np.abs(ex.grad_x).max() < 1e-12 and np.abs(ev.grad_v).max() < 1e-12


def test_smoothness_gradient_matches_finite_differences():
    rng = np.random.default_rng(2)
    X, V = random_state(rng, frames=7, n=5)
    ops = []
    for j in range(7):
        nbrs = [rng.choice(5, size=rng.integers(0, 4), replace=False) for _ in range(5)]
        ops.append(spatial_mean_operator(nbrs, 5))
    term = SmoothnessTerm(ops, w=2, c31=0.3, c32=0.7)
    t = term(V)
    fd_check(lambda X, V: term(V).value, X, V, t.grad_x, t.grad_v, rng)
    # and against a direct, loop-by-loop evaluation of Eq. 4
    ref = 0.0
    for j in range(7):
        dense = ops[j].toarray()
        for i in range(5):
            nb = np.flatnonzero(dense[i])
            if len(nb):
                ref += 0.3 * np.sum((V[j, i] - V[j, nb].mean(0)) ** 2)
            wj = min(2, j, 6 - j)
            ks = [k for k in range(j - wj, j + wj + 1) if k != j]
            if ks:
                ref += 0.7 * np.sum((V[j, i] - V[ks, i].mean(0)) ** 2)
    assert t.value == pytest.approx(ref, rel=1e-12)


def test_smoothness_is_zero_for_a_constant_acceleration():
    t = np.arange(9)[:, None, None]
    V = np.array([0.1, -0.4, 0.2]) + t * np.array([0.0, -0.327, 0.05])  # v linear in time
    V = np.repeat(V, 3, axis=1)
    ops = [spatial_mean_operator([[1, 2], [0, 2], [0, 1]], 3)] * 9
    term = SmoothnessTerm(ops, w=3)(V)
    assert term.value < 1e-26 and np.abs(term.grad_v).max() < 1e-12


def test_smoothness_is_zero_for_a_uniform_velocity_field():
    V = np.tile(np.array([0.3, -0.5, 0.1]), (6, 4, 1))
    ops = [spatial_mean_operator([[1, 2], [0], [0, 1, 3], [2]], 4)] * 6
    t = SmoothnessTerm(ops, w=2)(V)
    assert t.value < 1e-28 and np.abs(t.grad_v).max() < 1e-13


def test_operators():
    T = temporal_mean_operator(5, 2).toarray()
    np.testing.assert_allclose(T.sum(1), [0, 1, 1, 1, 0])  # the end frames have no temporal term
    assert np.all(np.diag(T) == 0)
    np.testing.assert_allclose(T[1], [0.5, 0, 0.5, 0, 0])  # the window shrinks symmetrically
    np.testing.assert_allclose(T[2], [0.25, 0.25, 0, 0.25, 0.25])
    A = spatial_mean_operator([[1, 2, 0], []], 3).toarray()
    np.testing.assert_allclose(A[0], [0, 0.5, 0.5])  # the particle itself is never its own neighbour
    np.testing.assert_allclose(A[1], 0)


def test_weighted_cost_reports_each_term_and_combines_gradients():
    rng = np.random.default_rng(3)
    X, V = random_state(rng)
    P = NonlinearPredictor()
    ops = [spatial_mean_operator([[1], [0, 2], [1, 3], [2]], 4)] * X.shape[0]
    sm = SmoothnessTerm(ops, w=1)
    cost = WeightedCost({"E_x": 2.0, "E_v": 0.5, "E_c": 0.1}, lambda X, V: [*dynamics_terms(X, V, P), sm(V)])
    e, gx, gv, parts = cost.evaluate(X, V)
    assert set(parts) == {"E_x", "E_v", "E_c"}
    assert e == pytest.approx(2.0 * parts["E_x"] + 0.5 * parts["E_v"] + 0.1 * parts["E_c"])
    fd_check(lambda X, V: cost.evaluate(X, V)[0], X, V, gx, gv, rng)


def test_bad_weights():
    with pytest.raises(ValueError, match="sum to 1"):
        SmoothnessTerm([], w=1, c31=0.6, c32=0.6)
    with pytest.raises(ValueError, match="window"):
        SmoothnessTerm([], w=0)


def test_operator_from_pairs_equals_the_one_from_neighbour_lists():
    # the direct CSR build against the list-based operator, on a random cloud with isolated points
    from scipy.spatial import cKDTree

    from featherfall.spacetime.solver import NeighbourOperators
    from featherfall.spacetime.terms import spatial_mean_from_index_pairs

    rng = np.random.default_rng(4)
    x = rng.uniform(0, 3, size=(400, 3))
    r = 0.35
    tree = cKDTree(x)
    lists = [np.array(nb) for nb in tree.query_ball_point(x, r)]
    ref = spatial_mean_operator(lists, len(x))
    pairs = tree.query_pairs(r, output_type="ndarray")
    A = spatial_mean_from_index_pairs(pairs[:, 0], pairs[:, 1], len(x))
    assert abs(A - ref).max() < 1e-15
    assert np.any(A.getnnz(axis=1) == 0)  # some points have no neighbour: empty rows
    ops = NeighbourOperators(x[None], r)
    assert abs(ops[0] - ref).max() < 1e-15
    assert spatial_mean_from_index_pairs(np.zeros(0, int), np.zeros(0, int), 5).nnz == 0

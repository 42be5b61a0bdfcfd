"""Central finite differences against the hand-derived reverse mode of the SPH predictor
(one substep, one frame, and the E_x + E_v gradient through dynamics_terms)."""

import dataclasses

import numpy as np
import pytest

from featherfall.spacetime.predictor import SPHPredictor
from featherfall.spacetime.terms import dynamics_terms
from featherfall.sph import (Particles, SPHParams, frame_step, make_gas_block, make_object_cluster,
                             neighbour_pairs, step)
from featherfall.sph.adjoint import frame_step_vjp, frame_trajectory, step_pairs, step_vjp

S = 0.25
EPS = 1e-6
TOL = 1e-6


def _tiny(seed, vel=0.5):
    """36 jittered gas particles around one 3-particle object cluster, random velocities."""
    rng = np.random.default_rng(seed)
    g = make_gas_block((0, 0, 0), (4 * S, 3 * S, 3 * S), S)
    o = make_object_cluster((2 * S, 1.5 * S, 1.5 * S), 0.1, 0.01, 3, 0)
    P = Particles.concat(g, o)
    x = P.x + rng.normal(0, 0.12 * S, P.x.shape)
    v = rng.normal(0, vel, P.x.shape)
    v[P.kind > 0] = v[P.kind > 0].mean(axis=0)  # a rigid cluster moves as one
    ext = rng.normal(0, 1.0, P.x.shape)
    return x, v, P.m, P.kind, ext, rng


def _rel(a, b):
    return abs(a - b) / max(abs(a), abs(b), 1e-300)


def _check_blocks(fwd, vjp, x, v, rng, n_dirs=2):
    """For each cotangent block (x1 only, v1 only, both) and each input (x, v), compare
    <g_out, J d> by central differences with <VJP(g_out), d>. The identity part of
    dx1/dx is removed from both sides so the force terms are what is compared."""
    n = x.shape[0]
    gx_r, gv_r = rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
    zero = np.zeros((n, 3))
    for gxo, gvo in ((gx_r, zero), (zero, gv_r), (gx_r, gv_r)):
        gxi, gvi = vjp(x, v, gxo, gvo)
        for wrt in ("x", "v"):
            for _ in range(n_dirs):
                d = rng.normal(size=(n, 3))
                if wrt == "x":
                    a, b = fwd(x + EPS * d, v), fwd(x - EPS * d, v)
                    an = np.sum((gxi - gxo) * d)
                    ident = np.sum(gxo * d)
                else:
                    a, b = fwd(x, v + EPS * d), fwd(x, v - EPS * d)
                    an = np.sum(gvi * d)
                    ident = 0.0
                fd = (np.sum(gxo * (a[0] - b[0])) + np.sum(gvo * (a[1] - b[1]))) / (2 * EPS) - ident
                assert abs(an) > 1e-8, "degenerate check"
                assert _rel(fd, an) < TOL, (wrt, fd, an)


def test_fixed_pair_forward_equals_step():
    x, v, m, kind, ext, _ = _tiny(0)
    p = SPHParams.for_spacing(S)
    dt = p.dt_frame / p.substeps
    pairs = neighbour_pairs(x, p.support)
    a = step(x, v, m, kind, p, dt, external=ext)
    b = step_pairs(x, v, m, kind, p, dt, pairs, ext)
    # all pairs i < j is a superset: beyond the support they contribute nothing
    iu, ju = np.triu_indices(x.shape[0], 1)
    c = step_pairs(x, v, m, kind, p, dt, (iu, ju), ext)
    for r in (b, c):
        np.testing.assert_allclose(r[0], a[0], rtol=0, atol=1e-14)
        np.testing.assert_allclose(r[1], a[1], rtol=0, atol=1e-12)


@pytest.mark.parametrize("seed,beta", [(0, 0.0), (1, 1.0)])
def test_step_vjp_matches_finite_differences(seed, beta):
    x, v, m, kind, ext, rng = _tiny(seed)
    p = SPHParams.for_spacing(S, beta=beta)
    dt = p.dt_frame / p.substeps
    pairs = neighbour_pairs(x, p.support)
    # the viscosity switch is active on many pairs (the check covers that branch)
    i, j = pairs
    assert np.sum(np.einsum("ij,ij->i", v[i] - v[j], x[i] - x[j]) < 0) > 50

    def fwd(xx, vv):
        return step_pairs(xx, vv, m, kind, p, dt, pairs, ext)

    def vjp(xx, vv, gx, gv):
        return step_vjp(xx, vv, m, kind, p, dt, gx, gv, pairs=pairs, external=ext)

    _check_blocks(fwd, vjp, x, v, rng)


def test_step_vjp_pure_gas_without_external():
    x, v, m, kind, _, rng = _tiny(2)
    kind = np.zeros_like(kind)
    # give the former cluster particles distinct velocities: equal velocities put their
    # pairs exactly on the viscosity switch v_ij . x_ij = 0, where the map has a kink
    v[-3:] = rng.normal(0, 0.5, (3, 3))
    p = SPHParams.for_spacing(S)
    dt = p.dt_frame / p.substeps
    pairs = neighbour_pairs(x, p.support)
    _check_blocks(lambda xx, vv: step_pairs(xx, vv, m, kind, p, dt, pairs),
                  lambda xx, vv, gx, gv: step_vjp(xx, vv, m, kind, p, dt, gx, gv, pairs=pairs), x, v, rng)


def test_frame_step_vjp_matches_finite_differences():
    x, v, m, kind, ext, rng = _tiny(3)
    p = dataclasses.replace(SPHParams.for_spacing(S), substeps=3, dt_frame=3 * SPHParams.for_spacing(S).dt_limit())
    assert p.substeps == 3
    _, _, states = frame_trajectory(x, v, m, kind, p, ext)

    def fwd(xx, vv):  # the substeps' pair lists of the unperturbed pass, held fixed
        dt = p.dt_frame / p.substeps
        for _, _, pk in states:
            xx, vv = step_pairs(xx, vv, m, kind, p, dt, pk, ext)
        return xx, vv

    np.testing.assert_allclose(fwd(x, v)[0], frame_step(x, v, m, kind, p, external=ext)[0], atol=1e-14)
    _check_blocks(fwd, lambda xx, vv, gx, gv: frame_step_vjp(xx, vv, m, kind, p, gx, gv, external=ext), x, v, rng)
    # the real frame_step (pairs rebuilt inside) gives the same derivative: the kernel is C2
    # at the support radius, so pair-list changes are smooth
    _check_blocks(lambda xx, vv: frame_step(xx, vv, m, kind, p, external=ext),
                  lambda xx, vv, gx, gv: frame_step_vjp(xx, vv, m, kind, p, gx, gv, external=ext), x, v, rng,
                  n_dirs=1)


def test_dynamics_terms_gradient_through_sph_predictor():
    x, v, m, kind, ext, rng = _tiny(4, vel=0.3)
    p = dataclasses.replace(SPHParams.for_spacing(S), substeps=2, dt_frame=2 * SPHParams.for_spacing(S).dt_limit())
    exts = {1: ext, 2: 0.5 * ext}
    pred = SPHPredictor(m, kind, p, external=lambda j: exts[j])
    F, n = 3, x.shape[0]
    X = np.empty((F, n, 3))
    V = np.empty((F, n, 3))
    X[0], V[0] = x, v
    for j in range(1, F):  # a trajectory near the SPH one, so the residuals are small but not zero
        X[j], V[j] = frame_step(X[j - 1], V[j - 1], m, kind, p, external=exts[j])
        X[j] += rng.normal(0, 1e-3, (n, 3))
        V[j] += rng.normal(0, 1e-2, (n, 3))
    obj = kind > 0
    X[:, obj] = X[:, obj].mean(axis=1, keepdims=True) + (x[obj] - x[obj].mean(axis=0))
    V[:, obj] = V[:, obj].mean(axis=1, keepdims=True)

    def energy(XX, VV):
        tx, tv = dynamics_terms(XX, VV, SPHPredictor(m, kind, p, external=lambda j: exts[j]))
        return tx.value + tv.value

    tx, tv = dynamics_terms(X, V, pred)
    gX, gV = tx.grad_x + tv.grad_x, tx.grad_v + tv.grad_v
    e = 1e-6
    for which, sel in (("gas", ~obj), ("object", obj), ("object-rigid", obj)):
        for var in ("X", "V"):
            d = np.zeros((F, n, 3))
            d[:, sel] = rng.normal(size=(F, int(sel.sum()), 3))
            if which == "object-rigid":
                d[:, sel] = d[:, sel].mean(axis=1, keepdims=True)  # move each cluster rigidly
            if var == "X":
                fd = (energy(X + e * d, V) - energy(X - e * d, V)) / (2 * e)
                an = np.sum(gX * d)
            else:
                fd = (energy(X, V + e * d) - energy(X, V - e * d)) / (2 * e)
                an = np.sum(gV * d)
            assert abs(an) > 1e-6
            assert _rel(fd, an) < 1e-6, (which, var, fd, an)


def test_walls_not_supported():
    x, v, m, kind, _, _ = _tiny(5)
    p = SPHParams.for_spacing(S, box=((-1, -1, -1), (2, 2, 2)))
    with pytest.raises(NotImplementedError, match="box"):
        step_vjp(x, v, m, kind, p, 1e-3, x, v)
    with pytest.raises(NotImplementedError, match="box"):
        SPHPredictor(m, kind, p)
    with pytest.raises(ValueError, match="gx_out"):
        step_vjp(x, v, m, kind, SPHParams.for_spacing(S), 1e-3, x[:-1], v)

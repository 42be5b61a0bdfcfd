"""Central finite differences against the hand-derived reverse mode of the SPH predictor
(one substep, one frame, and the E_x + E_v gradient through dynamics_terms)."""

import dataclasses

import numpy as np
import pytest

from featherfall.spacetime.predictor import SPHPredictor
from featherfall.spacetime.terms import dynamics_terms
from featherfall.sph import (Particles, SPHParams, frame_step, make_gas_block, make_object_cluster,
                             neighbour_pairs, step)
from featherfall.sph.step import mirror_ghosts
from featherfall.sph.adjoint import frame_step_vjp, frame_trajectory, step_pairs, step_vjp, wall_ghosts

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
        for _, _, pk, gk in states:
            xx, vv = step_pairs(xx, vv, m, kind, p, dt, pk, ext, ghosts=gk)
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


def test_cotangent_shape_checked():
    x, v, m, kind, _, _ = _tiny(5)
    with pytest.raises(ValueError, match="gx_out"):
        step_vjp(x, v, m, kind, SPHParams.for_spacing(S), 1e-3, x[:-1], v)
    with pytest.raises(ValueError, match="ghosts"):
        step_vjp(x, v, m, kind, SPHParams.for_spacing(S), 1e-3, x, v, ghosts=(np.zeros(0, int),) * 3)


# ---- walls (p.box): mirror ghosts held fixed like the pair list, wall fix-ups on their branch

BOX = ((0.0, 0.0, 0.0), (4 * S, 4 * S, 4 * S))


def _boxed(seed, vel=0.3, cross=False):
    """A 4x4x4 gas lattice half a spacing from the walls of BOX (every particle is within
    the support of several walls, and of both walls of an axis), jittered, plus one
    3-particle object cluster; small random velocities. ``cross``: one gas particle and
    the cluster are put just inside the floor moving out of it fast enough to cross it in
    one substep (reflection and cluster shift-back branches)."""
    rng = np.random.default_rng(seed)
    g = make_gas_block(*BOX, S)
    o = make_object_cluster((2 * S, 2 * S, 2 * S), 0.1, 0.01, 3, 0)
    P = Particles.concat(g, o)
    x = P.x + rng.normal(0, 0.1 * S, P.x.shape)
    v = rng.normal(0, vel, P.x.shape)
    obj = P.kind > 0
    if cross:
        x[5] = (0.4 * S, 1e-3, 2.1 * S)      # gas particle 1 mm above the floor
        v[5] = (0.1, -2.0, 0.05)
        x[obj, 1] += 1e-3 + 0.3 * S - x[obj, 1].min()  # lowest object particle 1 mm up
        x[obj, 1] -= 0.3 * S
        v[obj] = (0.2, -2.0, -0.1)
    v[obj] = v[obj].mean(axis=0)
    ext = rng.normal(0, 1.0, P.x.shape)
    return x, v, P.m, P.kind, ext, rng


def _box_params(**kw):
    return SPHParams.for_spacing(S, box=BOX, **kw)


def test_box_state_is_inside_and_near_walls():
    x, v, m, kind, _, _ = _boxed(0, cross=True)
    p = _box_params()
    assert np.all((x > 0) & (x < 4 * S))
    src, flip, b = wall_ghosts(x, p)
    xg, src2, _ = mirror_ghosts(x, p.box, p.support)
    np.testing.assert_array_equal(src, src2)
    np.testing.assert_array_equal(x[src] * flip + b, xg)   # bitwise the forward's ghosts
    assert np.all(np.isin(np.arange(x.shape[0]), src))     # every particle has ghosts
    dt = p.dt_frame / p.substeps
    x1, _ = step(x, v, m, kind, p, dt)
    # the crossing particle and the cluster were sent back in by the wall fix-up
    assert x[5, 1] + dt * v[5, 1] < 0 and x1[5, 1] > 0
    assert np.isclose(x1[kind > 0, 1].min(), 0.0, atol=1e-15)


@pytest.mark.parametrize("cross", [False, True])
def test_fixed_lists_forward_equals_step_in_box(cross):
    x, v, m, kind, ext, _ = _boxed(1, cross=cross)
    p = _box_params()
    dt = p.dt_frame / p.substeps
    a = step(x, v, m, kind, p, dt, external=ext)
    b = step_pairs(x, v, m, kind, p, dt, external=ext)
    gh = wall_ghosts(x, p)
    X = np.concatenate([x, x[gh[0]] * gh[1] + gh[2]])
    c = step_pairs(x, v, m, kind, p, dt, neighbour_pairs(X, p.support, n_query=x.shape[0]), ext, ghosts=gh)
    for r in (b, c):
        np.testing.assert_array_equal(r[0], a[0])
        np.testing.assert_array_equal(r[1], a[1])


@pytest.mark.parametrize("seed,beta,cross", [(0, 0.0, False), (1, 1.0, False), (2, 0.0, True)])
def test_step_vjp_in_box_matches_finite_differences(seed, beta, cross):
    x, v, m, kind, ext, rng = _boxed(seed, cross=cross)
    p = _box_params(beta=beta)
    dt = p.dt_frame / p.substeps
    gh = wall_ghosts(x, p)
    n = x.shape[0]
    X = np.concatenate([x, x[gh[0]] * gh[1] + gh[2]])
    pairs = neighbour_pairs(X, p.support, n_query=n)
    assert np.sum(pairs[1] >= n) > 500   # many real-ghost pairs

    def fwd(xx, vv):
        return step_pairs(xx, vv, m, kind, p, dt, pairs, ext, ghosts=gh)

    def vjp(xx, vv, gx, gv):
        return step_vjp(xx, vv, m, kind, p, dt, gx, gv, pairs=pairs, external=ext, ghosts=gh)

    _check_blocks(fwd, vjp, x, v, rng)
    # the default lists (rebuilt from the perturbed state) give the same derivative
    _check_blocks(lambda xx, vv: step(xx, vv, m, kind, p, dt, external=ext),
                  lambda xx, vv, gx, gv: step_vjp(xx, vv, m, kind, p, dt, gx, gv, external=ext), x, v, rng,
                  n_dirs=1)


@pytest.mark.parametrize("cross", [False, True])
def test_frame_step_vjp_in_box_matches_finite_differences(cross):
    x, v, m, kind, ext, rng = _boxed(3, cross=cross)
    p0 = _box_params()
    p = dataclasses.replace(p0, substeps=3, dt_frame=3 * p0.dt_limit())
    _, _, states = frame_trajectory(x, v, m, kind, p, ext)

    def fwd(xx, vv):  # the substeps' pair and ghost lists of the unperturbed pass, held fixed
        dt = p.dt_frame / p.substeps
        for _, _, pk, gk in states:
            xx, vv = step_pairs(xx, vv, m, kind, p, dt, pk, ext, ghosts=gk)
        return xx, vv

    ref = frame_step(x, v, m, kind, p, external=ext)
    np.testing.assert_array_equal(fwd(x, v)[0], ref[0])
    np.testing.assert_array_equal(fwd(x, v)[1], ref[1])
    vjp = lambda xx, vv, gx, gv: frame_step_vjp(xx, vv, m, kind, p, gx, gv, external=ext)  # noqa: E731
    _check_blocks(fwd, vjp, x, v, rng)
    # lists rebuilt inside: ghost-set changes happen at 2 h from a wall, where nothing is felt
    _check_blocks(lambda xx, vv: frame_step(xx, vv, m, kind, p, external=ext), vjp, x, v, rng, n_dirs=1)


def _box_predictor(m, kind, p, external):
    try:
        return SPHPredictor(m, kind, p, external=external)
    except NotImplementedError:
        # featherfall.spacetime.predictor still refuses walls in its constructor; the
        # adjoint it calls supports them, so test the same object with the box set after
        pred = SPHPredictor(m, kind, dataclasses.replace(p, box=None), external=external)
        pred.p = p
        return pred


def test_dynamics_terms_gradient_through_sph_predictor_in_box():
    x, v, m, kind, ext, rng = _boxed(4, vel=0.3)
    p0 = _box_params()
    p = dataclasses.replace(p0, substeps=2, dt_frame=2 * p0.dt_limit())
    exts = {1: ext, 2: 0.5 * ext}
    pred = _box_predictor(m, kind, p, lambda j: exts[j])
    F, n = 3, x.shape[0]
    X = np.empty((F, n, 3))
    V = np.empty((F, n, 3))
    X[0], V[0] = x, v
    for j in range(1, F):
        X[j], V[j] = frame_step(X[j - 1], V[j - 1], m, kind, p, external=exts[j])
        X[j] += rng.normal(0, 1e-3, (n, 3))
        V[j] += rng.normal(0, 1e-2, (n, 3))
    obj = kind > 0
    X[:, obj] = X[:, obj].mean(axis=1, keepdims=True) + (x[obj] - x[obj].mean(axis=0))
    V[:, obj] = V[:, obj].mean(axis=1, keepdims=True)
    assert np.all((X > 0) & (X < 4 * S))

    def energy(XX, VV):
        tx, tv = dynamics_terms(XX, VV, _box_predictor(m, kind, p, lambda j: exts[j]))
        return tx.value + tv.value

    tx, tv = dynamics_terms(X, V, pred)
    gX, gV = tx.grad_x + tv.grad_x, tx.grad_v + tv.grad_v
    e = 1e-6
    for which, sel in (("gas", ~obj), ("object", obj)):
        for var in ("X", "V"):
            d = np.zeros((F, n, 3))
            d[:, sel] = rng.normal(size=(F, int(sel.sum()), 3))
            if var == "X":
                fd = (energy(X + e * d, V) - energy(X - e * d, V)) / (2 * e)
                an = np.sum(gX * d)
            else:
                fd = (energy(X, V + e * d) - energy(X, V - e * d)) / (2 * e)
                an = np.sum(gV * d)
            assert abs(an) > 1e-6
            assert _rel(fd, an) < 1e-6, (which, var, fd, an)


def test_ghost_appearing_at_the_reach_is_not_felt():
    """A particle's mirror image across a wall exists only while the particle is closer than
    the support 2 h to that wall; just inside the reach, dropping that image changes neither
    the step nor its VJP beyond round-off (the kernel and two derivatives vanish there)."""
    x, v, m, kind, ext, rng = _boxed(6)
    p = _box_params()
    dt = p.dt_frame / p.substeps
    x[7, 0] = p.support - 1e-7        # just inside the reach of the wall x = 0
    src, flip, b = wall_ghosts(x, p)
    drop = (src == 7) & (flip[:, 0] < 0) & (b[:, 0] == 0.0)
    assert drop.sum() >= 1             # the face image, and edge and corner images
    keep = (src[~drop], flip[~drop], b[~drop])
    gx, gv = rng.normal(size=x.shape), rng.normal(size=x.shape)
    a = step_vjp(x, v, m, kind, p, dt, gx, gv, external=ext, ghosts=(src, flip, b))
    c = step_vjp(x, v, m, kind, p, dt, gx, gv, external=ext, ghosts=keep)
    for u, w in zip(a, c):
        np.testing.assert_allclose(u, w, rtol=0, atol=1e-9 * np.abs(u).max())
    f1 = step_pairs(x, v, m, kind, p, dt, external=ext, ghosts=(src, flip, b))
    f2 = step_pairs(x, v, m, kind, p, dt, external=ext, ghosts=keep)
    np.testing.assert_allclose(f1[0], f2[0], rtol=0, atol=1e-15)


# ---- object drag (SPHParams.drag)

KD = (40.0,)   # strong (V_t = 0.5 m/s) so the drag terms are a sizeable part of the step


def _check_drag_blocks(fwd, vjp, x, v, kind, rng, p, n_dirs=1):
    """Like :func:`_check_blocks`, with drag on, and also on the drag's own share: the
    difference (drag on) - (drag off) of the finite differences against that of the VJPs,
    for directions moving only the gas or only the object particles. That share can be small
    (1e-5 of the O(10) sums, whose central differences carry ~1e-15 / EPS of round-off), so an
    absolute 2e-9 is allowed on top of the relative 1e-5."""
    p0 = dataclasses.replace(p, drag=())
    e = EPS
    _check_blocks(lambda xx, vv: fwd(p, xx, vv), lambda xx, vv, gx, gv: vjp(p, xx, vv, gx, gv), x, v, rng)
    n = x.shape[0]
    gx_r, gv_r = rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
    zero = np.zeros((n, 3))
    for gxo, gvo in ((gx_r, zero), (zero, gv_r)):
        g = {q: vjp(q, x, v, gxo, gvo) for q in (p, p0)}
        for sel in (kind == 0, kind > 0):
            for wrt in (0, 1):
                for _ in range(n_dirs):
                    d = np.zeros((n, 3))
                    d[sel] = rng.normal(size=(int(sel.sum()), 3))
                    fd, an = {}, {}
                    for q in (p, p0):
                        if wrt == 0:
                            a, b = fwd(q, x + e * d, v), fwd(q, x - e * d, v)
                        else:
                            a, b = fwd(q, x, v + e * d), fwd(q, x, v - e * d)
                        fd[q] = (np.sum(gxo * (a[0] - b[0])) + np.sum(gvo * (a[1] - b[1]))) / (2 * e)
                        an[q] = np.sum(g[q][wrt] * d)
                    fdd, andd = fd[p] - fd[p0], an[p] - an[p0]
                    assert abs(andd) > 1e-7, "degenerate drag check"
                    assert abs(fdd - andd) < 1e-5 * abs(andd) + 2e-9, (wrt, sel.sum(), fdd, andd)


@pytest.mark.parametrize("walls", [False, True])
def test_step_vjp_with_drag_matches_finite_differences(walls):
    if walls:
        x, v, m, kind, ext, rng = _boxed(7)
        p = _box_params(drag=KD)
    else:
        x, v, m, kind, ext, rng = _tiny(7)
        p = SPHParams.for_spacing(S, drag=KD)
    dt = p.dt_frame / p.substeps
    gh = wall_ghosts(x, p)
    X = x if gh is None else np.concatenate([x, x[gh[0]] * gh[1] + gh[2]])
    pairs = neighbour_pairs(X, p.support, n_query=x.shape[0])

    def fwd(q, xx, vv):
        return step_pairs(xx, vv, m, kind, q, dt, pairs, ext, ghosts=gh)

    def vjp(q, xx, vv, gx, gv):
        return step_vjp(xx, vv, m, kind, q, dt, gx, gv, pairs=pairs, external=ext, ghosts=gh)

    _check_drag_blocks(fwd, vjp, x, v, kind, rng, p)


@pytest.mark.parametrize("walls", [False, True])
def test_frame_step_vjp_with_drag_matches_finite_differences(walls):
    if walls:
        x, v, m, kind, ext, rng = _boxed(8)
        p0 = _box_params(drag=KD)
    else:
        x, v, m, kind, ext, rng = _tiny(8)
        p0 = SPHParams.for_spacing(S, drag=KD)
    p = dataclasses.replace(p0, substeps=3, dt_frame=3 * p0.dt_limit())
    states = {q: frame_trajectory(x, v, m, kind, q, ext)[2] for q in (p, dataclasses.replace(p, drag=()))}

    def fwd(q, xx, vv):  # the substeps' pair and ghost lists of q's unperturbed pass, held fixed
        dt = q.dt_frame / q.substeps
        for _, _, pk, gk in states[q]:
            xx, vv = step_pairs(xx, vv, m, kind, q, dt, pk, ext, ghosts=gk)
        return xx, vv

    ref = frame_step(x, v, m, kind, p, external=ext)
    np.testing.assert_array_equal(fwd(p, x, v)[0], ref[0])
    _check_drag_blocks(fwd, lambda q, xx, vv, gx, gv: frame_step_vjp(xx, vv, m, kind, q, gx, gv, external=ext),
                       x, v, kind, rng, p)

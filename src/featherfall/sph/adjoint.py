"""Reverse mode (vector-Jacobian products) of the SPH predictor, for exact gradients of
the spacetime dynamics terms E_x, E_v (paper section 5).

One substep of :func:`featherfall.sph.step.substep` (in open space; walls below) is::

    rho_i = m_i W(0) + sum_j m_j W(r_ij)                       summation density
    q_i   = P(rho_i) / rho_i^2,  P = P0 ((rho/rho0)^gamma - 1)  Tait, Eq. 12
    a_i   = -sum_j m_j (q_i + q_j + Pi_ij) G(r_ij) x_ij + ext_i + g [kind_i > 0]   Eq. 9
    a_i  += D_i [kind_i > 0] - [kind_i = 0] sum_o (m_o / m_i) D_o W(r_io) / S_o    object drag
    D_o   = k_o |w_o| w_o,  w_o = U_o / S_o - v_o,  S_o = sum_g W(r_og),  U_o = sum_g W(r_og) v_g
    v1    = R (v + dt a)                                        rigid velocity averaging
    dv_i  = eps sum_j m_j (v1_j - v1_i) W(r_ij) / rho_bar_ij    XSPH, Eq. 10
    x1    = x + dt R (v1 + dv)                                  drift, Eq. 11

with ``G(r) = W'(r) / r`` and ``R`` the (linear) mass-weighted cluster averaging. The drag
line (``SPHParams.drag``; ``D_o = 0`` for gas, for ``k_o = 0`` and where ``S_o = 0``) sums over
the object-gas pairs: ``o`` an object particle with coefficient ``k_o``, ``g`` (resp. ``i``)
its gas neighbours; ``d(|w| w)/dw = |w| I + w w^T / |w|`` (0 at ``w = 0``, where ``|w| w`` is
still C1). This module back-propagates a cotangent ``(gx1, gv1)`` through these lines in
reverse order; the four pair loops (XSPH, momentum, drag, density) are Numba kernels.

What is held fixed: the masses, kinds, ``dt``, the external field and the neighbour
pair list. Holding the pair list fixed loses nothing here: a pair enters or leaves the
list only at ``r = 2 h``, where the Wendland C2 kernel vanishes together with its first
two derivatives, so every term (density, pressure force, viscosity, drag sums S and U,
XSPH) goes to zero smoothly and the gradient computed on the fixed list is the gradient of the real map.

Walls (``p.box``): each mirror particle of :func:`featherfall.sph.step.mirror_ghosts` is
a linear image of its source, ``x_g = F x_s + b``, ``v_g = F v_s`` (``F = diag(flip)``, entries
+-1; ``b`` is twice the wall coordinate on the flipped axes, 0 elsewhere), with the source's
mass, kind and density ``rho_g = rho_s``. The ghost list ``(src, flip, b)`` is held fixed like
the pair list; the three reverse pair loops run on the augmented (real + ghost) set and the
ghost cotangents are folded back onto the sources (``F^T = F``; the ghost density cotangent
onto the source density, before the density loop, since the ghost's own summed density is
discarded by the forward pass). Holding the list fixed loses nothing for states inside the
box: a ghost appears or disappears when its source crosses the distance ``2 h`` from a wall,
and then it lies at least ``2 h`` (along that wall's normal alone) from every particle inside
the box, where the kernel and its first two derivatives vanish. The post-drift fix-ups
(:func:`featherfall.sph.step._walls`) are differentiated on the branch taken: a gas
reflection ``x -> 2 w - x`` has slope -1, ``v -> +-|v|`` has slope ``+-sign(v)``, a clipped
coordinate slope 0; an object cluster shifted back moves with its extreme particle
(``x_l -> x_l + lo - min_k x_k``) and its zeroed outward velocity components have slope 0.

What is not differentiable: the viscosity switch ``v_ij . x_ij < 0`` (``Pi_ij`` is
continuous at the switch, its derivative jumps when ``alpha > 0``; the branch taken by the
forward pass is differentiated), the wall fix-ups at the instant a particle reaches a
wall (the branch taken is differentiated, as above), and the drag's switch-off where an
object particle has no gas neighbour left (``S_o = 0``; ``u_o`` is then undefined and the
drag jumps to 0: an object leaving the gas in open space). Coincident
particles are harmless: ``G(r) x_ij`` is differentiable at ``x_ij = 0`` (the ``G'(r)/r``
factor is multiplied by two factors of ``x_ij``), and its term is taken as its limit 0.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .forces import _drag_pairs, accelerations, density, has_drag, xsph_correction
from .kernels import grad_factor, w_scalar
from .model import SPHParams
from .neighbours import neighbour_pairs
from .step import (_augment_arrays, _check, _drift, _ghost_velocities, _kick, _mirror_ghosts_reference,
                   _walls, _wall_images)

_C1 = 105.0 / (16.0 * math.pi)


@njit(cache=True, inline="always")
def _dgrad_over_r(r, h):
    """``G'(r) / r`` for ``G = grad_factor``; 0 outside the support or at ``r = 0``."""
    q = r / h
    if q >= 2.0 or r <= 0.0:
        return 0.0
    t = 1.0 - 0.5 * q
    h2 = h * h
    return 1.5 * _C1 / (h2 * h2 * h2) * t * t / r


@njit(cache=True)
def _xsph_bwd(x, v1, m, rho, kind, pi, pj, h, eps, gas_only, gdv, gx, gv1, grho):
    """Back-propagate the XSPH cotangent ``gdv``; adds to ``gx``, ``gv1``, ``grho``."""
    for k in range(pi.shape[0]):
        i = pi[k]
        j = pj[k]
        if not (kind[i] == 0 or kind[j] == 0):
            continue
        if gas_only and (kind[i] != 0 or kind[j] != 0):
            continue
        d0 = x[i, 0] - x[j, 0]
        d1 = x[i, 1] - x[j, 1]
        d2 = x[i, 2] - x[j, 2]
        r = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        w = w_scalar(r, h)
        if w == 0.0:
            continue
        rb = 0.5 * (rho[i] + rho[j])
        s = eps * w / rb
        gs = 0.0
        for c in range(3):
            b = m[j] * gdv[i, c] - m[i] * gdv[j, c]
            vji = v1[j, c] - v1[i, c]
            gs += b * vji
            gv1[j, c] += s * b
            gv1[i, c] -= s * b
        gw = gs * eps / rb
        grb = -gs * s / rb
        grho[i] += 0.5 * grb
        grho[j] += 0.5 * grb
        f = gw * grad_factor(r, h)
        gx[i, 0] += f * d0
        gx[i, 1] += f * d1
        gx[i, 2] += f * d2
        gx[j, 0] -= f * d0
        gx[j, 1] -= f * d1
        gx[j, 2] -= f * d2


@njit(cache=True)
def _accel_bwd(x, v, m, rho, kind, pi, pj, h, rho0, p0, gamma, c0, alpha, beta, ga, gx, gv, grho):
    """Back-propagate the acceleration cotangent ``ga`` through Eq. 9 and Eq. 12."""
    n = x.shape[0]
    pr = np.empty(n)
    gpr = np.zeros(n)
    for i in range(n):
        pr[i] = p0 * ((rho[i] / rho0) ** gamma - 1.0) / (rho[i] * rho[i])
    eta2 = 0.01 * h * h
    for k in range(pi.shape[0]):
        i = pi[k]
        j = pj[k]
        if not (kind[i] == 0 or kind[j] == 0):
            continue
        d0 = x[i, 0] - x[j, 0]
        d1 = x[i, 1] - x[j, 1]
        d2 = x[i, 2] - x[j, 2]
        r2 = d0 * d0 + d1 * d1 + d2 * d2
        r = math.sqrt(r2)
        g = grad_factor(r, h)
        if g == 0.0:
            continue
        u0 = v[i, 0] - v[j, 0]
        u1 = v[i, 1] - v[j, 1]
        u2 = v[i, 2] - v[j, 2]
        coef = pr[i] + pr[j]
        vx = u0 * d0 + u1 * d1 + u2 * d2
        visc = vx < 0.0
        rb = 0.5 * (rho[i] + rho[j])
        mu = 0.0
        Pi = 0.0
        den = r2 + eta2
        if visc:
            mu = h * vx / den
            Pi = (-alpha * c0 * mu + beta * mu * mu) / rb
            coef += Pi
        s = coef * g
        # a_i -= m_j s d ; a_j += m_i s d  =>  dL/d(s d) = m_i ga_j - m_j ga_i
        q0 = m[i] * ga[j, 0] - m[j] * ga[i, 0]
        q1 = m[i] * ga[j, 1] - m[j] * ga[i, 1]
        q2 = m[i] * ga[j, 2] - m[j] * ga[i, 2]
        gs = q0 * d0 + q1 * d1 + q2 * d2
        gd0 = s * q0
        gd1 = s * q1
        gd2 = s * q2
        gcoef = gs * g
        # G(r): dG/dd = (G'(r)/r) d
        fg = gs * coef * _dgrad_over_r(r, h)
        gd0 += fg * d0
        gd1 += fg * d1
        gd2 += fg * d2
        gpr[i] += gcoef
        gpr[j] += gcoef
        if visc:
            gmu = gcoef * (-alpha * c0 + 2.0 * beta * mu) / rb
            grb = -gcoef * Pi / rb
            grho[i] += 0.5 * grb
            grho[j] += 0.5 * grb
            gvx = gmu * h / den
            gr2 = -gmu * mu / den
            gd0 += 2.0 * gr2 * d0 + gvx * u0
            gd1 += 2.0 * gr2 * d1 + gvx * u1
            gd2 += 2.0 * gr2 * d2 + gvx * u2
            gv[i, 0] += gvx * d0
            gv[i, 1] += gvx * d1
            gv[i, 2] += gvx * d2
            gv[j, 0] -= gvx * d0
            gv[j, 1] -= gvx * d1
            gv[j, 2] -= gvx * d2
        gx[i, 0] += gd0
        gx[i, 1] += gd1
        gx[i, 2] += gd2
        gx[j, 0] -= gd0
        gx[j, 1] -= gd1
        gx[j, 2] -= gd2
    for i in range(n):
        ri = rho[i]
        rg = (ri / rho0) ** gamma
        dq = p0 * gamma * rg / (ri * ri * ri) - 2.0 * p0 * (rg - 1.0) / (ri * ri * ri)
        grho[i] += gpr[i] * dq


@njit(cache=True)
def _drag_bwd(x, v, m, kind, pi, pj, h, kd, ga, gx, gv):
    """Back-propagate the acceleration cotangent ``ga`` through the object drag and its gas
    reactions (forward: :func:`featherfall.sph.forces._drag`); adds to ``gx``, ``gv``."""
    n = x.shape[0]
    po, pg = _drag_pairs(kind, pi, pj, kd)
    npr = po.shape[0]
    if npr == 0:
        return
    S = np.zeros(n)
    U = np.zeros((n, 3))
    B = np.zeros((n, 3))   # sum_g (m_o / m_g) W_og ga_g
    W = np.empty(npr)
    for k in range(npr):
        i = po[k]
        j = pg[k]
        d0 = x[i, 0] - x[j, 0]
        d1 = x[i, 1] - x[j, 1]
        d2 = x[i, 2] - x[j, 2]
        w = w_scalar(math.sqrt(d0 * d0 + d1 * d1 + d2 * d2), h)
        W[k] = w
        S[i] += w
        r = m[i] / m[j] * w
        for c in range(3):
            U[i, c] += w * v[j, c]
            B[i, c] += r * ga[j, c]
    F = np.zeros((n, 3))    # drag D_o
    u = np.zeros((n, 3))    # Shepard air velocity
    gU = np.zeros((n, 3))   # dL/dU_o = gw_o / S_o
    gSd = np.zeros(n)       # direct dL/dS_o of the reactions, (D_o . B_o) / S_o^2
    for i in range(n):
        if kind[i] == 0 or S[i] <= 0.0:
            continue
        k_o = kd[kind[i]]
        si = S[i]
        w0 = U[i, 0] / si - v[i, 0]
        w1 = U[i, 1] / si - v[i, 1]
        w2 = U[i, 2] / si - v[i, 2]
        aw = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
        F[i, 0] = k_o * aw * w0
        F[i, 1] = k_o * aw * w1
        F[i, 2] = k_o * aw * w2
        for c in range(3):
            u[i, c] = U[i, c] / si
        gSd[i] = (F[i, 0] * B[i, 0] + F[i, 1] * B[i, 1] + F[i, 2] * B[i, 2]) / (si * si)
        if aw == 0.0:
            continue
        c0 = ga[i, 0] - B[i, 0] / si   # dL/dD_o
        c1 = ga[i, 1] - B[i, 1] / si
        c2 = ga[i, 2] - B[i, 2] / si
        wc = (w0 * c0 + w1 * c1 + w2 * c2) / aw
        g0 = k_o * (aw * c0 + wc * w0)   # dL/dw_o
        g1 = k_o * (aw * c1 + wc * w1)
        g2 = k_o * (aw * c2 + wc * w2)
        gv[i, 0] -= g0
        gv[i, 1] -= g1
        gv[i, 2] -= g2
        gU[i, 0] = g0 / si
        gU[i, 1] = g1 / si
        gU[i, 2] = g2 / si
    for k in range(npr):
        i = po[k]
        j = pg[k]
        if S[i] <= 0.0:
            continue
        d0 = x[i, 0] - x[j, 0]
        d1 = x[i, 1] - x[j, 1]
        d2 = x[i, 2] - x[j, 2]
        r = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        gwk = gSd[i] - m[i] / m[j] * (ga[j, 0] * F[i, 0] + ga[j, 1] * F[i, 1] + ga[j, 2] * F[i, 2]) / S[i]
        for c in range(3):
            gwk += gU[i, c] * (v[j, c] - u[i, c])
            gv[j, c] += W[k] * gU[i, c]
        f = gwk * grad_factor(r, h)
        gx[i, 0] += f * d0
        gx[i, 1] += f * d1
        gx[i, 2] += f * d2
        gx[j, 0] -= f * d0
        gx[j, 1] -= f * d1
        gx[j, 2] -= f * d2


@njit(cache=True)
def _density_bwd(x, m, kind, pi, pj, h, grho, gx):
    """Back-propagate the density cotangent ``grho`` to positions."""
    for k in range(pi.shape[0]):
        i = pi[k]
        j = pj[k]
        if not (kind[i] == 0 or kind[j] == 0):
            continue
        d0 = x[i, 0] - x[j, 0]
        d1 = x[i, 1] - x[j, 1]
        d2 = x[i, 2] - x[j, 2]
        r = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        g = grad_factor(r, h)
        if g == 0.0:
            continue
        f = (m[j] * grho[i] + m[i] * grho[j]) * g
        gx[i, 0] += f * d0
        gx[i, 1] += f * d1
        gx[i, 2] += f * d2
        gx[j, 0] -= f * d0
        gx[j, 1] -= f * d1
        gx[j, 2] -= f * d2


def _rigid_mean_T(g, m, kind):
    """Transpose of the cluster averaging of :func:`featherfall.sph.step._rigid_mean`:
    an object particle l of cluster k receives ``m_l / M_k * sum_{i in k} g_i``."""
    obj = kind > 0
    if not obj.any():
        return g
    k = kind.astype(np.int64)
    mass = np.bincount(k, weights=m)
    sums = np.empty((mass.size, 3))
    for c in range(3):
        sums[:, c] = np.bincount(k, weights=g[:, c] * obj, minlength=mass.size)
    out = g.copy()
    safe = np.where(mass > 0, mass, 1.0)
    out[obj] = (m[obj] / safe[k[obj]])[:, None] * sums[k[obj]]
    return out


def _scatter_add(out, idx, vals):
    """``out[idx] += vals`` with repeated indices summed (``out`` (n,) or (n, 3))."""
    if idx.size == 0:
        return out
    n = out.shape[0]
    if out.ndim == 1:
        out += np.bincount(idx, weights=vals, minlength=n)
    else:
        for c in range(out.shape[1]):
            out[:, c] += np.bincount(idx, weights=vals[:, c], minlength=n)
    return out


def wall_ghosts(x, p: SPHParams):
    """The mirror particles the forward step creates at ``x`` (``p.box`` set), as the linear
    map held fixed by the adjoint: ``(src (g,) int64, flip (g,3), b (g,3))`` with ghost
    positions ``x[src] * flip + b`` (bitwise equal to :func:`featherfall.sph.step.mirror_ghosts`,
    in its order) and ghost velocities ``v[src] * flip``. ``None`` in open space."""
    if p.box is None:
        return None
    src, flip, b, _ = _wall_images(x, p.box, p.support)
    return src, flip, b


def _wall_ghosts_reference(x, p: SPHParams):
    """NumPy reference of :func:`wall_ghosts` (the same outputs, bit for bit), kept for the
    tests and benchmarks/sph_substep.py: the wall of each flipped axis is recovered from
    ``xg + x_s``."""
    if p.box is None:
        return None
    x = np.ascontiguousarray(x, dtype=np.float64)
    xg, src, flip = _mirror_ghosts_reference(x, p.box, p.support)
    lo2 = 2.0 * np.asarray(p.box[0], dtype=np.float64)
    hi2 = 2.0 * np.asarray(p.box[1], dtype=np.float64)
    # on a flipped axis xg = 2 w - x_s; recover which wall w from xg + x_s (rounding only)
    ssum = xg + x[src]
    wall = np.where(np.abs(ssum - lo2) <= np.abs(ssum - hi2), lo2, hi2)
    b = np.where(flip < 0, wall, 0.0)
    return (np.ascontiguousarray(src, dtype=np.int64), np.ascontiguousarray(flip, dtype=np.float64),
            np.ascontiguousarray(b))


def _ghosts_arg(x, p, ghosts):
    if p.box is None:
        if ghosts is not None:
            raise ValueError("ghosts are only meaningful with walls (SPHParams.box set)")
        return None
    if ghosts is None:
        return wall_ghosts(x, p)
    try:
        src, flip, b = ghosts
    except (TypeError, ValueError):
        raise ValueError("ghosts must be a tuple (src, flip, b) as from wall_ghosts") from None
    src = np.ascontiguousarray(src, dtype=np.int64)
    flip = np.ascontiguousarray(flip, dtype=np.float64)
    b = np.ascontiguousarray(b, dtype=np.float64)
    g = src.shape[0]
    if src.ndim != 1 or flip.shape != (g, 3) or b.shape != (g, 3):
        raise ValueError(f"ghosts: src (g,), flip (g,3), b (g,3) expected, got {src.shape}, {flip.shape}, {b.shape}")
    if g and (src.min() < 0 or src.max() >= x.shape[0]):
        raise ValueError(f"ghosts: source indices must lie in 0..{x.shape[0] - 1}")
    return src, flip, b


def _augment(x, v, m, kind, ghosts):
    """Real particles followed by their mirror images (the forward step's ordering):
    ``(X, V, M, K)``, bit for bit :func:`_augment_reference`."""
    if ghosts is None:
        return x, v, m, kind
    src, flip, b = ghosts
    return _augment_arrays(x, v, m, kind, src, flip, b)


def _augment_reference(x, v, m, kind, ghosts):
    """NumPy reference of :func:`_augment`."""
    if ghosts is None:
        return x, v, m, kind
    src, flip, b = ghosts
    X = np.concatenate([x, x[src] * flip + b])
    V = np.concatenate([v, v[src] * flip])
    return X, V, np.concatenate([m, m[src]]), np.concatenate([kind, kind[src]])


def _pairs(X, n, p, pairs):
    if pairs is None:
        return neighbour_pairs(X, p.support, n_query=n)
    pi, pj = pairs
    return np.ascontiguousarray(pi, dtype=np.int64), np.ascontiguousarray(pj, dtype=np.int64)


def step_pairs(x, v, m, kind, p: SPHParams, dt, pairs=None, external=None, ghosts=None):
    """One substep identical to :func:`featherfall.sph.step.step`, but on a given pair list
    (``None``: the list the forward step would build from ``x``) and, with walls, a given
    ghost list (``None``: :func:`wall_ghosts` of ``x``). With walls the pair indices refer
    to the augmented set (real particles, then ghosts). A superset of the true neighbour
    pairs gives the same result, since pairs beyond the support contribute nothing.
    Returns ``(x1, v1)``."""
    x, v, m, kind, external = _check(x, v, m, kind, external)
    ghosts = _ghosts_arg(x, p, ghosts)
    X = _augment(x, v, m, kind, ghosts)[0]
    return _forward(x, v, m, kind, p, float(dt), _pairs(X, x.shape[0], p, pairs), external, ghosts)[:2]


def _forward(x, v, m, kind, p, dt, pairs, external, ghosts, keep=False, aug=None):
    """One substep on fixed pair and ghost lists; ``aug``: ``_augment(x, v, m, kind, ghosts)``
    if the caller has it already."""
    n = x.shape[0]
    X, V, M, K = _augment(x, v, m, kind, ghosts) if aug is None else aug
    rho = density(X, M, pairs, p.h, kind=K)
    ext = external
    if ghosts is not None:
        src, flip, _ = ghosts
        if src.size:
            rho[n:] = rho[src]
        if external is not None:
            ext = np.zeros((X.shape[0], 3))
            ext[:n] = external
    a = accelerations(X, V, M, rho, pairs, p, external=ext, kind=K)[:n]
    v1 = _kick(v, a, dt, m, kind)                   # _rigid_mean(v + dt a)
    V1 = v1 if ghosts is None else _ghost_velocities(v1, src, flip)
    dv = xsph_correction(X, V1, M, rho, pairs, p, kind=K)[:n]
    x1 = _drift(x, v1, dv, dt, m, kind)             # x + dt _rigid_mean(v1 + dv)
    x1w, v1w = x1, v1
    if p.box is not None:
        # in place unless the pre-fix-up state is kept for the reverse pass
        x1w, v1w = _walls(x1.copy(), v1.copy(), kind, p.box) if keep else _walls(x1, v1, kind, p.box)
    if keep:
        return x1w, v1w, (X, V, V1, M, K, rho, x1, v1)
    return x1w, v1w


def _walls_vjp(x1, v1, kind, box, gx, gv):
    """Transpose of the derivative of :func:`featherfall.sph.step._walls` at the pre-fix-up
    state ``(x1, v1)``, on the branch that state takes; ``(gx, gv)`` are the cotangents of
    its outputs. Returns the cotangents of ``(x1, v1)``."""
    lo = np.asarray(box[0], dtype=np.float64)
    hi = np.asarray(box[1], dtype=np.float64)
    x = x1.copy()
    v = v1.copy()
    fx = np.ones_like(x)
    fv = np.ones_like(v)
    gas = kind == 0
    # replay the gas reflections in the forward order, recording each coordinate's slope
    for a in range(3):
        below = gas & (x[:, a] < lo[a])
        x[below, a] = 2 * lo[a] - x[below, a]
        fx[below, a] *= -1.0
        fv[below, a] *= np.sign(v[below, a])
        v[below, a] = np.abs(v[below, a])
        above = gas & (x[:, a] > hi[a])
        x[above, a] = 2 * hi[a] - x[above, a]
        fx[above, a] *= -1.0
        fv[above, a] *= -np.sign(v[above, a])
        v[above, a] = -np.abs(v[above, a])
    clipped = gas[:, None] & ((x < lo) | (x > hi))
    fx[clipped] = 0.0
    gx_in = gx * fx
    gv_in = gv * fv
    for k in np.unique(kind[kind > 0]):
        idx = np.nonzero(kind == k)[0]
        xs = x[idx]
        cmin = xs.min(axis=0)
        cmax = xs.max(axis=0)
        dlo = lo - cmin
        dhi = cmax - hi
        shift = np.maximum(dlo, 0.0) - np.maximum(dhi, 0.0)
        if not np.any(shift != 0):
            continue
        vel = v[idx]
        outward = ((shift > 0) & (vel < 0)) | ((shift < 0) & (vel > 0))
        gvk = gv_in[idx]
        gvk[outward] = 0.0
        gv_in[idx] = gvk
        tot = gx[idx].sum(axis=0)  # every particle of the cluster moves with the shift
        amin = idx[np.argmin(xs, axis=0)]
        amax = idx[np.argmax(xs, axis=0)]
        for a in range(3):
            if dlo[a] > 0:
                gx_in[amin[a], a] -= tot[a]
            if dhi[a] > 0:
                gx_in[amax[a], a] -= tot[a]
    return gx_in, gv_in


def _step_vjp(x, v, m, kind, p, dt, pairs, external, gx1, gv1, ghosts=None):
    _, _, (X, V, V1, M, K, rho, x1, v1) = _forward(x, v, m, kind, p, dt, pairs, external, ghosts,
                                                   keep=True)
    pi, pj = pairs
    n = x.shape[0]
    N = X.shape[0]
    if p.box is not None:
        gx1, gv1 = _walls_vjp(x1, v1, kind, p.box, gx1, gv1)

    def pad(a):
        if N == n:
            return np.ascontiguousarray(a)
        out = np.zeros((N,) + a.shape[1:])
        out[:n] = a
        return out

    gx = pad(np.array(gx1, dtype=np.float64, copy=True))
    gw = _rigid_mean_T(dt * gx1, m, kind)          # cotangent of v1 + dv
    gv1_tot = pad(gv1 + gw)
    gdv = pad(gw)
    grho = np.zeros(N)
    _xsph_bwd(X, V1, M, rho, K, pi, pj, p.h, p.epsilon_xsph, not p.xsph_objects, gdv, gx, gv1_tot, grho)
    g_v1 = gv1_tot[:n].copy()
    if ghosts is not None:
        src, flip, _ = ghosts
        _scatter_add(g_v1, src, gv1_tot[n:] * flip)    # ghost velocities are flip * v1[src]
    gpre = np.ascontiguousarray(_rigid_mean_T(g_v1, m, kind))   # cotangent of v + dt a
    gv = pad(gpre.copy())
    ga = pad(dt * gpre)
    _accel_bwd(X, V, M, rho, K, pi, pj, p.h, p.rho0, p.p0, p.gamma, p.c0, p.alpha, p.beta,
               ga, gx, gv, grho)
    if p.drag and has_drag(p, K):
        _drag_bwd(X, V, M, K, pi, pj, p.h, p.drag_by_kind(), ga, gx, gv)
    if ghosts is not None:
        # ghost densities are copies of their sources' (their own sums are discarded)
        _scatter_add(grho[:n], src, grho[n:])
        grho[n:] = 0.0
    _density_bwd(X, M, K, pi, pj, p.h, grho, gx)
    if ghosts is None:
        return gx, gv
    gx_in = gx[:n].copy()
    gv_in = gv[:n].copy()
    _scatter_add(gx_in, src, gx[n:] * flip)
    _scatter_add(gv_in, src, gv[n:] * flip)
    return gx_in, gv_in


def _cotangent(name, g, n):
    g = np.ascontiguousarray(g, dtype=np.float64)
    if g.shape != (n, 3):
        raise ValueError(f"{name} must have shape ({n}, 3), got {g.shape}")
    return g


def step_vjp(x, v, m, kind, p: SPHParams, dt, gx_out, gv_out, pairs=None, external=None, ghosts=None):
    """Vector-Jacobian product of one substep ``(x1, v1) = step(x, v, ...)``.

    Parameters
    ----------
    x (n,3) m, v (n,3) m/s, m (n,) kg, kind (n,) int8, p, dt (s), external (n,3) m/s^2 or
    None: as for :func:`featherfall.sph.step.step` (open space or walls).
    gx_out (n,3), gv_out (n,3): cotangents of x1 and v1.
    pairs : the pair list held fixed (default: built from ``x`` like the forward step; with
    walls it indexes real particles then ghosts). ghosts : with walls, the ghost list held
    fixed, ``(src, flip, b)`` as from :func:`wall_ghosts` (default: built from ``x``).

    Returns
    -------
    gx_in = (dx1/dx)^T gx_out + (dv1/dx)^T gv_out, gv_in = (dx1/dv)^T gx_out + (dv1/dv)^T gv_out,
    each (n,3). Wall fix-ups after the drift are differentiated on the branch taken.
    """
    dt = float(dt)
    if not np.isfinite(dt) or dt <= 0:
        raise ValueError(f"dt must be a finite positive time in seconds, got {dt!r}")
    x, v, m, kind, external = _check(x, v, m, kind, external)
    n = x.shape[0]
    gx_out = _cotangent("gx_out", gx_out, n)
    gv_out = _cotangent("gv_out", gv_out, n)
    ghosts = _ghosts_arg(x, p, ghosts)
    X = _augment(x, v, m, kind, ghosts)[0]
    return _step_vjp(x, v, m, kind, p, dt, _pairs(X, n, p, pairs), external, gx_out, gv_out, ghosts)


def frame_trajectory(x, v, m, kind, p: SPHParams, external=None):
    """Forward frame step (as :func:`featherfall.sph.step.frame_step`) keeping every
    substep's input state, pair list and ghost list: returns ``(x1, v1, states)`` with
    ``states[k] = (x_k, v_k, pairs_k, ghosts_k)`` (``ghosts_k`` None in open space)."""
    x, v, m, kind, external = _check(x, v, m, kind, external)
    n = x.shape[0]
    dt = p.dt_frame / p.substeps
    states = []
    for _ in range(p.substeps):
        ghosts = wall_ghosts(x, p)
        aug = _augment(x, v, m, kind, ghosts)
        pairs = neighbour_pairs(aug[0], p.support, n_query=n)
        states.append((x, v, pairs, ghosts))
        x, v = _forward(x, v, m, kind, p, dt, pairs, external, ghosts, aug=aug)
    return x, v, states


def frame_step_vjp(x, v, m, kind, p: SPHParams, gx_out, gv_out, external=None, states=None):
    """Vector-Jacobian product of :func:`featherfall.sph.step.frame_step` (``p.substeps``
    substeps of ``p.dt_frame / p.substeps``; open space or walls).

    Runs the forward pass storing each substep's state (or reuses ``states`` from
    :func:`frame_trajectory` for the same inputs), then applies :func:`step_vjp` backwards
    from the last substep to the first. Each substep's pair and ghost lists are the ones
    its forward pass used, held fixed. Returns ``(gx_in, gv_in)``, each (n,3).
    """
    x, v, m, kind, external = _check(x, v, m, kind, external)
    n = x.shape[0]
    gx = _cotangent("gx_out", gx_out, n)
    gv = _cotangent("gv_out", gv_out, n)
    if states is None:
        states = frame_trajectory(x, v, m, kind, p, external)[2]
    if len(states) != p.substeps:
        raise ValueError(f"states holds {len(states)} substeps, p.substeps is {p.substeps}")
    dt = p.dt_frame / p.substeps
    for st in reversed(states):
        xk, vk, pk = st[:3]
        gk = st[3] if len(st) > 3 else None
        if p.box is not None and gk is None:
            gk = wall_ghosts(xk, p)
        gx, gv = _step_vjp(xk, vk, m, kind, p, dt, pk, external, gx, gv, gk)
    return gx, gv

"""Reverse mode (vector-Jacobian products) of the SPH predictor, for exact gradients of
the spacetime dynamics terms E_x, E_v (paper section 5).

One substep of :func:`featherfall.sph.step.substep` (open space, ``p.box is None``) is::

    rho_i = m_i W(0) + sum_j m_j W(r_ij)                       summation density
    q_i   = P(rho_i) / rho_i^2,  P = P0 ((rho/rho0)^gamma - 1)  Tait, Eq. 12
    a_i   = -sum_j m_j (q_i + q_j + Pi_ij) G(r_ij) x_ij + ext_i + g [kind_i > 0]   Eq. 9
    v1    = R (v + dt a)                                        rigid velocity averaging
    dv_i  = eps sum_j m_j (v1_j - v1_i) W(r_ij) / rho_bar_ij    XSPH, Eq. 10
    x1    = x + dt R (v1 + dv)                                  drift, Eq. 11

with ``G(r) = W'(r) / r`` and ``R`` the (linear) mass-weighted cluster averaging. This
module back-propagates a cotangent ``(gx1, gv1)`` through these lines in reverse order;
the three pair loops (XSPH, momentum, density) are Numba kernels.

What is held fixed: the masses, kinds, ``dt``, the external field and the neighbour
pair list. Holding the pair list fixed loses nothing here: a pair enters or leaves the
list only at ``r = 2 h``, where the Wendland C2 kernel vanishes together with its first
two derivatives, so every term (density, pressure force, viscosity, XSPH) goes to zero
smoothly and the gradient computed on the fixed list is the gradient of the real map.

What is not differentiable: the viscosity switch ``v_ij . x_ij < 0`` (``Pi_ij`` is
continuous at the switch, its derivative jumps when ``alpha > 0``; the branch taken by the
forward pass is differentiated) and the walls (``p.box``), whose reflections are
clipping operations; walls are not supported here (``NotImplementedError``). Coincident
particles are harmless: ``G(r) x_ij`` is differentiable at ``x_ij = 0`` (the ``G'(r)/r``
factor is multiplied by two factors of ``x_ij``), and its term is taken as its limit 0.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .forces import accelerations, density, xsph_correction
from .kernels import grad_factor, w_scalar
from .model import SPHParams
from .neighbours import neighbour_pairs
from .step import _check, _rigid_mean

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
def _xsph_bwd(x, v1, m, rho, kind, pi, pj, h, eps, gdv, gx, gv1, grho):
    """Back-propagate the XSPH cotangent ``gdv``; adds to ``gx``, ``gv1``, ``grho``."""
    for k in range(pi.shape[0]):
        i = pi[k]
        j = pj[k]
        if not (kind[i] == 0 or kind[j] == 0):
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


def _no_walls(p: SPHParams):
    if p.box is not None:
        raise NotImplementedError(
            "SPH adjoint: mirror-particle walls (SPHParams.box) are not supported; "
            "only open space (box=None) is differentiated")


def _pairs(x, p, pairs):
    if pairs is None:
        return neighbour_pairs(x, p.support)
    pi, pj = pairs
    return np.ascontiguousarray(pi, dtype=np.int64), np.ascontiguousarray(pj, dtype=np.int64)


def step_pairs(x, v, m, kind, p: SPHParams, dt, pairs=None, external=None):
    """One open-space substep identical to :func:`featherfall.sph.step.step`, but on a
    given pair list (``None``: the list the forward step would build from ``x``). A
    superset of the true neighbour pairs gives the same result, since pairs beyond the
    support contribute nothing. Returns ``(x1, v1)``."""
    _no_walls(p)
    x, v, m, kind, external = _check(x, v, m, kind, external)
    return _forward(x, v, m, kind, p, float(dt), _pairs(x, p, pairs), external)[:2]


def _forward(x, v, m, kind, p, dt, pairs, external):
    rho = density(x, m, pairs, p.h, kind=kind)
    a = accelerations(x, v, m, rho, pairs, p, external=external, kind=kind)
    v1 = _rigid_mean(v + dt * a, m, kind)
    dv = xsph_correction(x, v1, m, rho, pairs, p, kind=kind)
    x1 = x + dt * _rigid_mean(v1 + dv, m, kind)
    return x1, v1, rho


def _step_vjp(x, v, m, kind, p, dt, pairs, external, gx1, gv1):
    x1, v1, rho = _forward(x, v, m, kind, p, dt, pairs, external)
    pi, pj = pairs
    n = x.shape[0]
    gx = np.array(gx1, dtype=np.float64, copy=True)
    gw = _rigid_mean_T(dt * gx, m, kind)          # cotangent of v1 + dv
    gv1_tot = np.ascontiguousarray(gv1 + gw)
    gdv = np.ascontiguousarray(gw)
    grho = np.zeros(n)
    _xsph_bwd(x, v1, m, rho, kind, pi, pj, p.h, p.epsilon_xsph, gdv, gx, gv1_tot, grho)
    gpre = np.ascontiguousarray(_rigid_mean_T(gv1_tot, m, kind))   # cotangent of v + dt a
    gv = gpre.copy()
    ga = np.ascontiguousarray(dt * gpre)
    _accel_bwd(x, v, m, rho, kind, pi, pj, p.h, p.rho0, p.p0, p.gamma, p.c0, p.alpha, p.beta,
               ga, gx, gv, grho)
    _density_bwd(x, m, kind, pi, pj, p.h, grho, gx)
    return gx, gv


def _cotangent(name, g, n):
    g = np.ascontiguousarray(g, dtype=np.float64)
    if g.shape != (n, 3):
        raise ValueError(f"{name} must have shape ({n}, 3), got {g.shape}")
    return g


def step_vjp(x, v, m, kind, p: SPHParams, dt, gx_out, gv_out, pairs=None, external=None):
    """Vector-Jacobian product of one substep ``(x1, v1) = step(x, v, ...)``.

    Parameters
    ----------
    x (n,3) m, v (n,3) m/s, m (n,) kg, kind (n,) int8, p, dt (s), external (n,3) m/s^2 or
    None: as for :func:`featherfall.sph.step.step` (open space only).
    gx_out (n,3), gv_out (n,3): cotangents of x1 and v1.
    pairs : the pair list held fixed (default: built from ``x`` like the forward step).

    Returns
    -------
    gx_in = (dx1/dx)^T gx_out + (dv1/dx)^T gv_out, gv_in = (dx1/dv)^T gx_out + (dv1/dv)^T gv_out,
    each (n,3). Raises NotImplementedError when ``p.box`` is set.
    """
    _no_walls(p)
    dt = float(dt)
    if not np.isfinite(dt) or dt <= 0:
        raise ValueError(f"dt must be a finite positive time in seconds, got {dt!r}")
    x, v, m, kind, external = _check(x, v, m, kind, external)
    n = x.shape[0]
    gx_out = _cotangent("gx_out", gx_out, n)
    gv_out = _cotangent("gv_out", gv_out, n)
    return _step_vjp(x, v, m, kind, p, dt, _pairs(x, p, pairs), external, gx_out, gv_out)


def frame_trajectory(x, v, m, kind, p: SPHParams, external=None):
    """Forward frame step (as :func:`featherfall.sph.step.frame_step`, open space) keeping
    every substep's input state and pair list: returns ``(x1, v1, states)`` with
    ``states[k] = (x_k, v_k, pairs_k)``."""
    _no_walls(p)
    x, v, m, kind, external = _check(x, v, m, kind, external)
    dt = p.dt_frame / p.substeps
    states = []
    for _ in range(p.substeps):
        pairs = neighbour_pairs(x, p.support)
        states.append((x, v, pairs))
        x, v, _ = _forward(x, v, m, kind, p, dt, pairs, external)
    return x, v, states


def frame_step_vjp(x, v, m, kind, p: SPHParams, gx_out, gv_out, external=None, states=None):
    """Vector-Jacobian product of :func:`featherfall.sph.step.frame_step` (``p.substeps``
    substeps of ``p.dt_frame / p.substeps``; open space only).

    Runs the forward pass storing each substep's state (or reuses ``states`` from
    :func:`frame_trajectory` for the same inputs), then applies :func:`step_vjp` backwards
    from the last substep to the first. Each substep's pair list is the one its forward
    pass used, held fixed. Returns ``(gx_in, gv_in)``, each (n,3).
    """
    _no_walls(p)
    x, v, m, kind, external = _check(x, v, m, kind, external)
    n = x.shape[0]
    gx = _cotangent("gx_out", gx_out, n)
    gv = _cotangent("gv_out", gv_out, n)
    if states is None:
        states = frame_trajectory(x, v, m, kind, p, external)[2]
    if len(states) != p.substeps:
        raise ValueError(f"states holds {len(states)} substeps, p.substeps is {p.substeps}")
    dt = p.dt_frame / p.substeps
    for xk, vk, pk in reversed(states):
        gx, gv = _step_vjp(xk, vk, m, kind, p, dt, pk, external, gx, gv)
    return gx, gv

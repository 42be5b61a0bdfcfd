"""Self-advection of the MAC velocity field.

Two schemes, both per face and fully jitted:

* ``semi-lagrangian`` -- trace each face centre backwards through the
  velocity field with a midpoint (RK2) step and interpolate the advected
  component there trilinearly.
* ``maccormack`` -- a forward semi-Lagrangian step, a backward step of that
  result, and half the round-trip error added back; where the corrected value
  leaves the [min, max] of the eight samples used by the forward
  interpolation, the plain semi-Lagrangian value is kept instead.

The backtrace samples the carrying velocity from a cell-centred copy with
ghost cells (:func:`collocate_velocity`, once per step): its three components
share one set of stencil indices, so the midpoint sample costs one stencil
computation instead of three, and the loops carry no data-dependent branches,
so the compiler vectorises them.  The face's own velocity at the start of the
trace is exact (its component directly, the two others averaged over its two
cells).  The normal component on the domain walls is left at zero; solid faces
are zeroed by the caller.
"""
from __future__ import annotations

import numpy as np
from numba import njit, prange

from .interp import _lerp3, interp_flat, interp_flat_minmax

__all__ = ["ADVECTION_SCHEMES", "check_scheme", "advect_velocity", "advect_component",
           "collocate_velocity"]

ADVECTION_SCHEMES = ("semi-lagrangian", "maccormack")

_JIT = dict(fastmath=False, cache=True)


def check_scheme(name):
    if name not in ADVECTION_SCHEMES:
        raise ValueError(
            f"unknown advection scheme {name!r} for option 'advection'; "
            f"choose one of {', '.join(repr(s) for s in ADVECTION_SCHEMES)}"
        )
    return name


@njit(parallel=True, **_JIT)
def collocate_velocity(u, v, w, out):
    """Cell-centred velocity with one layer of ghost cells, for the backtrace.

    ``out`` has shape (3, nx + 2, ny + 2, nz + 2); cell (i, j, k) is stored at
    (i + 1, j + 1, k + 1) and holds the average of each component's two faces.
    A ghost cell copies the tangential components of its neighbour and
    reflects the normal one through the wall face (``2 u_wall - u_cell``), so
    that trilinear sampling reproduces the wall's normal velocity on the wall
    and any linear field exactly.
    """
    nx = u.shape[0] - 1
    ny = v.shape[1] - 1
    nz = w.shape[2] - 1
    for gi in prange(nx + 2):
        ci = min(max(gi - 1, 0), nx - 1)
        for gj in range(ny + 2):
            cj = min(max(gj - 1, 0), ny - 1)
            for gk in range(nz + 2):
                ck = min(max(gk - 1, 0), nz - 1)
                a = 0.5 * (u[ci, cj, ck] + u[ci + 1, cj, ck])
                b = 0.5 * (v[ci, cj, ck] + v[ci, cj + 1, ck])
                g = 0.5 * (w[ci, cj, ck] + w[ci, cj, ck + 1])
                if gi == 0:
                    a = 2.0 * u[0, cj, ck] - a
                elif gi == nx + 1:
                    a = 2.0 * u[nx, cj, ck] - a
                if gj == 0:
                    b = 2.0 * v[ci, 0, ck] - b
                elif gj == ny + 1:
                    b = 2.0 * v[ci, ny, ck] - b
                if gk == 0:
                    g = 2.0 * w[ci, cj, 0] - g
                elif gk == nz + 1:
                    g = 2.0 * w[ci, cj, nz] - g
                out[0, gi, gj, gk] = a
                out[1, gi, gj, gk] = b
                out[2, gi, gj, gk] = g


@njit(inline="always", **_JIT)
def _ghost_axis(p, n):
    # index-unit position, clamped to the box [0, n], to (lower index, weight) in the ghosted
    # cell-centred array, whose entry m sits at index-unit position m - 1/2
    g = min(max(p, 0.0), n) + 0.5
    i0 = min(int(g), n)
    return i0, g - i0


@njit(inline="always", **_JIT)
def _collocated_sample(vx, vy, vz, nx, ny, nz, px, py, pz):
    # trilinear velocity from the flat ghosted components at index-unit position (px, py, pz)
    i0, tx = _ghost_axis(px, nx)
    j0, ty = _ghost_axis(py, ny)
    k0, tz = _ghost_axis(pz, nz)
    s2 = nz + 2
    b = np.uint64((i0 * (ny + 2) + j0) * s2 + k0)
    oi = np.uint64((ny + 2) * s2)
    oj = np.uint64(s2)
    o1 = np.uint64(1)
    a = _lerp3(vx[b], vx[b + oi], vx[b + oj], vx[b + oi + oj],
               vx[b + o1], vx[b + oi + o1], vx[b + oj + o1], vx[b + oi + oj + o1], tx, ty, tz)
    e = _lerp3(vy[b], vy[b + oi], vy[b + oj], vy[b + oi + oj],
               vy[b + o1], vy[b + oi + o1], vy[b + oj + o1], vy[b + oi + oj + o1], tx, ty, tz)
    g = _lerp3(vz[b], vz[b + oi], vz[b + oj], vz[b + oi + oj],
               vz[b + o1], vz[b + oi + o1], vz[b + oj + o1], vz[b + oi + oj + o1], tx, ty, tz)
    return a, e, g


@njit(inline="always", **_JIT)
def _departure(vx, vy, vz, nx, ny, nz, hv, back, qs, sa, sb, sg, px, py, pz, c):
    # midpoint (RK2) backtrace from the face centre (px, py, pz), clamped to the box.
    # The face's velocity: its own component ``qs`` exactly, the two others averaged over the
    # face's two cells (the flat ghosted indices hv and hv - back); c = dt/dx, negative for
    # the backward MacCormack pass.
    lv = hv - back
    a = 0.5 * (vx[lv] + vx[hv])
    b = 0.5 * (vy[lv] + vy[hv])
    g = 0.5 * (vz[lv] + vz[hv])
    a = a + sa * (qs - a)
    b = b + sb * (qs - b)
    g = g + sg * (qs - g)
    a, b, g = _collocated_sample(vx, vy, vz, nx, ny, nz,
                                 px - 0.5 * c * a, py - 0.5 * c * b, pz - 0.5 * c * g)
    bx = min(max(px - c * a, 0.0), nx)
    by = min(max(py - c * b, 0.0), ny)
    bz = min(max(pz - c * g, 0.0), nz)
    return bx, by, bz


@njit(**_JIT)
def _zero_wall_faces(axis, out):
    n0, n1, n2 = out.shape
    if axis == 0:
        for j in range(n1):
            for k in range(n2):
                out[0, j, k] = 0.0
                out[n0 - 1, j, k] = 0.0
    elif axis == 1:
        for i in range(n0):
            for k in range(n2):
                out[i, 0, k] = 0.0
                out[i, n1 - 1, k] = 0.0
    else:
        for i in range(n0):
            for j in range(n1):
                out[i, j, 0] = 0.0
                out[i, j, n2 - 1] = 0.0


@njit(inline="always", **_JIT)
def _setup(axis, vel):
    # what every face of the component normal to ``axis`` shares: the ghosted field's flat
    # components and sizes; the sample offsets (index units) of the component's faces; the flat
    # step from a face's upper cell to its lower one in the ghosted field; and the selector of
    # the face's own component
    nx, ny, nz = vel.shape[1] - 2, vel.shape[2] - 2, vel.shape[3] - 2
    ox = 0.0 if axis == 0 else 0.5
    oy = 0.0 if axis == 1 else 0.5
    oz = 0.0 if axis == 2 else 0.5
    if axis == 0:
        back = np.uint64((ny + 2) * (nz + 2))
    elif axis == 1:
        back = np.uint64(nz + 2)
    else:
        back = np.uint64(1)
    sa = 1.0 if axis == 0 else 0.0
    sb = 1.0 if axis == 1 else 0.0
    sg = 1.0 if axis == 2 else 0.0
    return (vel[0].reshape(-1), vel[1].reshape(-1), vel[2].reshape(-1), nx, ny, nz, ox, oy, oz, back, sa, sb, sg)


@njit(inline="always", **_JIT)
def _trace(vx, vy, vz, nx, ny, nz, ox, oy, oz, back, sa, sb, sg, qf, fq, fv, i, j, k, c):
    # face (i, j, k) of the component q (flat ``qf``; fq, fv: the flat indices of its row's first
    # face and of that face's upper cell in the ghosted field): its flat index and its departure
    # point in q's own fractional indices
    f = fq + np.uint64(k)
    bx, by, bz = _departure(vx, vy, vz, nx, ny, nz, fv + np.uint64(k), back, qf[f], sa, sb, sg,
                            i + ox, j + oy, k + oz, c)
    return f, bx - ox, by - oy, bz - oz


@njit(inline="always", **_JIT)
def _row(i, j, n1, n2, ny, nz):
    # flat index of face (i, j, 0) and of its upper cell in the ghosted field
    return np.uint64((i * n1 + j) * n2), np.uint64(((i + 1) * (ny + 2) + (j + 1)) * (nz + 2) + 1)


@njit(parallel=True, **_JIT)
def _advect_axis(axis, q, vel, c, out):
    # semi-Lagrangian advection of the MAC component q (normal to ``axis``); the loops carry no
    # branches on the data, so the compiler vectorises them
    n0, n1, n2 = q.shape
    qf, of = q.reshape(-1), out.reshape(-1)
    vx, vy, vz, nx, ny, nz, ox, oy, oz, back, sa, sb, sg = _setup(axis, vel)
    for i in prange(n0):
        for j in range(n1):
            fq, fv = _row(i, j, n1, n2, ny, nz)
            for k in range(n2):
                f, fx, fy, fz = _trace(vx, vy, vz, nx, ny, nz, ox, oy, oz, back, sa, sb, sg, qf, fq, fv, i, j, k, c)
                of[f] = interp_flat(qf, n0, n1, n2, fx, fy, fz)
    _zero_wall_faces(axis, out)


@njit(parallel=True, **_JIT)
def _advect_axis_minmax(axis, q, vel, c, out, qmin, qmax):
    # the same, also writing the extremes of each sample's 8 stencil values (for MacCormack)
    n0, n1, n2 = q.shape
    qf, of, lf, hf = q.reshape(-1), out.reshape(-1), qmin.reshape(-1), qmax.reshape(-1)
    vx, vy, vz, nx, ny, nz, ox, oy, oz, back, sa, sb, sg = _setup(axis, vel)
    for i in prange(n0):
        for j in range(n1):
            fq, fv = _row(i, j, n1, n2, ny, nz)
            for k in range(n2):
                f, fx, fy, fz = _trace(vx, vy, vz, nx, ny, nz, ox, oy, oz, back, sa, sb, sg, qf, fq, fv, i, j, k, c)
                of[f], lf[f], hf[f] = interp_flat_minmax(qf, n0, n1, n2, fx, fy, fz)
    for a in (out, qmin, qmax):
        _zero_wall_faces(axis, a)


@njit(parallel=True, **_JIT)
def _maccormack_correct(axis, q, qhat, vel, c, qmin, qmax, out):
    # backward pass of qhat, error correction and the min-max fallback, fused
    n0, n1, n2 = q.shape
    qf, hf, lof, hif, of = q.reshape(-1), qhat.reshape(-1), qmin.reshape(-1), qmax.reshape(-1), out.reshape(-1)
    vx, vy, vz, nx, ny, nz, ox, oy, oz, back, sa, sb, sg = _setup(axis, vel)
    for i in prange(n0):
        for j in range(n1):
            fq, fv = _row(i, j, n1, n2, ny, nz)
            for k in range(n2):
                f, fx, fy, fz = _trace(vx, vy, vz, nx, ny, nz, ox, oy, oz, back, sa, sb, sg, qf, fq, fv, i, j, k, -c)
                val = hf[f] + 0.5 * (qf[f] - interp_flat(hf, n0, n1, n2, fx, fy, fz))
                if val < lof[f] or val > hif[f]:
                    val = hf[f]
                of[f] = val
    _zero_wall_faces(axis, out)


def advect_component(axis, q, u0, v0, w0, c, out, qmin, qmax, want_minmax):
    """Semi-Lagrangian advection of the MAC component ``q`` (normal to ``axis``).

    ``u0, v0, w0`` carry the field, ``c = dt/dx``.  Writes ``out``; if
    ``want_minmax`` also writes the stencil extremes to ``qmin``/``qmax``.
    Normal faces on the box walls are set to zero.  All arrays C-contiguous.
    (The carrying field is collocated on each call; :func:`advect_velocity`
    does that once for all three components.)
    """
    nx = u0.shape[0] - 1
    vel = np.empty((3, nx + 2, v0.shape[1] + 1, w0.shape[2] + 1))
    collocate_velocity(u0, v0, w0, vel)
    if want_minmax:
        _advect_axis_minmax(axis, q, vel, c, out, qmin, qmax)
    else:
        _advect_axis(axis, q, vel, c, out)


class AdvectionWorkspace:
    """Scratch arrays reused across steps (no per-step allocation)."""

    def __init__(self, shapes, scheme):
        self.scheme = check_scheme(scheme)
        nx, ny, nz = shapes[0][0] - 1, shapes[1][1] - 1, shapes[2][2] - 1
        self.vel = np.zeros((3, nx + 2, ny + 2, nz + 2))
        if scheme == "maccormack":
            self.hat = [np.zeros(s) for s in shapes]
            self.lo = [np.zeros(s) for s in shapes]
            self.hi = [np.zeros(s) for s in shapes]


def advect_velocity(u, v, w, dt, dx, outs, work):
    """Advect the MAC field (u, v, w) by itself over ``dt``; results go to ``outs``."""
    c = dt / dx
    comps = (u, v, w)
    vel = work.vel
    collocate_velocity(u, v, w, vel)
    if work.scheme == "semi-lagrangian":
        for a in range(3):
            _advect_axis(a, comps[a], vel, c, outs[a])
    else:
        for a in range(3):
            _advect_axis_minmax(a, comps[a], vel, c, work.hat[a], work.lo[a], work.hi[a])
        for a in range(3):
            _maccormack_correct(a, comps[a], work.hat[a], vel, c,
                                work.lo[a], work.hi[a], outs[a])
    return outs

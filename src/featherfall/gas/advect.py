"""Self-advection of the MAC velocity field.

Two schemes, both per face and fully jitted:

* ``semi-lagrangian`` -- trace each face centre backwards through the
  velocity field with a midpoint (RK2) step and interpolate the advected
  component there trilinearly.
* ``maccormack`` -- a forward semi-Lagrangian step, a backward step of that
  result, and half the round-trip error added back; where the corrected value
  leaves the [min, max] of the eight samples used by the forward
  interpolation, the plain semi-Lagrangian value is kept instead.

The normal component on the domain walls is left at zero; solid faces are
zeroed by the caller.
"""
from __future__ import annotations

import numpy as np
from numba import njit, prange

from .interp import interp_flat, interp_flat_minmax, velocity_flat

__all__ = ["ADVECTION_SCHEMES", "check_scheme", "advect_velocity", "advect_component"]

ADVECTION_SCHEMES = ("semi-lagrangian", "maccormack")

_JIT = dict(fastmath=False, cache=True)


def check_scheme(name):
    if name not in ADVECTION_SCHEMES:
        raise ValueError(
            f"unknown advection scheme {name!r} for option 'advection'; "
            f"choose one of {', '.join(repr(s) for s in ADVECTION_SCHEMES)}"
        )
    return name


@njit(inline="always", **_JIT)
def _face_velocity(axis, u0, v0, w0, i, j, k):
    # full velocity at the centre of face (i, j, k) of the component normal to ``axis``:
    # its own component directly, the two others as 4-sample averages (clamped at walls)
    if axis == 0:
        il = max(i - 1, 0)
        ir = min(i, u0.shape[0] - 2)
        a = u0[i, j, k]
        b = 0.25 * (v0[il, j, k] + v0[il, j + 1, k] + v0[ir, j, k] + v0[ir, j + 1, k])
        g = 0.25 * (w0[il, j, k] + w0[il, j, k + 1] + w0[ir, j, k] + w0[ir, j, k + 1])
    elif axis == 1:
        jl = max(j - 1, 0)
        jr = min(j, v0.shape[1] - 2)
        a = 0.25 * (u0[i, jl, k] + u0[i + 1, jl, k] + u0[i, jr, k] + u0[i + 1, jr, k])
        b = v0[i, j, k]
        g = 0.25 * (w0[i, jl, k] + w0[i, jl, k + 1] + w0[i, jr, k] + w0[i, jr, k + 1])
    else:
        kl = max(k - 1, 0)
        kr = min(k, w0.shape[2] - 2)
        a = 0.25 * (u0[i, j, kl] + u0[i + 1, j, kl] + u0[i, j, kr] + u0[i + 1, j, kr])
        b = 0.25 * (v0[i, j, kl] + v0[i, j + 1, kl] + v0[i, j, kr] + v0[i, j + 1, kr])
        g = w0[i, j, k]
    return a, b, g


@njit(inline="always", **_JIT)
def _backtrace(axis, u0, v0, w0, uf, vf, wf, i, j, k, px, py, pz, c, nx, ny, nz):
    # midpoint rule from the centre (px, py, pz) of face (i, j, k);
    # c = dt/dx (negative for the backward MacCormack pass)
    a, b, g = _face_velocity(axis, u0, v0, w0, i, j, k)
    mx = px - 0.5 * c * a
    my = py - 0.5 * c * b
    mz = pz - 0.5 * c * g
    a, b, g = velocity_flat(uf, vf, wf, nx, ny, nz, mx, my, mz)
    bx = min(max(px - c * a, 0.0), nx)
    by = min(max(py - c * b, 0.0), ny)
    bz = min(max(pz - c * g, 0.0), nz)
    return bx, by, bz


@njit(inline="always", **_JIT)
def _offsets(axis):
    # index-unit offset of the sample points of the component along ``axis``
    if axis == 0:
        return 0.0, 0.5, 0.5
    elif axis == 1:
        return 0.5, 0.0, 0.5
    return 0.5, 0.5, 0.0


@njit(parallel=True, **_JIT)
def advect_component(axis, q, u0, v0, w0, c, out, qmin, qmax, want_minmax):
    """Semi-Lagrangian advection of the MAC component ``q`` (normal to ``axis``).

    ``u0, v0, w0`` carry the field, ``c = dt/dx``.  Writes ``out``; if
    ``want_minmax`` also writes the stencil extremes to ``qmin``/``qmax``.
    Normal faces on the box walls are set to zero.  All arrays C-contiguous.
    """
    nx = u0.shape[0] - 1
    ny = v0.shape[1] - 1
    nz = w0.shape[2] - 1
    uf = u0.reshape(-1)
    vf = v0.reshape(-1)
    wf = w0.reshape(-1)
    qf = q.reshape(-1)
    ox, oy, oz = _offsets(axis)
    n0, n1, n2 = q.shape
    for i in prange(n0):
        for j in range(n1):
            for k in range(n2):
                wall = ((axis == 0 and (i == 0 or i == n0 - 1))
                        or (axis == 1 and (j == 0 or j == n1 - 1))
                        or (axis == 2 and (k == 0 or k == n2 - 1)))
                if wall:
                    out[i, j, k] = 0.0
                    if want_minmax:
                        qmin[i, j, k] = 0.0
                        qmax[i, j, k] = 0.0
                    continue
                fi = np.int64(i)
                fj = np.int64(j)
                fk = np.int64(k)
                bx, by, bz = _backtrace(axis, u0, v0, w0, uf, vf, wf, fi, fj, fk,
                                        fi + ox, fj + oy, fk + oz, c, nx, ny, nz)
                if want_minmax:
                    val, lo, hi = interp_flat_minmax(qf, n0, n1, n2, bx - ox, by - oy, bz - oz)
                    out[i, j, k] = val
                    qmin[i, j, k] = lo
                    qmax[i, j, k] = hi
                else:
                    out[i, j, k] = interp_flat(qf, n0, n1, n2, bx - ox, by - oy, bz - oz)


@njit(parallel=True, **_JIT)
def _maccormack_correct(axis, q, qhat, u0, v0, w0, c, qmin, qmax, out):
    # backward pass of qhat, error correction and the min-max fallback, fused
    nx = u0.shape[0] - 1
    ny = v0.shape[1] - 1
    nz = w0.shape[2] - 1
    uf = u0.reshape(-1)
    vf = v0.reshape(-1)
    wf = w0.reshape(-1)
    hf = qhat.reshape(-1)
    ox, oy, oz = _offsets(axis)
    n0, n1, n2 = q.shape
    for i in prange(n0):
        for j in range(n1):
            for k in range(n2):
                wall = ((axis == 0 and (i == 0 or i == n0 - 1))
                        or (axis == 1 and (j == 0 or j == n1 - 1))
                        or (axis == 2 and (k == 0 or k == n2 - 1)))
                if wall:
                    out[i, j, k] = 0.0
                    continue
                fi = np.int64(i)
                fj = np.int64(j)
                fk = np.int64(k)
                bx, by, bz = _backtrace(axis, u0, v0, w0, uf, vf, wf, fi, fj, fk,
                                        fi + ox, fj + oy, fk + oz, -c, nx, ny, nz)
                qbar = interp_flat(hf, n0, n1, n2, bx - ox, by - oy, bz - oz)
                val = qhat[i, j, k] + 0.5 * (q[i, j, k] - qbar)
                if val < qmin[i, j, k] or val > qmax[i, j, k]:
                    val = qhat[i, j, k]
                out[i, j, k] = val


class AdvectionWorkspace:
    """Scratch arrays reused across steps (no per-step allocation)."""

    def __init__(self, shapes, scheme):
        self.scheme = check_scheme(scheme)
        self.dummy = np.zeros((1, 1, 1))
        if scheme == "maccormack":
            self.hat = [np.zeros(s) for s in shapes]
            self.lo = [np.zeros(s) for s in shapes]
            self.hi = [np.zeros(s) for s in shapes]


def advect_velocity(u, v, w, dt, dx, outs, work):
    """Advect the MAC field (u, v, w) by itself over ``dt``; results go to ``outs``."""
    c = dt / dx
    comps = (u, v, w)
    if work.scheme == "semi-lagrangian":
        d = work.dummy
        for a in range(3):
            advect_component(a, comps[a], u, v, w, c, outs[a], d, d, False)
    else:
        for a in range(3):
            advect_component(a, comps[a], u, v, w, c, work.hat[a], work.lo[a], work.hi[a], True)
        for a in range(3):
            _maccormack_correct(a, comps[a], work.hat[a], u, v, w, c,
                                work.lo[a], work.hi[a], outs[a])
    return outs

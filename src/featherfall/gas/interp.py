"""Trilinear sampling of MAC (staggered) velocity components.

Positions inside the kernels are in *index units*: metres from the box's
lower corner divided by ``dx``.  On that scale the x-faces of the MAC grid
sit at (i, j+1/2, k+1/2), the y-faces at (i+1/2, j, k+1/2) and the z-faces at
(i+1/2, j+1/2, k).
"""
from __future__ import annotations

import numpy as np
from numba import njit, prange

__all__ = ["sample_velocity", "sample_velocity_point", "interp_component", "interp_flat"]

_JIT = dict(fastmath=False, cache=True)


@njit(inline="always", **_JIT)
def _axis(f, n):
    # clamp a fractional index to [0, n-1]; return (lower index in [0, max(n-2, 0)], weight).
    # Written without branches (min/max only) so that loops over points vectorise; a NaN
    # position reads index 0 (not an arbitrary address) and gives NaN.
    g = min(max(f, 0.0), n - 1.0)
    i0 = max(min(int(g), n - 2), 0)
    return i0, g - i0


@njit(inline="always", **_JIT)
def _stencil(qf, n0, n1, n2, fx, fy, fz):
    """The 8 trilinear stencil values at fractional indices (fx, fy, fz) of a C-ordered
    (n0, n1, n2) array given flat as ``qf``, and the weights (tx, ty, tz).  Indices are
    clamped: values extend as constants past the edges.  Flat indices are unsigned, so no
    negative-index wraparound is generated; an axis of length one has no upper neighbour."""
    i0, tx = _axis(fx, n0)
    j0, ty = _axis(fy, n1)
    k0, tz = _axis(fz, n2)
    b = np.uint64((i0 * n1 + j0) * n2 + k0)
    oi = np.uint64(n1 * n2 if n0 > 1 else 0)
    oj = np.uint64(n2 if n1 > 1 else 0)
    c = b + np.uint64(1 if n2 > 1 else 0)
    return (qf[b], qf[b + oi], qf[b + oj], qf[b + oi + oj],
            qf[c], qf[c + oi], qf[c + oj], qf[c + oi + oj], tx, ty, tz)


@njit(inline="always", **_JIT)
def _lerp3(a000, a100, a010, a110, a001, a101, a011, a111, tx, ty, tz):
    c00 = a000 + tx * (a100 - a000)
    c10 = a010 + tx * (a110 - a010)
    c01 = a001 + tx * (a101 - a001)
    c11 = a011 + tx * (a111 - a011)
    c0 = c00 + ty * (c10 - c00)
    c1 = c01 + ty * (c11 - c01)
    return c0 + tz * (c1 - c0)


@njit(inline="always", **_JIT)
def interp_flat(qf, n0, n1, n2, fx, fy, fz):
    """Trilinear value at fractional indices (fx, fy, fz) of a C-ordered (n0, n1, n2) array
    given flat as ``qf``.  Indices are clamped: values extend as constants past the edges."""
    a000, a100, a010, a110, a001, a101, a011, a111, tx, ty, tz = _stencil(qf, n0, n1, n2, fx, fy, fz)
    return _lerp3(a000, a100, a010, a110, a001, a101, a011, a111, tx, ty, tz)


@njit(inline="always", **_JIT)
def interp_flat_minmax(qf, n0, n1, n2, fx, fy, fz):
    """Like :func:`interp_flat`, also returning the min and max of the 8 stencil values."""
    a000, a100, a010, a110, a001, a101, a011, a111, tx, ty, tz = _stencil(qf, n0, n1, n2, fx, fy, fz)
    lo = min(min(min(a000, a100), min(a010, a110)), min(min(a001, a101), min(a011, a111)))
    hi = max(max(max(a000, a100), max(a010, a110)), max(max(a001, a101), max(a011, a111)))
    return _lerp3(a000, a100, a010, a110, a001, a101, a011, a111, tx, ty, tz), lo, hi


@njit(**_JIT)
def interp_component(q, fx, fy, fz):
    """Trilinear value of the C-contiguous 3-D array ``q`` at fractional indices (fx, fy, fz)."""
    return interp_flat(q.reshape(-1), q.shape[0], q.shape[1], q.shape[2], fx, fy, fz)


@njit(inline="always", **_JIT)
def velocity_flat(uf, vf, wf, nx, ny, nz, px, py, pz):
    """Full velocity at index-unit position (px, py, pz) from flat MAC components."""
    a = interp_flat(uf, nx + 1, ny, nz, px, py - 0.5, pz - 0.5)
    b = interp_flat(vf, nx, ny + 1, nz, px - 0.5, py, pz - 0.5)
    c = interp_flat(wf, nx, ny, nz + 1, px - 0.5, py - 0.5, pz)
    return a, b, c


@njit(**_JIT)
def velocity_index_units(u, v, w, px, py, pz):
    """Full velocity at index-unit position (px, py, pz), clamped to the grid."""
    return velocity_flat(u.reshape(-1), v.reshape(-1), w.reshape(-1),
                         u.shape[0] - 1, v.shape[1] - 1, w.shape[2] - 1, px, py, pz)


@njit(**_JIT)
def sample_velocity_point(u, v, w, dx, lx, ly, lz, x, y, z):
    """Velocity (m/s, a 3-tuple) at one point (metres); zero outside the box.

    Scalar form of :func:`sample_velocity` for use inside other jitted code.
    """
    nx = u.shape[0] - 1
    ny = v.shape[1] - 1
    nz = w.shape[2] - 1
    px = (x - lx) / dx
    py = (y - ly) / dx
    pz = (z - lz) / dx
    if not (px >= 0.0 and px <= nx and py >= 0.0 and py <= ny and pz >= 0.0 and pz <= nz):
        return 0.0, 0.0, 0.0
    return velocity_index_units(u, v, w, px, py, pz)


@njit(parallel=True, **_JIT)
def sample_velocity(u, v, w, dx, lower, points):
    """Trilinear velocity of a MAC field at ``points``.

    u, v, w : MAC components, shapes (nx+1,ny,nz), (nx,ny+1,nz), (nx,ny,nz+1).
    dx      : cell size, metres.
    lower   : lower box corner (tuple or length-3 array), metres.
    points  : (n, 3) float64 array, metres.

    Returns an (n, 3) float64 array in m/s.  Each component is interpolated
    from its own staggered samples; points outside the closed box give zero.
    Callable from Python and from other jitted functions.
    """
    n = points.shape[0]
    out = np.zeros((n, 3), dtype=np.float64)
    uc = np.ascontiguousarray(u)
    vc = np.ascontiguousarray(v)
    wc = np.ascontiguousarray(w)
    uf = uc.reshape(-1)
    vf = vc.reshape(-1)
    wf = wc.reshape(-1)
    nx = u.shape[0] - 1
    ny = v.shape[1] - 1
    nz = w.shape[2] - 1
    lx = float(lower[0])
    ly = float(lower[1])
    lz = float(lower[2])
    for p in prange(n):
        px = (points[p, 0] - lx) / dx
        py = (points[p, 1] - ly) / dx
        pz = (points[p, 2] - lz) / dx
        if px >= 0.0 and px <= nx and py >= 0.0 and py <= ny and pz >= 0.0 and pz <= nz:
            a, b, c = velocity_flat(uf, vf, wf, nx, ny, nz, px, py, pz)
            out[p, 0] = a
            out[p, 1] = b
            out[p, 2] = c
    return out

"""Vorticity confinement and body forces on the MAC grid.

Vorticity confinement after Fedkiw, Stam & Jensen (2001): with the vorticity
omega = curl u at cell centres and N = grad|omega| / |grad|omega||, the force
per unit mass is f = eps * dx * (N x omega).  Derivatives are central
differences of cell-centred quantities, one-sided at the box walls.
"""
from __future__ import annotations

import numpy as np
from numba import njit, prange

__all__ = ["vorticity", "confinement_force", "cell_forces", "add_centre_force_to_faces"]

_JIT = dict(fastmath=False, cache=True)


@njit(inline="always", **_JIT)
def _nb(i, n, dx):
    # neighbour indices for a difference along one axis (one-sided at the walls) and the factor
    # turning the difference of the two values into a derivative; 0 where the axis has one cell
    lo = max(i - 1, 0)
    hi = min(i + 1, n - 1)
    return lo, hi, 1.0 / (max(hi - lo, 1) * dx)


@njit(parallel=True, **_JIT)
def vorticity(u, v, w, dx, omega, mag):
    """Curl (1/s) of the cell-centred velocity into ``omega`` (3, nx, ny, nz), its norm into
    ``mag`` (nx, ny, nz).

    The cell-centred velocity (each component the mean of its two faces) is formed on the fly
    from the MAC faces; central differences, one-sided at the box walls.  The loops have no
    data-dependent branches and the components are stored in planes, so the compiler vectorises
    them (an interleaved (..., 3) store kept it from doing so)."""
    nx, ny, nz = mag.shape
    for i in prange(nx):
        il, ih, si = _nb(i, nx, dx)
        for j in range(ny):
            jl, jh, sj = _nb(j, ny, dx)
            for k in range(nz):
                kl, kh, sk = _nb(k, nz, dx)
                dvdx = (0.5 * (v[ih, j, k] + v[ih, j + 1, k]) - 0.5 * (v[il, j, k] + v[il, j + 1, k])) * si
                dwdx = (0.5 * (w[ih, j, k] + w[ih, j, k + 1]) - 0.5 * (w[il, j, k] + w[il, j, k + 1])) * si
                dudy = (0.5 * (u[i, jh, k] + u[i + 1, jh, k]) - 0.5 * (u[i, jl, k] + u[i + 1, jl, k])) * sj
                dwdy = (0.5 * (w[i, jh, k] + w[i, jh, k + 1]) - 0.5 * (w[i, jl, k] + w[i, jl, k + 1])) * sj
                dudz = (0.5 * (u[i, j, kh] + u[i + 1, j, kh]) - 0.5 * (u[i, j, kl] + u[i + 1, j, kl])) * sk
                dvdz = (0.5 * (v[i, j, kh] + v[i, j + 1, kh]) - 0.5 * (v[i, j, kl] + v[i, j + 1, kl])) * sk
                ox = dwdy - dvdz
                oy = dudz - dwdx
                oz = dvdx - dudy
                omega[0, i, j, k] = ox
                omega[1, i, j, k] = oy
                omega[2, i, j, k] = oz
                mag[i, j, k] = np.sqrt(ox * ox + oy * oy + oz * oz)


@njit(inline="always", **_JIT)
def _confinement_at(omega, mag, s, i, j, k, nx, ny, nz):
    # eps dx (N x omega) at cell (i, j, k), N = grad|omega| / |grad|omega||; zero where |omega|
    # is flat.  The 1/dx of the gradient cancels in the normalisation.
    il, ih, si = _nb(i, nx, 1.0)
    jl, jh, sj = _nb(j, ny, 1.0)
    kl, kh, sk = _nb(k, nz, 1.0)
    gx = (mag[ih, j, k] - mag[il, j, k]) * si
    gy = (mag[i, jh, k] - mag[i, jl, k]) * sj
    gz = (mag[i, j, kh] - mag[i, j, kl]) * sk
    gn = np.sqrt(gx * gx + gy * gy + gz * gz)
    f = s / gn if gn > 1e-300 else 0.0
    nxv = gx * f
    nyv = gy * f
    nzv = gz * f
    ox = omega[0, i, j, k]
    oy = omega[1, i, j, k]
    oz = omega[2, i, j, k]
    return nyv * oz - nzv * oy, nzv * ox - nxv * oz, nxv * oy - nyv * ox


@njit(parallel=True, **_JIT)
def _confine(omega, mag, s, user, out):
    # confinement plus the user force (nx, ny, nz, 3) into ``out`` (3, nx, ny, nz); all fluid
    nx, ny, nz = mag.shape
    for i in prange(nx):
        for j in range(ny):
            for k in range(nz):
                fx, fy, fz = _confinement_at(omega, mag, s, i, j, k, nx, ny, nz)
                out[0, i, j, k] = fx + user[i, j, k, 0]
                out[1, i, j, k] = fy + user[i, j, k, 1]
                out[2, i, j, k] = fz + user[i, j, k, 2]


@njit(parallel=True, **_JIT)
def _confine_solid(omega, mag, s, fluid, user, out):
    # the same with obstacles: no confinement in solid cells
    nx, ny, nz = mag.shape
    for i in prange(nx):
        for j in range(ny):
            for k in range(nz):
                fx, fy, fz = _confinement_at(omega, mag, s, i, j, k, nx, ny, nz)
                keep = 1.0 if fluid[i, j, k] else 0.0
                out[0, i, j, k] = keep * fx + user[i, j, k, 0]
                out[1, i, j, k] = keep * fy + user[i, j, k, 1]
                out[2, i, j, k] = keep * fz + user[i, j, k, 2]


class ConfinementWorkspace:
    """Buffers of the force computation, allocated once: vorticity and force in planes
    (3, nx, ny, nz), and zeros standing in for an absent user force."""

    def __init__(self, res):
        nx, ny, nz = res
        self.omega = np.zeros((3, nx, ny, nz))
        self.mag = np.zeros((nx, ny, nz))
        self.force = np.zeros((3, nx, ny, nz))
        self._zero_user = None

    def zero_user(self):
        if self._zero_user is None:
            self._zero_user = np.zeros(self.mag.shape + (3,))
        return self._zero_user


def cell_forces(work, u, v, w, dx, eps, fluid=None, user_force=None):
    """eps dx (N x omega) plus ``user_force`` ((nx, ny, nz, 3) or None), m/s^2, into
    ``work.force`` (3, nx, ny, nz), which it returns; ``fluid``: a cell mask where obstacles
    stand (no confinement in solid cells), None for none."""
    if eps == 0.0:  # no confinement: the user force alone
        work.force[...] = 0.0 if user_force is None else np.moveaxis(user_force, -1, 0)
        return work.force
    vorticity(u, v, w, dx, work.omega, work.mag)
    user = work.zero_user() if user_force is None else user_force
    s = float(eps) * float(dx)
    if fluid is None:
        _confine(work.omega, work.mag, s, user, work.force)
    else:
        _confine_solid(work.omega, work.mag, s, fluid, user, work.force)
    return work.force


def confinement_force(u, v, w, dx, eps, solid=None, user_force=None, work=None):
    """Cell-centred force (m/s^2): eps * dx * (N x omega), plus ``user_force`` if given.

    Returns a new (nx, ny, nz, 3) array.  Solid cells get no confinement force.
    """
    res = (u.shape[0] - 1, u.shape[1], u.shape[2])
    if work is None:
        work = ConfinementWorkspace(res)
    fluid = solid_fluid(solid) if solid is not None else None
    user = None if user_force is None else np.ascontiguousarray(user_force, dtype=np.float64)
    f = cell_forces(work, u, v, w, float(dx), float(eps), fluid, user)
    return np.ascontiguousarray(np.moveaxis(f, 0, -1))


def solid_fluid(solid):
    return np.ascontiguousarray(~np.asarray(solid, dtype=bool))


@njit(parallel=True, **_JIT)
def add_centre_force_to_faces(u, v, w, f, dt):
    """Add dt * f (cell-centred, m/s^2, in planes (3, nx, ny, nz)) to interior faces, averaging
    the two adjacent cells."""
    nx, ny, nz = f.shape[1], f.shape[2], f.shape[3]
    h = 0.5 * dt
    for i in prange(1, nx):
        for j in range(ny):
            for k in range(nz):
                u[i, j, k] += h * (f[0, i - 1, j, k] + f[0, i, j, k])
    for i in prange(nx):
        for j in range(1, ny):
            for k in range(nz):
                v[i, j, k] += h * (f[1, i, j - 1, k] + f[1, i, j, k])
    for i in prange(nx):
        for j in range(ny):
            for k in range(1, nz):
                w[i, j, k] += h * (f[2, i, j, k - 1] + f[2, i, j, k])

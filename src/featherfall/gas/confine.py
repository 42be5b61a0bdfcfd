"""Vorticity confinement and body forces on the MAC grid.

Vorticity confinement after Fedkiw, Stam & Jensen (2001): with the vorticity
omega = curl u at cell centres and N = grad|omega| / |grad|omega||, the force
per unit mass is f = eps * dx * (N x omega).  Derivatives are central
differences of cell-centred quantities, one-sided at the box walls.
"""
from __future__ import annotations

import numpy as np
from numba import njit, prange

__all__ = ["cell_centred_velocity", "vorticity", "confinement_force", "add_centre_force_to_faces"]

_JIT = dict(fastmath=False, cache=True)


@njit(parallel=True, **_JIT)
def cell_centred_velocity(u, v, w, out):
    """out[..., :] = average of the two faces of each component (m/s)."""
    nx, ny, nz = out.shape[0], out.shape[1], out.shape[2]
    for i in prange(nx):
        for j in range(ny):
            for k in range(nz):
                out[i, j, k, 0] = 0.5 * (u[i, j, k] + u[i + 1, j, k])
                out[i, j, k, 1] = 0.5 * (v[i, j, k] + v[i, j + 1, k])
                out[i, j, k, 2] = 0.5 * (w[i, j, k] + w[i, j, k + 1])


@njit(**_JIT)
def _nb(i, n):
    # neighbour indices and the distance between them (in cells) for a difference along one axis
    lo = i - 1 if i > 0 else 0
    hi = i + 1 if i < n - 1 else n - 1
    return lo, hi, hi - lo


@njit(parallel=True, **_JIT)
def vorticity(uc, dx, omega, mag):
    """Curl of the cell-centred velocity ``uc`` (1/s) into ``omega``; its norm into ``mag``."""
    nx, ny, nz = uc.shape[0], uc.shape[1], uc.shape[2]
    for i in prange(nx):
        il, ih, di = _nb(i, nx)
        for j in range(ny):
            jl, jh, dj = _nb(j, ny)
            for k in range(nz):
                kl, kh, dk = _nb(k, nz)
                dvdx = dwdx = dudy = dwdy = dudz = dvdz = 0.0
                if di > 0:
                    s = 1.0 / (di * dx)
                    dvdx = (uc[ih, j, k, 1] - uc[il, j, k, 1]) * s
                    dwdx = (uc[ih, j, k, 2] - uc[il, j, k, 2]) * s
                if dj > 0:
                    s = 1.0 / (dj * dx)
                    dudy = (uc[i, jh, k, 0] - uc[i, jl, k, 0]) * s
                    dwdy = (uc[i, jh, k, 2] - uc[i, jl, k, 2]) * s
                if dk > 0:
                    s = 1.0 / (dk * dx)
                    dudz = (uc[i, j, kh, 0] - uc[i, j, kl, 0]) * s
                    dvdz = (uc[i, j, kh, 1] - uc[i, j, kl, 1]) * s
                ox = dwdy - dvdz
                oy = dudz - dwdx
                oz = dvdx - dudy
                omega[i, j, k, 0] = ox
                omega[i, j, k, 1] = oy
                omega[i, j, k, 2] = oz
                mag[i, j, k] = np.sqrt(ox * ox + oy * oy + oz * oz)


@njit(parallel=True, **_JIT)
def _confine_from_vorticity(omega, mag, dx, eps, fluid, has_solid, user, has_user, out):
    nx, ny, nz = mag.shape
    for i in prange(nx):
        il, ih, di = _nb(i, nx)
        for j in range(ny):
            jl, jh, dj = _nb(j, ny)
            for k in range(nz):
                kl, kh, dk = _nb(k, nz)
                fx = fy = fz = 0.0
                if eps != 0.0 and (not has_solid or fluid[i, j, k]):
                    # grad |omega|; the 1/dx factor cancels in the normalisation
                    gx = (mag[ih, j, k] - mag[il, j, k]) / di if di > 0 else 0.0
                    gy = (mag[i, jh, k] - mag[i, jl, k]) / dj if dj > 0 else 0.0
                    gz = (mag[i, j, kh] - mag[i, j, kl]) / dk if dk > 0 else 0.0
                    gn = np.sqrt(gx * gx + gy * gy + gz * gz)
                    if gn > 1e-300:
                        nxv = gx / gn
                        nyv = gy / gn
                        nzv = gz / gn
                        ox = omega[i, j, k, 0]
                        oy = omega[i, j, k, 1]
                        oz = omega[i, j, k, 2]
                        s = eps * dx
                        fx = s * (nyv * oz - nzv * oy)
                        fy = s * (nzv * ox - nxv * oz)
                        fz = s * (nxv * oy - nyv * ox)
                if has_user:
                    fx += user[i, j, k, 0]
                    fy += user[i, j, k, 1]
                    fz += user[i, j, k, 2]
                out[i, j, k, 0] = fx
                out[i, j, k, 1] = fy
                out[i, j, k, 2] = fz


class ConfinementWorkspace:
    def __init__(self, res):
        nx, ny, nz = res
        self.uc = np.zeros((nx, ny, nz, 3))
        self.omega = np.zeros((nx, ny, nz, 3))
        self.mag = np.zeros((nx, ny, nz))
        self.force = np.zeros((nx, ny, nz, 3))
        self.no_user = np.zeros((1, 1, 1, 3))
        self.no_mask = np.zeros((1, 1, 1), dtype=np.bool_)


def confinement_force(u, v, w, dx, eps, solid=None, user_force=None, work=None):
    """Cell-centred force (m/s^2): eps * dx * (N x omega), plus ``user_force`` if given.

    Returns an (nx, ny, nz, 3) array (a workspace buffer when ``work`` is given).
    Solid cells get no confinement force.
    """
    res = (u.shape[0] - 1, u.shape[1], u.shape[2])
    if work is None:
        work = ConfinementWorkspace(res)
    if eps != 0.0:
        cell_centred_velocity(u, v, w, work.uc)
        vorticity(work.uc, dx, work.omega, work.mag)
    has_user = user_force is not None
    has_solid = solid is not None
    _confine_from_vorticity(work.omega, work.mag, float(dx), float(eps),
                            solid_fluid(solid) if has_solid else work.no_mask, has_solid,
                            user_force if has_user else work.no_user, has_user, work.force)
    return work.force


def solid_fluid(solid):
    return np.ascontiguousarray(~np.asarray(solid, dtype=bool))


@njit(parallel=True, **_JIT)
def add_centre_force_to_faces(u, v, w, f, dt):
    """Add dt * f (cell-centred, m/s^2) to interior faces, averaging the two adjacent cells."""
    nx, ny, nz = f.shape[0], f.shape[1], f.shape[2]
    h = 0.5 * dt
    for i in prange(1, nx):
        for j in range(ny):
            for k in range(nz):
                u[i, j, k] += h * (f[i - 1, j, k, 0] + f[i, j, k, 0])
    for i in prange(nx):
        for j in range(1, ny):
            for k in range(nz):
                v[i, j, k] += h * (f[i, j - 1, k, 1] + f[i, j, k, 1])
    for i in prange(nx):
        for j in range(ny):
            for k in range(1, nz):
                w[i, j, k] += h * (f[i, j, k - 1, 2] + f[i, j, k, 2])

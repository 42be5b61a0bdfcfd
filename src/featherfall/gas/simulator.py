"""The grid gas simulator: inviscid, incompressible, unit density, closed box."""
from __future__ import annotations

import time

import numpy as np
from numba import njit, prange

from .advect import AdvectionWorkspace, advect_velocity, check_scheme
from .confine import ConfinementWorkspace, add_centre_force_to_faces, cell_forces
from .grid import GridSpec
from .interp import sample_velocity
from .project import DCTPoisson, face_open_masks, mac_divergence_sum, pcg_solve, \
    subtract_gradient, subtract_gradient_masked

__all__ = ["GasSimulator"]

_JIT = dict(fastmath=False, cache=True)


@njit(parallel=True, **_JIT)
def _apply_open(q, open_mask):
    n0, n1, n2 = q.shape
    for i in prange(n0):
        for j in range(n1):
            for k in range(n2):
                if not open_mask[i, j, k]:
                    q[i, j, k] = 0.0


@njit(parallel=True, **_JIT)
def _zero_walls(u, v, w):
    nx = u.shape[0] - 1
    ny = v.shape[1] - 1
    nz = w.shape[2] - 1
    for j in prange(u.shape[1]):
        for k in range(u.shape[2]):
            u[0, j, k] = 0.0
            u[nx, j, k] = 0.0
    for i in prange(v.shape[0]):
        for k in range(v.shape[2]):
            v[i, 0, k] = 0.0
            v[i, ny, k] = 0.0
    for i in prange(w.shape[0]):
        for j in range(w.shape[1]):
            w[i, j, 0] = 0.0
            w[i, j, nz] = 0.0


@njit(parallel=True, **_JIT)
def _sum_sq(q):
    part = np.zeros(q.shape[0])
    for i in prange(q.shape[0]):
        s = 0.0
        for j in range(q.shape[1]):
            for k in range(q.shape[2]):
                s += q[i, j, k] * q[i, j, k]
        part[i] = s
    return part.sum()


@njit(parallel=True, **_JIT)
def _divergence_sum_sq(u, v, w, fluid, has_solid):
    # sum over fluid cells of the squared outgoing face flux, without storing the divergence
    nx, ny, nz = u.shape[0] - 1, v.shape[1] - 1, w.shape[2] - 1
    part = np.zeros(nx)
    for i in prange(nx):
        s = 0.0
        for j in range(ny):
            for k in range(nz):
                d = (u[i + 1, j, k] - u[i, j, k] + v[i, j + 1, k] - v[i, j, k]
                     + w[i, j, k + 1] - w[i, j, k])
                if has_solid:
                    d = d if fluid[i, j, k] else 0.0
                s += d * d
        part[i] = s
    return part.sum()


class GasSimulator:
    """Incompressible inviscid gas on a MAC grid in a closed box (Fedkiw et al. 2001 style).

    Parameters
    ----------
    grid : GridSpec
    dt : time step, s.
    solid : optional (nx, ny, nz) bool mask of obstacle cells.
    advection : "semi-lagrangian" or "maccormack".
    confinement : vorticity confinement strength eps (dimensionless).
    pressure_tol : relative residual tolerance of the conjugate-gradient solve.
    pressure_solver : "auto" (DCT without obstacles, PCG with), "dct" or "pcg".
        "dct" is refused when there are obstacles.
    pcg_max_iter : iteration cap of the PCG solve.

    Each :meth:`step` does, in this order: (1) confinement force from the
    current velocity plus the user force, at cell centres; (2) ``dt`` times
    that force, averaged onto the faces, added to the velocity, and closed
    faces zeroed; (3) self-advection of the velocity; (4) projection to zero
    discrete divergence; then ``t += dt``.
    """

    def __init__(self, grid: GridSpec, dt=1 / 30, solid=None, advection="semi-lagrangian",
                 confinement=0.3, pressure_tol=1e-6, pressure_solver="auto", pcg_max_iter=1000):
        if not isinstance(grid, GridSpec):
            raise TypeError(f"grid must be a GridSpec, got {type(grid).__name__}")
        dt = float(dt)
        if not (dt > 0.0 and np.isfinite(dt)):
            raise ValueError(f"dt must be a positive finite number of seconds, got {dt!r}")
        check_scheme(advection)
        confinement = float(confinement)
        if not np.isfinite(confinement) or confinement < 0.0:
            raise ValueError(f"confinement must be a finite number >= 0, got {confinement!r}")
        pressure_tol = float(pressure_tol)
        if not (pressure_tol > 0.0):
            raise ValueError(f"pressure_tol must be positive, got {pressure_tol!r}")
        if pressure_solver not in ("auto", "dct", "pcg"):
            raise ValueError(f"unknown pressure_solver {pressure_solver!r}; choose 'auto', 'dct' or 'pcg'")

        self.grid = grid
        self.dt = dt
        self.advection = advection
        self.confinement = confinement
        self.pressure_tol = pressure_tol
        self.pcg_max_iter = int(pcg_max_iter)
        nx, ny, nz = grid.res
        self._shapes = ((nx + 1, ny, nz), (nx, ny + 1, nz), (nx, ny, nz + 1))

        if solid is not None:
            solid = np.ascontiguousarray(np.asarray(solid, dtype=bool))
            if solid.shape != grid.res:
                raise ValueError(f"solid mask must have shape {grid.res}, got {solid.shape}")
        self.solid = solid
        has_solid = solid is not None and bool(solid.any())
        if pressure_solver == "auto":
            method = "pcg" if has_solid else "dct"
        else:
            method = pressure_solver
            if method == "dct" and has_solid:
                raise ValueError("pressure_solver='dct' cannot handle obstacles; use 'pcg' or 'auto'")
        self._method = method
        self._has_solid = has_solid
        if solid is None:
            solid = np.zeros(grid.res, dtype=bool)
        self._fluid = np.ascontiguousarray(~solid)
        self._open = face_open_masks(solid)

        self.u = np.zeros(self._shapes[0])
        self.v = np.zeros(self._shapes[1])
        self.w = np.zeros(self._shapes[2])
        self.t = 0.0
        self.last_projection = {"method": method, "iterations": 0, "residual": 0.0}
        self.last_timings = {}

        self._new = [np.zeros(s) for s in self._shapes]
        self._adv = AdvectionWorkspace(self._shapes, advection)
        self._conf = ConfinementWorkspace(grid.res)
        self._dct = DCTPoisson(grid.res)
        self._div = np.zeros(grid.res)
        self._psi = np.zeros(grid.res)

    # -- state helpers ----------------------------------------------------
    def set_velocity_from_function(self, fn):
        """Set every face velocity from ``fn``: (n, 3) points in metres -> (n, 3) m/s.

        Each MAC component takes the matching column of ``fn`` at its face
        centres.  Wall faces and faces touching obstacles are then zeroed.
        """
        for axis, q in enumerate((self.u, self.v, self.w)):
            pts = self.grid.face_centres(axis).reshape(-1, 3)
            vals = np.asarray(fn(pts), dtype=np.float64)
            if vals.shape != (pts.shape[0], 3):
                raise ValueError(f"fn must return an array of shape (n, 3), got {vals.shape}")
            q[...] = vals[:, axis].reshape(q.shape)
        self.enforce_boundaries()

    def enforce_boundaries(self):
        """Zero the normal velocity on the box walls and on faces touching obstacles."""
        if self._has_solid:
            for q, m in zip((self.u, self.v, self.w), self._open):
                _apply_open(q, m)
        else:
            _zero_walls(self.u, self.v, self.w)

    def velocity_at(self, points):
        """Trilinear velocity (n, 3) m/s at points (n, 3) metres; zero outside the box."""
        pts = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 3))
        return sample_velocity(self.u, self.v, self.w, self.grid.dx,
                               np.asarray(self.grid.lower, dtype=np.float64), pts)

    def divergence(self):
        """(nx, ny, nz) discrete MAC divergence (1/s) of the current field; 0 in solid cells."""
        d = np.empty(self.grid.res)
        mac_divergence_sum(self.u, self.v, self.w, d)
        d /= self.grid.dx
        if self._has_solid:
            d[~self._fluid] = 0.0
        return d

    def kinetic_energy(self):
        """0.5 * sum over faces of u^2 * cell volume (unit density), joules per kg/m^3."""
        s = _sum_sq(self.u) + _sum_sq(self.v) + _sum_sq(self.w)
        return 0.5 * s * self.grid.dx ** 3

    def confinement_force(self):
        """Cell-centred confinement force (nx, ny, nz, 3), m/s^2, of the current field (a copy)."""
        return np.ascontiguousarray(np.moveaxis(self._forces(None), 0, -1))

    # -- the step ---------------------------------------------------------
    def _forces(self, force):
        # confinement plus ``force`` in planes (3, nx, ny, nz), a workspace buffer
        return cell_forces(self._conf, self.u, self.v, self.w, self.grid.dx, self.confinement,
                           self._fluid if self._has_solid else None, force)

    def step(self, force=None):
        """Advance one step of ``dt``; ``force`` is None or (nx, ny, nz, 3) m/s^2 at cell centres."""
        nx, ny, nz = self.grid.res
        if force is not None:
            force = np.asarray(force, dtype=np.float64)
            if force.shape != (nx, ny, nz, 3):
                raise ValueError(f"force must have shape {(nx, ny, nz, 3)}, got {force.shape}")
            if not force.flags.c_contiguous:
                force = np.ascontiguousarray(force)
        t0 = time.perf_counter()
        if force is not None or self.confinement != 0.0:
            f = self._forces(force)
            add_centre_force_to_faces(self.u, self.v, self.w, f, self.dt)
        self.enforce_boundaries()
        t1 = time.perf_counter()
        un, vn, wn = self._new
        advect_velocity(self.u, self.v, self.w, self.dt, self.grid.dx, self._new, self._adv)
        if self._has_solid:
            for q, m in zip(self._new, self._open):
                _apply_open(q, m)
        t2 = time.perf_counter()
        self._project(un, vn, wn)
        t3 = time.perf_counter()
        self.t += self.dt
        self.last_timings = {"forces": t1 - t0, "advect": t2 - t1, "project": t3 - t2,
                             "total": t3 - t0}

    def _project(self, un, vn, wn):
        div = self._div
        mac_divergence_sum(un, vn, wn, div)
        if self._has_solid:
            div[~self._fluid] = 0.0
        bn = np.sqrt(_sum_sq(div))
        if self._method == "dct":
            # A psi = -D: the solve of D is -psi exactly (negation commutes with every
            # rounding), so the field takes + grad(solve(D)) with no negated copy of D; the
            # transform may overwrite D, whose norm is taken
            phi = self._dct.solve(div, overwrite_b=True)
            iters = 1
            subtract_gradient(un, vn, wn, phi, self.u, self.v, self.w, -1.0)
        else:
            psi, iters, _ = pcg_solve(-div, *self._open, self._fluid, self._dct, x0=self._psi,
                                      tol=self.pressure_tol, max_iter=self.pcg_max_iter)
            self._psi = psi
            subtract_gradient_masked(un, vn, wn, psi, *self._open, self.u, self.v, self.w)
        # relative residual of the discrete divergence actually left in the field
        rn = np.sqrt(_divergence_sum_sq(self.u, self.v, self.w, self._fluid, self._has_solid))
        self.last_projection = {"method": self._method, "iterations": int(iters),
                                "residual": float(rn / bn) if bn > 0 else 0.0}

    def project(self):
        """Project the current field to zero divergence (no advection, no forces)."""
        self.enforce_boundaries()
        un, vn, wn = self._new
        for src, dst in zip((self.u, self.v, self.w), self._new):
            dst[...] = src
        self._project(un, vn, wn)

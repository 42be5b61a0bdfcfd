"""The air stage of the optimisation (``OptimiseOptions.air_stage``): the gas is set moving so
that it carries the objects, instead of staying at rest while a bounded field pushes them.

Why (docs/design.md, "What bounds the SPH residual"): with the gas at rest, a field of the
database's size can at best lower a database-like motion's residual about 2×, while moving air
acts through the drag's slope (2 k V_t ≈ 16 s⁻¹ for a leaf: 0.3 m/s of air is 5 m/s² on it).

One candidate, from the current iterate and the SPH predictions E was evaluated with:

1. **The air each object needs** (:func:`needed_air`).  For each object and counted transition
   j−1 → j, the residual r = vʲ − ṽʲ of its cluster's mean velocity.  It is turned into a change
   of the air at the cluster at frame j−1 through the drag's Jacobian,
   Δw = (Δt k (|s| I + s sᵀ/|s|))⁻¹ r, with s = w − u the slip against the current Shepard air w
   (first order: the drag k |s| s grows by r/Δt).  Δw is clipped to ``max_change``.
2. **A flow that carries those changes** (:func:`spread_flow`).  The changes are spread by a
   Gaussian in space (``sigma``) and time (``sigma_t``) on a grid of ``cells`` cells across the
   domain: at each cell the Gaussian-weighted mean of the changes, with a weight ``lam`` given to
   no change, so the flow falls to zero away from the samples (a leaf's own samples along its
   path, about ten within the Gaussians, outweigh it ten to one), and made divergence-free on the MAC grid with the gas
   solver's exact DCT projection (``gas.project``): the SPH gas is nearly incompressible, and a
   compressing flow is met by pressure.
3. **The gas run forward under it** (:func:`steer_gas`).  The gas is rolled out frame by frame
   with the SPH predictor, the objects held on their current paths, under the current field plus
   a steering acceleration (target − v)/``tau`` toward its current velocity plus the flow,
   clipped to ``steer_max`` (the field's own bound).  The gas's residual is then the steering
   alone, which the force stage that follows refits the field to.

The candidate replaces the iterate only if, with the field refitted to it, the exact E is lower
than at the current iterate (the solver judges; the objects do not move, so the style guard
need not).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..gas.interp import sample_velocity
from ..gas.project import DCTPoisson, mac_divergence_sum, subtract_gradient
from ..sph.step import frame_step
from .objectstep import air_velocities


@dataclass
class AirSamples:
    """Where and when each object needs the air changed, and by how much: positions (m, 3) m,
    times (m,) s (frame j−1's), changes (m, 3) m/s."""

    positions: np.ndarray
    times: np.ndarray
    changes: np.ndarray

    def __len__(self) -> int:
        return len(self.times)


def needed_air(problem, X: np.ndarray, V: np.ndarray, predicted_v: np.ndarray, max_change: float = 2.0
               ) -> AirSamples:
    """The air change each object's residual asks for (module docstring, step 1)."""
    p = problem.params
    dt = p.dt_frame
    rows = np.concatenate(problem.members) if problem.members else np.zeros(0, np.int64)
    W, ok = air_velocities(X, V, problem.kind, rows, p.h)
    pos, tim, chg = [], [], []
    start = 0
    for o, idx in enumerate(problem.members):
        sel = slice(start, start + len(idx))
        start += len(idx)
        k = p.drag[o] if o < len(p.drag) else 0.0
        if k <= 0:
            continue
        wt = problem.constraints.weights[o]
        c = np.einsum("k,fkd->fd", wt, X[:, idx])
        u = np.einsum("k,fkd->fd", wt, V[:, idx])
        r = np.einsum("k,fkd->fd", wt, V[1:, idx] - predicted_v[1:, idx])
        w = np.einsum("k,fkd->fd", wt, W[:, sel])
        use = (problem.active_transitions(o) > 0) & ok[:, sel].any(axis=1)
        if problem.held is not None:
            use &= ~problem.held[:-1, o]  # a transition out of a held frame is the hand's or the ground's
        j = np.flatnonzero(use)  # transition j + 1, air of frame j
        s = w[j] - u[j]
        sp = np.linalg.norm(s, axis=1)
        keep = sp > 1e-6
        j, s, sp = j[keep], s[keep], sp[keep]
        if not j.size:
            continue
        J = k * dt * (sp[:, None, None] * np.eye(3) + s[:, :, None] * s[:, None, :] / sp[:, None, None])
        d = np.linalg.solve(J, r[j][..., None])[..., 0]
        n = np.linalg.norm(d, axis=1, keepdims=True)
        d *= np.minimum(1.0, max_change / np.maximum(n, 1e-300))
        pos.append(c[j])
        tim.append(j * dt)
        chg.append(d)
    if not pos:
        return AirSamples(np.zeros((0, 3)), np.zeros(0), np.zeros((0, 3)))
    return AirSamples(np.concatenate(pos), np.concatenate(tim), np.concatenate(chg))


class FlowGrid:
    """The MAC grid over a box that :func:`spread_flow` builds its flows on (cells of equal size;
    ``cells`` along the longest side)."""

    def __init__(self, domain, cells: int = 32):
        self.lo, hi = (np.asarray(a, float) for a in domain)
        self.dx = float((hi - self.lo).max() / cells)
        self.shape = tuple(max(2, int(round(e / self.dx))) for e in (hi - self.lo))
        self.poisson = DCTPoisson(self.shape)

    def sample(self, faces, points: np.ndarray) -> np.ndarray:
        u, v, w = faces
        return sample_velocity(u, v, w, self.dx, self.lo, np.ascontiguousarray(points, dtype=np.float64))

    def divergence(self, faces) -> np.ndarray:
        """Per cell, the sum of outgoing face velocities (m/s): zero for a divergence-free flow."""
        D = np.zeros(self.shape)
        mac_divergence_sum(*faces, D)
        return D


def spread_flow(grid: FlowGrid, samples: AirSamples, t: float, sigma: float, sigma_t: float, lam: float = 1.0):
    """The divergence-free flow (MAC faces u, v, w) carrying ``samples``' changes at time t (module
    docstring, step 2)."""
    from scipy.ndimage import gaussian_filter

    shape = grid.shape
    num = np.zeros(shape + (3,))
    den = np.zeros(shape)
    near = np.abs(samples.times - t) < 3.0 * sigma_t
    if near.any():
        cell = np.clip(((samples.positions[near] - grid.lo) / grid.dx).astype(np.int64), 0, np.array(shape) - 1)
        wt = np.exp(-0.5 * ((samples.times[near] - t) / sigma_t) ** 2)
        np.add.at(den, tuple(cell.T), wt)
        for d in range(3):
            np.add.at(num[..., d], tuple(cell.T), wt * samples.changes[near, d])
    s = sigma / grid.dx
    peak = (2.0 * np.pi * s * s) ** 1.5  # gaussian_filter's kernel sums to 1: this makes its peak 1
    den = gaussian_filter(den, s, mode="constant") * peak
    uc = np.stack([gaussian_filter(num[..., d], s, mode="constant") for d in range(3)], axis=-1) * peak
    uc /= (den + lam)[..., None]
    nx, ny, nz = shape
    u = np.zeros((nx + 1, ny, nz))
    v = np.zeros((nx, ny + 1, nz))
    w = np.zeros((nx, ny, nz + 1))
    u[1:-1] = 0.5 * (uc[1:, :, :, 0] + uc[:-1, :, :, 0])
    v[:, 1:-1] = 0.5 * (uc[:, 1:, :, 1] + uc[:, :-1, :, 1])
    w[:, :, 1:-1] = 0.5 * (uc[:, :, 1:, 2] + uc[:, :, :-1, 2])
    D = np.zeros(shape)
    mac_divergence_sum(u, v, w, D)
    psi = grid.poisson.solve(-D)
    out = (np.empty_like(u), np.empty_like(v), np.empty_like(w))
    subtract_gradient(u, v, w, psi, *out, 1.0)
    return out


def steer_gas(problem, X: np.ndarray, V: np.ndarray, external: list[np.ndarray] | None, target,
              tau: float, steer_max: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The gas rolled out by the SPH predictor from frame 0, the objects held on their paths
    (module docstring, step 3).  ``target(j, x_gas)``: the gas velocities (n_gas, 3) to steer
    toward at frame j from positions x_gas.  Returns (X, V, steering), steering (frames, n_gas, 3)
    the acceleration added to the field on the gas over each transition into frame j."""
    gas = np.flatnonzero(problem.kind == 0)
    X2, V2 = X.copy(), V.copy()
    steer = np.zeros((len(X), gas.size, 3))
    for j in range(1, len(X)):
        xg = X2[j - 1, gas]
        a = (target(j - 1, xg) - V2[j - 1, gas]) / tau
        n = np.linalg.norm(a, axis=1, keepdims=True)
        a *= np.minimum(1.0, steer_max / np.maximum(n, 1e-300))
        e = np.zeros_like(X2[0]) if external is None else np.array(external[j], dtype=np.float64)
        e[gas] += a
        steer[j] = a
        x1, v1 = frame_step(X2[j - 1], V2[j - 1], problem.m, problem.kind, problem.params, external=e)
        X2[j, gas], V2[j, gas] = x1[gas], v1[gas]
    return X2, V2, steer


def air_candidate(problem, X: np.ndarray, V: np.ndarray, predicted_v: np.ndarray,
                  external: list[np.ndarray] | None, *, sigma: float, sigma_t: float, tau: float,
                  steer_max: float, max_change: float = 2.0, cells: int = 32, gain: float = 1.5
                  ) -> tuple[np.ndarray, np.ndarray, dict]:
    """The air stage's candidate (module docstring): (X, V with the gas's rows replaced, figures).
    ``gain`` scales the spread flow: its divergence-free part keeps about 2/3 of a local change at
    the change's own sample (the projection spreads the rest into the return flow), so 3/2 restores it."""
    samples = needed_air(problem, X, V, predicted_v, max_change)
    if not len(samples) or not np.any(problem.kind == 0):
        return X, V, {"samples": 0}
    grid = FlowGrid(problem.scene.domain, cells)
    dt = problem.params.dt_frame
    gas = np.flatnonzero(problem.kind == 0)

    def target(j, xg):
        return V[j, gas] + gain * grid.sample(spread_flow(grid, samples, j * dt, sigma, sigma_t), xg)

    X2, V2, steer = steer_gas(problem, X, V, external, target, tau, steer_max)
    return X2, V2, {"samples": len(samples),
                    "needed_rms_m_s": float(np.sqrt(np.mean(np.sum(samples.changes ** 2, axis=1)))),
                    "steering_rms_m_s2": float(np.sqrt(np.mean(np.sum(steer[1:] ** 2, axis=2)))),
                    "gas_speed_rms_m_s": float(np.sqrt(np.mean(np.sum(V2[:, gas] ** 2, axis=2))))}


__all__ = ["AirSamples", "FlowGrid", "air_candidate", "needed_air", "spread_flow", "steer_gas"]

"""What bounds the optimisation's SPH residual while the style is held (docs/design.md, "What
bounds the SPH residual").

Two measures, both on the objects' centres alone (no gas, no SPH evaluation), for the optimised
motion, the plan and the style database alike:

* :func:`still_air_residual` — the velocity residual an object leaves when it is a drag particle
  in still air (the optimisation's object model with the gas at rest: gravity and quadratic drag
  k |u| u, the SPH predictor's substeps), and what is left of it after the best force field no
  larger than ``bound`` at every object and frame, with no smoothness asked of it.  The field
  acts on the velocity through the substeps, where the drag damps it, so over one frame it moves
  the predicted velocity by at most ``bound·Δt`` (to first order); ``max(0, |r| − bound·Δt)²`` is
  therefore a lower bound on what any field of that size leaves of the transition's E_v share.
* :func:`~featherfall.motion.coherence.pair_velocity_differences` (in ``motion.coherence``) — how
  differently objects at a given distance move at the same instant, the other lever's limit:
  moving air lowers the residual through the drag (its slope 2 k V_t ≈ 16 s⁻¹ turns 0.3 m/s of
  air into 5 m/s² on a leaf), but one air carries nearby objects alike.
"""

from __future__ import annotations

import numpy as np

GRAVITY = np.array([0.0, -9.81, 0.0])


def drag_particle_step(c: np.ndarray, u: np.ndarray, k: np.ndarray, dt: float, substeps: int,
                       external: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """One frame of a drag particle in still air, (m, 3) centres and velocities, k (m,) 1/m:
    ``substeps`` symplectic Euler substeps of u ← u + δt (g + f − k |u| u), c ← c + δt u — the
    SPH predictor's step for an object without gas neighbours."""
    c, u = np.array(c, float), np.array(u, float)
    k = np.asarray(k, float)[:, None]
    f = 0.0 if external is None else np.asarray(external, float)
    h = dt / substeps
    for _ in range(substeps):
        u = u + h * (GRAVITY + f - k * np.linalg.norm(u, axis=1, keepdims=True) * u)
        c = c + h * u
    return c, u


def still_air_residual(centres: np.ndarray, velocities: np.ndarray, fps: float, k, *, substeps: int,
                       bound: float = 0.0, active: np.ndarray | None = None) -> np.ndarray:
    """(frames − 1, objects) squared velocity residuals (m²/s²) of each transition j → j + 1 of
    drag particles (k: one coefficient per object, 1/m) in still air, after the best field of
    magnitude at most ``bound`` (m/s²) at every object and frame: max(0, |r| − bound Δt)², r the
    residual without a field.  ``active`` (frames − 1, objects) bool: transitions not counted are 0
    (an object lying on the ground or held before its release)."""
    P = np.asarray(centres, float)
    V = np.asarray(velocities, float)
    if P.ndim != 3 or P.shape != V.shape or P.shape[2] != 3:
        raise ValueError(f"centres and velocities must be equal (frames, objects, 3) arrays, got {P.shape}, {V.shape}")
    F, n, _ = P.shape
    kk = np.broadcast_to(np.asarray(k, float), (n,))
    dt = 1.0 / float(fps)
    _, u1 = drag_particle_step(P[:-1].reshape(-1, 3), V[:-1].reshape(-1, 3), np.tile(kk, F - 1), dt, substeps)
    r = np.linalg.norm(V[1:].reshape(-1, 3) - u1, axis=1).reshape(F - 1, n)
    out = np.maximum(0.0, r - float(bound) * dt) ** 2
    if active is not None:
        out = np.where(np.asarray(active, bool), out, 0.0)
    return out


def residual_floor(centres: np.ndarray, velocities: np.ndarray, fps: float, k, *, substeps: int,
                   bounds=(0.0, 1.2, 2.5, 3.7), active: np.ndarray | None = None) -> dict:
    """:func:`still_air_residual` summed over the counted transitions for each field bound:
    {"transitions": count, "bounds": [...], "residual": [...] (m²/s²), "drop": [the no-field
    residual over each], "rms_m_s2": the no-field residual's rms as an acceleration}."""
    P = np.asarray(centres, float)
    act = np.ones((len(P) - 1, P.shape[1]), bool) if active is None else np.asarray(active, bool)
    sums = [float(still_air_residual(P, velocities, fps, k, substeps=substeps, bound=b, active=act).sum())
            for b in bounds]
    return floor_summary(sums, int(act.sum()), fps, bounds)


def floor_summary(sums, transitions: int, fps: float, bounds) -> dict:
    """:func:`residual_floor`'s figures from the summed residuals per bound (``sums``, the first
    without a field) over ``transitions`` counted transitions — also for sums pooled over several
    calls."""
    sums = [float(x) for x in sums]
    return {"transitions": int(transitions), "bounds": [float(b) for b in bounds], "residual": sums,
            "drop": [sums[0] / s if s > 0 else float("inf") for s in sums],
            "rms_m_s2": float(np.sqrt(sums[0] / max(transitions, 1)) * fps)}


__all__ = ["GRAVITY", "drag_particle_step", "floor_summary", "still_air_residual", "residual_floor"]

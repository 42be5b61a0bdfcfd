"""Fitting the parametric spacetime vortex (App. C, Eq. 13) to forces sampled along a
trajectory stretch annotated ``vortex`` (§5: "we fit the parametric spatiotemporal vortex
model to the estimated forces at the points along that segment").

Parameters fitted: centre c (3), axis direction (2 angles), half-length L, strength ω,
centre in time t0, duration (FWHM of G) and core radius rc, so p1 = c − L â, p2 = c + L â.
Positive quantities are fitted through their logarithms.  The fit is a nonlinear least
squares problem (``scipy.optimize.least_squares``, trust-region reflective) on the
difference between the model's acceleration and the sampled forces.

The initial guess comes from the samples themselves: a vortex force is azimuthal, hence
perpendicular to the axis, so the axis starts as the direction least present in the
forces (smallest singular vector); the centre, the time and the duration start as the
force-weighted mean position, mean time and 2.355 × standard deviation of time; the
strength is scaled to match the mean force magnitude.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from ..fields import SpacetimeVortex


@dataclass
class VortexFit:
    vortex: SpacetimeVortex
    rms_residual: float  # m/s^2
    rms_force: float  # m/s^2, of the samples
    iterations: int
    success: bool

    @property
    def relative_residual(self) -> float:
        return self.rms_residual / self.rms_force if self.rms_force > 0 else 0.0


def _unpack(theta: np.ndarray) -> SpacetimeVortex:
    c = theta[0:3]
    az, el = theta[3], theta[4]
    a = np.array([math.cos(el) * math.cos(az), math.sin(el), math.cos(el) * math.sin(az)])
    half = math.exp(theta[5])
    return SpacetimeVortex(tuple(c - half * a), tuple(c + half * a), float(theta[6]), float(theta[7]),
                           math.exp(theta[8]), math.exp(theta[9]))


def _pack(v: SpacetimeVortex) -> np.ndarray:
    a = v.axis
    half = 0.5 * float(np.linalg.norm(np.asarray(v.p2) - np.asarray(v.p1)))
    el = math.asin(max(-1.0, min(1.0, a[1])))
    az = math.atan2(a[2], a[0])
    duration = v.duration if math.isfinite(v.duration) else 1e3
    return np.array([*v.centre, az, el, math.log(half), v.strength, v.t0, math.log(duration),
                     math.log(max(v.core_radius, 1e-3))])


def initial_guess(points: np.ndarray, times: np.ndarray, forces: np.ndarray) -> SpacetimeVortex:
    """A starting vortex from the samples (see the module docstring)."""
    w = np.linalg.norm(forces, axis=1) + 1e-12
    c = (points * w[:, None]).sum(0) / w.sum()
    t0 = float((times * w).sum() / w.sum())
    sd = float(np.sqrt((w * (times - t0) ** 2).sum() / w.sum()))
    _, _, vt = np.linalg.svd(forces, full_matrices=True)
    axis = vt[-1]
    extent = float(np.sqrt(np.mean(np.sum((points - c) ** 2, axis=1)))) + 0.05
    guess = SpacetimeVortex(tuple(c - extent * axis), tuple(c + extent * axis), 1.0, t0,
                            max(2.355 * sd, 0.5), max(0.3 * extent, 0.05))
    # strength and sign of the circulation: least-squares scale of the unit-strength model
    model = _model(_pack(guess), points, times)
    num = float(np.sum(model * forces))
    den = float(np.sum(model * model)) or 1.0
    strength = num / den if den > 0 else 1.0
    return SpacetimeVortex(guess.p1, guess.p2, strength if strength != 0 else 1.0, t0, guess.duration,
                           guess.core_radius)


def _model(theta, points, times):
    v = _unpack(theta)
    # evaluate the vortex at each sample's own time (G(t) varies per sample)
    f = SpacetimeVortex(v.p1, v.p2, v.strength, 0.0, math.inf, v.core_radius).evaluate(points, 0.0)
    s = (times - v.t0) / v.duration
    return f * np.exp(-4 * math.log(2) * s * s)[:, None]


def fit_bounds(points: np.ndarray, times: np.ndarray, forces: np.ndarray, domain,
               min_core: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """Box bounds on the packed parameters that keep a fitted vortex physical and local to the
    samples it explains: its centre within 0.5 m of the domain, half-length 5 cm to the samples'
    extent (at least 0.5 m), core radius ``min_core`` to 2 m (no thinner than the SPH gas
    resolves), centre in time within 1 s of the samples, duration 0.2 s to ten times their span
    plus 1 s, and strength at most 4π times the samples' RMS force times their extent (a line
    vortex's field at distance r is ~ ω / (2π r): twice what the samples' size and spread need)."""
    lo, hi = (np.asarray(a, float) for a in domain)
    rms = float(np.sqrt(np.mean(np.sum(forces ** 2, axis=1)))) or 1.0
    extent = max(float(np.ptp(points, axis=0).max()), 0.5)
    span = float(np.ptp(times))
    smax = 4.0 * math.pi * rms * extent
    lower = np.array([*(lo - 0.5), -np.inf, -0.5 * math.pi, math.log(0.05), -smax, times.min() - 1.0,
                      math.log(0.2), math.log(min_core)])
    upper = np.array([*(hi + 0.5), np.inf, 0.5 * math.pi, math.log(extent), smax, times.max() + 1.0,
                      math.log(10 * span + 1.0), math.log(max(2.0, 2 * min_core))])
    return lower, upper


def fit_vortex(points: np.ndarray, times: np.ndarray, forces: np.ndarray,
               init: SpacetimeVortex | None = None, max_nfev: int = 400, domain=None,
               min_core: float = 0.1) -> VortexFit:
    """Least-squares fit of Eq. 13 × G(t) to sampled accelerations.

    points (n, 3) metres, times (n,) seconds, forces (n, 3) m/s²; n ≥ 10 recommended.
    ``init`` (e.g. the previous iteration's vortex) replaces the data-driven initial guess.
    ``domain`` ((3,), (3,)) metres: fit within :func:`fit_bounds` (the starting point is
    clipped into them); ``None`` fits unbounded.
    """
    points = np.asarray(points, float)
    times = np.asarray(times, float)
    forces = np.asarray(forces, float)
    if points.shape != forces.shape or points.ndim != 2 or points.shape[1] != 3 or len(times) != len(points):
        raise ValueError("fit_vortex: points and forces must be (n, 3) and times (n,)")
    if len(points) < 4:
        raise ValueError(f"fit_vortex: need at least 4 samples, got {len(points)}")
    start = _pack(init if init is not None else initial_guess(points, times, forces))
    bounds = (-np.inf, np.inf)
    if domain is not None:
        lower, upper = fit_bounds(points, times, forces, domain, min_core)
        start[4] = math.asin(math.sin(start[4]))  # elevation into [-pi/2, pi/2]
        width = upper - lower
        inner = np.where(np.isfinite(width), 1e-9 * np.maximum(width, 1.0), 0.0)
        start = np.clip(start, lower + inner, upper - inner)
        bounds = (lower, upper)

    def residual(theta):
        return (_model(theta, points, times) - forces).ravel()

    res = least_squares(residual, start, method="trf", max_nfev=max_nfev, x_scale="jac", bounds=bounds)
    rms = float(np.sqrt(np.mean(res.fun ** 2) * 3))
    rms_f = float(np.sqrt(np.mean(np.sum(forces ** 2, axis=1))))
    return VortexFit(_unpack(res.x), rms, rms_f, int(res.nfev), bool(res.success))


def estimate_forces(X: np.ndarray, V: np.ndarray, m: np.ndarray, kind: np.ndarray, params) -> np.ndarray:
    """External accelerations F (frames, n, 3), m/s², that the state sequence needs beyond the
    SPH forces and gravity (§5: "given an estimate of x and v, we can estimate F from Eq. 9").

    Fᵢʲ = (vᵢʲ − ṽᵢʲ) / Δt with ṽʲ the SPH prediction of frame j from frame j−1 without any
    external field (``sph.frame_step``), Δt the frame time: a constant external acceleration over
    a frame adds Δt·F to every velocity to first order.  A uniform field is recovered exactly
    (SPH forces depend only on relative positions and velocities); a non-uniform one only to
    first order, since the gas already responds within the frame (27 % on a solid-body swirl of a
    free 1.2 m block, tests/test_vortexfit.py).  Frame 0 has no estimate (zeros).
    """
    from ..sph import frame_step

    F = np.zeros_like(V)
    for j in range(1, len(X)):
        _, vt = frame_step(X[j - 1], V[j - 1], m, kind, params)
        F[j] = (V[j] - vt) / params.dt_frame
    return F


def needed_forces(V: np.ndarray, predicted: np.ndarray, external: list[np.ndarray] | None, dt: float) -> np.ndarray:
    """The needed accelerations of :func:`estimate_forces` from predictions already made under a
    field: Fʲ = fʲ + (vʲ − ṽʲ_f) / Δt, ṽʲ_f the SPH prediction of frame j under the field f
    (``external[j]``, as the predictor took it; None: no field), Δt the frame time.

    To first order in the field, ṽ_f = ṽ_0 + Δt f, so this is Eq. 9's estimate linearised about
    the current field instead of about no field: the same as :func:`estimate_forces` without a
    field or with a uniform one, and no SPH pass of its own (the solver takes ṽ from the
    evaluation of E it has just made)."""
    F = np.zeros_like(V)
    F[1:] = (V[1:] - predicted[1:]) / dt
    if external is not None:
        for j in range(1, len(V)):
            F[j] += external[j]
    return F

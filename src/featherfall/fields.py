"""External force fields: parametric spacetime vortices (App. C, Eq. 13) and winds (§3.1).

Both kinds act as accelerations (m/s^2) on the air.  The database simulations
superpose several of each (§3.1); the spacetime optimiser (§5) refits the
vortex model to forces estimated along trajectories, so the model lives here,
in one place, with an evaluation that works on any array of points.

Vortex (App. C, Eq. 13), with a core radius ``rc`` to remove the singularity on
the axis (``rc = 0`` gives the paper's formula exactly)::

    r0 = p2 - p1,  r1 = x - p1,  r2 = x - p2
    f3d(x) = omega (r0.r1/|r1| - r0.r2/|r2|) / (4 pi (|r1 x r2|^2 + rc^2 |r0|^2)) * (r1 x r2)
    f(x, t) = G(t) f3d(x),   G(t) = exp(-4 ln2 ((t - t0) / duration)^2)

``duration`` is the full width at half maximum of G.  Since |r1 x r2| = |r0| d with
d the distance from the axis, the core term only changes the radial profile; the
field stays axisymmetric and azimuthal, hence divergence-free everywhere.

Wind (the law this project states, §3.1 only says "parallel force vectors with a
deteriorating strength in both space and time")::

    h(x, t) = a * e_dir * exp(-|x - c|^2 / (2 R^2)) * T(t)
    T(t) = 0 for t < t0;  s(t - t0) * exp(-(t - t0) / tau) otherwise,
    s(u) = (1 - cos(pi min(u / ramp, 1))) / 2        (smooth onset over ``ramp`` seconds)

All vectors are parallel (``e_dir``); strength decays as a Gaussian with distance
from the gust centre ``c`` and exponentially in time after a smooth onset.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numba as nb
import numpy as np

FOUR_LN2 = 4.0 * math.log(2.0)


@dataclass(frozen=True)
class SpacetimeVortex:
    """Parametric spacetime vortex (App. C).  Positions in metres, times in seconds,
    ``strength`` omega in m^2/s^2 (so that f is an acceleration)."""

    p1: tuple[float, float, float]
    p2: tuple[float, float, float]
    strength: float
    t0: float = 0.0
    duration: float = math.inf
    core_radius: float = 0.0

    def __post_init__(self) -> None:
        p1, p2 = np.asarray(self.p1, float), np.asarray(self.p2, float)
        if p1.shape != (3,) or p2.shape != (3,):
            raise ValueError("vortex: poles p1 and p2 must be 3-vectors")
        if np.linalg.norm(p2 - p1) < 1e-9:
            raise ValueError(f"vortex: poles p1 and p2 coincide at {tuple(p1)}; they must differ")
        if not self.duration > 0:
            raise ValueError("vortex: duration must be positive")
        if self.core_radius < 0:
            raise ValueError("vortex: core_radius must be >= 0")

    @property
    def centre(self) -> np.ndarray:
        return (np.asarray(self.p1) + np.asarray(self.p2)) / 2

    @property
    def axis(self) -> np.ndarray:
        r0 = np.asarray(self.p2, float) - np.asarray(self.p1, float)
        return r0 / np.linalg.norm(r0)

    def params(self) -> np.ndarray:
        """Packed (10,) float64: p1, p2, strength, t0, duration, core_radius."""
        return np.array([*self.p1, *self.p2, self.strength, self.t0, self.duration, self.core_radius], float)

    def evaluate(self, points: np.ndarray, t: float) -> np.ndarray:
        """points: (n, 3) metres -> (n, 3) acceleration m/s^2 at time t."""
        return _eval_vortices(np.ascontiguousarray(np.atleast_2d(points), dtype=np.float64), float(t),
                              self.params()[None, :])


@dataclass(frozen=True)
class Wind:
    """Gust of parallel force vectors, decaying in space and time (law in the module docstring).
    ``strength`` a in m/s^2, ``radius`` R and ``centre`` c in metres, ``t0``, ``decay`` tau and
    ``ramp`` in seconds."""

    direction: tuple[float, float, float]
    strength: float
    centre: tuple[float, float, float]
    radius: float
    t0: float = 0.0
    decay: float = math.inf
    ramp: float = 0.25

    def __post_init__(self) -> None:
        d = np.asarray(self.direction, float)
        if d.shape != (3,) or np.linalg.norm(d) < 1e-12:
            raise ValueError("wind: direction must be a non-zero 3-vector")
        if self.radius <= 0 or not self.decay > 0 or self.ramp < 0:
            raise ValueError("wind: radius and decay must be positive, ramp >= 0")
        object.__setattr__(self, "direction", tuple(float(c) for c in d / np.linalg.norm(d)))

    def params(self) -> np.ndarray:
        """Packed (11,) float64: direction, strength, centre, radius, t0, decay, ramp."""
        return np.array([*self.direction, self.strength, *self.centre, self.radius, self.t0, self.decay,
                         self.ramp], float)

    def evaluate(self, points: np.ndarray, t: float) -> np.ndarray:
        """points: (n, 3) metres -> (n, 3) acceleration m/s^2 at time t."""
        return _eval_winds(np.ascontiguousarray(np.atleast_2d(points), dtype=np.float64), float(t),
                           self.params()[None, :])


@nb.njit(cache=True, inline="always")
def _vortex_temporal(t, t0, duration):
    if math.isinf(duration):
        return 1.0
    s = (t - t0) / duration
    return math.exp(-FOUR_LN2 * s * s)


@nb.njit(cache=True, inline="always")
def _wind_temporal(t, t0, decay, ramp):
    if t < t0:
        return 0.0
    u = t - t0
    s = 1.0 if ramp <= 0.0 else 0.5 * (1.0 - math.cos(math.pi * min(u / ramp, 1.0)))
    if math.isinf(decay):
        return s
    return s * math.exp(-u / decay)


@nb.njit(cache=True, inline="always")
def _segment_terms(px, py, pz, p1x, p1y, p1z, p2x, p2y, p2z, r0sq, rc):
    """Eq. 13's geometry at one point for the segment p1 → p2 (r0sq = |p2 − p1|²): whether it is
    defined there, the numerator r0·r1/|r1| − r0·r2/|r2| and denominator 4π (|r1 × r2|² + rc² |r0|²)
    of the point's strength factor, and r1 × r2 (r1 = x − p1, r2 = x − p2)."""
    r1x, r1y, r1z = px - p1x, py - p1y, pz - p1z
    r2x, r2y, r2z = px - p2x, py - p2y, pz - p2z
    n1 = math.sqrt(r1x * r1x + r1y * r1y + r1z * r1z)
    n2 = math.sqrt(r2x * r2x + r2y * r2y + r2z * r2z)
    cx = r1y * r2z - r1z * r2y
    cy = r1z * r2x - r1x * r2z
    cz = r1x * r2y - r1y * r2x
    den = 4.0 * math.pi * (cx * cx + cy * cy + cz * cz + rc * rc * r0sq)
    if den < 1e-300 or n1 < 1e-300 or n2 < 1e-300:
        return False, 0.0, den, cx, cy, cz
    r0x, r0y, r0z = p2x - p1x, p2y - p1y, p2z - p1z
    num = (r0x * r1x + r0y * r1y + r0z * r1z) / n1 - (r0x * r2x + r0y * r2y + r0z * r2z) / n2
    return True, num, den, cx, cy, cz


@nb.njit(parallel=True, cache=True)
def _eval_vortices(points, t, params):
    n = points.shape[0]
    out = np.zeros((n, 3))
    for k in range(params.shape[0]):
        p1x, p1y, p1z, p2x, p2y, p2z, om, t0, dur, rc = params[k]
        g = _vortex_temporal(t, t0, dur) * om
        if g == 0.0:
            continue
        r0x, r0y, r0z = p2x - p1x, p2y - p1y, p2z - p1z
        r0sq = r0x * r0x + r0y * r0y + r0z * r0z
        for i in nb.prange(n):
            ok, num, den, cx, cy, cz = _segment_terms(points[i, 0], points[i, 1], points[i, 2], p1x, p1y, p1z,
                                                      p2x, p2y, p2z, r0sq, rc)
            if not ok:
                continue
            s = g * num / den
            out[i, 0] += s * cx
            out[i, 1] += s * cy
            out[i, 2] += s * cz
    return out


@nb.njit(parallel=True, cache=True)
def _eval_winds(points, t, params):
    n = points.shape[0]
    out = np.zeros((n, 3))
    for k in range(params.shape[0]):
        dx, dy, dz, a, cx, cy, cz, rad, t0, decay, ramp = params[k]
        g = a * _wind_temporal(t, t0, decay, ramp)
        if g == 0.0:
            continue
        inv = 1.0 / (2.0 * rad * rad)
        for i in nb.prange(n):
            ex, ey, ez = points[i, 0] - cx, points[i, 1] - cy, points[i, 2] - cz
            s = g * math.exp(-(ex * ex + ey * ey + ez * ez) * inv)
            out[i, 0] += s * dx
            out[i, 1] += s * dy
            out[i, 2] += s * dz
    return out


@dataclass
class ForceField:
    """Superposition of vortices and winds (§3.1).  ``evaluate`` returns accelerations."""

    vortices: list[SpacetimeVortex] = field(default_factory=list)
    winds: list[Wind] = field(default_factory=list)

    def _packed(self):
        vp = np.array([v.params() for v in self.vortices], float).reshape(-1, 10)
        wp = np.array([w.params() for w in self.winds], float).reshape(-1, 11)
        return vp, wp

    def vortex_part(self, points: np.ndarray, t: float) -> np.ndarray:
        """(n, 3) -> (n, 3) acceleration from the vortices alone."""
        p = np.ascontiguousarray(np.reshape(points, (-1, 3)), dtype=np.float64)
        return _eval_vortices(p, float(t), self._packed()[0])

    def wind_part(self, points: np.ndarray, t: float) -> np.ndarray:
        """(n, 3) -> (n, 3) acceleration from the winds alone."""
        p = np.ascontiguousarray(np.reshape(points, (-1, 3)), dtype=np.float64)
        return _eval_winds(p, float(t), self._packed()[1])

    def evaluate(self, points: np.ndarray, t: float) -> np.ndarray:
        """points (..., 3) metres -> (..., 3) total acceleration m/s^2 at time t."""
        shape = np.shape(points)
        return (self.vortex_part(points, t) + self.wind_part(points, t)).reshape(shape)

    def to_dict(self) -> dict:
        return {"vortices": [asdict(v) for v in self.vortices], "winds": [asdict(w) for w in self.winds]}

    @classmethod
    def from_dict(cls, d: dict) -> "ForceField":
        def tup(v):
            return {k: tuple(x) if isinstance(x, list) else x for k, x in v.items()}

        return cls([SpacetimeVortex(**tup(v)) for v in d.get("vortices", [])],
                   [Wind(**tup(w)) for w in d.get("winds", [])])

"""Obstacles, voxelisation and rigid transforms.

Obstacles are the solids of §3.1 (database simulations) and of the scene
(§4 planning): axis-aligned boxes and cylinders with any axis.  Every obstacle
answers a signed-distance query (negative inside, metres), which the planner
uses for clearance and the gas simulator uses to voxelise solid cells.  A
:class:`Workspace` (domain, obstacles, an object's clearance) answers "is this
path clear?" for the planner and for every stage that measures clearance.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba as nb
import numpy as np


@dataclass(frozen=True)
class Box:
    """Axis-aligned box ``lower <= x <= upper`` (metres)."""

    lower: tuple[float, float, float]
    upper: tuple[float, float, float]

    def __post_init__(self) -> None:
        lo, hi = np.asarray(self.lower, float), np.asarray(self.upper, float)
        if lo.shape != (3,) or hi.shape != (3,):
            raise ValueError("box: min and max must be 3-vectors")
        if np.any(hi <= lo):
            raise ValueError(f"box: max {tuple(hi)} must exceed min {tuple(lo)} on every axis")

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """points: (n, 3) metres -> (n,) signed distance, negative inside."""
        p = np.asarray(points, float)
        lo, hi = np.asarray(self.lower), np.asarray(self.upper)
        centre, half = (lo + hi) / 2, (hi - lo) / 2
        q = np.abs(p - centre) - half
        outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
        inside = np.minimum(np.max(q, axis=-1), 0.0)
        return outside + inside

    def to_dict(self) -> dict:
        return {"type": "box", "min": list(map(float, self.lower)), "max": list(map(float, self.upper))}


@dataclass(frozen=True)
class Cylinder:
    """Finite solid cylinder: ``base`` is the centre of one end, ``axis`` the
    direction to the other end (normalised here), ``radius`` and ``height`` in metres."""

    base: tuple[float, float, float]
    axis: tuple[float, float, float]
    radius: float
    height: float

    def __post_init__(self) -> None:
        a = np.asarray(self.axis, float)
        if a.shape != (3,) or np.linalg.norm(a) < 1e-12:
            raise ValueError("cylinder: axis must be a non-zero 3-vector")
        if self.radius <= 0 or self.height <= 0:
            raise ValueError("cylinder: radius and height must be positive")
        object.__setattr__(self, "axis", tuple(float(c) for c in a / np.linalg.norm(a)))

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """points: (n, 3) metres -> (n,) signed distance, negative inside."""
        p = np.asarray(points, float) - np.asarray(self.base)
        a = np.asarray(self.axis)
        along = p @ a
        radial = np.linalg.norm(p - along[..., None] * a, axis=-1)
        d_rad = radial - self.radius
        d_ax = np.abs(along - self.height / 2) - self.height / 2
        outside = np.hypot(np.maximum(d_rad, 0.0), np.maximum(d_ax, 0.0))
        inside = np.minimum(np.maximum(d_rad, d_ax), 0.0)
        return outside + inside

    def to_dict(self) -> dict:
        return {
            "type": "cylinder",
            "base": list(map(float, self.base)),
            "axis": list(map(float, self.axis)),
            "radius": float(self.radius),
            "height": float(self.height),
        }


Obstacle = Box | Cylinder


def obstacle_from_dict(d: dict) -> Obstacle:
    """Inverse of ``to_dict``; raises ValueError naming the bad field."""
    kind = d.get("type")
    if kind == "box":
        return Box(tuple(d["min"]), tuple(d["max"]))
    if kind == "cylinder":
        return Cylinder(tuple(d["base"]), tuple(d["axis"]), float(d["radius"]), float(d["height"]))
    raise ValueError(f"obstacle type {kind!r}: expected 'box' or 'cylinder'")


def signed_distance(obstacles: list[Obstacle], points: np.ndarray) -> np.ndarray:
    """Union of obstacles: (n, 3) -> (n,) minimum signed distance (inf if none)."""
    p = np.asarray(points, float)
    out = np.full(p.shape[:-1], np.inf)
    for ob in obstacles:
        out = np.minimum(out, ob.signed_distance(p))
    return out


def cell_centres(res: tuple[int, int, int], lower, upper) -> np.ndarray:
    """Centres of a regular grid of ``res`` cells over [lower, upper]: (nx, ny, nz, 3)."""
    lower, upper = np.asarray(lower, float), np.asarray(upper, float)
    h = (upper - lower) / np.asarray(res)
    axes = [lower[k] + (np.arange(res[k]) + 0.5) * h[k] for k in range(3)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)


def voxelize(obstacles: list[Obstacle], res: tuple[int, int, int], lower, upper) -> np.ndarray:
    """Solid mask: a cell is solid when its centre lies inside an obstacle.

    Returns (nx, ny, nz) bool.
    """
    if not obstacles:
        return np.zeros(res, bool)
    c = cell_centres(res, lower, upper).reshape(-1, 3)
    return (signed_distance(obstacles, c) <= 0.0).reshape(res)


def kabsch(source: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rigid transform (R, t) with ``R @ source_j + t ≈ target_j``.

    source, target: (n, 3). Proper rotation (det R = +1).
    """
    a, b = np.asarray(source, float), np.asarray(target, float)
    ca, cb = a.mean(0), b.mean(0)
    h = (a - ca).T @ (b - cb)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return r, cb - r @ ca


def pack_obstacles(obstacles: list[Obstacle]) -> tuple[np.ndarray, np.ndarray]:
    """Boxes (nb, 6: lower, upper) and cylinders (nc, 8: base, axis, radius, height) as arrays."""
    boxes = np.array([[*o.lower, *o.upper] for o in obstacles if isinstance(o, Box)], float).reshape(-1, 6)
    cyls = np.array([[*o.base, *o.axis, o.radius, o.height] for o in obstacles if isinstance(o, Cylinder)],
                    float).reshape(-1, 8)
    return boxes, cyls


@nb.njit(cache=True)
def _min_margin(points, lo, hi, clearance, ground_clearance, boxes, cyls):
    """Smallest validity margin over points (the same rule as Workspace.clearance_of)."""
    best = np.inf
    for i in range(points.shape[0]):
        x, y, z = points[i, 0], points[i, 1], points[i, 2]
        m = min(x - lo[0], hi[0] - x, z - lo[2], hi[2] - z, hi[1] - y) - clearance
        m = min(m, y - lo[1] - ground_clearance)
        for b in range(boxes.shape[0]):
            qx = abs(x - 0.5 * (boxes[b, 0] + boxes[b, 3])) - 0.5 * (boxes[b, 3] - boxes[b, 0])
            qy = abs(y - 0.5 * (boxes[b, 1] + boxes[b, 4])) - 0.5 * (boxes[b, 4] - boxes[b, 1])
            qz = abs(z - 0.5 * (boxes[b, 2] + boxes[b, 5])) - 0.5 * (boxes[b, 5] - boxes[b, 2])
            ox, oy, oz = max(qx, 0.0), max(qy, 0.0), max(qz, 0.0)
            d = math.sqrt(ox * ox + oy * oy + oz * oz) + min(max(qx, max(qy, qz)), 0.0)
            m = min(m, d - clearance)
        for c in range(cyls.shape[0]):
            px, py, pz = x - cyls[c, 0], y - cyls[c, 1], z - cyls[c, 2]
            ax, ay, az = cyls[c, 3], cyls[c, 4], cyls[c, 5]
            along = px * ax + py * ay + pz * az
            rx, ry, rz = px - along * ax, py - along * ay, pz - along * az
            d_rad = math.sqrt(rx * rx + ry * ry + rz * rz) - cyls[c, 6]
            d_ax = abs(along - 0.5 * cyls[c, 7]) - 0.5 * cyls[c, 7]
            d = math.hypot(max(d_rad, 0.0), max(d_ax, 0.0)) + min(max(d_rad, d_ax), 0.0)
            m = min(m, d - clearance)
        if m < best:
            best = m
            if best < 0.0:
                return best
    return best


@nb.njit(cache=True)
def _polyline_margin(p, step, lo, hi, clearance, ground_clearance, boxes, cyls):
    """Smallest margin over a polyline sampled densely: every piece cut into the same number
    n of equal parts, n = the largest ceil(length / step) over the pieces (at least one), the
    samples taken in order, the last vertex too; stops at the first invalid sample."""
    m = p.shape[0]
    n = 1
    for i in range(m - 1):
        dx = p[i + 1, 0] - p[i, 0]
        dy = p[i + 1, 1] - p[i, 1]
        dz = p[i + 1, 2] - p[i, 2]
        n = max(n, int(math.ceil(math.sqrt(dx * dx + dy * dy + dz * dz) / step)))
    if n <= 1:  # a single vertex, or every piece short enough already
        return _min_margin(p, lo, hi, clearance, ground_clearance, boxes, cyls)
    best = np.inf
    q = np.empty((n, 3))
    for i in range(m - 1):
        for s in range(n):
            f = s / n
            for a in range(3):
                q[s, a] = p[i, a] + f * (p[i + 1, a] - p[i, a])
        best = min(best, _min_margin(q, lo, hi, clearance, ground_clearance, boxes, cyls))
        if best < 0.0:
            return best
    return min(best, _min_margin(p[m - 1:], lo, hi, clearance, ground_clearance, boxes, cyls))


@dataclass
class Workspace:
    """Domain, obstacles and clearance of one object (metres).

    A point is valid when it is at least ``clearance`` from every obstacle and every
    domain wall and the ceiling, and at least ``ground_clearance`` above the ground.
    """

    lower: np.ndarray
    upper: np.ndarray
    obstacles: list[Obstacle]
    clearance: float
    ground_clearance: float

    def __post_init__(self) -> None:
        self.lower = np.asarray(self.lower, float)
        self.upper = np.asarray(self.upper, float)
        self._boxes, self._cyls = pack_obstacles(self.obstacles)

    def clearance_of(self, points: np.ndarray) -> np.ndarray:
        """(n, 3) -> (n,) signed margin to the nearest violation (>= 0: valid), metres."""
        p = np.asarray(points, float)
        lo, hi = self.lower, self.upper
        walls = np.minimum.reduce([p[:, 0] - lo[0], hi[0] - p[:, 0], p[:, 2] - lo[2], hi[2] - p[:, 2],
                                   hi[1] - p[:, 1]]) - self.clearance
        ground = p[:, 1] - lo[1] - self.ground_clearance
        m = np.minimum(walls, ground)
        if self.obstacles:
            m = np.minimum(m, signed_distance(self.obstacles, p) - self.clearance)
        return m

    def obstacle_distance(self, points: np.ndarray) -> np.ndarray:
        """(n, 3) -> (n,) distance to the nearest obstacle surface (inf without obstacles)."""
        if not self.obstacles:
            return np.full(len(points), np.inf)
        return signed_distance(self.obstacles, np.asarray(points, float))

    def valid_polyline(self, points: np.ndarray, max_step: float | None = None) -> bool:
        """Dense check of a polyline: every sample at most ``max_step`` apart (default
        clearance / 2) along each piece is valid."""
        p = np.ascontiguousarray(points, dtype=float)
        if len(p) == 0:
            return True
        step = max_step or max(self.clearance / 2, 1e-3)
        return bool(_polyline_margin(p, float(step), self.lower, self.upper, float(self.clearance),
                                     float(self.ground_clearance), self._boxes, self._cyls) >= 0.0)

"""The planning problem of one portion (§4): where to start, where to arrive, what to avoid.

Kept apart from the planner (as OMPL separates problem and planner): the validity
checker here answers "does this placed segment stay clear?" for any planner.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numba as nb
import numpy as np

from ..geometry import Box, Cylinder, Obstacle, signed_distance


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
        p = np.asarray(points, float)
        if len(p) == 0:
            return True
        step = max_step or max(self.clearance / 2, 1e-3)
        seg = np.linalg.norm(np.diff(p, axis=0), axis=1) if len(p) > 1 else np.zeros(0)
        n = int(np.max(np.ceil(seg / step))) if len(seg) else 1
        if n > 1:
            s = (np.arange(n) / n)[None, :, None]
            p = np.concatenate([(p[:-1, None] + s * (p[1:] - p[:-1])[:, None]).reshape(-1, 3), p[-1:]])
        return bool(_min_margin(np.ascontiguousarray(p), self.lower, self.upper, float(self.clearance),
                                float(self.ground_clearance), self._boxes, self._cyls) >= 0.0)


@dataclass
class PortionProblem:
    """Plan from ``start`` at ``start_frame`` to ``goal`` at ``goal_frame`` (inclusive frames)."""

    start: np.ndarray
    start_frame: int
    goal: np.ndarray
    goal_frame: int
    workspace: Workspace
    start_velocity: np.ndarray | None = None
    goal_velocity: np.ndarray | None = None
    seed: int = 0
    time_limit: float = 5.0
    max_branches: int = 4000
    threshold: float = 0.25
    notes: list[str] = field(default_factory=list)

    @property
    def frames(self) -> int:
        return self.goal_frame - self.start_frame + 1

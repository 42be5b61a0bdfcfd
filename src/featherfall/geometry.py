"""Obstacles, voxelisation and rigid transforms.

Obstacles are the solids of §3.1 (database simulations) and of the scene
(§4 planning): axis-aligned boxes and cylinders with any axis.  Every obstacle
answers a signed-distance query (negative inside, metres), which the planner
uses for clearance and the gas simulator uses to voxelise solid cells.
"""

from __future__ import annotations

from dataclasses import dataclass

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

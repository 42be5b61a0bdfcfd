"""Unit quaternions in the ``plan.npz`` convention: (w, x, y, z), scalar first.

SciPy's :class:`~scipy.spatial.transform.Rotation` is scalar-last by default; these helpers keep
the scalar-first order everywhere in featherfall and convert at the boundary.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])


def normalise(q) -> np.ndarray:
    """Unit quaternion(s) (..., 4); the sign is fixed so that w >= 0."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0, -q, q)


def to_scipy(q) -> Rotation:
    """(..., 4) w, x, y, z -> a SciPy Rotation."""
    q = np.asarray(q, dtype=np.float64)
    return Rotation.from_quat(np.concatenate([q[..., 1:], q[..., :1]], axis=-1))


def from_scipy(r: Rotation) -> np.ndarray:
    """A SciPy Rotation -> (..., 4) w, x, y, z with w >= 0."""
    xyzw = r.as_quat()
    return normalise(np.concatenate([xyzw[..., 3:], xyzw[..., :3]], axis=-1))


def to_matrix(q) -> np.ndarray:
    """(4,) -> (3, 3) rotation matrix (or (..., 4) -> (..., 3, 3)); q need not be normalised."""
    q = np.asarray(q, dtype=np.float64)
    w, x, y, z = np.moveaxis(q / np.linalg.norm(q, axis=-1, keepdims=True), -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)], -2)


def from_matrix(R) -> np.ndarray:
    """(3, 3) rotation matrix -> (4,) unit quaternion, w >= 0."""
    return from_scipy(Rotation.from_matrix(np.asarray(R, dtype=np.float64)))


def multiply(a, b) -> np.ndarray:
    """Hamilton product a ⊗ b (rotate by b, then by a)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz,
                     aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw], -1)


def exp_map(rotvec) -> np.ndarray:
    """Rotation vector (axis × angle, rad) -> unit quaternion (exact exponential map)."""
    v = np.asarray(rotvec, dtype=np.float64)
    theta = np.linalg.norm(v, axis=-1, keepdims=True)
    half = 0.5 * theta
    # sin(θ/2)/θ, with its series near 0
    k = np.where(theta > 1e-8, np.sin(half) / np.maximum(theta, 1e-300), 0.5 - theta ** 2 / 48.0)
    return np.concatenate([np.cos(half), k * v], axis=-1)


def angle_between(a, b) -> np.ndarray:
    """Angle (rad) of the rotation taking orientation a to b (sign-agnostic)."""
    d = np.abs(np.sum(normalise(a) * normalise(b), axis=-1))
    return 2.0 * np.arccos(np.clip(d, -1.0, 1.0))


def rotate(q, v) -> np.ndarray:
    """Rotate vector(s) v (..., 3) by q."""
    return np.einsum("...ij,...j->...i", to_matrix(q), np.asarray(v, dtype=np.float64))


__all__ = ["IDENTITY", "angle_between", "exp_map", "from_matrix", "from_scipy", "multiply", "normalise", "rotate",
           "to_matrix", "to_scipy"]

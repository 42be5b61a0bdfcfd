"""Coherence of group motion (§1, §5: "the object motion should appear to be divergence free").

At each frame a linear velocity field v(x) ≈ a + B (x − xᵢ) is fitted by least squares
through each object's k nearest objects (itself included); its divergence is trace(B).
The measure is the mean |trace B| over objects and frames (1/s), reported with the mean
Frobenius norm of B for scale: a rigid or rotating group has ~0 divergence however fast it
turns, while objects flying apart or converging have |div| comparable to |B|.
"""

from __future__ import annotations

import numpy as np


def local_velocity_gradients(x: np.ndarray, v: np.ndarray, k: int = 8, ridge: float = 1e-6) -> np.ndarray:
    """Fitted velocity gradients B (n, 3, 3) (B[i] @ d ≈ v(xᵢ + d) − v(xᵢ)), 1/s.

    x, v: (n, 3) positions (m) and velocities (m/s) of n ≥ 4 objects at one frame.  ``ridge``
    (relative to the neighbourhood's squared extent) keeps flat neighbourhoods, such as
    objects lying on the ground, solvable; directions without spread get B ≈ 0 there.
    """
    from scipy.spatial import cKDTree  # imported here: a fifth of a second, and most commands need none

    n = len(x)
    k = min(k, n)
    _, idx = cKDTree(x).query(x, k=k)
    out = np.zeros((n, 3, 3))
    for i in range(n):
        nb = np.atleast_1d(idx[i])
        d = x[nb] - x[nb].mean(0)
        dv = v[nb] - v[nb].mean(0)
        scale = max(float(np.mean(np.sum(d * d, axis=1))), 1e-12)
        A = d.T @ d + ridge * scale * np.eye(3)
        out[i] = np.linalg.solve(A, d.T @ dv).T
    return out


def group_coherence(positions: np.ndarray, velocities: np.ndarray, k: int = 8) -> dict | None:
    """positions, velocities: (frames, n, 3).  Returns {mean_abs_divergence, mean_gradient_norm,
    divergence_ratio} over all frames (1/s, 1/s, dimensionless), or None for fewer than 4 objects."""
    frames, n, _ = positions.shape
    if n < 4:
        return None
    div, norm = [], []
    for f in range(frames):
        B = local_velocity_gradients(positions[f], velocities[f], k)
        div.append(np.abs(np.trace(B, axis1=1, axis2=2)))
        norm.append(np.linalg.norm(B, axis=(1, 2)))
    d, g = float(np.mean(div)), float(np.mean(norm))
    return {"mean_abs_divergence": d, "mean_gradient_norm": g, "divergence_ratio": d / g if g > 0 else 0.0,
            "neighbours": min(k, n)}

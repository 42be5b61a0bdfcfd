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


#: distance bins (m) of :func:`pair_velocity_differences`: up to the SPH gas's kernel support
#: (h ≈ 0.37 m) and beyond, where one air flow still carries objects alike
PAIR_EDGES = (0.0, 0.1, 0.2, 0.3, 0.5, 0.75, 1.0, 1.5)


def _pair_sums(x: np.ndarray, v: np.ndarray, edges: np.ndarray, sums: np.ndarray, counts: np.ndarray) -> None:
    """Add one instant's pairs (x, v: (n, 3)) to the per-bin sums of |Δv|² and counts."""
    from scipy.spatial import cKDTree

    if len(x) < 2:
        return
    pairs = cKDTree(x).query_pairs(float(edges[-1]), output_type="ndarray")
    if not len(pairs):
        return
    d = np.linalg.norm(x[pairs[:, 0]] - x[pairs[:, 1]], axis=1)
    dv = np.sum((v[pairs[:, 0]] - v[pairs[:, 1]]) ** 2, axis=1)
    b = np.searchsorted(edges, d, side="right") - 1
    ok = (b >= 0) & (b < len(edges) - 1)
    np.add.at(sums, b[ok], dv[ok])
    np.add.at(counts, b[ok], 1)


def _pair_result(edges: np.ndarray, sums: np.ndarray, counts: np.ndarray) -> dict:
    rms = [float(np.sqrt(s / c)) if c else None for s, c in zip(sums, counts)]
    return {"edges_m": [float(e) for e in edges], "rms_m_s": rms, "pairs": [int(c) for c in counts]}


def pair_velocity_differences(positions: np.ndarray, velocities: np.ndarray, live: np.ndarray | None = None,
                              edges=PAIR_EDGES) -> dict:
    """How differently objects at a given distance move at the same instant: the rms of |vᵢ − vⱼ|
    (m/s) over the pairs of objects live at the same frame whose distance falls in each bin of
    ``edges`` (m), with the pair counts.  positions, velocities: (frames, n, 3); live (frames, n)
    bool (default all).  One air flow carries nearby objects alike: in a smooth flow the rms falls
    toward 0 with the distance, while objects moving independently differ as much near as far."""
    X, V = np.asarray(positions, float), np.asarray(velocities, float)
    edges = np.asarray(edges, float)
    L = np.ones(X.shape[:2], bool) if live is None else np.asarray(live, bool)
    sums, counts = np.zeros(len(edges) - 1), np.zeros(len(edges) - 1, np.int64)
    for j in range(len(X)):
        _pair_sums(X[j, L[j]], V[j, L[j]], edges, sums, counts)
    return _pair_result(edges, sums, counts)


def database_pair_differences(db, edges=PAIR_EDGES) -> dict:
    """:func:`pair_velocity_differences` of a motion database's tracers: the pairs traced through the
    same simulation at the same frame (the segments put back where they were traced, velocities by
    central differences within each segment, two frames left out at each end)."""
    edges = np.asarray(edges, float)
    dt = 1.0 / float(db.fps)
    frames: dict = {}
    for g in db.groups:
        W = g.world()
        Vw = np.gradient(W, dt, axis=1)
        for i in range(g.n):
            sim, traj, first = (int(a) for a in g.source[i])
            for j in range(2, W.shape[1] - 2):
                frames.setdefault((sim, first + j), {})[traj] = (W[i, j], Vw[i, j])
    sums, counts = np.zeros(len(edges) - 1), np.zeros(len(edges) - 1, np.int64)
    for d in frames.values():
        pts = list(d.values())
        _pair_sums(np.array([p for p, _ in pts]), np.array([q for _, q in pts]), edges, sums, counts)
    return _pair_result(edges, sums, counts)

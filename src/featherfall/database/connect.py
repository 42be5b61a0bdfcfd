"""Connection costs between segments (§4, Eq. 1).

Two consecutive segments overlap by ``window`` frames: the tail window of the first
and the head window of the second.  The connection of segment ``b`` after segment ``a``
is the rigid transform M (rotation R, translation t) that best lays b's head window
onto a's tail window,

    argmin_M  sum_j || x1_j - M x2_j ||^2          (Eq. 1)

and its cost is the RMS residual of that fit (metres): how far the two windows differ
in shape and speed once rigidly aligned.  Two solvers:

``pca``     the paper's approximation: align the centroids and the principal axes of
            the two windows (trying the sign choices of the axes that keep a proper
            rotation and keeping the best).
``kabsch``  the exact least-squares rigid fit (SVD of the cross-covariance).

``vertical_only`` restricts R to rotations about the vertical (Y) axis, so a segment
that falls keeps falling after it is moved; the exact solution is then a 2D Kabsch fit
in the horizontal plane plus a vertical translation.
"""

from __future__ import annotations

import itertools

import numpy as np

_SIGNS = [np.diag(s) for s in itertools.product([1.0, -1.0], repeat=3) if np.prod(s) > 0]


def _yaw_rotation(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def fit_kabsch(target: np.ndarray, source: np.ndarray, *, vertical_only: bool = False):
    """Exact least-squares rigid fit R, t with R @ source_j + t ≈ target_j.

    target, source: (w, 3) metres.  Returns (R (3, 3), t (3,), rms residual m).
    """
    a, b = np.asarray(target, float), np.asarray(source, float)
    ca, cb = a.mean(0), b.mean(0)
    pa, pb = a - ca, b - cb
    if vertical_only:
        # maximise sum of (R pb) . pa over yaw: closed form from the horizontal cross terms
        sxx = np.sum(pb[:, 0] * pa[:, 0] + pb[:, 2] * pa[:, 2])
        sxz = np.sum(pb[:, 2] * pa[:, 0] - pb[:, 0] * pa[:, 2])
        r = _yaw_rotation(np.arctan2(sxz, sxx))
    else:
        u, _, vt = np.linalg.svd(pb.T @ pa)
        d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
        r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    t = ca - r @ cb
    res = a - (b @ r.T + t)
    return r, t, float(np.sqrt(np.mean(np.sum(res * res, axis=1))))


def _principal_axes(p: np.ndarray) -> np.ndarray:
    """Columns: principal axes of the centred points p (w, 3), largest variance first, proper frame."""
    _, _, vt = np.linalg.svd(p, full_matrices=True)
    e = vt.T
    if np.linalg.det(e) < 0:
        e[:, 2] *= -1
    return e


def fit_pca(target: np.ndarray, source: np.ndarray, *, vertical_only: bool = False):
    """The paper's approximate fit: align centroids and principal axes (§4).

    Same return as ``fit_kabsch``.  With ``vertical_only`` the horizontal principal axis
    of each window (the 2D PCA of its x, z coordinates) is aligned by a yaw.
    """
    a, b = np.asarray(target, float), np.asarray(source, float)
    ca, cb = a.mean(0), b.mean(0)
    pa, pb = a - ca, b - cb
    candidates = []
    if vertical_only:
        def main_yaw(p):
            h = p[:, [0, 2]]
            _, _, vt = np.linalg.svd(h, full_matrices=True)
            return np.arctan2(-vt[0, 1], vt[0, 0])  # yaw that takes +X onto the main horizontal axis
        base = main_yaw(pa) - main_yaw(pb)
        for flip in (0.0, np.pi):
            candidates.append(_yaw_rotation(base + flip))
    else:
        ea, eb = _principal_axes(pa), _principal_axes(pb)
        for s in _SIGNS:
            candidates.append(ea @ s @ eb.T)
    best = None
    for r in candidates:
        t = ca - r @ cb
        res = a - (b @ r.T + t)
        rms = float(np.sqrt(np.mean(np.sum(res * res, axis=1))))
        if best is None or rms < best[2]:
            best = (r, t, rms)
    return best


def connection_cost(tail: np.ndarray, head: np.ndarray, *, method: str = "pca", vertical_only: bool = False):
    """Eq. 1 for one pair: tail window of the first segment (w, 3), head window of the next (w, 3).

    Returns (R, t, cost): R @ head_j + t ≈ tail_j; cost = RMS residual, metres.
    """
    if method == "pca":
        return fit_pca(tail, head, vertical_only=vertical_only)
    if method == "kabsch":
        return fit_kabsch(tail, head, vertical_only=vertical_only)
    raise ValueError(f"connection method {method!r}: expected 'pca' or 'kabsch'")


def connection_table(segments: list[np.ndarray], window: int, *, method: str = "pca", vertical_only: bool = False,
                     threshold: float = np.inf):
    """The lookup table of §4 over representative segments.

    segments: list of (L_i, 3) arrays (any lengths >= window).  Entry [i, j] connects
    segment j after segment i.  Returns (cost (k, k) float64 with +inf where "not
    connectible" (cost > threshold), rotation (k, k, 3, 3), translation (k, k, 3)).
    """
    k = len(segments)
    cost = np.full((k, k), np.inf)
    rot = np.zeros((k, k, 3, 3))
    trans = np.zeros((k, k, 3))
    tails = [np.asarray(s[-window:], float) for s in segments]
    heads = [np.asarray(s[:window], float) for s in segments]
    for i in range(k):
        for j in range(k):
            r, t, c = connection_cost(tails[i], heads[j], method=method, vertical_only=vertical_only)
            rot[i, j], trans[i, j] = r, t
            if c <= threshold:
                cost[i, j] = c
    return cost, rot, trans

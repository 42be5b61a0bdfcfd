"""Segmentation of traced trajectories and grouping by length (§3.2).

A traced trajectory is an ``(n, 3)`` array of positions in metres, one row per
simulation frame.  §3.2 cuts every trajectory into motion units:

1. a discrete curvature is computed at every frame (:func:`curvature`);
2. high-curvature frames are *features*; cuts are placed only at local
   curvature minima outside features, so a feature is never split
   (:func:`cut_points`);
3. segments of roughly the same length form a group and are truncated to the
   group's exact length (:func:`group_segments`), so that each group can be
   compressed by one SVD basis (``compress.py``) and clustered by one tree
   (``tsvq.py``).

Boundary convention: :func:`cut_points` returns boundaries ``b`` (frame
indices, sorted, ``b[0] == 0`` and ``b[-1] == n - 1``); segment ``i`` covers
frames ``b[i] .. b[i+1]`` *inclusive*, so consecutive segments share their
boundary frame and a segment has ``b[i+1] - b[i] + 1`` frames.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Steps shorter than this (metres) count as "not moving": curvature 0 there.
MIN_STEP_M = 1e-9


def curvature(points: np.ndarray) -> np.ndarray:
    """Discrete curvature at every frame of a trajectory (§3.2).

    Parameters
    ----------
    points : (n, 3) array, metres, one row per frame.

    Returns
    -------
    (n,) array, 1/m.

    Formula: at an interior frame ``i`` with incoming step ``a = p[i] - p[i-1]``
    and outgoing step ``b = p[i+1] - p[i]``, let ``theta`` in ``[0, pi]`` be the
    turning angle between ``a`` and ``b``; then::

        kappa[i] = 2 sin(theta / 2) / ((|a| + |b|) / 2)

    This is exact (``1/r``) for points spaced evenly on a circle of radius
    ``r`` at any angular step, tends to ``theta / step`` for small angles, and
    grows monotonically with the turning angle up to a full reversal
    (``theta = pi``), so hairpin turns rank as the strongest features.
    Where either step is shorter than :data:`MIN_STEP_M` (a particle at
    rest) the curvature is 0.  The two end frames copy their neighbour's
    value; trajectories with fewer than 3 frames get all zeros.
    """
    p = np.asarray(points, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"curvature: points must be (n, 3), got {p.shape}")
    n = p.shape[0]
    kappa = np.zeros(n)
    if n < 3:
        return kappa
    a = p[1:-1] - p[:-2]
    b = p[2:] - p[1:-1]
    la = np.linalg.norm(a, axis=1)
    lb = np.linalg.norm(b, axis=1)
    moving = (la >= MIN_STEP_M) & (lb >= MIN_STEP_M)
    cross = np.linalg.norm(np.cross(a, b), axis=1)
    dot = np.einsum("ij,ij->i", a, b)
    theta = np.arctan2(cross, dot)
    inner = np.zeros(n - 2)
    inner[moving] = 2.0 * np.sin(0.5 * theta[moving]) / (0.5 * (la[moving] + lb[moving]))
    kappa[1:-1] = inner
    kappa[0] = kappa[1]
    kappa[-1] = kappa[-2]
    return kappa


def feature_mask(
    kappa: np.ndarray, *, feature_quantile: float = 0.75, min_feature_curvature: float = 0.0
) -> np.ndarray:
    """Boolean ``(n,)`` mask of feature frames (§3.2 "high curvature portions").

    A frame is a feature when its curvature is *strictly* above
    ``max(quantile(kappa, feature_quantile), min_feature_curvature)``.  The
    quantile makes the rule relative to each trajectory; the absolute floor
    (1/m, default 0) lets a caller stop near-straight trajectories from having
    noise-level wiggles marked as features.  A constant-curvature trajectory
    (line, circle) has no features.
    """
    k = np.asarray(kappa, dtype=float)
    if k.size == 0:
        return np.zeros(0, dtype=bool)
    threshold = max(float(np.quantile(k, feature_quantile)), float(min_feature_curvature))
    return k > threshold


def cut_candidates(kappa: np.ndarray, features: np.ndarray) -> np.ndarray:
    """Interior frames allowed as cuts: local curvature minima that are not features.

    ``kappa[i] <= kappa[i-1]`` and ``kappa[i] <= kappa[i+1]`` (non-strict, so
    every frame of a flat plateau such as a straight run qualifies) and
    ``features[i]`` is false.  Returns sorted frame indices in ``1 .. n-2``.
    """
    k = np.asarray(kappa, dtype=float)
    n = k.size
    if n < 3:
        return np.zeros(0, dtype=np.int64)
    inner = (k[1:-1] <= k[:-2]) & (k[1:-1] <= k[2:]) & ~np.asarray(features, bool)[1:-1]
    return np.flatnonzero(inner) + 1


def cut_points(
    kappa: np.ndarray,
    *,
    min_length: int,
    max_length: int,
    feature_quantile: float = 0.75,
    min_feature_curvature: float = 0.0,
) -> list[int]:
    """Segment boundaries of one trajectory (§3.2 "partitioning ... at points
    with locally minimal curvature").

    Parameters
    ----------
    kappa : (n,) curvature per frame, 1/m (from :func:`curvature`).
    min_length, max_length : wanted segment length range, frames (inclusive,
        counting both boundary frames).
    feature_quantile, min_feature_curvature : feature rule, see
        :func:`feature_mask`.

    Returns
    -------
    Sorted boundary frame indices ``b`` with ``b[0] == 0`` and
    ``b[-1] == n - 1`` (``[0]`` for one frame, ``[]`` for none); segment ``i``
    is frames ``b[i] .. b[i+1]`` inclusive (consecutive segments share a frame).

    Rule: interior boundaries are taken only from :func:`cut_candidates`
    (non-feature local minima), so no boundary lies inside a feature run.
    Among all subsets of candidates, a dynamic programme (exact optimum)
    chooses the boundaries that

    1. minimise the number of *lost frames*, :func:`lost_frames` summed over
       segments: 0 for a segment of ``min_length .. max_length`` frames, all
       ``L`` frames of a shorter one (grouping drops it), the ``L -
       max_length`` excess frames of a longer one (grouping truncates it);
       this is 0 whenever the candidates allow every segment in range; then
    2. minimise the sum of the curvature at the chosen cuts (normalised by the
       trajectory's peak curvature), which prefers the flattest minima and,
       among equally flat ones, fewer and therefore longer segments.

    Feature integrity is never traded for length.  Cost: O(c^2) for ``c``
    candidates (vectorised; about a millisecond for a few hundred frames).
    """
    k = np.asarray(kappa, dtype=float)
    n = k.size
    if min_length < 2 or max_length < min_length:
        raise ValueError(f"cut_points: need 2 <= min_length <= max_length, got {min_length}, {max_length}")
    if n == 0:
        return []
    if n == 1:
        return [0]
    feats = feature_mask(k, feature_quantile=feature_quantile, min_feature_curvature=min_feature_curvature)
    cand = cut_candidates(k, feats)
    peak = float(k.max())
    weight = k / peak if peak > 0 else np.zeros(n)
    big = float(n + 1)  # one lost frame outweighs any sum of cut weights (each <= 1)

    nodes = np.concatenate(([0], cand, [n - 1])).astype(np.int64)
    w = weight[nodes]
    w[-1] = 0.0
    cost = np.zeros(nodes.size)
    parent = np.zeros(nodes.size, dtype=np.int64)
    for j in range(1, nodes.size):
        lost = lost_frames(nodes[j] - nodes[:j] + 1, min_length=min_length, max_length=max_length)
        total = cost[:j] + big * lost
        i = int(np.argmin(total))
        cost[j] = total[i] + w[j]
        parent[j] = i
    out = [nodes.size - 1]
    while out[-1] != 0:
        out.append(int(parent[out[-1]]))
    return [int(nodes[i]) for i in out[::-1]]


def lost_frames(lengths, *, min_length: int, max_length: int) -> np.ndarray:
    """Frames a segment of each given length (frames) loses to grouping.

    0 inside ``[min_length, max_length]``; ``L`` below (the segment is
    dropped); ``L - max_length`` above (the excess is truncated).
    """
    L = np.asarray(lengths, dtype=np.int64)
    return np.where(L < min_length, L, np.maximum(L - max_length, 0))


@dataclass
class Segment:
    """One motion unit (§3.2): frames ``start .. start + length - 1`` of a trajectory.

    trajectory : index of the source trajectory in the list given to
        :func:`segment_trajectories`.
    start : first frame index within the trajectory (inclusive).
    length : number of frames.
    """

    trajectory: int
    start: int
    length: int

    @property
    def stop(self) -> int:
        """One past the last frame (``start + length``)."""
        return self.start + self.length

    def take(self, trajectories: list[np.ndarray]) -> np.ndarray:
        """The segment's positions, ``(length, 3)`` metres (a view, not a copy)."""
        return trajectories[self.trajectory][self.start : self.stop]


def segment_trajectories(
    trajectories: list[np.ndarray],
    *,
    min_length: int,
    max_length: int,
    feature_quantile: float = 0.75,
    min_feature_curvature: float = 0.0,
) -> list[Segment]:
    """Cut every trajectory (each ``(n_t, 3)`` metres) into segments (§3.2).

    Uses :func:`curvature` then :func:`cut_points`; consecutive segments of a
    trajectory share their boundary frame.  Trajectories with fewer than 2
    frames give no segments.  Segments are listed by trajectory, then start.
    """
    out: list[Segment] = []
    for t, traj in enumerate(trajectories):
        kappa = curvature(traj)
        b = cut_points(
            kappa,
            min_length=min_length,
            max_length=max_length,
            feature_quantile=feature_quantile,
            min_feature_curvature=min_feature_curvature,
        )
        for s, e in zip(b[:-1], b[1:]):
            out.append(Segment(trajectory=t, start=int(s), length=int(e - s + 1)))
    return out


def group_segments(segments: list[Segment], *, group_lengths: list[int]) -> dict[int, list[Segment]]:
    """Group segments by length and truncate each to its group's length (§3.2).

    Each segment goes to the largest group length ``g <= segment.length`` and
    is truncated to exactly ``g`` frames by keeping its start and dropping
    frames from the end (the truncated segment is a prefix of the original).
    Segments shorter than the smallest group length are dropped.

    Returns ``{g: [truncated segments]}`` with keys in ascending order and
    only for groups that received at least one segment; input order is kept
    within a group.
    """
    lengths = sorted({int(g) for g in group_lengths})
    if not lengths or lengths[0] < 1:
        raise ValueError(f"group_segments: group lengths must be positive, got {group_lengths}")
    arr = np.asarray(lengths)
    groups: dict[int, list[Segment]] = {}
    for seg in segments:
        i = int(np.searchsorted(arr, seg.length, side="right")) - 1
        if i < 0:
            continue
        g = lengths[i]
        groups.setdefault(g, []).append(Segment(seg.trajectory, seg.start, g))
    return {g: groups[g] for g in lengths if g in groups}


def default_group_lengths(min_length: int, max_length: int, n_groups: int) -> list[int]:
    """Group lengths (frames) spaced geometrically from ``min_length`` to ``max_length``.

    Geometric spacing bounds the share of frames lost to truncation by the
    same ratio in every group.  Values are rounded to ints and de-duplicated,
    so fewer than ``n_groups`` may come back for a narrow range; one group
    gives ``[min_length]`` (every in-range segment kept, truncated to the minimum).
    """
    if n_groups < 1 or min_length < 1 or max_length < min_length:
        raise ValueError("default_group_lengths: need n_groups >= 1 and 1 <= min_length <= max_length")
    g = np.rint(np.geomspace(min_length, max_length, n_groups)).astype(int)
    return sorted({int(v) for v in g})

"""The planner's view of a motion database (§4): top-level representatives, the
connection-cost table and the cluster subtrees used for refinement.

A *placement* puts a canonical segment c (L, 3) into the world by a rigid transform
(R, t): world = c @ R.T + t.  Connecting segment j after segment i places j with
T_j = T_i ∘ M_ij, where M_ij is the table's transform (its head window onto i's tail).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from ..database.connect import connection_cost, connection_table
from ..database.store import MotionDatabase

#: frames of the assembly's end-velocity bumps (``assemble.correct_ends``): half a second — a leaf
#: let go from rest reaches its terminal speed in about a quarter of one (τ = V_t / 2g = 61 ms)
START_RAMP_FRAMES = 15


@dataclass
class SegmentLibrary:
    """Arrays over the k top-level representatives of a database.

    shapes: list of k canonical (L_i, 3) arrays, metres; lengths (k,) int;
    annotations: list of k (L_i,) uint8; cost (k, k) m (+inf: not connectible);
    rot (k, k, 3, 3), trans (k, k, 3): M_ij; window: overlap in frames;
    group (k,), node (k,): where each representative sits in the database's trees;
    end_pos (k, k, 3): j's last point in i's frame after connection (R_ij c_j[-1] + t_ij);
    fps: frames per second of the database; speed: median speed of the representatives, m/s;
    descent (3,): the 10th, 50th and 90th percentile over the database's segments of their mean
    descent speed (m/s, start to end over the segment's duration); drift (3,): the same of their
    mean horizontal speed (m/s) — the style's range, what :meth:`natural_frames` and the planner's
    check of the constraints' timing read; frame_speed: the median speed over all the
    database's segment frames, m/s (the style's own pace).
    """

    db: MotionDatabase
    shapes: list[np.ndarray]
    lengths: np.ndarray
    annotations: list[np.ndarray]
    cost: np.ndarray
    rot: np.ndarray
    trans: np.ndarray
    window: int
    vertical_only: bool
    group: np.ndarray
    node: np.ndarray
    end_pos: np.ndarray
    start_pos: np.ndarray
    fps: float
    speed: float
    descent: np.ndarray
    drift: np.ndarray
    frame_speed: float = 0.0

    @classmethod
    def from_database(cls, db: MotionDatabase) -> "SegmentLibrary":
        conn = db.meta.get("connection")
        if conn is None:  # a database built before the table existed: compute it now
            shapes, group, node = [], [], []
            for gi, g in enumerate(db.groups):
                for nd in g.tree.top_level_:
                    shapes.append(g.canonical(int(g.tree.node_representative_[nd]))[0])
                    group.append(gi)
                    node.append(int(nd))
            window, vertical = 5, db.style != "streamline"
            cost, rot, trans = connection_table(shapes, window, vertical_only=vertical, threshold=0.05)
            group, node = np.array(group), np.array(node)
        else:
            group = db.array("connect/rep_group").astype(int)
            node = db.array("connect/rep_node").astype(int)
            segs = db.array("connect/rep_segment").astype(int)
            shapes = [db.groups[g].canonical(s)[0] for g, s in zip(group, segs)]
            cost = db.array("connect/cost")
            rot = db.array("connect/rotation").astype(float)
            trans = db.array("connect/translation").astype(float)
            window, vertical = int(conn["window"]), bool(conn["vertical_only"])
        anns = []
        for g, nd in zip(group, node):
            seg = int(db.groups[g].tree.node_representative_[nd])
            anns.append(db.groups[g].annotation[seg])
        last = np.stack([s[-1] for s in shapes])  # (k, 3)
        first_in_parent = np.stack([s[0] for s in shapes])
        end_pos = np.einsum("ijab,jb->ija", rot, last) + trans
        start_pos = np.einsum("ijab,jb->ija", rot, first_in_parent) + trans
        speeds = np.concatenate([np.linalg.norm(np.diff(s, axis=0), axis=1) for s in shapes]) * db.fps
        descent, drift, frame_speed = segment_speed_ranges(db)
        return cls(db, shapes, np.array([len(s) for s in shapes]), anns, cost, rot, trans, window, vertical,
                   group, node, end_pos, start_pos, db.fps, float(np.median(speeds)), descent, drift, frame_speed)

    def natural_frames(self, start: np.ndarray, goal: np.ndarray, start_velocity=None,
                       ramp_frames: int = START_RAMP_FRAMES) -> int | None:
        """Frames the style takes from ``start`` down to ``goal``: the drop at the style's median
        descent speed or the horizontal distance at its 90th-percentile drift, whichever takes
        longer, plus half of the assembly's start ramp (``ramp_frames``, the Hermite bump that
        brings the path from ``start_velocity`` to the segments' speed) for the share of the
        style's speed the start lacks; None when ``goal`` is not below ``start``."""
        d = np.asarray(goal, float) - np.asarray(start, float)
        drop = -float(d[1])
        if drop <= 0:
            return None
        seconds = max(drop / max(float(self.descent[1]), 1e-6), float(np.hypot(d[0], d[2])) /
                      max(float(self.drift[2]), 1e-6))
        v0 = 0.0 if start_velocity is None else float(np.linalg.norm(start_velocity))
        lack = max(0.0, 1.0 - v0 / max(self.frame_speed, 1e-6))
        return int(np.ceil(seconds * self.fps + 0.5 * ramp_frames * lack))

    @cached_property
    def style_reference(self):
        """The plausibility reference's score (:class:`featherfall.motion.plausibility.StyleScore`)
        of the database's own trajectories (:func:`featherfall.motion.plausibility.database_reference`,
        kept on disk between runs) that :meth:`style_deficit` scores candidate paths with."""
        from ..motion.plausibility import StyleScore, database_reference

        return StyleScore(database_reference(str(self.db.path)).samples)

    def style_deficit(self, paths: list[np.ndarray], ground: float) -> float:
        """How far paths ((frames, 3) m each; their samples pooled) are from the style, in units
        of the plausibility goals (:class:`featherfall.motion.plausibility.StyleScore`): at most 1
        where the paths alone would meet every goal, 0 without an airborne frame."""
        from ..motion.plausibility import Samples, object_samples

        s = Samples.pooled([object_samples(np.asarray(p, float), self.fps, ground) for p in paths])
        return self.style_reference.of_samples(s)

    @property
    def k(self) -> int:
        return len(self.shapes)

    def members(self, rep: int) -> tuple[int, np.ndarray]:
        """(group index, segment indices) of the cluster subtree under representative ``rep``."""
        g = int(self.group[rep])
        return g, self.db.groups[g].tree.subtree_segments(int(self.node[rep]))

    def continuity(self, prev_tail: np.ndarray | None, cand: np.ndarray, next_head: np.ndarray | None) -> float:
        """Connection costs of a candidate canonical segment with its neighbours' windows (§4 refinement)."""
        w = self.window
        c = 0.0
        if prev_tail is not None:
            c += connection_cost(prev_tail, cand[:w], method="kabsch", vertical_only=self.vertical_only)[2]
        if next_head is not None:
            c += connection_cost(cand[-w:], next_head, method="kabsch", vertical_only=self.vertical_only)[2]
        return c


def segment_speed_ranges(db: MotionDatabase) -> tuple[np.ndarray, np.ndarray, float]:
    """(descent (3,), drift (3,), speed): 10th, 50th and 90th percentiles over every segment of the
    database of its mean descent speed and of its mean horizontal speed, m/s (start to end over
    its duration; the canonical frame keeps heights and horizontal distances), and the median
    speed over all their frames, m/s."""
    des, hor, spd = [], [], []
    for g in db.groups:
        c = g.canonical()
        chord = c[:, -1] - c[:, 0]
        T = (g.length - 1) / db.fps
        des.append(-chord[:, 1] / T)
        hor.append(np.hypot(chord[:, 0], chord[:, 2]) / T)
        spd.append(np.linalg.norm(np.diff(c, axis=1), axis=2).ravel() * db.fps)
    des, hor = np.concatenate(des), np.concatenate(hor)
    return np.percentile(des, [10, 50, 90]), np.percentile(hor, [10, 50, 90]), float(np.median(np.concatenate(spd)))

"""The planner's view of a motion database (§4): top-level representatives, the
connection-cost table and the cluster subtrees used for refinement.

A *placement* puts a canonical segment c (L, 3) into the world by a rigid transform
(R, t): world = c @ R.T + t.  Connecting segment j after segment i places j with
T_j = T_i ∘ M_ij, where M_ij is the table's transform (its head window onto i's tail).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..database.connect import connection_cost, connection_table
from ..database.store import MotionDatabase


@dataclass
class SegmentLibrary:
    """Arrays over the k top-level representatives of a database.

    shapes: list of k canonical (L_i, 3) arrays, metres; lengths (k,) int;
    annotations: list of k (L_i,) uint8; cost (k, k) m (+inf: not connectible);
    rot (k, k, 3, 3), trans (k, k, 3): M_ij; window: overlap in frames;
    group (k,), node (k,): where each representative sits in the database's trees;
    end_pos (k, k, 3): j's last point in i's frame after connection (R_ij c_j[-1] + t_ij);
    fps: frames per second of the database; speed: median speed of the representatives, m/s.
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
        return cls(db, shapes, np.array([len(s) for s in shapes]), anns, cost, rot, trans, window, vertical,
                   group, node, end_pos, start_pos, db.fps, float(np.median(speeds)))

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

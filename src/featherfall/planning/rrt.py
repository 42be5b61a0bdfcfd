"""Stylistic bidirectional RRT over database segments (§4).

Two trees grow, one forward in time from the source, one backward from the
destination.  Every branch is a top-level representative segment of the database,
rigidly placed so that it connects to its parent branch through the connection
table (Eq. 1).  Planning happens in spacetime: a node has a position and a frame,
seed points are drawn in domain x frames, and the distance between them weighs a
frame by the database's typical speed, so a chain that reaches the destination
also reaches it at the right time (retiming then only has to absorb a little).

Node conventions (both trees): ``pos`` is the free end of the node's branch (the end
of a forward branch, the start of a backward branch), ``frame`` the frame of that end,
``rep`` the branch's representative (-1 at a root) and (R, t) its placement.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from .extend import ROOT, best_join, extend_core
from .library import SegmentLibrary
from .problem import PortionProblem

REACHED, BEST_EFFORT, FAILED = "reached", "best_effort", "failed"


def yaw(theta) -> np.ndarray:
    """Rotation(s) about +Y: a float gives (3, 3), an array (n,) gives (n, 3, 3)."""
    th = np.asarray(theta, float)
    c, s = np.cos(th), np.sin(th)
    out = np.zeros(th.shape + (3, 3))
    out[..., 0, 0], out[..., 0, 2], out[..., 1, 1], out[..., 2, 0], out[..., 2, 2] = c, s, 1.0, -s, c
    return out


class _Tree:
    """Growable arrays of nodes."""

    def __init__(self, pos, frame, window, cap=256):
        self.win = np.zeros((cap, window, 3))
        self.pos = np.zeros((cap, 3))
        self.frame = np.zeros(cap)
        self.rep = np.full(cap, -1, np.int64)
        self.R = np.zeros((cap, 3, 3))
        self.t = np.zeros((cap, 3))
        self.parent = np.full(cap, -1, np.int64)
        self.n = 0
        self.add(pos, frame, -1, np.eye(3), np.asarray(pos, float), -1, np.repeat(np.asarray(pos, float)[None],
                                                                                 window, 0))

    def add(self, pos, frame, rep, R, t, parent, win) -> int:
        if self.n == len(self.frame):
            for name in ("win", "pos", "frame", "rep", "R", "t", "parent"):
                a = getattr(self, name)
                setattr(self, name, np.concatenate([a, np.zeros_like(a) if name != "rep" and name != "parent"
                                                    else np.full_like(a, -1)]))
        i = self.n
        self.pos[i], self.frame[i], self.rep[i], self.R[i], self.t[i], self.parent[i] = pos, frame, rep, R, t, parent
        self.win[i] = win
        self.n += 1
        return i

    def chain(self, i: int) -> list[int]:
        out = []
        while i > 0:
            out.append(i)
            i = int(self.parent[i])
        return out[::-1]  # root's child first


@dataclass
class RRTResult:
    """Outcome of one portion: the chain of placed representatives, start to goal.

    placements: list of (rep, R (3, 3), t (3,)) in time order; status; branches grown;
    connection_cost (the best cost between the trees, metres-equivalent); seconds.
    """

    placements: list[tuple[int, np.ndarray, np.ndarray]]
    status: str
    branches: int
    connection_cost: float
    seconds: float
    notes: list[str] = field(default_factory=list)


class StylisticRRT:
    """The planner of §4.  ``plan(problem)`` returns an RRTResult; deterministic for a seed."""

    def __init__(self, library: SegmentLibrary, *, goal_bias: float = 0.15, root_yaws: int = 8,
                 candidates_tried: int = 4, time_weight: float = 0.5,
                 connect_steps: int = 3, tube_bias: float = 0.6, tube_width: float = 0.3):
        self.lib = library
        self.goal_bias = goal_bias
        self.tube_bias = tube_bias
        self.tube_width = tube_width
        self.falling = library.vertical_only  # the styles with gravity (feather, leaf)
        self.height_spread = 0.3  # m
        self.root_yaws = root_yaws
        self.candidates_tried = candidates_tried
        self.time_weight = time_weight
        self.connect_steps = connect_steps
        self.metres_per_frame = library.speed / library.fps
        self._last = np.stack([sh[-1] for sh in library.shapes])
        # the connection table as flat arrays for the compiled extension step (extend.py): for
        # representative k, the representatives that may follow it (succ) and precede it (pred)
        finite = np.isfinite(library.cost)
        csr = lambda rows: (np.concatenate([[0], np.cumsum(rows.sum(axis=1))]).astype(np.int64),
                            np.nonzero(rows)[1].astype(np.int64))
        self._succ_csr = csr(finite)
        self._pred_csr = csr(finite.T)
        self._shape_ptr = np.concatenate([[0], np.cumsum(library.lengths)]).astype(np.int64)
        self._shape_pts = np.ascontiguousarray(np.concatenate(library.shapes), dtype=float)
        self._lib_arrays = tuple(np.ascontiguousarray(a, dtype=float) for a in
                                 (library.rot, library.trans, library.end_pos))
        self._lengths = np.ascontiguousarray(library.lengths, dtype=np.int64)

    # -- placement helpers -------------------------------------------------------------------
    def _world(self, rep: int, R: np.ndarray, t: np.ndarray) -> np.ndarray:
        return self.lib.shapes[rep] @ R.T + t

    def _root_placements(self, rng):
        """At a root every representative at ``root_yaws`` evenly spaced yaws (random offset):
        reps (k·y,), rotations (k·y, 3, 3), and each rotated segment's last point (k·y, 3)."""
        k, y = self.lib.k, self.root_yaws
        reps = np.repeat(np.arange(k), y)
        R = yaw(rng.uniform(0, 2 * np.pi) + 2 * np.pi * np.tile(np.arange(y), k) / y)
        return reps, R, np.matmul(R, self._last[reps][:, :, None])[:, :, 0]

    def _root_candidates(self, tree: _Tree, i: int, forward: bool, rng):
        """Placements of the first branch at root i (every representative at ``root_yaws`` yaws,
        drawn from ``rng``): reps, free-end positions, free-end frames, rotations, translations.
        A forward branch starts at the root, a backward one ends there."""
        reps, R, last = self._root_placements(rng)
        if forward:
            t = np.repeat(tree.pos[i][None], len(reps), 0)
            return reps, last + t, tree.frame[i] + self.lib.lengths[reps] - 1, R, t
        t = tree.pos[i][None] - last
        return reps, t, tree.frame[i] - (self.lib.lengths[reps] - 1), R, t

    # -- the planner ---------------------------------------------------------------------------
    def plan(self, prob: PortionProblem) -> RRTResult:
        t0 = time.perf_counter()
        rng = np.random.default_rng(prob.seed)
        lib, ws = self.lib, prob.workspace
        fwd = _Tree(prob.start, prob.start_frame, lib.window)
        bwd = _Tree(prob.goal, prob.goal_frame, lib.window)
        slack = max(10, 0.25 * prob.frames)  # frames a chain may over- or undershoot before retiming
        lo = ws.lower + ws.clearance
        hi = ws.upper - ws.clearance
        lo = np.array([lo[0], ws.lower[1] + ws.ground_clearance, lo[2]])
        best = (np.inf, 0, 0)  # cost, forward node, backward node
        mpf = self.metres_per_frame
        branches = 0
        # the straight way blocked (a wall between start and goal): explore more, the tube less
        tube_bias = self.tube_bias if ws.valid_polyline(np.stack([prob.start, prob.goal])) \
            else self.tube_bias / 3
        d = prob.goal - prob.start
        tube_sd = self.tube_width + 0.25 * float(np.hypot(d[0], d[2]))
        tube_scale = np.array([1.0, 0.5, 1.0])

        tw = self.time_weight / prob.frames  # metres per frame of duration mismatch

        def consider(tree_new, idx, other, forward):
            nonlocal best
            c, j = best_join(other.pos, other.frame, other.rep, other.win, other.n, tree_new.pos[idx],
                             float(tree_new.frame[idx]), int(tree_new.rep[idx]), tree_new.win[idx], forward, tw)
            if c < best[0]:
                best = (float(c), idx, int(j)) if forward else (float(c), int(j), idx)

        consider(fwd, 0, bwd, True)  # a start already at the goal

        step = max(ws.clearance / 2, 1e-3)  # the workspace's dense-check spacing
        geo = (step, ws.lower, ws.upper, float(ws.clearance), float(ws.ground_clearance), ws._boxes, ws._cyls)
        rot, trans, end_pos = self._lib_arrays
        R_out, t_out, end_out = np.empty((3, 3)), np.empty(3), np.empty(3)
        pts_out = np.empty((int(lib.lengths.max()), 3))

        def extend(tree, other, forward, seed, seed_frame):
            """Grow ``tree`` by one branch toward (seed, seed_frame); returns the new node or -1."""
            ptr, idx = self._succ_csr if forward else self._pred_csr
            bound = prob.goal_frame + slack if forward else prob.start_frame - slack
            node, rep, frame, length = extend_core(
                tree.pos, tree.frame, tree.rep, tree.R, tree.t, tree.n, seed,
                float(seed_frame), mpf, forward, float(bound), rot, trans, end_pos, self._lengths,
                lib.window, ptr, idx, self._shape_ptr, self._shape_pts, self.candidates_tried, *geo,
                R_out, t_out, end_out, pts_out)
            if rep == ROOT:
                return extend_root(tree, other, forward, seed, seed_frame, node)
            if rep < 0:
                return -1
            pts = pts_out[:length]
            win = pts[-lib.window:] if forward else pts[:lib.window]
            i = tree.add(end_out.copy(), frame, rep, R_out.copy(), t_out.copy(), node, win.copy())
            consider(tree, i, other, forward)
            return i

        def extend_root(tree, other, forward, seed, seed_frame, node):
            """A branch from a root (the nearest node ``node``): placements at random yaws, drawn
            from the random stream; a root always counts as progress."""
            reps, ends, frames, R, t = self._root_candidates(tree, node, forward, rng)
            ok_time = frames <= prob.goal_frame + slack if forward else frames >= prob.start_frame - slack
            dd = np.sum((ends - seed) ** 2, axis=1) + (mpf * (frames - seed_frame)) ** 2
            dd[~ok_time] = np.inf
            for c in np.argsort(dd)[: self.candidates_tried]:
                if not np.isfinite(dd[c]):
                    break
                pts = self._world(reps[c], R[c], t[c])
                if prob.workspace.valid_polyline(pts):
                    win = pts[-lib.window:] if forward else pts[:lib.window]
                    idx = tree.add(ends[c], frames[c], reps[c], R[c], t[c], node, win)
                    consider(tree, idx, other, forward)
                    return idx
            return -1

        iteration = 0
        while True:
            if best[0] <= prob.threshold or branches >= prob.max_branches or \
                    time.perf_counter() - t0 > prob.time_limit:
                break
            iteration += 1
            forward = iteration % 2 == 1
            tree, other = (fwd, bwd) if forward else (bwd, fwd)
            r = rng.uniform()
            if r < self.goal_bias:
                j = int(rng.integers(other.n))
                seed, seed_frame = other.pos[j], other.frame[j]
            elif r < self.goal_bias + tube_bias:
                # near the straight spacetime line from start to goal: the direct way the style
                # would fall, Gaussian about it (tube_width plus a quarter of the horizontal distance)
                u = rng.uniform()
                line = (1 - u) * prob.start + u * prob.goal
                seed = np.minimum(np.maximum(line + rng.normal(0.0, tube_sd, 3) * tube_scale, lo), hi)
                seed_frame = prob.start_frame + u * (prob.goal_frame - prob.start_frame)
            else:
                seed = lo + (hi - lo) * rng.random(3)  # rng.uniform(lo, hi), bit for bit, without its overhead
                seed_frame = rng.uniform(prob.start_frame, prob.goal_frame)
                if self.falling:
                    # a falling style explores sideways, not upwards: the seed's height follows the
                    # straight descent from start to goal at the seed's time (± height_spread)
                    u = (seed_frame - prob.start_frame) / max(prob.goal_frame - prob.start_frame, 1)
                    y = (1 - u) * prob.start[1] + u * prob.goal[1] + rng.normal(0.0, self.height_spread)
                    seed[1] = min(max(y, lo[1]), hi[1])
            idx = extend(tree, other, forward, seed, seed_frame)
            if idx < 0:
                continue
            branches += 1
            # connect heuristic (after RRT-Connect): the other tree greedily grows toward the new node
            target, target_frame = tree.pos[idx].copy(), tree.frame[idx]
            for _ in range(self.connect_steps):
                if best[0] <= prob.threshold:
                    break
                j = extend(other, tree, not forward, target, target_frame)
                if j < 0:
                    break
                branches += 1
        seconds = time.perf_counter() - t0
        cost, fi, bi = best
        if not np.isfinite(cost):
            # best effort: the forward chain that came nearest the goal
            near = int(np.argmin(np.linalg.norm(fwd.pos[:fwd.n] - prob.goal, axis=1)))
            chain = [(int(fwd.rep[i]), fwd.R[i].copy(), fwd.t[i].copy()) for i in fwd.chain(near)]
            return RRTResult(chain, FAILED, branches, float("inf"), seconds)
        placements = [(int(fwd.rep[i]), fwd.R[i].copy(), fwd.t[i].copy()) for i in fwd.chain(fi)]
        placements += [(int(bwd.rep[i]), bwd.R[i].copy(), bwd.t[i].copy()) for i in bwd.chain(bi)[::-1]]
        status = REACHED if cost <= prob.threshold else BEST_EFFORT
        return RRTResult(placements, status, branches, cost, seconds)

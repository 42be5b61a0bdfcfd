"""The inner steps of the stylistic RRT (``StylisticRRT.plan``'s ``extend`` and ``consider``) as
Numba calls: growing a tree by one branch, and the cheapest join of a new node with the other tree.

Growing a tree by one branch toward a seed: the node nearest the seed in spacetime, every
database segment that can follow it (forward tree) or precede it (backward tree) placed by the
connection table, the candidates ordered by how near their free end comes to the seed, and the
first few tried against the workspace (a dense check of the placed segment).  The planner calls
it some 17 000 times for a maze; as NumPy on small arrays each call cost ~90 µs of interpreter
overhead, here a few.  A node at a root (no branch yet) is left to the caller, whose placements
draw from the random stream.

The arithmetic is that of the NumPy formulas they replace, written out: products of 3-vectors and
3 × 3 matrices, means and norms summed in index order, so the plans are bit for bit those of the
NumPy formulas (tests/test_planning.py compares the two on random trees).
"""
from __future__ import annotations

import numba as nb
import numpy as np

from ..geometry import _polyline_margin

ROOT = -2   # the nearest node is a root: the caller places the first branch
NONE = -1   # no candidate made progress and was valid


@nb.njit(cache=True)
def _placement(forward, Rn, tn, k, r, rot, trans, R_out, t_out):
    # forward: T_j = T_i ∘ M_ij (R = R_i R_ij, t = R_i t_ij + t_i);
    # backward: the segment r that ends where node's branch k starts (R = R_k R_rk^T, t = t_k - R t_rk)
    if forward:
        for a in range(3):
            for b in range(3):
                R_out[a, b] = Rn[a, 0] * rot[k, r, 0, b] + Rn[a, 1] * rot[k, r, 1, b] + Rn[a, 2] * rot[k, r, 2, b]
            t_out[a] = (trans[k, r, 0] * Rn[a, 0] + trans[k, r, 1] * Rn[a, 1] + trans[k, r, 2] * Rn[a, 2]) + tn[a]
    else:
        for a in range(3):
            for b in range(3):
                R_out[a, b] = Rn[a, 0] * rot[r, k, b, 0] + Rn[a, 1] * rot[r, k, b, 1] + Rn[a, 2] * rot[r, k, b, 2]
        for a in range(3):
            t_out[a] = tn[a] - (R_out[a, 0] * trans[r, k, 0] + R_out[a, 1] * trans[r, k, 1]
                                + R_out[a, 2] * trans[r, k, 2])


@nb.njit(cache=True)
def extend_core(pos, frame, rep, R, t, n, seed, seed_frame, mpf, forward, frame_bound,
                rot, trans, end_pos, lengths, window, nbr_ptr, nbr_idx, shp_ptr, shp_pts, tried,
                step, lo, hi, clearance, ground_clearance, boxes, cyls, R_out, t_out, end_out, pts_out):
    """One extension of a tree toward (seed, seed_frame).

    Returns (node, rep, frame, length): the nearest node; the chosen segment (``ROOT`` when the
    node is a root, ``NONE`` when no candidate was taken); its free end's frame; its number of
    points.  On success R_out, t_out, end_out and pts_out[:length] hold the placement, the free
    end and the placed points."""
    sx, sy, sz = seed[0], seed[1], seed[2]
    node = 0
    dn = np.inf
    for i in range(n):
        dx = pos[i, 0] - sx
        dy = pos[i, 1] - sy
        dz = pos[i, 2] - sz
        df = mpf * (frame[i] - seed_frame)
        d = dx * dx + dy * dy + dz * dz + df * df
        if d < dn:
            dn = d
            node = i
    k = rep[node]
    if k < 0:
        return node, ROOT, 0.0, 0
    Rn = R[node]
    tn = t[node]
    a0, a1 = nbr_ptr[k], nbr_ptr[k + 1]
    m = a1 - a0
    if m == 0:
        return node, NONE, 0.0, 0
    dd = np.empty(m)
    fr = np.empty(m)
    ends = np.empty((m, 3))
    Rc = np.empty((3, 3))
    tc = np.empty(3)
    for j in range(m):
        r = nbr_idx[a0 + j]
        if forward:
            f = frame[node] + lengths[r] - window
            ok = f <= frame_bound
            e0 = (end_pos[k, r, 0] * Rn[0, 0] + end_pos[k, r, 1] * Rn[0, 1] + end_pos[k, r, 2] * Rn[0, 2]) + tn[0]
            e1 = (end_pos[k, r, 0] * Rn[1, 0] + end_pos[k, r, 1] * Rn[1, 1] + end_pos[k, r, 2] * Rn[1, 2]) + tn[1]
            e2 = (end_pos[k, r, 0] * Rn[2, 0] + end_pos[k, r, 1] * Rn[2, 1] + end_pos[k, r, 2] * Rn[2, 2]) + tn[2]
        else:
            f = frame[node] - (lengths[r] - window)
            ok = f >= frame_bound
            _placement(False, Rn, tn, k, r, rot, trans, Rc, tc)
            e0, e1, e2 = tc[0], tc[1], tc[2]
        fr[j] = f
        ends[j, 0] = e0
        ends[j, 1] = e1
        ends[j, 2] = e2
        if ok:
            df = mpf * (f - seed_frame)
            dd[j] = (e0 - sx) ** 2 + (e1 - sy) ** 2 + (e2 - sz) ** 2 + df * df
        else:
            dd[j] = np.inf
    taken = np.zeros(m, np.bool_)
    for _ in range(min(tried, m)):
        # the next nearest candidate (the lower index among equals)
        c = -1
        best = np.inf
        for j in range(m):
            if not taken[j] and (c < 0 or dd[j] < best):
                c = j
                best = dd[j]
        taken[c] = True
        if not np.isfinite(best):
            break
        if dn <= best and n > 1:
            break  # no progress toward the seed
        r = nbr_idx[a0 + c]
        _placement(forward, Rn, tn, k, r, rot, trans, Rc, tc)
        p0, p1 = shp_ptr[r], shp_ptr[r + 1]
        L = p1 - p0
        for q in range(L):
            for a in range(3):
                pts_out[q, a] = (shp_pts[p0 + q, 0] * Rc[a, 0] + shp_pts[p0 + q, 1] * Rc[a, 1]
                                 + shp_pts[p0 + q, 2] * Rc[a, 2]) + tc[a]
        if _polyline_margin(pts_out[:L], step, lo, hi, clearance, ground_clearance, boxes, cyls) >= 0.0:
            R_out[:, :] = Rc
            t_out[:] = tc
            end_out[:] = ends[c]
            return node, r, fr[c], L
    return node, NONE, 0.0, 0


@nb.njit(cache=True)
def best_join(pos, frame, rep, win, n, q_pos, q_frame, q_rep, q_win, q_forward, tw):
    """The cheapest join between a new node (q_*: position, frame, segment, window) of one tree
    and the n nodes of the other; q_forward: the new node is the forward tree's.  Returns
    (cost, index), the lower index among equal costs (+inf, 0 when no pair can join).

    Two branches join by overlapping the forward branch's tail window with the backward
    branch's head window.  Their difference D (w, 3) splits into a mean offset (a gap the
    assembly closes) and a residual (a change of shape, direction or speed that no shift
    removes): cost = rms(D - mean D) + |mean D| + tw × frame mismatch, tw the planner's metres
    per frame of duration mismatch.  A root joins by its point alone (start -> first segment,
    last segment -> goal); two roots do not join."""
    w = win.shape[1]
    best = np.inf
    bj = 0
    mean = np.empty(3)
    for j in range(n):
        if q_forward:
            rf, rb = q_rep, rep[j]
            ff, fb = q_frame, frame[j]
        else:
            rf, rb = rep[j], q_rep
            ff, fb = frame[j], q_frame
        if rf >= 0 and rb >= 0:
            for a in range(3):
                s = 0.0
                for r in range(w):
                    s += (q_win[r, a] - win[j, r, a]) if q_forward else (win[j, r, a] - q_win[r, a])
                mean[a] = s / w
            ss = 0.0
            for r in range(w):
                e = 0.0
                for a in range(3):
                    d = ((q_win[r, a] - win[j, r, a]) if q_forward else (win[j, r, a] - q_win[r, a])) - mean[a]
                    e += d * d
                ss += e
            m2 = mean[0] * mean[0] + mean[1] * mean[1] + mean[2] * mean[2]
            c = np.sqrt(ss / w) + np.sqrt(m2) + tw * abs(fb - (ff - (w - 1)))
        elif rf >= 0 or rb >= 0:
            d0 = q_pos[0] - pos[j, 0]
            d1 = q_pos[1] - pos[j, 1]
            d2 = q_pos[2] - pos[j, 2]
            if not q_forward:
                d0, d1, d2 = -d0, -d1, -d2
            c = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2) + tw * abs(fb - ff)
        else:
            c = np.inf
        if c < best:
            best = c
            bj = j
    return best, bj

"""Benchmark: the SPH forward frame step of the spacetime optimisation
(:func:`featherfall.sph.adjoint.frame_trajectory`) on the paper-scale problem, current code
against the previous one (two-pass neighbour search, serial pair sums, NumPy wall and rigid
helpers).

Problem: ``scenes/letters25.toml`` with its plan (``--plan``, or planned afresh: ``paper_problem.py``),
gas spacing 4/14 m (2744 gas + 125 object particles, plus wall ghosts), states ``X0[f], V0[f]``
of a few frames. The previous neighbour search is copied below; the previous pair sums are the
serial references kept in :mod:`featherfall.sph.forces`; the previous NumPy forward helpers
(mirror ghosts, ghost list, augmented arrays, rigid averaging, wall fix-up) are the
``_*_reference`` functions kept in :mod:`featherfall.sph.step` and :mod:`featherfall.sph.adjoint`.
Old and new run alternately, median of ``--repeats`` (single kernels and helpers: 3x as many).
Prints one table (milliseconds) and the largest old/new difference of the frame step's
outputs relative to their magnitude. Rows: the single kernels and helpers; ``frame: helpers``
the whole frame step with the NumPy helpers against the Numba ones (everything else current);
``frame: all`` the whole previous code against the current.

    .venv/bin/python benchmarks/sph_substep.py [--plan PATH] [--frames 50 150 250] [--repeats 7]
"""

from __future__ import annotations

import argparse
import importlib
import os
import statistics
import time
from contextlib import contextmanager

import numba
import numpy as np
from numba import njit, prange

from featherfall.sph import adjoint, forces
from featherfall.sph.adjoint import _augment, frame_trajectory, wall_ghosts
from featherfall.sph.neighbours import neighbour_pairs
from paper_problem import paper_problem

step_mod = importlib.import_module("featherfall.sph.step")  # the package exports a function `step`



# --- previous neighbour search (cells of side h_support, count pass + fill pass) -----------

@njit
def _old_bin(x, lo, cs, dims):
    n = x.shape[0]
    cid = np.empty(n, dtype=np.int64)
    for i in range(n):
        cx = min(int((x[i, 0] - lo[0]) / cs), dims[0] - 1)
        cy = min(int((x[i, 1] - lo[1]) / cs), dims[1] - 1)
        cz = min(int((x[i, 2] - lo[2]) / cs), dims[2] - 1)
        cid[i] = (cz * dims[1] + cy) * dims[0] + cx
    order = np.argsort(cid, kind="mergesort")
    ncell = dims[0] * dims[1] * dims[2]
    starts = np.zeros(ncell + 1, dtype=np.int64)
    for i in range(n):
        starts[cid[i] + 1] += 1
    for c in range(ncell):
        starts[c + 1] += starts[c]
    return cid, order, starts


@njit(parallel=True)
def _old_scan(x, nq, cid, order, starts, dims, r2max, offsets, out_i, out_j, fill):
    nx, ny, nz = dims[0], dims[1], dims[2]
    counts = np.zeros(nq, dtype=np.int64)
    for i in prange(nq):
        c = cid[i]
        cx = c % nx
        cy = (c // nx) % ny
        cz = c // (nx * ny)
        k = 0
        for dz in range(-1, 2):
            zz = cz + dz
            if zz < 0 or zz >= nz:
                continue
            for dy in range(-1, 2):
                yy = cy + dy
                if yy < 0 or yy >= ny:
                    continue
                for dxc in range(-1, 2):
                    xx = cx + dxc
                    if xx < 0 or xx >= nx:
                        continue
                    cc = (zz * ny + yy) * nx + xx
                    for s in range(starts[cc], starts[cc + 1]):
                        j = order[s]
                        if j <= i:
                            continue
                        d0 = x[i, 0] - x[j, 0]
                        d1 = x[i, 1] - x[j, 1]
                        d2 = x[i, 2] - x[j, 2]
                        if d0 * d0 + d1 * d1 + d2 * d2 < r2max:
                            if fill:
                                out_i[offsets[i] + k] = i
                                out_j[offsets[i] + k] = j
                            k += 1
        counts[i] = k
    return counts


def old_neighbour_pairs(x, h_support, max_cells_per_particle=8, n_query=None):
    x = np.ascontiguousarray(x, dtype=np.float64)
    r = float(h_support)
    n = x.shape[0]
    lo = x.min(axis=0)
    ext = x.max(axis=0) - lo
    cs = r
    limit = max(64, max_cells_per_particle * n)
    while np.prod(np.floor(ext / cs) + 1.0) > limit:
        cs *= 1.25
    dims = np.floor(ext / cs).astype(np.int64) + 1
    cid, order, starts = _old_bin(x, lo, cs, dims)
    nq = n if n_query is None else int(n_query)
    dummy = np.empty(0, dtype=np.int64)
    counts = _old_scan(x, nq, cid, order, starts, dims, r * r, dummy, dummy, dummy, False)
    offsets = np.zeros(nq, dtype=np.int64)
    np.cumsum(counts[:-1], out=offsets[1:])
    total = int(counts.sum())
    pi = np.empty(total, dtype=np.int64)
    pj = np.empty(total, dtype=np.int64)
    _old_scan(x, nq, cid, order, starts, dims, r * r, offsets, pi, pj, True)
    return pi, pj


@contextmanager
def old_kernels():
    """Run the frame step with the previous neighbour search and the serial pair sums."""
    saved = (adjoint.neighbour_pairs, forces._density, forces._accel, forces._xsph)
    adjoint.neighbour_pairs = old_neighbour_pairs
    forces._density, forces._accel, forces._xsph = (
        forces._density_serial, forces._accel_serial, forces._xsph_serial)
    try:
        yield
    finally:
        adjoint.neighbour_pairs, forces._density, forces._accel, forces._xsph = saved


def _old_kick(v, a, dt, m, kind):
    return step_mod._rigid_mean_reference(v + dt * a, m, kind)


def _old_drift(x, v1, dv, dt, m, kind):
    return x + dt * step_mod._rigid_mean_reference(v1 + dv, m, kind)


def _old_ghost_velocities(v1, src, flip):
    return np.concatenate([v1, v1[src] * flip])


# --- previous forward frame step (adjoint._forward / frame_trajectory with the NumPy helpers:
# ghosts augmented twice per substep, post-drift fix-up on copies) ---------------------------

def _old_forward(x, v, m, kind, p, dt, pairs, external, ghosts):
    n = x.shape[0]
    X, V, M, K = adjoint._augment_reference(x, v, m, kind, ghosts)
    rho = forces.density(X, M, pairs, p.h, kind=K)
    ext = external
    if ghosts is not None:
        src, flip, _ = ghosts
        if src.size:
            rho[n:] = rho[src]
        if external is not None:
            ext = np.zeros((X.shape[0], 3))
            ext[:n] = external
    a = forces.accelerations(X, V, M, rho, pairs, p, external=ext, kind=K)[:n]
    v1 = step_mod._rigid_mean_reference(v + dt * a, m, kind)
    V1 = v1 if ghosts is None else np.concatenate([v1, v1[src] * flip])
    dv = forces.xsph_correction(X, V1, M, rho, pairs, p, kind=K)[:n]
    x1 = x + dt * step_mod._rigid_mean_reference(v1 + dv, m, kind)
    if p.box is not None:
        return step_mod._walls_reference(x1.copy(), v1.copy(), kind, p.box)
    return x1, v1


def old_frame_trajectory(x, v, m, kind, p, external=None):
    x, v, m, kind, external = step_mod._check(x, v, m, kind, external)
    n = x.shape[0]
    dt = p.dt_frame / p.substeps
    states = []
    for _ in range(p.substeps):
        ghosts = adjoint._wall_ghosts_reference(x, p)
        X = adjoint._augment_reference(x, v, m, kind, ghosts)[0]
        pairs = adjoint.neighbour_pairs(X, p.support, n_query=n)
        states.append((x, v, pairs, ghosts))
        x, v = _old_forward(x, v, m, kind, p, dt, pairs, external, ghosts)
    return x, v, states


# --- timing ---------------------------------------------------------------------------------

def _pair_timing(cases, repeats):
    """Median seconds of each ``(old, new)`` callable, run alternately."""
    out = []
    for old, new in cases:
        old(), new()  # compile / warm
        to, tn = [], []
        for _ in range(repeats):
            t = time.perf_counter()
            old()
            to.append(time.perf_counter() - t)
            t = time.perf_counter()
            new()
            tn.append(time.perf_counter() - t)
        out.append((statistics.median(to), statistics.median(tn)))
    return out


def _cycled(make, count):
    """A callable handing out ``count`` prepared argument tuples in turn (in-place helpers
    get a fresh copy each call without timing the copy)."""
    items = [make() for _ in range(count)]
    state = {"k": 0}

    def nxt():
        k = state["k"]
        state["k"] = (k + 1) % count
        return items[k]
    return nxt


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--plan", default=None)
    ap.add_argument("--frames", type=int, nargs="+", default=[50, 150, 250])
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args()

    pb = paper_problem(args.plan)
    m, kind, p = pb.m, pb.kind, pb.params
    acc = (p.h, p.rho0, p.p0, p.gamma, p.c0, p.alpha, p.beta)
    print(f"threads {numba.get_num_threads()}, load average {os.getloadavg()[0]:.2f} at the start, "
          f"repeats {args.repeats} (single kernels {3 * args.repeats})")
    head = f"{'frame':>5} {'case':<26} {'old ms':>8} {'new ms':>8} {'old/new':>8}"
    print(head)
    print("-" * len(head))
    for f in args.frames:
        x, v = pb.X0[f], pb.V0[f]
        n = x.shape[0]
        X, V, M, K = _augment(x, v, m, kind, wall_ghosts(x, p))
        pairs = neighbour_pairs(X, p.support, n_query=n)
        pi, pj = pairs
        rho = forces._density_serial(X, M, K, pi, pj, p.h)
        go = not p.xsph_objects

        def frame_old():
            with old_kernels():
                return old_frame_trajectory(x, v, m, kind, p)[:2]

        def frame_old_helpers():
            return old_frame_trajectory(x, v, m, kind, p)[:2]

        def frame_new():
            return frame_trajectory(x, v, m, kind, p)[:2]

        # helper inputs from one substep of this frame: kick and drift inputs, pre-fix-up state
        gh = wall_ghosts(x, p)
        src, flip, _ = gh
        dt = p.dt_frame / p.substeps
        _, _, (_, _, V1, _, _, _, x1p, v1p) = adjoint._forward(x, v, m, kind, p, dt, pairs, None, gh, keep=True)
        a = forces.accelerations(X, V, M, rho, pairs, p, kind=K)[:n]
        dv = forces.xsph_correction(X, V1, M, rho, pairs, p, kind=K)[:n]
        nrep = 3 * args.repeats + 1
        wall_old = _cycled(lambda: (x1p.copy(), v1p.copy()), nrep)
        wall_new = _cycled(lambda: (x1p.copy(), v1p.copy()), nrep)
        box = p.box
        helpers = _pair_timing([
            (lambda: step_mod._mirror_ghosts_reference(x, box, p.support), lambda: step_mod.mirror_ghosts(x, box, p.support)),
            (lambda: adjoint._wall_ghosts_reference(x, p), lambda: wall_ghosts(x, p)),
            (lambda: adjoint._augment_reference(x, v, m, kind, gh), lambda: _augment(x, v, m, kind, gh)),
            (lambda: step_mod._rigid_mean_reference(v, m, kind), lambda: step_mod._rigid_mean(v, m, kind)),
            (lambda: _old_kick(v, a, dt, m, kind), lambda: step_mod._kick(v, a, dt, m, kind)),
            (lambda: _old_ghost_velocities(v1p, src, flip), lambda: step_mod._ghost_velocities(v1p, src, flip)),
            (lambda: _old_drift(x, v1p, dv, dt, m, kind), lambda: step_mod._drift(x, v1p, dv, dt, m, kind)),
            (lambda: step_mod._walls_reference(*wall_old(), kind, box), lambda: step_mod._walls(*wall_new(), kind, box)),
        ], 3 * args.repeats)

        kern = _pair_timing([
            (lambda: old_neighbour_pairs(X, p.support, n_query=n), lambda: neighbour_pairs(X, p.support, n_query=n)),
            (lambda: forces._density_serial(X, M, K, pi, pj, p.h), lambda: forces._density(X, M, K, pi, pj, p.h)),
            (lambda: forces._accel_serial(X, V, M, rho, K, pi, pj, *acc), lambda: forces._accel(X, V, M, rho, K, pi, pj, *acc)),
            (lambda: forces._xsph_serial(X, V, M, rho, K, pi, pj, p.h, p.epsilon_xsph, go),
             lambda: forces._xsph(X, V, M, rho, K, pi, pj, p.h, p.epsilon_xsph, go)),
        ], 3 * args.repeats)
        whole = _pair_timing([(frame_old_helpers, frame_new), (frame_old, frame_new)], args.repeats)
        names = ["neighbour_pairs", "_density", "_accel", "_xsph",
                 "mirror_ghosts", "wall_ghosts", "_augment", "_rigid_mean", "_kick (v+dt a, mean)",
                 "_ghost_velocities", "_drift (x+dt mean)", "_walls",
                 f"frame: helpers ({p.substeps} sub)", f"frame: all ({p.substeps} sub)"]
        rows = kern + helpers + whole
        for name, (to, tn) in zip(names, rows):
            print(f"{f:>5} {name:<26} {to * 1e3:8.3f} {tn * 1e3:8.3f} {to / tn:8.2f}")
        # per substep the previous frame step ran wall_ghosts, _augment twice, the kick and
        # drift averagings, the ghost velocities and _walls; the current one _augment once
        so = helpers[1][0] + 2 * helpers[2][0] + sum(r[0] for r in helpers[4:])
        sn = helpers[1][1] + helpers[2][1] + sum(r[1] for r in helpers[4:])
        print(f"{f:>5} {'helpers, one substep':<26} {so * 1e3:8.3f} {sn * 1e3:8.3f} {so / sn:8.2f}")
        (xo, vo), (xh, vh), (xn, vn) = frame_old(), frame_old_helpers(), frame_new()
        ox = pb.X0[f]
        dx = np.abs(xn - xo).max() / np.abs(xo - ox).max()
        dv = np.abs(vn - vo).max() / np.abs(vo).max()
        po, pn = old_neighbour_pairs(X, p.support, n_query=n), pairs
        same = np.array_equal(np.sort(po[0] * X.shape[0] + po[1]), np.sort(pn[0] * X.shape[0] + pn[1]))
        print(f"{f:>5} pairs {pi.size} (same set as old: {same}), particles {X.shape[0]} ({n} real); "
              f"frame step old vs new: max|dx| / max|x1 - x0| {dx:.1e}, max|dv| / max|v1| {dv:.1e}; "
              f"NumPy vs Numba helpers bit-identical: {np.array_equal(xh, xn) and np.array_equal(vh, vn)}")
    print(f"threading layer {numba.threading_layer()}, load average {os.getloadavg()[0]:.2f} at the end")


if __name__ == "__main__":
    main()

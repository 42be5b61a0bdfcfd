"""Benchmark: one evaluation of E and its exact gradient (§5) at the paper's scale, against a
simple floor (pair interactions × floating-point operations per pair ÷ a measured machine rate).

    python benchmarks/optimize_eval.py [--frames 10]

Problem: scenes/letters.toml planned (30 leaves), 2744 gas particles (4/14 m lattice in the 4 m
box, mirror walls) + 5 particles per leaf; the evaluation covers ``--frames`` frame transitions
(the cost of a full 300-frame evaluation is that time × 299 / frames).  Prints one JSON line per
case and the ratio to the floor.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numba as nb
import numpy as np

from featherfall.planning import plan_scene, write_plan
from featherfall.scene import load_scene
from featherfall.sph import neighbour_pairs
from featherfall.spacetime.problem import OptimisationProblem
from featherfall.spacetime.solver import Objective, OptimiseOptions

ROOT = Path(__file__).resolve().parents[1]
# floating-point operations per interacting pair and substep, counted from the kernels:
# density ~20, momentum with viscosity ~70, XSPH ~30 forward; the reverse pass about twice that
FLOPS_PER_PAIR = 120 + 240


@nb.njit(parallel=True, cache=True)
def _fma_rate_kernel(a, b, reps):
    out = np.zeros(a.shape[0])
    for i in nb.prange(a.shape[0]):
        s = 0.0
        x, y = a[i], b[i]
        for _ in range(reps):
            s = s * x + y
        out[i] = s
    return out


def machine_rate() -> float:
    """Measured floating-point operations per second of a simple parallel Numba loop."""
    a = np.full(4096, 0.999999)
    b = np.full(4096, 1e-6)
    _fma_rate_kernel(a, b, 10)
    reps = 20000
    t0 = time.perf_counter()
    _fma_rate_kernel(a, b, reps)
    dt = time.perf_counter() - t0
    return 2.0 * a.size * reps / dt


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=10)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    scene = load_scene(ROOT / "scenes" / "letters.toml")
    with tempfile.TemporaryDirectory() as tmp:
        npz, _ = write_plan(plan_scene(scene, workers=2), tmp)
        prob = OptimisationProblem.from_plan(scene, npz)
    n = len(prob.m)
    k = args.frames + 1
    X, V = prob.X0[:k].copy(), prob.V0[:k].copy()
    obj = Objective(prob, OptimiseOptions(), None)
    obj.refresh_neighbours(X)
    obj(X, V)  # compile
    times = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        e, gX, gV, parts = obj(X, V)
        times.append(time.perf_counter() - t0)
    med = float(np.median(times))
    pairs = len(neighbour_pairs(X[0], 2 * prob.params.h)[0])
    rate = machine_rate()
    floor = pairs * FLOPS_PER_PAIR * prob.params.substeps * args.frames / rate
    full = med * 299 / args.frames
    print(json.dumps({"case": "optimize_eval", "particles": n, "gas": prob.n_gas, "frames": args.frames,
                      "substeps": prob.params.substeps, "seconds_median": med,
                      "seconds_300_frames_extrapolated": full, "E": e, "terms": parts,
                      "nproc": os.cpu_count()}), flush=True)
    print(json.dumps({"case": "optimize_eval_floor", "pairs_per_substep": pairs, "flops_per_pair": FLOPS_PER_PAIR,
                      "machine_flops_per_s": rate, "floor_seconds": floor,
                      "ratio_to_floor": med / floor}), flush=True)


if __name__ == "__main__":
    main()

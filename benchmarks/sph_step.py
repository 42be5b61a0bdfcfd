"""Benchmark: one SPH frame_step (the section 5 predictor) of the paper-sized
problem, Numba implementation against the NumPy + cKDTree reference.

Scene: a 4 m closed box, 14^3 = 2744 gas particles (spacing 0.286 m; the paper
uses ~2500) plus 5 objects of 25 particles (125 object particles), with
mirror walls, default SPHParams (12 substeps). Prints one JSON line per case.
"""

from __future__ import annotations

import json
import os
import statistics
import time

import numpy as np

from featherfall.sph import Particles, SPHParams, frame_step, make_gas_block, make_object_cluster
from featherfall.sph.reference import BACKEND


def _scene():
    g = make_gas_block((0, 0, 0), (4, 4, 4), 4 / 14)
    objs = [make_object_cluster((1.0 + 0.5 * k, 2.5, 2.0), 0.2, 0.002, 25, k) for k in range(5)]
    P = Particles.concat(g, *objs)
    P.v = np.random.default_rng(0).normal(0, 0.5, P.x.shape)
    return P


def _time(fn, repeats):
    fn()  # compile / warm
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return statistics.median(out)


def main(repeats: int = 7):
    P = _scene()
    p = SPHParams(box=((0, 0, 0), (4, 4, 4)))
    t_nb = _time(lambda: frame_step(P.x, P.v, P.m, P.kind, p), repeats)
    t_np = _time(lambda: frame_step(P.x, P.v, P.m, P.kind, p, backend=BACKEND), max(3, repeats // 2))
    common = dict(particles=P.n, substeps=p.substeps, threads=os.cpu_count())
    print(json.dumps(dict(case="sph_frame_step_numba", seconds_median=t_nb, **common)))
    print(json.dumps(dict(case="sph_frame_step_numpy_ckdtree", seconds_median=t_np, **common)))
    print(json.dumps(dict(case="sph_frame_step_ratio", particles=P.n, seconds_median=t_nb,
                          reference_seconds_median=t_np, speedup=t_np / t_nb)))


if __name__ == "__main__":
    main()

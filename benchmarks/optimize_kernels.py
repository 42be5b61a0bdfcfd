"""Benchmark: two kernels of the optimisation's pass on the paper-scale problem, each against
the SciPy path it replaced, run alternately in one process (median of ``--repeats``).

* E_c's spatial averaging operator of one frame: ``NeighbourOperators`` (the SPH neighbour
  search and a Numba CSR pass) against ``cKDTree.query_pairs`` and SciPy's COO → CSR conversion.
* The wind fit's normal matrix: building it (SciPy CSR band plus λ DᵀD + ελ I, against the
  matrix-free ``_NormalOperator`` from the band; the first build in the process, on fresh
  memory, and the median of three more) and one product with the three components (SciPy's two CSR
  products against the operator's parallel kernel), on the lattice the solver uses (61 × 15³)
  over the plan's motion.

    .venv/bin/python benchmarks/optimize_kernels.py [--plan PATH] [--repeats 7]

Prints one JSON line per case with both medians (seconds), their ratio and the largest
difference between the two results.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from featherfall.spacetime import windfit
from featherfall.spacetime.solver import NeighbourOperators, wind_lattice_nodes
from paper_problem import paper_problem


def _alternate(old, new, repeats):
    """Medians of old() and new(), each timed once per round, rounds alternating the order."""
    to, tn = [], []
    for r in range(repeats):
        for name in (("old", "new") if r % 2 == 0 else ("new", "old")):
            fn, acc = (old, to) if name == "old" else (new, tn)
            t = time.perf_counter()
            fn()
            acc.append(time.perf_counter() - t)
    return statistics.median(to), statistics.median(tn)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--plan", default=None)
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args()
    pb = paper_problem(args.plan)
    X = pb.X0
    F, n = X.shape[:2]
    r = 2 * pb.params.h
    frames = list(range(0, F, 30))

    def ec_old():
        for f in frames:
            pairs = cKDTree(X[f]).query_pairs(r, output_type="ndarray")
            rows = np.concatenate([pairs[:, 0], pairs[:, 1]])
            cols = np.concatenate([pairs[:, 1], pairs[:, 0]])
            count = np.bincount(rows, minlength=n).astype(float)
            sp.csr_matrix((1.0 / count[rows], (rows, cols)), shape=(n, n))

    ops = NeighbourOperators(X, r, keep=1)

    def ec_new():
        for f in frames:
            ops._cache.clear()
            ops[f]

    ec_new()
    told, tnew = _alternate(ec_old, ec_new, args.repeats)
    pairs = cKDTree(X[150]).query_pairs(r, output_type="ndarray")
    rows = np.concatenate([pairs[:, 0], pairs[:, 1]])
    ref = sp.csr_matrix((1.0 / np.bincount(rows, minlength=n)[rows], (rows, np.concatenate([pairs[:, 1], pairs[:, 0]]))),
                        shape=(n, n))
    diff = float(abs(ref - ops[150]).max())
    print(json.dumps({"case": "ec_spatial_operator_per_frame", "scipy_s": told / len(frames),
                      "numba_s": tnew / len(frames), "ratio": told / tnew, "max_difference": diff,
                      "nonzeros": int(ref.nnz)}))

    rng = np.random.default_rng(0)
    system = windfit.WindSystem(X, pb.params.dt_frame, pb.scene.domain, nodes=wind_lattice_nodes(pb),
                                frames_per_node=5, smoothness=1e-3)
    op = system.normal
    shape = system.shape
    band = op.bandT
    lam = op.lam

    def build_csr():
        A = windfit._band_matrix(band, shape)
        D = windfit._second_differences(shape)
        return A, (lam * (D.T @ D) + 1e-6 * lam * sp.identity(A.shape[0])).tocsr()

    t = time.perf_counter()
    A, pen = build_csr()
    first_csr = time.perf_counter() - t  # the first build in a process (fresh memory), as each pass makes it
    t = time.perf_counter()
    windfit._NormalOperator(band, shape, lam)
    first_op = time.perf_counter() - t
    t_build_csr, t_build_op = _alternate(build_csr, lambda: windfit._NormalOperator(band, shape, lam), 3)
    x = rng.normal(size=(A.shape[0], 3))
    tcsr, top = _alternate(lambda: A @ x + pen @ x, lambda: op @ x, args.repeats)
    ref = A @ x + pen @ x
    print(json.dumps({"case": "wind_normal_matrix", "unknowns_per_component": int(A.shape[0]),
                      "csr_nonzeros": int(A.nnz + pen.nnz), "first_build_scipy_s": first_csr, "first_build_operator_s": first_op,
                      "build_scipy_s": t_build_csr, "build_operator_s": t_build_op,
                      "product_scipy_s": tcsr, "product_operator_s": top, "product_ratio": tcsr / top,
                      "max_relative_difference": float(np.abs(op @ x - ref).max() / np.abs(ref).max())}))


if __name__ == "__main__":
    main()

"""Benchmark: nearest-segment search by descending the tree (§3.2) against brute force.

    python benchmarks/tree_search.py [--db PATH] [--queries 500]

On the largest group of the database (default: the shipped feather database), queries are
stored segments' coefficients plus noise of 10 % of the coefficient spread.  Prints one JSON
line per search method (median seconds per query, recall against brute force) and a ratio.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from featherfall.database.store import MotionDatabase


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--db", default=None)
    ap.add_argument("--queries", type=int, default=500)
    args = ap.parse_args()
    db = MotionDatabase.load(args.db)
    g = max(db.groups, key=lambda g: g.n)
    x = g.coeffs.astype(float)
    rng = np.random.default_rng(0)
    q = x[rng.integers(0, len(x), args.queries)] + 0.1 * x.std(0) * rng.normal(size=(args.queries, x.shape[1]))
    truth = np.array([int(np.argmin(((x - qi) ** 2).sum(1))) for qi in q])
    rows = {}
    for name, fn in [("brute", lambda qi: int(np.argmin(((x - qi) ** 2).sum(1)))),
                     ("tree_beam1", lambda qi: g.tree.query(qi, beam=1)),
                     ("tree_beam4", lambda qi: g.tree.query(qi, beam=4))]:
        times, hits = [], 0
        for qi, t in zip(q, truth):
            t0 = time.perf_counter()
            ans = fn(qi)
            times.append(time.perf_counter() - t0)
            hits += np.allclose(x[ans], x[t])
        rows[name] = {"case": f"tree_search_{name}", "group_length": g.length, "segments": g.n,
                      "dim": x.shape[1], "seconds_median": float(np.median(times)), "recall": hits / len(q)}
        print(json.dumps(rows[name]), flush=True)
    print(json.dumps({"case": "tree_search_ratio", "brute_over_beam1":
                      rows["brute"]["seconds_median"] / rows["tree_beam1"]["seconds_median"],
                      "brute_over_beam4": rows["brute"]["seconds_median"] / rows["tree_beam4"]["seconds_median"]}))


if __name__ == "__main__":
    main()

"""docs/figures/vertical_only.png: attaching database segments with a free rigid fit (Eq. 1)
against a fit restricted to turns about the vertical (the default for gravity styles).

    .venv/bin/python scripts/figure_vertical_only.py [--db PATH] [--out docs/figures/vertical_only.png]

For 200 random pairs of top-level representatives, the second is laid onto the first's tail
window both ways; the figure shows one chain of five segments built each way, and the
distribution of the vertical direction of travel after attachment.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from featherfall.database.connect import fit_pca
from featherfall.database.store import MotionDatabase
from featherfall.planning.library import SegmentLibrary


def chain(lib, reps, vertical):
    w = lib.window
    world = [lib.shapes[reps[0]]]
    for r in reps[1:]:
        R, t, _ = fit_pca(world[-1][-w:], lib.shapes[r][:w], vertical_only=vertical)
        world.append(lib.shapes[r] @ R.T + t)
    return world


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--db", default=None)
    ap.add_argument("--out", default="docs/figures/vertical_only.png")
    args = ap.parse_args()
    lib = SegmentLibrary.from_database(MotionDatabase.load(args.db))
    rng = np.random.default_rng(1)
    descent = {True: [], False: []}
    for _ in range(200):
        i, j = rng.integers(0, lib.k, 2)
        for vertical in (True, False):
            w = lib.window
            R, t, _ = fit_pca(lib.shapes[i][-w:], lib.shapes[j][:w], vertical_only=vertical)
            placed = lib.shapes[j] @ R.T + t
            d = placed[-1] - placed[0]
            descent[vertical].append(d[1] / max(np.linalg.norm(d), 1e-9))
    reps = rng.integers(0, lib.k, 5)
    fig = plt.figure(figsize=(13, 4.8), dpi=110)
    for k, vertical in enumerate((False, True)):
        ax = fig.add_subplot(1, 3, k + 1, projection="3d")
        for s, p in enumerate(chain(lib, reps, vertical)):
            ax.plot(p[:, 0], p[:, 2], p[:, 1], lw=1.6, label=f"segment {s + 1}")
        ax.set_title("free rotation (Eq. 1)" if not vertical else "turns about the vertical only")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("z (m)")
        ax.set_zlabel("y, up (m)")
    ax = fig.add_subplot(1, 3, 3)
    bins = np.linspace(-1, 1, 21)
    ax.hist(descent[False], bins, alpha=0.6, label="free rotation")
    ax.hist(descent[True], bins, alpha=0.6, label="vertical only")
    ax.set_xlabel("chord of the attached segment: vertical part (−1: down)")
    ax.set_ylabel("pairs")
    ax.legend()
    fig.suptitle(f"attaching {lib.db.style} segments: the same five representatives chained both ways")
    fig.tight_layout()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out)
    print(f"wrote {args.out}; mean vertical chord component: free {np.mean(descent[False]):+.2f}, "
          f"vertical only {np.mean(descent[True]):+.2f}")


if __name__ == "__main__":
    main()

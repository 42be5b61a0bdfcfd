"""Picture of a run's planned paths against its optimised ones (a side view and the top view).

    python scripts/plan_vs_optimized.py DIR [--out DIR/plan_vs_optimized.png] [--title TEXT]

DIR holds ``plan.npz`` and ``optimized.npz`` (from ``featherfall plan`` and ``featherfall
optimize``); the title gives E before and after from ``DIR/report.json`` when it has them.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dir", type=Path)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--title", default=None, help="the picture's title (default: DIR's name)")
    args = ap.parse_args(argv)
    d: Path = args.dir
    paths = {}
    for name in ("plan", "optimized"):
        f = d / f"{name}.npz"
        try:
            with np.load(f, allow_pickle=False) as z:
                paths[name] = z["positions"]
        except (OSError, KeyError, ValueError) as exc:
            print(f"error: {f}: cannot read 'positions' ({exc})", file=sys.stderr)
            return 2
    if paths["plan"].shape != paths["optimized"].shape:
        print(f"error: {d}: plan.npz positions {paths['plan'].shape} and optimized.npz "
              f"{paths['optimized'].shape} differ in shape", file=sys.stderr)
        return 2
    title = args.title or d.name
    rep = d / "report.json"
    if rep.exists():
        try:
            sec = json.loads(rep.read_text()).get("optimization", {})
            if sec.get("cost"):
                title += (f": E {sec['cost'][0]:.4g} → {sec['cost'][-1]:.4g} in {sec.get('passes', '?')} passes"
                          f"{' (converged)' if sec.get('converged') else ''}")
        except (OSError, ValueError):
            pass
    P, O = paths["plan"], paths["optimized"]
    moved = np.linalg.norm(O - P, axis=2)
    fig, axes = plt.subplots(1, 2, figsize=(13, 6))
    for ax, (a, b, la, lb) in zip(axes, ((0, 1, "x (m)", "y, up (m)"), (0, 2, "x (m)", "z (m)"))):
        for o in range(P.shape[1]):
            ax.plot(P[:, o, a], P[:, o, b], color="0.6", lw=1.0, label="planned" if o == 0 else None)
            ax.plot(O[:, o, a], O[:, o, b], color="tab:blue", lw=1.2, label="optimised" if o == 0 else None)
        ax.scatter(O[0, :, a], O[0, :, b], s=18, facecolor="white", edgecolor="k", zorder=3, label="start")
        ax.scatter(O[-1, :, a], O[-1, :, b], s=22, color="tab:green", zorder=3, label="end")
        ax.set_xlabel(la)
        ax.set_ylabel(lb)
        ax.set_aspect("equal", adjustable="datalim")
    axes[0].set_title("side view")
    axes[1].set_title("top view")
    axes[1].invert_yaxis()
    axes[0].legend(loc="upper right", fontsize=8)
    fig.suptitle(f"{title}\nmoved from the plan: max {moved.max():.2f} m, mean {moved.mean():.2f} m")
    fig.tight_layout()
    out = args.out or d / "plan_vs_optimized.png"
    fig.savefig(out, dpi=90)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

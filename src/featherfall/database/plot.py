"""Pictures of a motion database: traced segments coloured by annotation (§3.1)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .store import MotionDatabase

COLOURS = {0: "#2b6cb0", 1: "#e53e3e"}  # laminar blue, vortex red


def y_up_axes(ax, lower, upper) -> None:
    """Limits and labels of a 3D matplotlib axis that shows world (x, z, y): Y drawn up."""
    ax.set_xlim(lower[0], upper[0])
    ax.set_ylim(lower[2], upper[2])
    ax.set_zlim(lower[1], upper[1])
    ax.set_xlabel("x (m)")
    ax.set_ylabel("z (m)")
    ax.set_zlabel("y, up (m)")


def plot_database(db: MotionDatabase, out: Path, *, max_segments: int = 400, seed: int = 0) -> Path:
    """Write a PNG with a 3D view and a side view (x–y) of whole traced trajectories (about
    ``max_segments`` segments in all), each segment placed back where it was traced and every
    piece coloured by its annotation."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection
    from mpl_toolkits.mplot3d.art3d import Line3DCollection

    rng = np.random.default_rng(seed)
    pieces, labels = [], []
    # whole traced trajectories: pick (simulation, trajectory) sources and draw all their segments
    owners = np.concatenate([g.source[:, :2] for g in db.groups]) if db.groups else np.zeros((0, 2), int)
    unique = np.unique(owners, axis=0)
    per_traj = max(1.0, sum(g.n for g in db.groups) / max(len(unique), 1))
    pick = unique[rng.choice(len(unique), size=min(len(unique), max(1, int(max_segments / per_traj))),
                             replace=False)] if len(unique) else unique
    chosen = {(int(a), int(b)) for a, b in pick}
    for g in db.groups:
        idx = np.flatnonzero([(int(a), int(b)) in chosen for a, b in g.source[:, :2]])
        if len(idx) == 0:
            continue
        pts = g.world(idx)
        ann = g.annotation[idx]
        for p, a in zip(pts, ann):
            pieces.append(np.stack([p[:-1], p[1:]], axis=1))
            labels.append(np.maximum(a[:-1], a[1:]))
    segs = np.concatenate(pieces) if pieces else np.zeros((0, 2, 3))
    lab = np.concatenate(labels) if labels else np.zeros(0, int)
    colours = [COLOURS[int(v)] for v in lab]
    lo, hi = np.asarray(db.meta["config"]["domain"][0]), np.asarray(db.meta["config"]["domain"][1])

    fig = plt.figure(figsize=(13, 6), dpi=110)
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    # world Y is up: draw (x, z, y) so matplotlib's vertical axis is Y
    ax.add_collection3d(Line3DCollection(segs[:, :, [0, 2, 1]], colors=colours, linewidths=0.7, alpha=0.8))
    y_up_axes(ax, lo, hi)
    ax.set_title("traced trajectories")
    ax2 = fig.add_subplot(1, 2, 2)
    ax2.add_collection(LineCollection(segs[:, :, [0, 1]], colors=colours, linewidths=0.7, alpha=0.8))
    ax2.set_xlim(lo[0], hi[0])
    ax2.set_ylim(lo[1], hi[1])
    ax2.set_aspect("equal")
    ax2.set_xlabel("x (m)")
    ax2.set_ylabel("y, up (m)")
    ax2.set_title("side view")
    from matplotlib.lines import Line2D

    share = db.meta.get("annotation_share_vortex") or 0.0
    ax2.legend(handles=[Line2D([], [], color=COLOURS[1], label=f"vortex ({100 * share:.0f}% of points)"),
                        Line2D([], [], color=COLOURS[0], label="laminar")], loc="upper right")
    fig.suptitle(f"{db.path.name}: style {db.style}, {db.meta['simulations']} simulations, "
                 f"{db.meta['segments']} segments; {len(chosen)} trajectories drawn ({len(pieces)} segments)")
    fig.tight_layout()
    out = Path(out)
    fig.savefig(out)
    plt.close(fig)
    return out

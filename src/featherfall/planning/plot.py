"""Picture of a plan: paths (coloured by annotation), constraints and obstacles (matplotlib)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..database.plot import y_up_axes
from ..geometry import Box, Cylinder
from ..scene import Scene

VORTEX, LAMINAR = "#e53e3e", "#2b6cb0"


def _box_edges(b: Box):
    lo, hi = np.asarray(b.lower), np.asarray(b.upper)
    c = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    edges = []
    for i in range(8):
        for j in range(i + 1, 8):
            if np.sum(c[i] != c[j]) == 1:
                edges.append((c[i], c[j]))
    return edges


def _cylinder_lines(cy: Cylinder, n: int = 24):
    a = np.asarray(cy.axis)
    u = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 0, 1.0])
    u /= np.linalg.norm(u)
    v = np.cross(a, u)
    th = np.linspace(0, 2 * np.pi, n + 1)
    ring = cy.radius * (np.cos(th)[:, None] * u + np.sin(th)[:, None] * v)
    base = np.asarray(cy.base)
    top = base + cy.height * a
    lines = [base + ring, top + ring]
    for k in range(0, n, n // 6):
        lines.append(np.stack([base + ring[k], top + ring[k]]))
    return lines


def plot_plan(scene: Scene, positions: np.ndarray, annotations: np.ndarray, names: list[str], out: Path,
              title: str | None = None) -> Path:
    """3D view and top view of every object's path; constraints as markers, obstacles as wireframes.

    positions: (frames, n, 3) metres; annotations: (frames, n) 0/1.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection
    from mpl_toolkits.mplot3d.art3d import Line3DCollection

    lo, hi = np.asarray(scene.domain[0]), np.asarray(scene.domain[1])
    fig = plt.figure(figsize=(13, 6), dpi=110)
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    top = fig.add_subplot(1, 2, 2)
    sw = lambda p: np.asarray(p)[..., [0, 2, 1]]  # draw Y up
    for i in range(positions.shape[1]):
        p = positions[:, i]
        segs = np.stack([p[:-1], p[1:]], 1)
        cols = [VORTEX if a else LAMINAR for a in np.maximum(annotations[:-1, i], annotations[1:, i])]
        ax.add_collection3d(Line3DCollection(sw(segs), colors=cols, linewidths=1.2))
        top.add_collection(LineCollection(segs[:, :, [0, 2]], colors=cols, linewidths=1.2))
        ax.scatter(*sw(p[0]), color="white", edgecolors="black", s=40, depthshade=False)
        top.scatter(p[0, 0], p[0, 2], color="white", edgecolors="black", s=40, zorder=3)
    colours = {"position": "#38a169", "velocity": "#805ad5", "path": "#3182ce"}
    for name in names:
        for c in scene.constraints_for(name):
            if c.is_start:
                continue
            if c.kind == "position":
                ax.scatter(*sw(c.target), color=colours["position"], s=60, marker="o", depthshade=False)
                top.scatter(c.target[0], c.target[2], color=colours["position"], s=60, zorder=3)
            elif c.kind == "path":
                ax.plot(*sw(c.target).T, color=colours["path"], lw=3, alpha=0.35)
                top.plot(c.target[:, 0], c.target[:, 2], color=colours["path"], lw=3, alpha=0.35)
    for ob in scene.obstacles:
        lines = [np.stack(e) for e in _box_edges(ob)] if isinstance(ob, Box) else _cylinder_lines(ob)
        for ln in lines:
            ax.plot(*sw(ln).T, color="0.35", lw=0.8)
        if isinstance(ob, Box):
            top.add_patch(plt.Rectangle((ob.lower[0], ob.lower[2]), ob.upper[0] - ob.lower[0],
                                        ob.upper[2] - ob.lower[2], color="0.6"))
        else:
            top.add_patch(plt.Circle((ob.base[0], ob.base[2]), ob.radius, color="0.6"))
    y_up_axes(ax, lo, hi)
    top.set_xlim(lo[0], hi[0])
    top.set_ylim(hi[2], lo[2])
    top.set_aspect("equal")
    top.set_xlabel("x (m)")
    top.set_ylabel("z (m)")
    top.set_title("top view (white: start, green: position constraints, blue: partial trajectories)")
    fig.suptitle(title or f"{scene.name}: planned paths (red: vortex, blue: laminar)")
    fig.tight_layout()
    out = Path(out)
    fig.savefig(out)
    plt.close(fig)
    return out

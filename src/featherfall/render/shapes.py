"""Static scene geometry for the previews: ground quad, boxes and cylinders as triangle lists.

Each builder returns (positions (m, 3), normals (m, 3)) float32 arrays, three rows per
triangle, counter-clockwise seen from outside.
"""

from __future__ import annotations

import numpy as np

from ..geometry import Box, Cylinder

GROUND_REACH = 5.0  #: the ground quad reaches this many domain half-extents from the centre


def _tris(quads_or_tris: list[np.ndarray], normals: list[np.ndarray]):
    return (np.concatenate(quads_or_tris).astype(np.float32), np.concatenate(normals).astype(np.float32))


def ground_quad(lower, upper) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = np.asarray(lower, float), np.asarray(upper, float)
    c = 0.5 * (lo + hi)
    r = GROUND_REACH * max(0.5 * max(hi[0] - lo[0], hi[2] - lo[2]), 1e-3)
    y = lo[1]
    a, b, cc, d = ([c[0] - r, y, c[2] - r], [c[0] - r, y, c[2] + r], [c[0] + r, y, c[2] + r], [c[0] + r, y, c[2] - r])
    pos = np.array([a, b, cc, a, cc, d], float)
    return pos.astype(np.float32), np.tile([0.0, 1.0, 0.0], (6, 1)).astype(np.float32)


def box_triangles(box: Box) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = np.asarray(box.lower, float), np.asarray(box.upper, float)
    pos, nrm = [], []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            n = np.zeros(3)
            n[axis] = sign
            u, v = (axis + 1) % 3, (axis + 2) % 3
            corners = []
            for du, dv in ((0, 0), (1, 0), (1, 1), (0, 1)):
                p = np.empty(3)
                p[axis] = hi[axis] if sign > 0 else lo[axis]
                p[u] = hi[u] if du else lo[u]
                p[v] = hi[v] if dv else lo[v]
                corners.append(p)
            a, b, c, d = corners
            tri = np.array([a, b, c, a, c, d])
            if np.cross(b - a, c - a) @ n < 0:
                tri = tri[[0, 2, 1, 3, 5, 4]]
            pos.append(tri)
            nrm.append(np.tile(n, (6, 1)))
    return _tris(pos, nrm)


def cylinder_triangles(cy: Cylinder, segments: int = 40) -> tuple[np.ndarray, np.ndarray]:
    a = np.asarray(cy.axis, float)
    u = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 0, 1.0])
    u /= np.linalg.norm(u)
    v = np.cross(a, u)
    th = np.linspace(0, 2 * np.pi, segments + 1)
    radial = np.cos(th)[:, None] * u + np.sin(th)[:, None] * v  # (s+1, 3)
    base = np.asarray(cy.base, float)
    top = base + cy.height * a
    b0, b1 = base + cy.radius * radial[:-1], base + cy.radius * radial[1:]
    t0, t1 = top + cy.radius * radial[:-1], top + cy.radius * radial[1:]
    n0, n1 = radial[:-1], radial[1:]
    side = np.stack([b0, b1, t1, b0, t1, t0], 1).reshape(-1, 3)
    side_n = np.stack([n0, n1, n1, n0, n1, n0], 1).reshape(-1, 3)
    cap_top = np.stack([np.broadcast_to(top, t0.shape), t0, t1], 1).reshape(-1, 3)
    cap_bot = np.stack([np.broadcast_to(base, b0.shape), b1, b0], 1).reshape(-1, 3)
    return _tris([side, cap_top, cap_bot],
                 [side_n, np.tile(a, (len(cap_top), 1)), np.tile(-a, (len(cap_bot), 1))])


def obstacle_triangles(ob) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(ob, Box):
        return box_triangles(ob)
    if isinstance(ob, Cylinder):
        return cylinder_triangles(ob)
    raise TypeError(f"unknown obstacle {ob!r}")


#: Colours (linear RGB 0..1) of obstacles and of models without a texture.
BOX_COLOUR = (0.62, 0.60, 0.57)
CYLINDER_COLOUR = (0.58, 0.48, 0.38)
MODEL_COLOURS = {"leaf": (0.42, 0.58, 0.18), "maple": (0.80, 0.36, 0.12), "feather": (0.88, 0.87, 0.84)}
DEFAULT_MODEL_COLOUR = (0.75, 0.70, 0.55)


def obstacle_colour(ob) -> tuple[float, float, float]:
    return BOX_COLOUR if isinstance(ob, Box) else CYLINDER_COLOUR


def checker_cell(lower, upper) -> float:
    """Checker square (m) of the ground: about an eighth of the domain's width, rounded to
    1, 2 or 5 times a power of ten."""
    lo, hi = np.asarray(lower, float), np.asarray(upper, float)
    w = max(hi[0] - lo[0], hi[2] - lo[2], 1e-3) / 8
    e = np.floor(np.log10(w))
    m = w / 10 ** e
    m = 1.0 if m < 1.5 else 2.0 if m < 3.5 else 5.0
    return float(m * 10 ** e)

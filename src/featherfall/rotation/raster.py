"""The paper's drag torque (§6, Eq. 5): project, rasterise, sum per pixel.

The mesh (world orientation, torque origin = centre of mass at 0) is projected onto the plane
perpendicular to the stream direction v̂ (v the object's velocity relative to still air) with an
orthonormal in-plane frame (e1, e2) such that (e1, e2, v̂) is right-handed.  A square grid of
``pixels`` × ``pixels`` square cells covers the projection's bounding box (the square of its
longer side, centred on the box).  A pixel is covered when its centre lies in at least one
projected triangle (edges inclusive): coverage is visibility-free and counted once, so two layers
of a curled leaf shadow a pixel once.  Each covered pixel of area a_p at in-plane offset
(x, y) gets the force f_p = ½ c_d ρ |v|² a_p (−v̂), so its torque r_p × f_p about the centre of
mass has the two in-plane components

    τ_e1 = −P a_p y,   τ_e2 = P a_p x,       P = ½ c_d ρ |v|²

(r_p × (−P a_p v̂) with r_p = x e1 + y e2), summed over the pixels and mapped back to the world
by τ = τ_e1 e1 + τ_e2 e2.  The kernel is Numba-compiled (cached on disk).
"""

from __future__ import annotations

import math

import numba
import numpy as np

C_D = 1.2
"""Drag coefficient of a thin flat plate broadside to the flow at high Reynolds number
(≈ 1.17–1.2 for a square plate, Hoerner, *Fluid-Dynamic Drag*, 1965, ch. 3); the paper's c_d."""

RHO_AIR = 1.2
"""Density of air at about 20 °C and sea level, kg/m³ (1.204)."""

PIXELS = 64
"""Default raster resolution (pixels per side)."""


@numba.njit(cache=True, nogil=True)
def _raster_moments(px, py, faces, n):
    """Cover an n × n grid over the square bounding box of the projected points (px, py) with the
    projected triangles; returns (pixel side h, covered count, Σx, Σy) over covered pixel centres."""
    xmin = px.min()
    xmax = px.max()
    ymin = py.min()
    ymax = py.max()
    side = max(xmax - xmin, ymax - ymin)
    if not side > 0.0:
        return 0.0, 0, 0.0, 0.0
    h = side / n
    x0 = 0.5 * (xmin + xmax) - 0.5 * side
    y0 = 0.5 * (ymin + ymax) - 0.5 * side
    mask = np.zeros((n, n), dtype=np.bool_)
    eps_rel = 1e-12
    for t in range(faces.shape[0]):
        a = faces[t, 0]
        b = faces[t, 1]
        c = faces[t, 2]
        ax, ay, bx, by, cx, cy = px[a], py[a], px[b], py[b], px[c], py[c]
        area2 = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)
        if abs(area2) <= 1e-14 * side * side:
            continue                      # edge-on: no shadow
        sgn = 1.0 if area2 > 0 else -1.0
        eps = -eps_rel * abs(area2)
        # edge functions as affine forms E(x, y) = A x + B y + C, oriented so inside is >= 0
        A0 = -sgn * (by - ay)
        B0 = sgn * (bx - ax)
        C0 = -(A0 * ax + B0 * ay)
        A1 = -sgn * (cy - by)
        B1 = sgn * (cx - bx)
        C1 = -(A1 * bx + B1 * by)
        A2 = -sgn * (ay - cy)
        B2 = sgn * (ax - cx)
        C2 = -(A2 * cx + B2 * cy)
        fi0 = (min(ax, bx, cx) - x0) / h - 0.5
        fi1 = (max(ax, bx, cx) - x0) / h - 0.5
        fj0 = (min(ay, by, cy) - y0) / h - 0.5
        fj1 = (max(ay, by, cy) - y0) / h - 0.5
        i0 = max(0, int(math.floor(fi0)))
        i1 = min(n - 1, int(math.ceil(fi1)))
        j0 = max(0, int(math.floor(fj0)))
        j1 = min(n - 1, int(math.ceil(fj1)))
        for i in range(i0, i1 + 1):
            x = x0 + (i + 0.5) * h
            r0 = A0 * x + C0
            r1 = A1 * x + C1
            r2 = A2 * x + C2
            for j in range(j0, j1 + 1):
                y = y0 + (j + 0.5) * h
                if r0 + B0 * y >= eps and r1 + B1 * y >= eps and r2 + B2 * y >= eps:
                    mask[i, j] = True
    count = 0
    sx = 0.0
    sy = 0.0
    for i in range(n):
        x = x0 + (i + 0.5) * h
        for j in range(n):
            if mask[i, j]:
                count += 1
                sx += x
                sy += y0 + (j + 0.5) * h
    return h, count, sx, sy


def plane_frame(direction) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Orthonormal (e1, e2, d̂) with e1 × e2 = d̂ (right-handed), for a non-zero ``direction``."""
    d = np.asarray(direction, dtype=np.float64).reshape(3)
    d = d / np.linalg.norm(d)
    helper = np.array([1.0, 0.0, 0.0]) if abs(d[0]) < 0.9 else np.array([0.0, 0.0, 1.0])
    e1 = np.cross(helper, d)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(d, e1)
    return e1, e2, d


def drag_torque(vertices, faces, velocity, *, c_d: float = C_D, rho: float = RHO_AIR, pixels: int = PIXELS,
                min_speed: float = 1e-6, R=None) -> tuple[np.ndarray, np.ndarray, float]:
    """The paper's drag on a mesh moving with ``velocity`` (m/s) through still air (§6, Eq. 5).

    vertices (n, 3) world-oriented, relative to the torque origin (the centre of mass); faces
    (m, 3); with ``R`` (3, 3) the vertices are in the body frame and the body's orientation is R
    (world = R · body; cheaper than rotating them: the plane axes are rotated instead).  Returns (torque (3,) N m about the origin, force (3,) N, shadow area m²).  Below
    ``min_speed`` there is no drag (zeros).  See the module docstring for the method.
    """
    v = np.asarray(velocity, dtype=np.float64).reshape(3)
    speed = float(np.linalg.norm(v))
    if speed < min_speed:
        return np.zeros(3), np.zeros(3), 0.0
    e1, e2, vh = plane_frame(v)
    verts = np.asarray(vertices, dtype=np.float64)
    if R is not None:
        R = np.asarray(R, dtype=np.float64)
        px, py = verts @ (R.T @ e1), verts @ (R.T @ e2)
    else:
        px, py = verts @ e1, verts @ e2
    f = faces if isinstance(faces, np.ndarray) and faces.dtype == np.int64 and faces.flags.c_contiguous else \
        np.ascontiguousarray(faces, dtype=np.int64)
    h, count, sx, sy = _raster_moments(px, py, f, int(pixels))
    a = h * h
    P = 0.5 * c_d * rho * speed * speed
    tau = P * a * (-sy * e1 + sx * e2)
    area = a * count
    return tau, -P * area * vh, area


__all__ = ["C_D", "PIXELS", "RHO_AIR", "drag_torque", "plane_frame"]

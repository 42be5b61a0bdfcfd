"""Simple test bodies for validating the rotation models (not scene models)."""

from __future__ import annotations

import numpy as np

from ..models.mesh import Mesh, vertex_normals


def flat_plate(chord: float, span: float, nx: int = 8, nz: int = 4, name: str = "plate") -> Mesh:
    """A flat rectangular plate in the x–z plane (chord along x, span along z), centred at the
    origin, upper side +Y, triangulated as nx × nz quads with alternating diagonals (so the
    triangulation is centrally symmetric when nx and nz are even)."""
    xs = np.linspace(-0.5 * chord, 0.5 * chord, nx + 1)
    zs = np.linspace(-0.5 * span, 0.5 * span, nz + 1)
    X, Z = np.meshgrid(xs, zs, indexing="ij")
    verts = np.stack([X.ravel(), np.zeros(X.size), Z.ravel()], axis=1)
    faces = []
    for i in range(nx):
        for j in range(nz):
            a, b, c, d = i * (nz + 1) + j, (i + 1) * (nz + 1) + j, (i + 1) * (nz + 1) + j + 1, i * (nz + 1) + j + 1
            # counter-clockwise seen from +Y: (x, z) → normal +Y needs a, d, c order
            if (i + j) % 2 == 0:
                faces += [(a, d, c), (a, c, b)]
            else:
                faces += [(a, d, b), (d, c, b)]
    faces = np.array(faces)
    return Mesh(name, verts, faces, vertex_normals(verts, faces))


__all__ = ["flat_plate"]

"""Triangle meshes of the objects (§7: leaves and feathers), the common currency of rotation,
previews and exports.

Conventions: metres; Y up; a flat model lies in the x–z plane with its upper side facing +Y
and its tip along +X; vertices are centred at the model's centre of mass (a thin shell of
uniform surface density), so an object's animated transform places that centre on its
optimised path.  Faces are counter-clockwise seen from +Y (upper side).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np


class ModelError(ValueError):
    """A bad model or texture file.  The message is one line: ``<file>: <problem>``
    (with ``line <k>: `` after the file where a line is to blame)."""


@dataclass
class Mesh:
    """A textured triangle mesh.

    name: a short identifier (``"leaf"``, ``"maple"``, ``"feather"`` or a file's stem);
    vertices (n, 3) float64 m; faces (m, 3) int32 vertex indices; uvs (n, 2) float64 in [0, 1]
    or None; normals (n, 3) float64 unit vertex normals; texture (H, W, 4) uint8 RGBA (alpha
    cut-out) or None; double_sided: render and export both sides (thin leaves and vanes).
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    uvs: np.ndarray | None = None
    texture: np.ndarray | None = None
    double_sided: bool = True

    def __post_init__(self) -> None:
        self.vertices = np.ascontiguousarray(self.vertices, dtype=np.float64)
        self.faces = np.ascontiguousarray(self.faces, dtype=np.int32)
        self.normals = np.ascontiguousarray(self.normals, dtype=np.float64)
        n = len(self.vertices)
        if self.vertices.ndim != 2 or self.vertices.shape[1] != 3 or n < 3:
            raise ValueError(f"mesh {self.name!r}: vertices must be (n >= 3, 3), got {self.vertices.shape}")
        if self.faces.ndim != 2 or self.faces.shape[1] != 3 or len(self.faces) < 1:
            raise ValueError(f"mesh {self.name!r}: faces must be (m >= 1, 3), got {self.faces.shape}")
        if self.faces.min() < 0 or self.faces.max() >= n:
            raise ValueError(f"mesh {self.name!r}: face indices must lie in 0..{n - 1}")
        if self.normals.shape != (n, 3):
            raise ValueError(f"mesh {self.name!r}: normals must be ({n}, 3), got {self.normals.shape}")
        if self.uvs is not None:
            self.uvs = np.ascontiguousarray(self.uvs, dtype=np.float64)
            if self.uvs.shape != (n, 2):
                raise ValueError(f"mesh {self.name!r}: uvs must be ({n}, 2), got {self.uvs.shape}")
        if self.texture is not None:
            t = np.asarray(self.texture)
            if t.ndim != 3 or t.shape[2] != 4 or t.dtype != np.uint8:
                raise ValueError(f"mesh {self.name!r}: texture must be (H, W, 4) uint8 RGBA")
        if not (np.all(np.isfinite(self.vertices)) and np.all(np.isfinite(self.normals))):
            raise ValueError(f"mesh {self.name!r}: vertices and normals must be finite")

    def triangle_areas(self) -> np.ndarray:
        """(m,) m²."""
        a, b, c = (self.vertices[self.faces[:, k]] for k in range(3))
        return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)

    def face_normals(self) -> np.ndarray:
        """(m, 3) unit normals of the faces (right-hand rule on the vertex order)."""
        a, b, c = (self.vertices[self.faces[:, k]] for k in range(3))
        n = np.cross(b - a, c - a)
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)

    @property
    def area(self) -> float:
        """One-sided surface area, m²."""
        return float(self.triangle_areas().sum())

    @property
    def extent(self) -> float:
        """Longest side of the axis-aligned bounding box, m."""
        return float(np.ptp(self.vertices, axis=0).max())

    def centre_of_mass(self) -> np.ndarray:
        """(3,) m: centre of mass of a thin shell of uniform surface density (area-weighted
        triangle centroids)."""
        areas = self.triangle_areas()
        total = areas.sum()
        if not total > 0:
            raise ValueError(f"mesh {self.name!r}: zero area, no centre of mass")
        centroids = self.vertices[self.faces].mean(axis=1)
        return areas @ centroids / total

    def recentred(self) -> Mesh:
        """A copy translated so that its centre of mass is the origin."""
        return replace(self, vertices=self.vertices - self.centre_of_mass(), normals=self.normals.copy(),
                       uvs=None if self.uvs is None else self.uvs.copy())

    def second_moment(self) -> np.ndarray:
        """(3, 3) m⁴: ∫ x xᵀ dA over the surface, about the origin (exact).

        Per triangle a, b, c of area A: A/12 · (a aᵀ + b bᵀ + c cᵀ + s sᵀ), s = a + b + c.
        """
        tri = self.vertices[self.faces]                     # (m, 3 corners, 3)
        areas = self.triangle_areas()
        s = tri.sum(axis=1)
        outer = np.einsum("mki,mkj->mij", tri, tri) + np.einsum("mi,mj->mij", s, s)
        return np.einsum("m,mij->ij", areas / 12.0, outer)

    def inertia(self, mass: float) -> np.ndarray:
        """(3, 3) kg m²: inertia tensor about the centre of mass of a thin shell of total mass
        ``mass`` (kg) spread uniformly over the surface (one layer, both sides together).

        I = tr(C) 𝟙 − C with C = ∫ (x − c)(x − c)ᵀ dm, from the exact per-triangle second
        moments (:meth:`second_moment`).
        """
        if not mass > 0:
            raise ValueError(f"mesh {self.name!r}: mass must be > 0, got {mass}")
        total = self.area
        c = self.centre_of_mass()
        cov = mass * (self.second_moment() / total - np.outer(c, c))
        cov = 0.5 * (cov + cov.T)
        return np.trace(cov) * np.eye(3) - cov

    def projected_area(self, direction) -> float:
        """Area (m²) of the mesh's shadow on the plane perpendicular to ``direction`` (normalised
        here), for a flat-ish one-layer mesh: Σ_t A_t |n_t · d|.

        For a curved surface whose shadow overlaps itself this counts the overlap twice; it is
        the drag area of the surface seen from ``direction``, not the silhouette.
        """
        d = np.asarray(direction, dtype=np.float64).reshape(3)
        nd = np.linalg.norm(d)
        if not nd > 0:
            raise ValueError("direction must be non-zero")
        a, b, c = (self.vertices[self.faces[:, k]] for k in range(3))
        crossed = np.cross(b - a, c - a)                    # 2 A_t n_t
        return float(0.5 * np.abs(crossed @ (d / nd)).sum())

    def scaled(self, size: float) -> Mesh:
        """A copy scaled uniformly about the origin so that :attr:`extent` == ``size`` (m);
        normals, UVs and texture are unchanged."""
        if not size > 0:
            raise ValueError(f"mesh {self.name!r}: size must be > 0, got {size}")
        ext = self.extent
        if not ext > 0:
            raise ValueError(f"mesh {self.name!r}: zero extent, cannot scale")
        return replace(self, vertices=self.vertices * (size / ext), normals=self.normals.copy(),
                       uvs=None if self.uvs is None else self.uvs.copy())

    def transformed(self, R, t=(0.0, 0.0, 0.0)) -> Mesh:
        """A copy with vertices x ↦ R x + t (R (3, 3) invertible, normally a rotation; t (3,) m).

        Normals are mapped by R⁻ᵀ and renormalised; a reflection (det R < 0) also reverses the
        faces' vertex order so that the right-hand face normals keep agreeing with them.
        """
        R = np.asarray(R, dtype=np.float64)
        t = np.asarray(t, dtype=np.float64).reshape(3)
        if R.shape != (3, 3):
            raise ValueError(f"R must be (3, 3), got {R.shape}")
        det = np.linalg.det(R)
        if not abs(det) > 1e-300:
            raise ValueError("R must be invertible")
        normals = self.normals @ np.linalg.inv(R)
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-300)
        faces = self.faces[:, ::-1].copy() if det < 0 else self.faces.copy()
        return replace(self, vertices=self.vertices @ R.T + t, faces=faces, normals=normals,
                       uvs=None if self.uvs is None else self.uvs.copy())


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(n, 3) unit vertex normals: area-weighted sums of the right-hand face normals (a vertex
    on no face gets +Y)."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    a, b, c = (v[f[:, k]] for k in range(3))
    crossed = np.cross(b - a, c - a)                        # 2 A n, so the sum is area-weighted
    acc = np.zeros_like(v)
    for k in range(3):
        np.add.at(acc, f[:, k], crossed)
    norm = np.linalg.norm(acc, axis=1, keepdims=True)
    out = np.where(norm > 0, acc / np.maximum(norm, 1e-300), np.array([0.0, 1.0, 0.0]))
    return out

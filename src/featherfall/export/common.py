"""Shared checks of the exporters: animation arrays, output folders, names, obstacles, textures."""

from __future__ import annotations

import hashlib
import io
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..models.mesh import Mesh


@dataclass(frozen=True)
class Animation:
    """Checked animation arrays: names (n,), fps, positions (F, n, 3) float64 m, orientations
    (F, n, 4) float64 unit quaternions (w, x, y, z), made hemisphere-continuous per object."""

    names: list[str]
    fps: float
    positions: np.ndarray
    orientations: np.ndarray

    @property
    def frames(self) -> int:
        return int(self.positions.shape[0])


def check_animation(target: Path, names, fps, positions, orientations, meshes) -> Animation:
    """Validate the exporters' inputs; ValueError ``<target>: <problem>`` (one line) otherwise."""
    names = [str(n) for n in names]
    n = len(names)
    try:
        fps = float(fps)
    except (TypeError, ValueError):
        raise ValueError(f"{target}: fps must be a number, got {fps!r}") from None
    if not (np.isfinite(fps) and fps > 0):
        raise ValueError(f"{target}: fps must be > 0, got {fps}")
    pos = np.asarray(positions, dtype=np.float64)
    quat = np.asarray(orientations, dtype=np.float64)
    if n == 0:
        raise ValueError(f"{target}: no objects to export")
    if pos.ndim != 3 or pos.shape[1:] != (n, 3) or pos.shape[0] < 1:
        raise ValueError(f"{target}: positions must be (frames >= 1, {n}, 3), got {pos.shape}")
    if quat.shape != (pos.shape[0], n, 4):
        raise ValueError(f"{target}: orientations must be ({pos.shape[0]}, {n}, 4), got {quat.shape}")
    if len(meshes) != n:
        raise ValueError(f"{target}: {len(meshes)} meshes for {n} objects")
    for m in meshes:
        if not isinstance(m, Mesh):
            raise ValueError(f"{target}: meshes must be featherfall Mesh objects, got {type(m).__name__}")
    if len(set(names)) != n:
        raise ValueError(f"{target}: object names must be distinct")
    if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(quat))):
        raise ValueError(f"{target}: positions and orientations must be finite")
    norm = np.linalg.norm(quat, axis=-1, keepdims=True)
    if not np.all(norm > 1e-9):
        raise ValueError(f"{target}: orientations hold a zero quaternion")
    quat = continuous_quaternions(quat / norm)
    return Animation(names, fps, pos, quat)


def continuous_quaternions(q: np.ndarray) -> np.ndarray:
    """(F, n, 4) -> the same rotations with each quaternion's sign chosen so that consecutive
    frames of an object lie in one hemisphere (dot >= 0): slerp between keys then takes the short
    way round, as the animation meant."""
    q = np.array(q, dtype=np.float64)
    for f in range(1, len(q)):
        flip = np.einsum("ij,ij->i", q[f], q[f - 1]) < 0
        q[f, flip] *= -1
    return q


def prepare_output(path: str | os.PathLike, suffix: str) -> Path:
    """The output file ``path`` (``suffix`` appended when missing) after making sure its folder
    exists (created) and is writable; ValueError naming the path otherwise."""
    path = Path(path)
    if path.suffix.lower() != suffix:
        path = path.with_name(path.name + suffix)
    folder = path.parent
    for p in (folder, *folder.parents):
        if p.exists():
            if not p.is_dir():
                raise ValueError(f"{path}: cannot write, {p} is not a folder")
            break
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"{path}: cannot create output folder {folder} ({exc.strerror or exc})") from None
    if not os.access(folder, os.W_OK | os.X_OK):
        raise ValueError(f"{path}: output folder {folder} is not writable")
    if path.is_dir():
        raise ValueError(f"{path}: is a folder, expected a file path")
    return path


def write_atomic(path: Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` through a temporary file and a rename; ValueError on failure."""
    tmp = path.with_name("." + path.name + ".tmp")
    try:
        tmp.write_bytes(data)
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise ValueError(f"{path}: cannot write ({exc.strerror or exc})") from None
    return path


_IDENT = re.compile(r"[^A-Za-z0-9_]")


def sanitise(name: str, taken: set[str]) -> str:
    """A USD prim name (``[A-Za-z_][A-Za-z0-9_]*``) for ``name``, distinct from ``taken`` (added)."""
    base = _IDENT.sub("_", name) or "_"
    if base[0].isdigit():
        base = "_" + base
    out, k = base, 2
    while out in taken:
        out, k = f"{base}_{k}", k + 1
    taken.add(out)
    return out


def mesh_key(mesh: Mesh) -> str:
    """A content digest of a mesh: objects whose meshes are equal share one prototype."""
    h = hashlib.sha1()
    for a in (mesh.vertices, mesh.faces, mesh.normals, mesh.uvs, mesh.texture):
        h.update(b"-" if a is None else np.ascontiguousarray(a).tobytes())
    h.update(mesh.name.encode() + bytes([mesh.double_sided]))
    return h.hexdigest()


def distinct_meshes(meshes) -> tuple[list[Mesh], list[int]]:
    """(prototypes, index of each object's prototype), in order of first use."""
    protos, index, keys = [], [], {}
    by_id: dict[int, int] = {}
    for m in meshes:
        k = by_id.get(id(m))
        if k is None:
            digest = mesh_key(m)
            if digest not in keys:
                keys[digest] = len(protos)
                protos.append(m)
            k = by_id[id(m)] = keys[digest]
        index.append(k)
    return protos, index


def png_bytes(texture: np.ndarray) -> bytes:
    """RGBA (H, W, 4) uint8 -> PNG file bytes."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(texture, dtype=np.uint8), mode="RGBA").save(buf, format="PNG")
    return buf.getvalue()


def textured(mesh: Mesh) -> bool:
    return mesh.texture is not None and mesh.uvs is not None


@dataclass(frozen=True)
class BoxObstacle:
    lower: np.ndarray
    upper: np.ndarray


@dataclass(frozen=True)
class CylinderObstacle:
    centre: np.ndarray  # (3,) the middle of the axis
    axis: np.ndarray    # (3,) unit
    radius: float
    height: float


_AXES = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0)}


def normalise_obstacles(obstacles, target: Path) -> list[BoxObstacle | CylinderObstacle]:
    """Accept :class:`featherfall.geometry.Box`/``Cylinder``, their ``to_dict()`` form
    (``type``, cylinder ``base``), dicts ``{"kind": "box", "min", "max"}`` and
    ``{"kind": "cylinder", "centre", "radius", "height", "axis": "y" | [x, y, z]}``, and
    ``(kind, params)`` pairs; ValueError naming ``target`` for anything else."""
    out = []
    for i, ob in enumerate(obstacles or ()):
        if hasattr(ob, "to_dict"):
            ob = ob.to_dict()
        if isinstance(ob, (tuple, list)) and len(ob) == 2 and isinstance(ob[0], str):
            ob = {"kind": ob[0], **dict(ob[1])}
        if not isinstance(ob, dict):
            raise ValueError(f"{target}: obstacle[{i}] must be a dict or (kind, params), got {type(ob).__name__}")
        kind = ob.get("kind", ob.get("type"))
        try:
            if kind == "box":
                lo = np.asarray(ob["min"], float).reshape(3)
                hi = np.asarray(ob["max"], float).reshape(3)
                if not np.all(hi > lo):
                    raise ValueError("max must exceed min on every axis")
                out.append(BoxObstacle(lo, hi))
            elif kind == "cylinder":
                axis = ob.get("axis", "y")
                a = np.asarray(_AXES[axis.lower()] if isinstance(axis, str) else axis, float).reshape(3)
                if not np.linalg.norm(a) > 1e-12:
                    raise ValueError("axis must be non-zero")
                a = a / np.linalg.norm(a)
                r, h = float(ob["radius"]), float(ob["height"])
                if not (r > 0 and h > 0):
                    raise ValueError("radius and height must be > 0")
                if "centre" in ob or "center" in ob:
                    c = np.asarray(ob.get("centre", ob.get("center")), float).reshape(3)
                else:
                    c = np.asarray(ob["base"], float).reshape(3) + 0.5 * h * a
                out.append(CylinderObstacle(c, a, r, h))
            else:
                raise ValueError(f"kind {kind!r}: expected 'box' or 'cylinder'")
        except (KeyError, TypeError, ValueError) as exc:
            what = f"missing {exc}" if isinstance(exc, KeyError) else str(exc)
            raise ValueError(f"{target}: obstacle[{i}]: {what}") from None
    return out


def rotation_y_to(axis: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) turning +Y onto the unit vector ``axis``."""
    y = np.array([0.0, 1.0, 0.0])
    d = float(np.dot(y, axis))
    if d < -1 + 1e-12:
        return np.array([0.0, 1.0, 0.0, 0.0])  # half turn about X
    c = np.cross(y, axis)
    q = np.array([1.0 + d, *c])
    return q / np.linalg.norm(q)

"""User models: Wavefront ``.obj`` meshes with an optional PNG (or any Pillow-readable) texture.

The file is first checked line by line here (numbers, face sizes, index ranges, convexity of
polygons, with the line to blame), then read with ``trimesh``'s OBJ reader (polygons
fan-triangulated, hence the convexity check; a vertex used with different texture coordinates
or normals is split; materials are not read).  Normals are the file's when every face corner names one, else area-weighted face
normals.  The mesh is recentred at its centre of mass (thin shell) and optionally scaled.

Every problem raises :class:`~.mesh.ModelError` with one line naming the file:
``model.obj: line 12: face index 9 out of range (8 vertices)``.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from .mesh import Mesh, ModelError, vertex_normals


def _one_line(e: BaseException) -> str:
    msg = " ".join(str(e).split())
    return f"{type(e).__name__}: {msg}" if msg else type(e).__name__


def read_texture(path: str | Path) -> np.ndarray:
    """(H, W, 4) uint8 RGBA image read with Pillow (any mode converted to RGBA)."""
    from PIL import Image

    p = Path(path)
    if not p.exists():
        raise ModelError(f"{p.name}: no such file")
    try:
        with Image.open(p) as img:
            rgba = np.array(img.convert("RGBA"), dtype=np.uint8)
    except Exception as e:              # Pillow raises many types for a bad image
        raise ModelError(f"{p.name}: cannot read texture ({_one_line(e)})") from None
    if rgba.ndim != 3 or rgba.shape[2] != 4 or rgba.size == 0:
        raise ModelError(f"{p.name}: cannot read texture (unexpected shape {rgba.shape})")
    return rgba


def _check_obj_text(name: str, text: str) -> tuple[int, bool, bool]:
    """Validate the OBJ statements this project uses: numbers, face sizes, index ranges (positive
    indices against the whole file, negative ones relative to the line) and convexity of faces
    with more than three corners (trimesh fan-triangulates them).  Returns (number of faces,
    every corner has a texture coordinate, every corner has a normal)."""
    need = {"v": 3, "vt": 2, "vn": 3}
    data = {"v": [], "vt": [], "vn": []}
    face_lines = []                                     # (line number, corners, counts so far)
    lines = text.split("\n")
    i = 0
    while i < len(lines):
        lineno = i + 1
        line = lines[i]
        while line.endswith("\\") and i + 1 < len(lines):     # continuation
            i += 1
            line = line[:-1] + " " + lines[i]
        i += 1
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        key, *args = line.split()
        where = f"{name}: line {lineno}"
        if key in data:
            if len(args) < need[key]:
                raise ModelError(f"{where}: '{key}' needs {need[key]} numbers, got {len(args)}")
            try:
                vals = [float(a) for a in args[:need[key]]]
            except ValueError:
                raise ModelError(f"{where}: '{key}' has a value that is not a number") from None
            if not all(np.isfinite(vals)):
                raise ModelError(f"{where}: '{key}' has a value that is not finite")
            data[key].append(vals)
        elif key == "f":
            if len(args) < 3:
                raise ModelError(f"{where}: face has {len(args)} vertices (needs at least 3)")
            face_lines.append((where, args, {k: len(v) for k, v in data.items()}))
    if not face_lines:
        raise ModelError(f"{name}: no faces")
    total = {k: len(v) for k, v in data.items()}
    verts = np.asarray(data["v"], dtype=np.float64).reshape(-1, 3)
    what = {"v": "face index", "vt": "texture index", "vn": "normal index"}
    noun = {"v": "vertices", "vt": "texture coordinates", "vn": "normals"}
    all_vt = all_vn = True
    for where, corners, so_far in face_lines:
        vidx = []
        for corner in corners:
            parts = corner.split("/")
            if len(parts) > 3 or not parts[0]:
                raise ModelError(f"{where}: bad face corner {corner!r}")
            for kind, token in zip(("v", "vt", "vn"), parts):
                if not token:
                    continue
                try:
                    idx = int(token)
                except ValueError:
                    raise ModelError(f"{where}: bad face corner {corner!r}") from None
                n = total[kind] if idx > 0 else so_far[kind]
                if idx == 0 or not -n <= idx <= n:
                    raise ModelError(f"{where}: {what[kind]} {idx} out of range ({n} {noun[kind]})")
                if kind == "v":
                    vidx.append(idx - 1 if idx > 0 else so_far["v"] + idx)
            all_vt &= len(parts) >= 2 and bool(parts[1])
            all_vn &= len(parts) == 3 and bool(parts[2])
        if len(vidx) > 3:
            poly = verts[vidx]
            normal = np.cross(poly - poly.mean(axis=0), np.roll(poly, -1, axis=0) - poly.mean(axis=0)).sum(axis=0)
            turns = np.cross(poly - np.roll(poly, 1, axis=0), np.roll(poly, -1, axis=0) - poly) @ normal
            scale = np.linalg.norm(normal) * np.ptp(poly, axis=0).max() ** 2
            if np.any(turns < -1e-9 * scale):
                raise ModelError(f"{where}: face with {len(vidx)} corners is not convex "
                                 "(triangulate it when exporting)")
    return len(face_lines), all_vt, all_vn


def load_obj(path: str | Path, texture: str | Path | None = None, size: float | None = None) -> Mesh:
    """Read a Wavefront ``.obj`` as a :class:`~.mesh.Mesh` named after the file's stem.

    texture: an image file for the mesh's UVs (the file must then have texture coordinates);
    size: if given, scale uniformly so that the extent is ``size`` m (else the file's units are
    taken as metres).  Vertices are recentred at the centre of mass; UVs are kept per vertex
    (vertices split where corners disagree).  Raises :class:`ModelError` (one line).
    """
    p = Path(path)
    name = p.name
    if not p.exists():
        raise ModelError(f"{name}: no such file")
    if not p.is_file():
        raise ModelError(f"{name}: not a file")
    if size is not None and not (np.isfinite(size) and size > 0):
        raise ModelError(f"{name}: size must be a finite number > 0, got {size!r}")
    try:
        text = p.read_bytes().decode("utf-8", errors="replace").replace("\r\n", "\n").replace("\r", "\n")
    except OSError as e:
        raise ModelError(f"{name}: cannot read ({_one_line(e)})") from None
    _, all_vt, all_vn = _check_obj_text(name, text)

    from trimesh.exchange.obj import load_obj as trimesh_load_obj
    from trimesh.geometry import triangulate_quads

    # trimesh's raw OBJ reader (not trimesh.load: building a Trimesh may replace file normals)
    log = logging.getLogger("trimesh")
    level = log.level
    log.setLevel(logging.ERROR)
    try:
        with open(p, "rb") as fh:
            parts = list(trimesh_load_obj(fh, skip_materials=True)["geometry"].values())
    except Exception as e:
        raise ModelError(f"{name}: cannot read OBJ ({_one_line(e)})") from None
    finally:
        log.setLevel(level)
    vs, fs, uv_parts, n_parts, offset = [], [], [], [], 0
    for g in parts:
        v = np.asarray(g.get("vertices", np.empty((0, 3))), dtype=np.float64).reshape(-1, 3)
        f = g.get("faces")
        f = np.empty((0, 3), np.int64) if f is None or len(f) == 0 else \
            np.asarray(triangulate_quads(f), dtype=np.int64).reshape(-1, 3)   # raw reader keeps quads
        uv = getattr(g.get("visual"), "uv", None)
        uv_parts.append(None if uv is None or len(uv) != len(v) else np.asarray(uv, np.float64).reshape(-1, 2))
        vn = g.get("vertex_normals")
        n_parts.append(None if vn is None or len(vn) != len(v) else np.asarray(vn, np.float64).reshape(-1, 3))
        vs.append(v)
        fs.append(f + offset)
        offset += len(v)
    vertices = np.concatenate(vs) if vs else np.empty((0, 3))
    faces = np.concatenate(fs) if fs else np.empty((0, 3), np.int64)
    if len(faces) == 0 or len(vertices) < 3:
        raise ModelError(f"{name}: no faces")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise ModelError(f"{name}: cannot read OBJ (face indices out of range after triangulation)")
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    if not np.linalg.norm(np.cross(b - a, c - a), axis=1).sum() > 0:
        raise ModelError(f"{name}: all faces have zero area")

    uvs = np.concatenate(uv_parts) if all_vt and all(u is not None for u in uv_parts) else None
    normals = None
    if all_vn and all(n is not None for n in n_parts):
        n = np.concatenate(n_parts)
        length = np.linalg.norm(n, axis=1, keepdims=True)
        if np.all(np.isfinite(n)) and np.all(length > 0):
            normals = n / length
    if normals is None:
        normals = vertex_normals(vertices, faces)

    tex = None
    if texture is not None:
        if uvs is None:
            raise ModelError(f"{name}: has no texture coordinates (vt on every face) for texture "
                             f"{Path(texture).name}")
        tex = read_texture(texture)
    try:
        mesh = Mesh(name=p.stem, vertices=vertices, faces=faces, normals=normals, uvs=uvs, texture=tex)
        mesh = mesh.recentred()
        if size is not None:
            mesh = mesh.scaled(float(size))
    except ValueError as e:
        raise ModelError(f"{name}: {' '.join(str(e).split())}") from None
    return mesh

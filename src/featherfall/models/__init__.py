"""Object models (§7): triangle meshes with textures, procedural leaves and feathers, user .obj."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np

from .mesh import Mesh, ModelError
from .objfile import load_obj, read_texture

BUILTIN = ("leaf", "maple", "feather")

#: the built-in models' builders, by name, in :mod:`.procedural` (imported when a mesh is built:
#: its triangulation brings SciPy's spatial module, a quarter of a second, which a command whose
#: meshes are all kept, :func:`builtin_mesh`, does not need)
_BUILDER_NAMES = {"leaf": "elliptic_leaf", "maple": "maple_leaf", "feather": "feather"}
_BUILDERS: dict = {}


def _builder(model: str):
    if model not in _BUILDERS:
        from . import procedural

        _BUILDERS[model] = getattr(procedural, _BUILDER_NAMES[model])
    return _BUILDERS[model]


def __getattr__(name: str):
    if name in _BUILDER_NAMES.values():
        from . import procedural

        return getattr(procedural, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def model_mesh(model: str, size: float, seed: int = 0) -> Mesh:
    """The mesh of a scene object's ``model``: a built-in name (:data:`BUILTIN`) built with
    ``seed``, or the path of an ``.obj`` file, scaled to ``size`` (extent, m) and recentred.

    A built-in mesh is kept between runs (:func:`builtin_mesh`).  An ``.obj`` uses a texture next
    to it with the same stem and a ``.png`` extension when one exists and the file has texture
    coordinates.  Raises :class:`ModelError` for a bad file.
    """
    if model in _BUILDER_NAMES:
        return builtin_mesh(model, size, seed)
    mesh = load_obj(model, size=size)
    png = Path(model).with_suffix(".png")
    if mesh.uvs is not None and png.is_file():
        mesh.texture = read_texture(png)
    return mesh


#: areal density (kg/m² of one face) of the built-in models at their default mass.  Leaves: a fallen
#: leaf weighs about its dry mass, and the mean dry leaf mass per area of 85 temperate woody species
#: is 68.6 g/m² (Niinemets & Kull 1994; 12–560 g/m² across woody plants, Niinemets 1999) — about
#: the 70 g/m² paper whose measured falls the flight model is held against.  Feathers: no measured
#: figure was found; 45 g/m² gives a 20 cm feather 0.3 g and a 14 cm one 0.14 g (a contour feather
#: of a few centimetres weighs about 0.05 g, a large flight feather up to about 1.5 g, by popular
#: sources only) — an assumption, stated as such in docs/design.md.
AREAL_DENSITY = {"leaf": 0.070, "maple": 0.070, "feather": 0.045}


def one_face_area(mesh: Mesh) -> float:
    """The area (m²) of the mesh's surface (one face of a thin shell)."""
    import numpy as np

    t = mesh.vertices[mesh.faces]
    return float(0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1).sum())


def default_mass(model: str, size: float, seed: int = 0) -> float:
    """The default mass (kg) of a built-in ``model`` of ``size`` m: :data:`AREAL_DENSITY` times its
    mesh's area.  Raises KeyError for a model that is not built in (give its mass)."""
    return AREAL_DENSITY[model] * one_face_area(model_mesh(model, size, seed))


__all__ = ["AREAL_DENSITY", "BUILTIN", "Mesh", "default_mass", "one_face_area", "ModelError", "elliptic_leaf", "feather", "load_obj", "maple_leaf", "model_mesh",
           "read_texture"]


_MESH_ARRAYS = ("vertices", "faces", "normals", "uvs", "texture")


def _mesh_key(model: str, size: float, seed: int) -> str:
    """Changes with the arguments and with the code that builds the models, so a stale entry is
    never read."""
    import hashlib

    h = hashlib.sha256(f"{model}|{float(size)!r}|{int(seed)}".encode())
    for mod in ("procedural.py", "textures.py", "mesh.py"):
        with open(Path(__file__).with_name(mod), "rb") as fh:
            h.update(fh.read())
    return h.hexdigest()[:32]


def builtin_mesh(model: str, size: float, seed: int = 0) -> Mesh:
    """A built-in model's mesh (:data:`BUILTIN`), built once and kept in the cache folder
    (:func:`featherfall.cache.cache_dir`): a procedural maple leaf or feather takes most of a
    second to triangulate and texture, which every command that loads a scene paid for its default
    mass.  The kept arrays are the built ones, bit for bit.  A damaged entry is said in one line,
    built again and replaced; an unwritable cache folder is passed over (the mesh is built)."""
    import zipfile

    from ..cache import cache_dir

    file = None
    try:
        file = cache_dir() / "meshes" / f"{model}-{_mesh_key(model, size, seed)}.npz"
        if file.exists():
            with np.load(file, allow_pickle=False) as z:
                parts = {k: (np.array(z[k]) if k in z.files else None) for k in _MESH_ARRAYS}
                return Mesh(str(z["name"]), parts["vertices"], parts["faces"], parts["normals"], parts["uvs"],
                            parts["texture"], bool(z["double_sided"]))
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as e:
        if file is not None and file.exists():
            print(f"featherfall: {file}: damaged mesh cache entry ({type(e).__name__}); building the {model} "
                  f"again and replacing it", file=sys.stderr)
    mesh = _builder(model)(size=size, seed=seed)
    if file is not None:
        try:
            file.parent.mkdir(parents=True, exist_ok=True)
            arrays = {k: getattr(mesh, k) for k in _MESH_ARRAYS if getattr(mesh, k) is not None}
            tmp = file.with_name(f".{file.name}.{os.getpid()}.tmp.npz")
            np.savez_compressed(tmp, name=np.array(mesh.name), double_sided=np.array(mesh.double_sided), **arrays)
            os.replace(tmp, file)
        except OSError:
            pass
    return mesh

"""Object models (§7): triangle meshes with textures, procedural leaves and feathers, user .obj."""

from __future__ import annotations

from pathlib import Path

from .mesh import Mesh, ModelError
from .objfile import load_obj, read_texture
from .procedural import elliptic_leaf, feather, maple_leaf

BUILTIN = ("leaf", "maple", "feather")

_BUILDERS = {"leaf": elliptic_leaf, "maple": maple_leaf, "feather": feather}


def model_mesh(model: str, size: float, seed: int = 0) -> Mesh:
    """The mesh of a scene object's ``model``: a built-in name (:data:`BUILTIN`) built with
    ``seed``, or the path of an ``.obj`` file, scaled to ``size`` (extent, m) and recentred.

    An ``.obj`` uses a texture next to it with the same stem and a ``.png`` extension when one
    exists and the file has texture coordinates.  Raises :class:`ModelError` for a bad file.
    """
    build = _BUILDERS.get(model)
    if build is not None:
        return build(size=size, seed=seed)
    mesh = load_obj(model, size=size)
    png = Path(model).with_suffix(".png")
    if mesh.uvs is not None and png.is_file():
        mesh.texture = read_texture(png)
    return mesh


__all__ = ["BUILTIN", "Mesh", "ModelError", "elliptic_leaf", "feather", "load_obj", "maple_leaf", "model_mesh",
           "read_texture"]

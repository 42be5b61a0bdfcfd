"""Exports of an animation for other tools: USD (:func:`write_usd`) and glTF 2.0 binary
(:func:`write_glb`), and :func:`write_exports` for a scene's output folder."""

from __future__ import annotations

from .folder import write_exports
from .gltf import write_glb
from .usd import write_usd

__all__ = ["write_exports", "write_glb", "write_usd"]

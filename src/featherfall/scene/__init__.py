"""The scene: the user's input to planning (§2, §4) — objects, their starts,
constraints, keyframes, partial trajectories and obstacles — read from a TOML
scene file, validated, and resolved into plain arrays.

    from featherfall.scene import load_scene
    scene = load_scene("scenes/maze.toml")
    for c in scene.constraints_for("f1"): ...

The file format is documented in ``docs/scenes.md``.
"""

from .load import load_scene, parse_scene, scene_from_dict
from .model import (BUILTIN_MODELS, ROTATION_MODES, SCENE_FORMAT_VERSION, Constraint, Group, Keyframe, Scene,
                    SceneError, SceneObject)

__all__ = [
    "BUILTIN_MODELS",
    "ROTATION_MODES",
    "SCENE_FORMAT_VERSION",
    "Constraint",
    "Group",
    "Keyframe",
    "Scene",
    "SceneError",
    "SceneObject",
    "load_scene",
    "parse_scene",
    "scene_from_dict",
]

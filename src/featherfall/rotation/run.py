"""`featherfall rotate`: DIR/optimized.npz (or any plan-layout file) in, DIR/animation.npz and the
report's ``rotation`` section out (§6).

Translation is the input's centre-of-mass path exactly (the optimised path is the contract);
only the orientations are computed, per object, from its mesh (``model_mesh(obj.model, obj.size,
seed)``, seed defaulting to the scene's) and mass, starting from identity (the model lies flat)
at rest.  The load model is chosen per object: the object's ``rotation`` key in the scene file
(``[[object]]`` or ``[[group]]``) when it has one, else the ``mode`` argument (the command's
``--mode``, the pipeline's ``rotation_mode``), else "paper" (the paper's §6 model); "quasi-steady"
is the thin-plate model beyond the paper.  An explicit ``mode`` is the default for objects
without a key; it does not override a key.
"""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from ..models import model_mesh
from ..planning.plan import read_plan, save_plan_file, update_report
from ..scene import Scene
from .dynamics import MODES, RotationParams, rotate_object


def rotate_animation(scene: Scene, in_path: str | Path, out_dir: str | Path, mode: str | None = None,
                     seed: int | None = None, params: RotationParams | None = None) -> dict:
    """Compute every object's orientations along the path in ``in_path`` and write
    DIR/animation.npz (plan layout: names, fps, positions, velocities, annotations copied,
    orientations filled) and DIR/report.json → ``rotation``.  Returns that section.

    mode: the load model, "paper" or "quasi-steady", of every object whose scene entry has no
    ``rotation`` key (default: ``params.mode`` when params are given, else "paper"); an object's
    own key always wins.  seed: the models' seed (default ``scene.seed``); params:
    load/integrator parameters, shared by all objects except for their mode.  The section's
    ``mode`` is that default mode; each entry of ``objects`` names the ``mode`` it was rotated
    with (and its angular damping, which depends on the mode unless ``params.damping`` is set).
    Raises PlanFileError for a missing or mismatched input file, ValueError for an unknown mode.
    """
    if mode is None:
        mode = params.mode if params is not None else "paper"
    if mode not in MODES:
        raise ValueError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    params = RotationParams(mode=mode) if params is None else replace(params, mode=mode)
    for obj in scene.objects:
        if obj.rotation is not None and obj.rotation not in MODES:
            raise ValueError(f"object {obj.name!r}: rotation must be one of {', '.join(MODES)}, "
                             f"got {obj.rotation!r}")
    t0 = time.perf_counter()
    d = read_plan(in_path, scene)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    seed = scene.seed if seed is None else int(seed)
    fps = float(d["fps"])
    positions, velocities = d["positions"], d["velocities"]
    F, n = positions.shape[:2]
    orientations = np.zeros((F, n, 4))
    objects = []
    for i, obj in enumerate(scene.objects):
        t1 = time.perf_counter()
        obj_params = params if obj.rotation in (None, mode) else replace(params, mode=obj.rotation)
        mesh = model_mesh(obj.model, obj.size, seed)
        q, w = rotate_object(mesh, obj.mass, velocities[:, i], fps, obj_params)
        orientations[:, i] = q
        normal_y = np.abs(np.einsum("fj,j->f", _normals(q), np.array([0.0, 1.0, 0.0])))
        objects.append({"object": obj.name, "mode": obj_params.mode,
                        "angular_damping": obj_params.angular_damping,
                        "max_angular_speed_rad_s": float(np.linalg.norm(w, axis=1).max()),
                        "mean_tilt_deg": float(np.degrees(np.arccos(np.clip(normal_y, 0.0, 1.0))).mean()),
                        "seconds": time.perf_counter() - t1})
    save_plan_file(out / "animation.npz", [str(x) for x in d["names"]], fps, positions, velocities, orientations,
                   d["annotations"])
    section = {"mode": mode, "input": str(in_path), "seed": seed, "objects": objects,
               "parameters": {"c_d": params.c_d, "rho": params.rho, "pixels": params.pixels,
                              "substeps": params.substeps, "angular_damping": params.angular_damping,
                              "c_n": params.c_n, "c_t": params.c_t, "c_r": params.c_r},
               "seconds": time.perf_counter() - t0}
    update_report(out, {"rotation": section})
    return section


def describe_modes(section: dict) -> str:
    """'paper' or, where scene keys chose others, e.g. 'paper (2 of 5 objects quasi-steady by scene key)'."""
    mode = section["mode"]
    others: dict[str, int] = {}
    for o in section["objects"]:
        if o.get("mode", mode) != mode:
            others[o["mode"]] = others.get(o["mode"], 0) + 1
    if not others:
        return mode
    n = len(section["objects"])
    return f"{mode} ({', '.join(f'{k} of {n} objects {m}' for m, k in others.items())} by scene key)"


def _normals(q: np.ndarray) -> np.ndarray:
    """(F, 4) -> (F, 3): the model's up axis (+Y, the upper side's normal) in the world."""
    w, x, y, z = q.T
    return np.stack([2 * (x * y - w * z), 1 - 2 * (x * x + z * z), 2 * (y * z + w * x)], axis=1)


__all__ = ["describe_modes", "rotate_animation"]

"""`featherfall rotate`: DIR/optimized.npz (or any plan-layout file) in, DIR/animation.npz and the
report's ``rotation`` section out (§6).

Translation is the input's centre-of-mass path exactly (the optimised path is the contract);
only the orientations are computed, per object, from its mesh (``model_mesh(obj.model, obj.size,
seed)``, seed defaulting to the scene's) and mass, starting from identity (the model lies flat)
at rest.  The load model is one ``mode`` for all objects ("paper" by default; "quasi-steady"
beyond the paper) — the scene schema has no per-object rotation key.
"""

from __future__ import annotations

import time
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

    mode: "paper" (default) or "quasi-steady"; seed: the models' seed (default ``scene.seed``);
    params: load/integrator parameters (its mode is replaced by ``mode`` when given).
    Raises PlanFileError for a missing or mismatched input file, ValueError for an unknown mode.
    """
    if mode is None:
        mode = params.mode if params is not None else "paper"
    if mode not in MODES:
        raise ValueError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    params = RotationParams(mode=mode) if params is None else RotationParams(**{**params.__dict__, "mode": mode})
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
        mesh = model_mesh(obj.model, obj.size, seed)
        q, w = rotate_object(mesh, obj.mass, velocities[:, i], fps, params)
        orientations[:, i] = q
        normal_y = np.abs(np.einsum("fj,j->f", _normals(q), np.array([0.0, 1.0, 0.0])))
        objects.append({"object": obj.name, "max_angular_speed_rad_s": float(np.linalg.norm(w, axis=1).max()),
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


def _normals(q: np.ndarray) -> np.ndarray:
    """(F, 4) -> (F, 3): the model's up axis (+Y, the upper side's normal) in the world."""
    w, x, y, z = q.T
    return np.stack([2 * (x * y - w * z), 1 - 2 * (x * x + z * z), 2 * (y * z + w * x)], axis=1)


__all__ = ["rotate_animation"]

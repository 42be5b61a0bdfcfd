"""Benchmark: rotation refinement (§6) and headless previews, against the issue's goals.

    python benchmarks/rotate_render.py [--repeats 3]

* rotation: `rotate_object` for one leaf mesh along a 300-frame planned path (the letters
  scene's first leaf), both modes; goal ≤ 1 s per object per 300 frames.  The mesh is built once
  outside the timing (it is shared by every object of a model).
* the quasi-steady loads' fused Numba kernel against the same loads written with NumPy arrays
  (the previous implementation), side by side: ``rotate_object`` with each;
* previews: `render_frames` of the 25 leaves of `scenes/letters25.toml` at 640×360, 60 frames,
  GL (EGL; Mesa's llvmpipe here) and the CPU fallback; goal ≥ 20 frames/s.
Prints one JSON line per case (medians).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from featherfall.models import model_mesh
from featherfall.planning import plan_scene
from featherfall.render import render_frames
from featherfall.rotation import RotationParams, rotate_object
from featherfall.scene import load_scene

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    scene = load_scene(ROOT / "scenes" / "letters25.toml")
    plan = plan_scene(scene, workers=2)
    mesh = model_mesh("leaf", scene.objects[0].size, seed=scene.seed)
    vel = plan.velocities[:, 0]
    for mode in ("paper", "quasi-steady"):
        params = RotationParams(mode=mode)
        rotate_object(mesh, scene.objects[0].mass, vel[:10], scene.fps, params)  # compile
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            rotate_object(mesh, scene.objects[0].mass, vel, scene.fps, params)
            times.append(time.perf_counter() - t0)
        print(json.dumps({"case": "rotate_object", "mode": mode, "frames": len(vel), "triangles": len(mesh.faces),
                          "seconds_median": float(np.median(times)), "goal_seconds": 1.0}), flush=True)
        if mode == "quasi-steady":
            from featherfall.rotation import dynamics

            fused = dynamics._plate_loads
            dynamics._plate_loads = dynamics.plate_loads_reference
            try:
                ref = []
                for _ in range(args.repeats):
                    t0 = time.perf_counter()
                    rotate_object(mesh, scene.objects[0].mass, vel, scene.fps, params)
                    ref.append(time.perf_counter() - t0)
            finally:
                dynamics._plate_loads = fused
            print(json.dumps({"case": "rotate_object", "mode": mode, "loads": "numpy reference",
                              "seconds_median": float(np.median(ref)),
                              "ratio_to_kernel": float(np.median(ref) / np.median(times))}), flush=True)
    meshes = [model_mesh(o.model, o.size, seed=scene.seed) for o in scene.objects]
    q = np.zeros(plan.positions.shape[:2] + (4,))
    q[..., 0] = 1.0
    for backend in ("gl", "cpu"):
        rates = []
        used = backend
        for _ in range(args.repeats):
            try:
                fr = render_frames(scene, plan.names, plan.positions, q, meshes, 640, 360, frames=range(60),
                                   backend=backend)
            except Exception as exc:  # no GL here: say so, measure the rest
                print(json.dumps({"case": "render_frames", "backend": backend, "error": str(exc)}), flush=True)
                break
            t0 = time.perf_counter()
            n = sum(1 for _ in fr)
            rates.append(n / (time.perf_counter() - t0))
            used = getattr(fr, "renderer", backend)
            fr.close()
        if rates:
            print(json.dumps({"case": "render_frames", "backend": backend, "renderer": used, "objects": len(meshes),
                              "size": [640, 360], "frames": 60, "frames_per_second_median": float(np.median(rates)),
                              "goal_frames_per_second": 20}), flush=True)


if __name__ == "__main__":
    with tempfile.TemporaryDirectory():
        main()

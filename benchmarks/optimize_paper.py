"""Benchmark: the paper-scale spacetime optimisation (§7, Fig. 6) end to end.

    python benchmarks/optimize_paper.py [--outer 3] [--iterations 1] [--object-rounds 3] [--window 30]
        [--no-style-guard] [--out DIR]

Scene ``scenes/letters25.toml``: 25 leaves of 5 particles (125 object particles) with 2744 gas
particles (the paper: 2500 + 125), 300 frames, let go over 3 s and landing to spell "HI" on the
ground.  Plans the
scene, then runs ``featherfall optimize``'s own code path (``run_optimisation``) and prints one
JSON line with: wall time, peak memory, iterations, E and each term before and after, the SPH
residual drop (E_x and E_v together, as weighted in E), every keyframe error, how far objects
moved from their planned paths (max and mean), the group coherence before and after, the
optimised field's size at the objects and the gas, the style guard's scores and cuts, and the
optimised path's plausibility checks.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import tempfile
import time
from pathlib import Path

import numpy as np

from featherfall.planning import plan_scene, write_plan
from featherfall.scene import load_scene
from featherfall.spacetime.run import run_optimisation
from featherfall.spacetime.solver import OptimiseOptions

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--outer", type=int, default=OptimiseOptions.outer)
    ap.add_argument("--iterations", type=int, default=OptimiseOptions.iterations)
    ap.add_argument("--window", type=int, default=30)
    ap.add_argument("--method", default="lbfgs")
    ap.add_argument("--object-rounds", type=int, default=OptimiseOptions.object_rounds)
    ap.add_argument("--path-radius", type=float, default=OptimiseOptions.path_radius)
    ap.add_argument("--path-growth", type=float, default=OptimiseOptions.path_growth)
    ap.add_argument("--no-style-guard", action="store_true", help="let the iterates leave the style (the former default)")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    scene = load_scene(ROOT / "scenes" / "letters25.toml")
    out = args.out or Path(tempfile.mkdtemp(prefix="ff-paper-"))
    # the benchmark times the whole optimisation: never resume a checkpoint an earlier run left here
    (out / "optimize.checkpoint.npz").unlink(missing_ok=True)
    t0 = time.perf_counter()
    npz, _ = write_plan(plan_scene(scene, workers=2), out)
    t_plan = time.perf_counter() - t0
    opts = OptimiseOptions(method=args.method, outer=args.outer, iterations=args.iterations, window=args.window,
                           object_rounds=args.object_rounds, path_radius=args.path_radius,
                           path_growth=args.path_growth, style_guard=not args.no_style_guard)

    def progress(d):
        print(f"  {time.perf_counter() - t0:7.1f} s  pass {d['outer'] + 1}  iteration {d['iteration']}  "
              f"E {d['cost']:.5g}  (E_x {d['E_x']:.4g}  E_v {d['E_v']:.4g}  E_c {d['E_c']:.4g})", flush=True)

    t1 = time.perf_counter()
    sec = run_optimisation(scene, npz, out, opts, progress=progress)
    wall = time.perf_counter() - t1
    w = sec["weights"]
    before, after = sec["terms"][0], sec["terms"][-1]
    sph_before = w["E_x"] * before["E_x"] + w["E_v"] * before["E_v"]
    sph_after = w["E_x"] * after["E_x"] + w["E_v"] * after["E_v"]
    with np.load(out / "optimized.npz") as z, np.load(npz) as p:
        moved = np.linalg.norm(z["positions"] - p["positions"], axis=2)
    keyframes = [{"object": c["object"], "frame": c["frame"], "error": c["error"], "radius": c["radius"]}
                 for c in sec["constraints"] if c["kind"] == "position" and not c["is_start"]]
    print(json.dumps({
        "case": "optimize_paper", "out": str(out), "plan_seconds": t_plan, "optimize_seconds": wall,
        "peak_memory_bytes": int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024,
        "particles": sec["particles"], "sph": sec["sph"], "iterations": sec["iterations"],
        "passes": len(sec["pass_starts"]), "E_before": sec["cost"][0], "E_after": sec["cost"][-1],
        "terms_before": before, "terms_after": after, "sph_residual_before": sph_before,
        "sph_residual_after": sph_after, "sph_residual_drop": sph_before / max(sph_after, 1e-300),
        "max_constraint_error": sec["max_constraint_error"],
        "keyframe_error_max": max((k["error"] for k in keyframes), default=0.0),
        "keyframes": keyframes, "moved_from_plan_max_m": float(moved.max()),
        "moved_from_plan_mean_m": float(moved.mean()), "coherence_before": sec["coherence_before"],
        "coherence_after": sec["coherence_after"], "vortices": len(sec["vortices"]),
        "wind": sec.get("wind"), "accepted_object_steps": sec.get("accepted_object_steps"), "converged": sec.get("converged"), "accepted_rollouts": sec["accepted_rollouts"],
        "rejected_steps": sec["rejected_steps"], "style_guard": sec.get("style_guard"), "notes": sec["notes"], "nproc": os.cpu_count(),
        "field_objects": sec["field"]["objects"], "field_gas_p99": sec["field"]["gas"]["total"]["p99"],
        "plausibility": [(c["name"], c["value"], c["passed"]) for c in
                         json.loads((out / "report.json").read_text())["plausibility"]["optimized.npz"]["checks"]],
    }), flush=True)


if __name__ == "__main__":
    main()

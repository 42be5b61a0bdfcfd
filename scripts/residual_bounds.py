"""What bounds the optimisation's SPH residual while the style is held: the two measures of
``featherfall.spacetime.bounds`` for a run's plan and optimised path and for the style database.

    .venv/bin/python scripts/residual_bounds.py SCENE RUN_DIR [--segments N] [--json FILE]

1. The still-air floor: each object as a drag particle in still air (the optimisation's object
   model with the gas at rest), its velocity residual without a field and after the best field
   no larger than 1.2 / 2.5 / 3.7 m/s² at every object and frame (no smoothness asked) — how far a
   field of the database's size could take the residual down if the motion stayed as it is.
2. Pair velocity differences: the rms |Δv| of objects at the same instant by their distance, for
   the run's objects and for the database's tracers traced through the same simulation — whether
   one air flow could carry the objects (in a flow, nearby objects move alike).

docs/design.md ("What bounds the SPH residual") and BENCHMARKS.md quote its output.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def main(argv=None) -> int:
    from featherfall.database.store import MotionDatabase
    from featherfall.motion.coherence import database_pair_differences, pair_velocity_differences
    from featherfall.motion.file import read_plan, resting_of
    from featherfall.motion.plausibility import reference_database
    from featherfall.scene import load_scene
    from featherfall.spacetime.bounds import floor_summary, residual_floor
    from featherfall.spacetime.problem import SOUND_MACH, held_frames, terminal_speed
    from featherfall.sph.model import SPHParams

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene")
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--segments", type=int, default=2000, help="database segments for the floor (seeded draw)")
    ap.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = ap.parse_args(argv)

    scene = load_scene(args.scene)
    plan_path = args.run_dir / "plan.npz"
    db_path = reference_database(scene, plan_path)
    k = [SPHParams.drag_coefficient(terminal_speed(o)) for o in scene.objects]
    substeps = SPHParams.for_spacing(4.0 / 14, mach=SOUND_MACH, dt_frame=1.0 / scene.fps, drag=tuple(k)).substeps
    out: dict = {"scene": str(args.scene), "database": str(db_path), "substeps": int(substeps)}

    for name in ("plan.npz", "optimized.npz"):
        p = args.run_dir / name
        if not p.exists():
            continue
        plan = read_plan(p, scene)
        held = held_frames(scene, resting_of(plan))
        active = ~(held[1:] & held[:-1])
        out[name] = {"floor": residual_floor(plan["positions"], plan["velocities"], scene.fps, k,
                                             substeps=substeps, active=active),
                     "pairs": pair_velocity_differences(plan["positions"], plan["velocities"], ~held)}

    db = MotionDatabase.load(db_path)
    rng = np.random.default_rng(0)
    total = sum(g.n for g in db.groups)
    kd = SPHParams.drag_coefficient(terminal_speed(scene.objects[0]))
    sums, count = 0.0, 0
    for g in db.groups:
        m = min(g.n, max(1, int(round(args.segments * g.n / total))))
        W = g.world(np.sort(rng.choice(g.n, size=m, replace=False)))
        Vw = np.gradient(W, 1.0 / db.fps, axis=1)
        # each segment an object of its own; two frames left out at each end (central differences)
        P, Vv = np.swapaxes(W[:, 2:-2], 0, 1), np.swapaxes(Vw[:, 2:-2], 0, 1)
        f = residual_floor(P, Vv, db.fps, np.full(P.shape[1], kd), substeps=substeps)
        sums, count = sums + np.array(f["residual"]), count + f["transitions"]
    out["database"] = {"path": str(db_path), "floor": floor_summary(sums, count, db.fps, f["bounds"]),
        "pairs": database_pair_differences(db)}

    bounds = out["database"]["floor"]["bounds"]
    print(f"still-air floor (drag particles, gas at rest; {substeps} substeps): the residual's drop that the best "
          f"field of each size could give")
    print(f"  {'motion':14s} {'transitions':>11s} {'rms need':>9s}  " + "  ".join(f"≤{b:g} m/s²" for b in bounds[1:]))
    for name in ("database", "plan.npz", "optimized.npz"):
        if name in out:
            f = out[name]["floor"]
            print(f"  {name:14s} {f['transitions']:11d} {f['rms_m_s2']:7.2f}    "
                  + "  ".join(f"{d:8.2f}×" for d in f["drop"][1:]))
    edges = out["database"]["pairs"]["edges_m"]
    print("rms |Δv| (m/s) of objects at the same instant, by distance (m):")
    print(f"  {'motion':14s} " + " ".join(f"{a:g}–{b:g}".rjust(9) for a, b in zip(edges[:-1], edges[1:])))
    for name in ("database", "plan.npz", "optimized.npz"):
        if name in out:
            r = out[name]["pairs"]["rms_m_s"]
            print(f"  {name:14s} " + " ".join(("–" if x is None else f"{x:.2f}").rjust(9) for x in r))
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

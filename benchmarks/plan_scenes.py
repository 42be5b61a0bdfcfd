"""Benchmark: planning (§4) on the maze and on many objects to one keyframe.

    python benchmarks/plan_scenes.py [--repeats 10] [--db PATH]

Cases (one JSON line each):
* ``plan_maze``: one 300-frame feather path through scenes/maze.toml, median over scene seeds
  of the whole ``plan_object`` (RRT, refinement, blending, retiming, checks);
* ``plan_maze_no_connect``: the same with the RRT-Connect heuristic switched off (the plain
  bidirectional RRT of the paper), and their ratio;
* ``plan_letters``: every object of scenes/letters.toml (a group falling to a text keyframe),
  whole ``plan_scene`` with 2 worker processes;
* the style statistics of the maze plans against the database (Kolmogorov–Smirnov D).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from pathlib import Path


from featherfall.database.store import MotionDatabase
from featherfall.planning import plan_scene
from featherfall.planning import plan as plan_mod
from featherfall.planning.library import SegmentLibrary
from featherfall.planning.rrt import StylisticRRT
from featherfall.scene import load_scene

ROOT = Path(__file__).resolve().parents[1]


def maze_case(lib, repeats: int, connect_steps: int) -> dict:
    scene = load_scene(ROOT / "scenes" / "maze.toml")
    times, statuses, speed = [], [], []
    original = StylisticRRT.__init__

    def patched(self, library, **kw):
        original(self, library, **{**kw, "connect_steps": connect_steps})

    StylisticRRT.__init__ = patched
    try:
        for seed in range(repeats):
            scene.seed = seed
            t0 = time.perf_counter()
            op = plan_mod.plan_object(scene, 0, lib)
            times.append(time.perf_counter() - t0)
            statuses.append(op.portions[0]["status"])
            speed.append(op.portions[0]["speed_factor"])
    finally:
        StylisticRRT.__init__ = original
    return {"seconds_median": statistics.median(times), "seconds_max": max(times),
            "reached": statuses.count("reached") / repeats,
            "collision_free_success": sum(s != "failed" for s in statuses) / repeats,
            "speed_factor_median": statistics.median(speed), "repeats": repeats}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--db", default=None)
    args = ap.parse_args()
    meta = {"nproc": os.cpu_count()}
    scene = load_scene(ROOT / "scenes" / "maze.toml")
    db = MotionDatabase.load(args.db or plan_mod.database_for(scene, None))
    lib = SegmentLibrary.from_database(db)
    ours = maze_case(lib, args.repeats, connect_steps=3)
    print(json.dumps({"case": "plan_maze", **ours, **meta}), flush=True)
    plain = maze_case(lib, args.repeats, connect_steps=0)
    print(json.dumps({"case": "plan_maze_no_connect", **plain, **meta}), flush=True)
    print(json.dumps({"case": "plan_maze_ratio", "no_connect_over_connect":
                      plain["seconds_median"] / ours["seconds_median"]}), flush=True)
    plan = plan_scene(scene, args.db)
    print(json.dumps({"case": "plan_maze_style", **plan.report["style"]}), flush=True)
    letters = load_scene(ROOT / "scenes" / "letters.toml")
    t0 = time.perf_counter()
    res = plan_scene(letters, None, workers=2)
    dt = time.perf_counter() - t0
    r = res.report
    print(json.dumps({"case": "plan_letters", "objects": r["objects"], "frames": r["frames"], "seconds": dt,
                      "status": r["status"], "constraints_satisfied": r["constraints_satisfied"],
                      "style": r["style"]["planned"], "baseline": r["style"]["straight_line_baseline"], **meta}),
          flush=True)


if __name__ == "__main__":
    main()

"""The air stage (``OptimiseOptions.air_stage``) where nearby objects move like one air, and where
they do not: the SPH residual's drop, E, the style score and the time, with and without it, in one
run.

    .venv/bin/python benchmarks/air_stage.py [--leaves 25] [--frames 60] [--outer 3]
    .venv/bin/python benchmarks/air_stage.py --scene scenes/letters25.toml --plan DIR/plan.npz

Without --scene the scene is one flow of the shipped leaf database: ``--leaves`` of its tracers, traced
through the same simulation over the same ``--frames`` frames (the simulation and window whose
tracers' speeds spread most), at least 0.3 m apart at the start, airborne throughout. Their
paths, unchanged, are the plan: leaves carried by one air. With --scene/--plan a planned scene
is run instead (letters25's plan, whose group now shares one air; a plan of each leaf on its own
gives leaves whose paths come from different flows). Paper-scale gas (4/14 m,
2744 particles), 5 particles per leaf, the style guard as `featherfall optimize` runs it.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np


def flow_scene(leaves: int, frames: int, out: Path) -> tuple[Path, Path, dict]:
    """The one-flow scene and its plan in ``out``: (scene path, plan path, its source)."""
    from featherfall.database.store import MotionDatabase, shipped_database
    from featherfall.motion.file import save_plan_file

    db = MotionDatabase.load(shipped_database("leaf"))
    tracks: dict = {}
    for g in db.groups:
        W = g.world()
        for i in range(g.n):
            sim, traj, first = (int(a) for a in g.source[i])
            d = tracks.setdefault((sim, traj), {})
            for j in range(W.shape[1]):
                d.setdefault(first + j, W[i, j])
    lo, hi = (np.asarray(a, float) for a in db.meta["config"]["domain"])
    n_frames = int(db.meta["config"]["frames"])
    best = None
    for sim in sorted({s for s, _ in tracks}):
        for f0 in range(0, n_frames - frames + 1, 10):
            paths = []
            for (s, _), d in tracks.items():
                if s != sim or not all(f0 + j in d for j in range(frames)):
                    continue
                P = np.array([d[f0 + j] for j in range(frames)])
                if P[:, 1].min() > lo[1] + 0.3 and (P > lo + 0.1).all() and (P < hi - 0.1).all():
                    paths.append(P)
            if len(paths) < leaves:
                continue
            paths = np.array(paths)
            centre = paths[:, 0].mean(axis=0)
            pick: list[int] = []
            for i in np.argsort(np.linalg.norm(paths[:, 0] - centre, axis=1)):
                if all(np.linalg.norm(paths[i, 0] - paths[k, 0]) >= 0.3 for k in pick):
                    pick.append(int(i))
                if len(pick) == leaves:
                    break
            if len(pick) < leaves:
                continue
            chosen = paths[pick]
            spread = float(np.std(np.linalg.norm(np.gradient(chosen, 1 / db.fps, axis=1), axis=2)))
            if best is None or spread > best[0]:
                best = (spread, sim, f0, chosen)
    if best is None:
        raise SystemExit(f"no simulation has {leaves} tracers airborne together for {frames} frames")
    spread, sim, f0, chosen = best
    P = np.swapaxes(chosen, 0, 1)
    V = np.gradient(P, 1 / db.fps, axis=0)
    names = [f"leaf_{k:03d}" for k in range(leaves)]
    objs = "".join(f"[[object]]\nname = '{n}'\nmodel = 'leaf'\nmass = 0.0008\nsize = 0.12\n"
                   f"start = {{ frame = 0, position = {P[0, k].tolist()}, velocity = {V[0, k].tolist()} }}\n"
                   for k, n in enumerate(names))
    scene = out / "oneflow.toml"
    scene.write_text(f"[scene]\nname = 'oneflow'\nfps = {db.fps:g}\nframes = {frames}\n"
                     f"domain = [{lo.tolist()}, {hi.tolist()}]\nstyle = 'leaf'\nseed = 1\n" + objs)
    q = np.zeros((frames, leaves, 4))
    q[..., 0] = 1.0
    plan = save_plan_file(out / "plan.npz", names, db.fps, P, V, q, np.zeros((frames, leaves), np.int8),
                          resting=np.zeros((frames, leaves), bool))
    return scene, plan, {"simulation": sim, "first_frame": f0, "speed_std_m_s": spread}


def run(scene_path: Path, plan: Path, air: bool, outer: int) -> dict:
    from featherfall.motion.coherence import pair_velocity_differences
    from featherfall.scene import load_scene
    from featherfall.spacetime.problem import OptimisationProblem
    from featherfall.spacetime.run import style_score
    from featherfall.spacetime.solver import OptimiseOptions, optimise

    scene = load_scene(scene_path)
    prob = OptimisationProblem.from_plan(scene, plan, gas_spacing=4.0 / 14, particles_per_object=5)
    opts = OptimiseOptions(air_stage=air, outer=outer)
    score = style_score(scene, plan, prob.names, opts.style_guard_speed)
    t0 = time.perf_counter()
    res = optimise(prob, opts, style=score)
    seconds = time.perf_counter() - t0
    w = opts.weights(prob.params.dt_frame)
    sph = [w["E_x"] * t["E_x"] + w["E_v"] * t["E_v"] for t in (res.terms[0], res.terms[-1])]
    centres, vel = prob.centres(res.X), prob.centres(res.V)
    pairs = pair_velocity_differences(centres, vel)
    return {"air_stage": air, "seconds": seconds, "passes": len(res.pass_starts), "E": [res.cost[0], res.cost[-1]],
            "sph": sph, "drop": sph[0] / sph[1], "E_c": res.terms[-1]["E_c"], "style_score": float(score(centres)),
            "style_limit": res.style_guard["limit"] if res.style_guard else None,
            "air": res.air, "accepted_air_steps": res.accepted_air_steps,
            "pairs_0.3_0.5_m": pairs["rms_m_s"][pairs["edges_m"].index(0.3)]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--leaves", type=int, default=25)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--outer", type=int, default=3)
    ap.add_argument("--scene", type=Path, default=None)
    ap.add_argument("--plan", type=Path, default=None)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    if (args.scene is None) != (args.plan is None):
        raise SystemExit("--scene and --plan go together")
    source = None
    if args.scene is None:
        args.scene, args.plan, source = flow_scene(args.leaves, args.frames, Path(tempfile.mkdtemp(prefix="ff-air-")))
        print(f"one flow: simulation {source['simulation']}, frames {source['first_frame']}–"
              f"{source['first_frame'] + args.frames - 1}, speed std {source['speed_std_m_s']:.2f} m/s")
    rows = [run(args.scene, args.plan, air, args.outer) for air in (False, True)]
    for r in rows:
        kept = f"{r['accepted_air_steps']} of {len(r['air'])} kept" if r["air_stage"] else "off"
        print(f"  air stage {kept:12s} {r['seconds']:6.1f} s  E {r['E'][0]:8.1f} -> {r['E'][1]:8.1f}  SPH residual "
              f"{r['sph'][0]:8.1f} -> {r['sph'][1]:7.1f} ({r['drop']:.1f}x)  E_c {r['E_c']:7.1f}  style "
              f"{r['style_score']:.3f} (limit {r['style_limit']:.3f})")
    if args.json:
        args.json.write_text(json.dumps({"source": source, "runs": rows}, indent=1, default=float))


if __name__ == "__main__":
    main()

"""The planning report: constraints re-measured, clearance, smoothness, timings, style."""

from __future__ import annotations

import numpy as np
from scipy import stats

from ..database.segment import curvature
from ..database.store import MotionDatabase
from ..scene import Scene
from ..spacetime.coherence import group_coherence
from .problem import Workspace


def constraint_tolerance(scene: Scene) -> float:
    """Exact constraints hold to 1e-6 of the domain size (the largest extent)."""
    ext = np.asarray(scene.domain[1], float) - np.asarray(scene.domain[0], float)
    return 1e-6 * float(np.max(ext))


def measure_constraints(scene: Scene, names: list[str], positions: np.ndarray, velocities: np.ndarray) -> list[dict]:
    """Every constraint of every object: target, achieved, error, radius, satisfied."""
    tol = constraint_tolerance(scene)
    out = []
    for i, name in enumerate(names):
        for c in scene.constraints_for(name):
            if c.kind == "path":
                f0, f1 = c.frames
                achieved = positions[f0:f1 + 1, i]
                err = float(np.max(np.linalg.norm(achieved - c.target, axis=1)))
                target = np.asarray(c.target).tolist()
                achieved_l = achieved.tolist()
            else:
                arr = positions if c.kind == "position" else velocities
                a = arr[c.frame, i]
                err = float(np.linalg.norm(a - c.target))
                target, achieved_l = np.asarray(c.target).tolist(), a.tolist()
            out.append({"object": name, "frame": int(c.frame), "kind": c.kind, "target": target,
                        "achieved": achieved_l, "error": err, "radius": float(c.radius),
                        "satisfied": bool(err <= c.radius + tol), "is_start": bool(c.is_start),
                        "source": c.source})
    return out


def dense_clearance(ws: Workspace, path: np.ndarray, samples: int = 4) -> tuple[float, float]:
    """(distance to the nearest obstacle surface, margin to the nearest violation) over a path
    sampled ``samples`` times per frame interval, metres."""
    s = (np.arange(samples) / samples)[None, :, None]
    dense = np.concatenate([(path[:-1, None] + s * (path[1:] - path[:-1])[:, None]).reshape(-1, 3), path[-1:]])
    return float(np.min(ws.obstacle_distance(dense))), float(np.min(ws.clearance_of(dense)))


def _curv_speed(paths: list[np.ndarray], fps: float) -> tuple[np.ndarray, np.ndarray]:
    curv, speed = [], []
    for p in paths:
        if len(p) < 3:
            continue
        v = np.linalg.norm(np.diff(p, axis=0), axis=1) * fps
        moving = v > 1e-3
        if moving.sum() < 3:
            continue
        speed.append(v[moving])
        curv.append(curvature(p)[1:-1][moving[1:] & moving[:-1]])
    if not curv:
        return np.zeros(0), np.zeros(0)
    return np.concatenate(curv), np.concatenate(speed)


def style_statistics(db: MotionDatabase, paths: list[np.ndarray], fps: float, anchors: list[tuple], seed: int = 0,
                     max_reference: int = 600) -> dict:
    """Two-sample Kolmogorov–Smirnov statistics of curvature and speed: planned paths
    against the database's own trajectories, and a straight-line-with-noise baseline
    (same ends and frame count as each planned portion, 2 cm Gaussian noise) against them."""
    rng = np.random.default_rng(seed)
    ref = []
    for g in db.groups:
        idx = rng.choice(g.n, size=min(g.n, max_reference // max(len(db.groups), 1)), replace=False)
        ref.extend(list(g.world(np.sort(idx))))
    ref_k, ref_v = _curv_speed(ref, db.fps)
    plan_k, plan_v = _curv_speed(paths, fps)
    base = []
    for (a, fa), (b, fb) in anchors:
        n = fb - fa + 1
        if n >= 3:
            base.append(np.linspace(a, b, n) + 0.02 * rng.normal(size=(n, 3)))
    base_k, base_v = _curv_speed(base, fps)

    def ks(x, y):
        if len(x) < 2 or len(y) < 2:
            return None
        return float(stats.ks_2samp(x, y).statistic)

    return {"statistic": "two-sample Kolmogorov-Smirnov D (0 = same distribution, 1 = disjoint)",
            "planned": {"curvature_ks": ks(plan_k, ref_k), "speed_ks": ks(plan_v, ref_v)},
            "straight_line_baseline": {"curvature_ks": ks(base_k, ref_k), "speed_ks": ks(base_v, ref_v)},
            "median": {"database_curvature": float(np.median(ref_k)) if len(ref_k) else None,
                       "planned_curvature": float(np.median(plan_k)) if len(plan_k) else None,
                       "database_speed": float(np.median(ref_v)) if len(ref_v) else None,
                       "planned_speed": float(np.median(plan_v)) if len(plan_v) else None},
            "samples": {"database": int(len(ref_v)), "planned": int(len(plan_v)), "baseline": int(len(base_v))}}


def build_report(scene: Scene, db: MotionDatabase, plans, positions, velocities, timings: dict) -> dict:
    from .plan import _workspace

    names = [p.name for p in plans]
    cons = measure_constraints(scene, names, positions, velocities)
    dist, margin = np.inf, np.inf
    for i, p in enumerate(plans):
        ws = _workspace(scene, scene.objects[i])
        d, m = dense_clearance(ws, positions[:, i])
        dist, margin = min(dist, d), min(margin, m)
    jumps = np.linalg.norm(np.diff(velocities, axis=0), axis=2) if len(velocities) > 1 else np.zeros((0, 1))
    anchors = []
    for p in plans:
        for q in p.portions:
            fa, fb = q["frames"]
            i = names.index(p.name)
            anchors.append(((positions[fa, i], fa), (positions[fb, i], fb)))
    planned_paths = []
    for p in plans:
        for q in p.portions:
            fa, fb = q["frames"]
            planned_paths.append(p.positions[fa:fb + 1])
    rrt = [q for p in plans for q in p.portions]
    statuses = [q["status"] for q in rrt]
    overall = "failed" if "failed" in statuses else ("best_effort" if "best_effort" in statuses else "reached")
    return {
        "scene": scene.name,
        "status": overall,
        "objects": len(plans),
        "frames": scene.frames,
        "fps": scene.fps,
        "constraints": cons,
        "constraints_satisfied": all(c["satisfied"] for c in cons),
        "max_constraint_error": max((c["error"] - c["radius"] for c in cons), default=0.0),
        "min_clearance_m": None if not np.isfinite(dist) else dist,
        "min_clearance_margin_m": None if not np.isfinite(margin) else margin,
        "max_velocity_jump": float(jumps.max()) if jumps.size else 0.0,
        "timings": dict(timings),
        "rrt": rrt,
        "style": style_statistics(db, planned_paths, scene.fps, anchors, seed=scene.seed),
        "coherence": group_coherence(positions, velocities),
    }

"""`featherfall optimize`: scene + plan in, ``optimized.npz`` and the report's ``optimization``
section out, with checkpoints, resume and a clean Ctrl-C (§5).

``DIR/optimized.npz`` has the layout of ``plan.npz`` (object centres of mass, their SPH
velocities, identity orientations, the plan's annotations).  A checkpoint
(``DIR/optimize.checkpoint.npz``: the solver's whole state at a boundary between stages,
:mod:`featherfall.spacetime.checkpoint`, and a digest of the inputs) is written atomically at the
first boundary ``checkpoint_seconds`` after the last, at the end of each outer pass and on Ctrl-C;
a rerun with the same inputs resumes from it and ends with the uninterrupted run's result, bit for
bit; a finished run removes it.
"""

from __future__ import annotations

import hashlib
import json
import os
import resource
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from ..motion.coherence import group_coherence
from ..motion.file import save_plan_file, velocities_of
from ..motion.measures import constraint_tolerance, measure_constraints
from ..motion.report import update_report
from ..scene import Scene
from .checkpoint import SolverState
from .problem import OptimisationProblem
from .solver import OptimiseOptions, OptimiseResult, air_stage_on, optimise, vortex_stretches

CHECKPOINT = "optimize.checkpoint.npz"


def _digest(scene: Scene, plan_path: Path, opts: OptimiseOptions, extra: dict) -> str:
    h = hashlib.sha256()
    h.update(json.dumps(scene.to_dict(), sort_keys=True, default=str).encode())
    h.update(Path(plan_path).read_bytes())
    h.update(json.dumps({**asdict(opts), **extra}, sort_keys=True).encode())
    return h.hexdigest()[:16]


def _atomic_savez(path: Path, **arrays) -> None:
    tmp = path.with_name("." + path.name + ".tmp")
    with open(tmp, "wb") as fh:
        np.savez(fh, **arrays)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def _object_states(problem: OptimisationProblem, X: np.ndarray, V: np.ndarray):
    c = problem.centres(X)
    v = problem.centres(V)
    return c, v


def infeasible_pairs(scene: Scene, v_max: float) -> list[dict]:
    """Pairs of exact position constraints of one object that no motion slower than ``v_max`` can
    meet: |Δx| / Δt > v_max between consecutive constrained frames.  The optimisation still meets
    both (the hard constraints win) and reports the pair as a best compromise."""
    out = []
    for name in scene.object_names:
        pts = sorted((c.frame, c) for c in scene.constraints_for(name) if c.kind == "position")
        for (fa, a), (fb, b) in zip(pts, pts[1:]):
            if fb <= fa:
                continue
            gap = float(np.linalg.norm(np.asarray(b.target) - np.asarray(a.target))) - a.radius - b.radius
            speed = gap * scene.fps / (fb - fa)
            if speed > v_max:
                out.append({"object": name, "frames": [int(fa), int(fb)],
                            "constraints": [a.source or "start", b.source or "start"],
                            "required_speed": speed, "v_max": v_max})
    return out


def _magnitudes(a: np.ndarray) -> dict:
    m = np.linalg.norm(a.reshape(-1, 3), axis=1)
    if not len(m):
        return {"rms": 0.0, "p99": 0.0, "max": 0.0}
    return {"rms": float(np.sqrt(np.mean(m * m))), "p99": float(np.percentile(m, 99)), "max": float(m.max())}


def field_statistics(problem: OptimisationProblem, X: np.ndarray, vortices, wind) -> dict:
    """The optimised force field's acceleration where it acts (per frame j ≥ 1, at the particles'
    positions of frame j − 1, as the predictor applies it), at the object and at the gas particles:
    {rms, p99, max} in m/s² of the total, the vortices and the wind, and the vortices' share of the
    field's mean square, Σ|a_vortex|² / (Σ|a_vortex|² + Σ|a_wind|²) (0 without vortices)."""
    from ..fields import ForceField

    F = len(X)
    dt = problem.params.dt_frame
    vf = ForceField(list(vortices), []) if vortices else None
    objects = np.concatenate(problem.members) if problem.members else np.zeros(0, np.int64)
    gas = np.flatnonzero(problem.kind == 0)
    parts = {"objects": objects, "gas": gas}
    acc = {k: {"vortices": [], "wind": []} for k in parts}
    for j in range(1, F):
        x, t = X[j - 1], (j - 1) * dt
        a_v = vf.evaluate(x, t) if vf is not None else np.zeros_like(x)
        a_w = wind.evaluate(x, t) if wind is not None else np.zeros_like(x)
        for k, idx in parts.items():
            acc[k]["vortices"].append(a_v[idx])
            acc[k]["wind"].append(a_w[idx])
    out = {"vortices": len(vortices), "wind": wind is not None}
    for k in parts:
        av = np.concatenate(acc[k]["vortices"]) if acc[k]["vortices"] else np.zeros((0, 3))
        aw = np.concatenate(acc[k]["wind"]) if acc[k]["wind"] else np.zeros((0, 3))
        sv, sw = float(np.sum(av * av)), float(np.sum(aw * aw))
        out[k] = {"total": _magnitudes(av + aw), "vortices": _magnitudes(av), "wind": _magnitudes(aw),
                  "vortex_share": sv / (sv + sw) if sv + sw > 0 else 0.0}
    return out


def style_score(scene: Scene, plan_path: str | Path, names: list[str], speed_share: float = 1.0):
    """The style guard's score (solver.StyleGuard): the objects' centres (frames, objects, 3) →
    the plausibility goals' :class:`~featherfall.motion.plausibility.StyleScore` against the style
    database the report measures the optimised path with, the scene's partial trajectories left
    out as there; ``speed_share``: :class:`~featherfall.motion.plausibility.StyleScore`'s."""
    from ..motion.plausibility import (StyleScore, database_reference, ground_of, prescribed_frames,
                                       reference_database)

    score = StyleScore(database_reference(str(reference_database(scene, plan_path))).samples, speed_share)
    fps, ground, prescribed = scene.fps, ground_of(scene), prescribed_frames(scene, names)
    return lambda centres: score.of_paths(centres, fps, ground, prescribed)


def run_optimisation(scene: Scene, plan_path: str | Path, out_dir: str | Path, opts: OptimiseOptions | None = None,
                     *, gas_spacing: float | None = 4.0 / 14, particles_per_object: int = 5,
                     checkpoint_seconds: float = 120.0, progress=None, message=None) -> dict:
    """Optimise and write DIR/optimized.npz and DIR/report.json → optimization.  Returns the section."""
    opts = opts or OptimiseOptions()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    problem = OptimisationProblem.from_plan(scene, plan_path, gas_spacing=gas_spacing,
                                            particles_per_object=particles_per_object)
    digest = _digest(scene, Path(plan_path), opts, {"gas_spacing": gas_spacing, "ppo": particles_per_object})
    ck = out / CHECKPOINT
    resume, resumed, ck_problem = None, False, None
    if ck.exists():
        import zipfile

        try:
            with np.load(ck, allow_pickle=False) as z:
                if str(z["digest"]) == digest:
                    resume, resumed = SolverState.from_arrays(z), True
                    if message:
                        message(f"resuming from {ck} ({resume.where})")
                else:
                    ck_problem = f"{ck}: a checkpoint of other inputs (scene, plan or options changed); starting afresh"
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as e:
            ck_problem = f"{ck}: unreadable checkpoint ({type(e).__name__}: {e}); starting afresh from the plan"
        if ck_problem and message:
            message(ck_problem)
    last = {"t": time.perf_counter()}

    def write_checkpoint(st: SolverState) -> None:
        _atomic_savez(ck, digest=np.array(digest), **st.to_arrays())
        last["t"] = time.perf_counter()

    def on_state(st: SolverState) -> None:
        """Every boundary's state: written at each pass's end, and otherwise at the first boundary
        ``checkpoint_seconds`` after the last write."""
        if st.phase == 0 and st.outer > 0 and not (resume is not None and st.outer == resume.outer
                                                    and resume.phase == 0):
            write_checkpoint(st)
            if message:
                message(f"pass {st.outer} done: checkpoint written to {ck}")
        elif time.perf_counter() - last["t"] >= checkpoint_seconds:
            write_checkpoint(st)

    c0, v0 = _object_states(problem, problem.X0, problem.V0)
    before = group_coherence(c0, velocities_of(c0, scene.fps))
    res: OptimiseResult = optimise(problem, opts, progress=progress, resume=resume, on_state=on_state,
                                   style=style_score(scene, plan_path, problem.names, opts.style_guard_speed)
                                   if opts.style_guard else None)
    centres, cvel = _object_states(problem, res.X, res.V)
    # the plan's clearance kept: no centre nearer an obstacle than half its size (spacetime.clearance)
    from .clearance import keep_clearance

    fixed = np.zeros(centres.shape[:2], bool) if problem.held is None else np.array(problem.held, bool)
    for o, name in enumerate(problem.names):
        for c in scene.constraints_for(name):
            fixed[c.frames[0]:c.frames[1] + 1, o] = True
    centres, cvel, clearance = keep_clearance(scene, centres, cvel, problem.resting, scene.fps, fixed)
    q = np.zeros(centres.shape[:2] + (4,))
    q[..., 0] = 1.0
    save_plan_file(out / "optimized.npz", problem.names, scene.fps, centres, cvel, q, problem.annotations,
                   resting=problem.resting)
    if res.interrupted:
        if res.state is not None:  # the last boundary the run reached: a rerun goes on from there
            write_checkpoint(res.state)
    else:
        ck.unlink(missing_ok=True)
    cons = measure_constraints(scene, problem.names, centres, cvel)
    section = {
        "iterations": res.iterations,
        "cost": res.cost,
        "weights": opts.weights(problem.params.dt_frame),
        "pass_starts": res.pass_starts,
        "terms": res.terms,
        "constraints": cons,
        "max_constraint_error": max((c["error"] - c["radius"] for c in cons), default=0.0),
        "constraint_tolerance": constraint_tolerance(scene),
        "vortices": [{"centre": v.centre.tolist(), "orientation": v.axis.tolist(), "strength": v.strength,
                      "t0": v.t0, "duration": v.duration, "radius": v.core_radius} for v in res.vortices],
        "coherence_before": before,
        "coherence_after": group_coherence(centres, velocities_of(centres, scene.fps)),
        "seconds": time.perf_counter() - t0,
        "peak_memory_bytes": int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024,
        "method": opts.method,
        "particles": {"gas": problem.n_gas, "objects": int(len(problem.m) - problem.n_gas)},
        "interrupted": res.interrupted,
        "resumed": resumed,
        "checkpoint_not_resumed": ck_problem,
        "moved_from_plan_m": float(np.max(np.linalg.norm(centres - problem.planned, axis=2))),
        "clearance": clearance,
        "infeasible_constraints": infeasible_pairs(scene, problem.params.v_max),
        "wind": res.wind.to_dict() if res.wind is not None else None,
        "accepted_force_fields": res.accepted_fields,
        "accepted_object_steps": res.accepted_object_steps,
        "passes": len(res.pass_starts),
        "converged": res.converged,
        "tol": opts.tol,
        "rejected_steps": res.rejected_steps,
        "accepted_rollouts": res.accepted_rollouts,
        "notes": res.notes,
        "style_guard": res.style_guard,
        "air_stage": air_stage_on(opts, scene),
        "accepted_air_steps": res.accepted_air_steps,
        "air": res.air,
        "sph": {"c0": problem.params.c0, "h": problem.params.h, "substeps": problem.params.substeps,
                "rho0": problem.params.rho0, "alpha": problem.params.alpha},
    }
    section["field"] = field_statistics(problem, res.X, res.vortices, res.wind)
    # what the vortices answer to: the plan's vortex stretches of at least a second
    section["field"]["plan_vortex_stretches_1s"] = len(vortex_stretches(problem.annotations, int(round(scene.fps))))
    update_report(out, {"optimization": section})
    from ..motion.plausibility import record_plausibility, reference_database

    record_plausibility(out, scene, "optimized.npz", db_path=reference_database(scene, plan_path),
                        extra={"field": section["field"]})
    return section

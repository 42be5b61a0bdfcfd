"""Groups carried by one air (``[[group]] air = "shared"``): the group's objects planned together
as tracers of one of the motion database's own flows, instead of each from segments of its own.

Why (docs/design.md, "Groups carried by one air"): objects planned one by one from database
segments each move like the style, but each in an air of its own; leaves 0.1–0.5 m apart then
differ in velocity by ~1 m/s, where tracers of one database flow differ by ~0.4 m/s, and no
moving gas can carry them all, so the optimisation's SPH residual stays high whatever it does.

How, for one group whose objects each have a release (start frame, position, velocity) and one
landing keyframe and nothing else:

1. **The flows.** Each of the database's simulations without obstacles is run again
   (:class:`featherfall.database.simulate.Flow`: the same drawn forces, bit for bit, one gas step
   per frame), and the group's objects are traced through it with the style's tracer model
   (:class:`featherfall.database.trace.TracerModel`, as the database's own tracers were), each
   released at its start frame, position and velocity, until it comes down to its landing
   keyframe's height.  Every flow is tried under the 8 symmetries of the box's square floor plan
   (quarter turns and mirrors about its vertical axis: the same air, turned) and the time shifts
   :data:`SHIFTS` (scene frame f is the flow's frame f + shift), all traced in one run.
2. **Onto the landings.** Each traced path is moved by a smoothstep, zero at the release and
   the whole offset at the landing, so that it lands exactly on its keyframe, then lies there.
   Every object of a variant gets the same kind of correction from the same air, so neighbours
   that the flow carried alike stay alike.
3. **The choice.** A variant counts if every object lands by its keyframe's frame and its path
   is clear of the scene's obstacles.  Among those whose paths meet the style's goals
   (:meth:`SegmentLibrary.style_deficit` at most ``accept``), the one with the smallest rms
   offset (the least correction) is kept; failing that, the most stylish one.  When no variant
   counts, the group is planned object by object as usual and the report says why.

Deterministic: the flows are the database's, the releases the scene's; no random numbers.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

#: time shifts (frames) tried for each flow: scene frame f is the flow's frame f + shift
SHIFTS = (0, 20, 40, 60)


class SharedAirError(ValueError):
    """A group asked to share one air that cannot (one-line message naming the group)."""


def symmetries() -> np.ndarray:
    """(8, 3, 3): the quarter turns about +Y and their mirrors (x → −x), integer matrices."""
    out = []
    for k in range(4):
        c, s = [(1, 0), (0, 1), (-1, 0), (0, -1)][k]
        R = np.array([[c, 0, -s], [0, 1, 0], [s, 0, c]], float)
        out += [R, R @ np.diag([-1.0, 1.0, 1.0])]
    return np.stack(out)


@dataclass
class GroupTask:
    """What one shared-air group asks: its objects' indices in the scene, releases and landings."""

    group: str
    source: str
    indices: list[int]
    start_frames: np.ndarray  # (n,) int
    starts: np.ndarray  # (n, 3) m
    velocities: np.ndarray  # (n, 3) m/s
    land_frames: np.ndarray  # (n,) int: the landing keyframes' frames (land by then)
    targets: np.ndarray  # (n, 3) m


def group_task(scene, group) -> GroupTask:
    """The releases and landings of ``group``'s objects (the scene loader has checked that each
    has its start and one landing keyframe only)."""
    where = f"{group.source or group.name}.air = 'shared'"
    idx, lands = [], []
    for name in group.members:
        found = [c for c in scene.constraints_for(name, include_start=False) if c.kind == "position" and c.landing]
        if len(found) != 1:
            raise SharedAirError(f"{where}: {name} needs one landing keyframe, has {len(found)}")
        idx.append(scene.object_names.index(name))
        lands.append(found[0])
    objs = [scene.objects[i] for i in idx]
    return GroupTask(group.name, where, idx, np.array([o.start_frame for o in objs], int),
                     np.array([o.start_position for o in objs], float), np.array([o.start_velocity for o in objs], float),
                     np.array([c.frame for c in lands], int), np.array([c.target for c in lands], float))


def free_simulations(config, count: int) -> list[int]:
    """The database's simulations drawn without obstacles (all of them when every one has some):
    a flow around an obstacle the scene does not have would swerve round nothing."""
    from ..database.config import draw_simulation

    free = [i for i in range(count) if not draw_simulation(config, i)[1]]
    return free or list(range(count))


def trace_in_flow(flow, tracer, task: GroupTask, frames: int, fps: float, mats: np.ndarray, shifts,
                  lower: np.ndarray, upper: np.ndarray, vortex_threshold: float):
    """Trace the task's objects through ``flow`` under every (symmetry, shift) variant at once.

    Returns (P, L, A, variants): P (frames, variants, n, 3) scene positions (held at the start
    before the release, at the landing point after it), L (variants, n) the landing frame (−1: not
    landed within the flow's frames), A (frames, variants, n) uint8 annotations (1 where the
    flow's vortex forces lead, the database's own rule), variants the (symmetry index into
    ``mats``, shift) pairs.  Under symmetry R, scene point p sits at flow point Rᵀ(p − c) + c, c on
    the flow box's vertical axis, and the flow's air u there is R u in the scene."""
    from ..database.trace import annotate
    from ..gas import sample_velocity

    c = 0.5 * (flow.lower + flow.upper)
    c[1] = 0.0
    variants = [(g, s) for g in range(len(mats)) for s in shifts]
    nv, n = len(variants), len(task.indices)
    T = np.stack([mats[g] for g, _ in variants])
    S = np.array([s for _, s in variants], int)
    dt = 1.0 / fps
    P = np.repeat(np.repeat(task.starts[None, None], nv, 1), frames, 0)
    A = np.zeros((frames, nv, n), np.uint8)
    x = np.repeat(task.starts[None], nv, 0).copy()
    v = np.repeat(task.velocities[None], nv, 0).copy()
    alive = np.zeros((nv, n), bool)
    done = np.zeros((nv, n), bool)
    L = np.full((nv, n), -1)
    land_y = task.targets[:, 1]
    for frame, t0, prev, cur in flow.steps():
        if frame < 1:
            continue
        sf = frame - S  # the scene frame this flow step ends on, per variant
        if sf.min() >= frames or (done.all()):
            break
        alive |= (~alive) & (~done) & (task.start_frames[None] == (sf - 1)[:, None])
        live = np.argwhere(alive)
        if len(live):
            Tv = T[live[:, 0]]

            def air(p, s, prev=prev, cur=cur, Tv=Tv):
                pf = np.ascontiguousarray(np.einsum("nji,nj->ni", Tv, p - c) + c)
                a = sample_velocity(*prev, flow.dx, flow.lower, pf)
                b = sample_velocity(*cur, flow.dx, flow.lower, pf)
                return np.einsum("nij,nj->ni", Tv, (1.0 - s) * a + s * b)

            xa, va = tracer.advance(x[alive], v[alive], air, dt)
            x[alive] = np.clip(xa, lower, upper)
            v[alive] = va
            pf = np.einsum("nji,nj->ni", Tv, x[alive] - c) + c
            lab = annotate(pf, t0 + dt, flow.forces, flow.dx, vortex_threshold)
        hit = alive & (x[..., 1] <= land_y[None])
        x[..., 1] = np.where(hit, land_y[None], x[..., 1])
        if len(live):
            f = sf[live[:, 0]]
            on = (f > 0) & (f < frames)
            A[f[on], live[on, 0], live[on, 1]] = lab[on]
        vis = np.flatnonzero((sf > 0) & (sf < frames))  # the variants recording this step
        f = sf[vis]
        moving = (alive | done)[vis, :, None]
        P[f, vis] = np.where(moving, x[vis], P[f - 1, vis])
        L[hit] = np.broadcast_to(sf[:, None], L.shape)[hit]
        done |= hit
        alive &= ~hit
    # frames after the flow's end (or after a late shift's) keep the last point
    for vi in range(nv):
        last = min(frames - 1, max(int(flow.config.frames) - 1 - S[vi], 0))
        P[last + 1:, vi] = P[last, vi]
    return P, L, A, variants


def onto_landings(P: np.ndarray, L: np.ndarray, task: GroupTask) -> tuple[np.ndarray, np.ndarray]:
    """One variant's paths P (frames, n, 3) moved onto the landing keyframes (module docstring,
    step 2): returns (paths, offsets (n, 3) m)."""
    from .assemble import smoothstep

    frames, n = P.shape[0], P.shape[1]
    Q = P.copy()
    D = task.targets - P[L, np.arange(n)]
    f = np.arange(frames)
    for i in range(n):
        u = np.clip((f - task.start_frames[i]) / max(L[i] - task.start_frames[i], 1), 0.0, 1.0)
        Q[:, i] += smoothstep(u)[:, None] * D[i]
        Q[L[i]:, i] = task.targets[i]
    return Q, D


def landing_drift(P: np.ndarray, Q: np.ndarray, L: np.ndarray, task: GroupTask, fps: float) -> dict:
    """What the move onto the landings (:func:`onto_landings`) adds to the flow's motion, per object
    while it is carried (release to landing): the horizontal ("sideways") speed of Q − P, against
    the flow's own horizontal speed along the traced path P.  Returns per-object arrays
    ``added_peak_m_s``, ``added_rms_m_s``, ``flow_rms_m_s`` and ``ratio`` = added rms / flow rms
    (0 where the flow does not move sideways and nothing is added)."""
    n = P.shape[1]
    peak, rms_add, rms_flow = np.zeros(n), np.zeros(n), np.zeros(n)
    for i in range(n):
        a, b = int(task.start_frames[i]), int(L[i])
        if b <= a:
            continue
        d = np.diff((Q - P)[a:b + 1, i, :], axis=0) * fps
        v = np.diff(P[a:b + 1, i, :], axis=0) * fps
        dh = np.hypot(d[:, 0], d[:, 2])
        vh = np.hypot(v[:, 0], v[:, 2])
        peak[i], rms_add[i], rms_flow[i] = dh.max(), np.sqrt(np.mean(dh ** 2)), np.sqrt(np.mean(vh ** 2))
    ratio = np.divide(rms_add, rms_flow, out=np.where(rms_add > 0, np.inf, 0.0), where=rms_flow > 0)
    return {"added_peak_m_s": peak, "added_rms_m_s": rms_add, "flow_rms_m_s": rms_flow, "ratio": ratio}


def drift_summary(drift: dict) -> dict:
    """The report's figures of a :func:`landing_drift`: over the group's objects, the sideways speed
    the move onto the landings adds (rms: median and largest; peak: largest), the flow's own
    sideways speed (rms: median), and their ratio (median and largest)."""
    a, f, r = drift["added_rms_m_s"], drift["flow_rms_m_s"], drift["ratio"]
    return {"added_rms_m_s": {"median": float(np.median(a)), "max": float(a.max())},
            "added_peak_m_s": float(drift["added_peak_m_s"].max()),
            "flow_rms_m_s": {"median": float(np.median(f))},
            "ratio": {"median": float(np.median(r)), "max": float(r.max())}}


def plan_shared_group(scene, group, db, lib, *, accept: float = 1.0, simulations=None) -> tuple[list, dict]:
    """Plan ``group``'s objects in one air (module docstring), trying the database's
    ``simulations`` (default :func:`free_simulations`).  Returns (object plans in the group's
    order — empty when no variant counts —, the report entry)."""
    from ..database.config import BuildConfig
    from ..database.simulate import Flow
    from ..database.trace import TracerModel
    from ..motion.measures import object_workspace
    from .plan import ObjectPlan, resting_frames

    t0 = time.perf_counter()
    task = group_task(scene, group)
    if abs(float(db.fps) - float(scene.fps)) > 1e-9:
        raise SharedAirError(f"{task.source}: the scene runs at {scene.fps:g} frames/s, the database's flows at "
                             f"{db.fps:g}")
    cfg = BuildConfig(**db.meta["config"])
    lo_db, hi_db = (np.asarray(a, float) for a in cfg.domain)
    lo_sc, hi_sc = (np.asarray(a, float) for a in scene.domain)
    mats = symmetries()
    c = 0.5 * (lo_db + hi_db)
    corners = np.array([[x, y, z] for x in (lo_sc[0], hi_sc[0]) for y in (lo_sc[1], hi_sc[1])
                        for z in (lo_sc[2], hi_sc[2])])
    turned = np.einsum("gji,kj->gki", mats, corners - c) + c  # the scene's corners in each flow's frame
    fits = [g for g in range(len(mats))
            if np.all(turned[g] >= lo_db - 1e-9) and np.all(turned[g] <= hi_db + 1e-9)]
    if not fits:
        raise SharedAirError(f"{task.source}: the scene's domain does not fit in the database's flows' box "
                             f"{lo_db.tolist()}–{hi_db.tolist()}")
    mats = mats[fits]
    sims = free_simulations(cfg, int(db.meta["simulations"])) if simulations is None else list(simulations)
    tracer = TracerModel.for_style(db.style)
    objs = [scene.objects[i] for i in task.indices]
    clear = np.array([o.clearance for o in objs])
    lower = np.maximum(lo_sc, lo_db) + clear.max()
    lower[1] = -np.inf  # the landing height stops the fall
    upper = np.minimum(hi_sc, hi_db) - clear.max()
    ground = float(scene.domain[0][1])
    spaces = [object_workspace(scene, o) for o in objs]
    best, tried, counted = None, 0, 0
    for sim in sims:
        flow = Flow(cfg, sim)
        P, L, A, variants = trace_in_flow(flow, tracer, task, scene.frames, scene.fps, mats, SHIFTS, lower, upper,
                                          cfg.vortex_threshold)
        for vi, (g, shift) in enumerate(variants):
            tried += 1
            if np.any(L[vi] < 0) or np.any(L[vi] > task.land_frames):
                continue
            Q, D = onto_landings(P[:, vi], L[vi], task)
            if not all(ws.valid_polyline(Q[task.start_frames[i]:L[vi, i] + 1, i]) for i, ws in enumerate(spaces)):
                continue
            counted += 1
            paths = [Q[task.start_frames[i]:L[vi, i] + 1, i] for i in range(len(objs))]
            deficit = float(lib.style_deficit(paths, ground))
            off = np.linalg.norm(D, axis=1)
            rms = float(np.sqrt(np.mean(off ** 2)))
            rank = (0, rms) if deficit <= accept else (1, deficit)
            if best is None or rank < best[0]:
                best = (rank, {"simulation": int(sim), "symmetry": int(fits[g]), "shift_frames": int(shift),
                               "style_deficit": deficit, "offset_rms_m": rms, "offset_max_m": float(off.max())},
                        Q, L[vi].copy(), A[:, vi].copy(), off, landing_drift(P[:, vi], Q, L[vi], task, scene.fps))
    entry = {"group": group.name, "objects": len(objs), "simulations": [int(s) for s in sims],
             "variants_tried": tried, "variants_counted": counted}
    if best is None:
        entry.update({"planned": False, "seconds": time.perf_counter() - t0,
                      "reason": "no flow lands every object by its keyframe clear of the obstacles"})
        return [], entry
    _, choice, Q, Ls, Ann, off, drift = best
    from ..motion.coherence import pair_velocity_differences

    live = np.zeros(Q.shape[:2], bool)
    for i in range(len(objs)):
        live[task.start_frames[i]:Ls[i], i] = True
    pairs = pair_velocity_differences(Q, np.gradient(Q, 1.0 / scene.fps, axis=0), live, edges=(0.0, 0.5))
    entry.update({"planned": True, **choice, "style_accept": accept, "sideways": drift_summary(drift),
                  "pairs_within_0.5_m": {"rms_m_s": pairs["rms_m_s"][0], "pairs": pairs["pairs"][0]},
                  "seconds": time.perf_counter() - t0})
    plans = []
    for i, o in enumerate(objs):
        fa, fb, land = int(task.start_frames[i]), int(task.land_frames[i]), int(Ls[i])
        ann = Ann[:, i].astype(np.int8)
        ann[:fa + 1] = 0
        ann[land + 1:] = 0
        portion = {"object": o.name, "portion": 0, "frames": [fa, fb], "landing": True, "landed_frame": land,
                   "status": "reached", "planner": "shared_air", "group": group.name,
                   "offset_m": float(off[i]),
                   "added_sideways_rms_m_s": float(drift["added_rms_m_s"][i]),
                   "flow_sideways_rms_m_s": float(drift["flow_rms_m_s"][i]),
                   "collision_free": True}
        plans.append(ObjectPlan(o.name, Q[:, i].copy(), ann, [portion],
                                resting_frames(Q[:, i], ground, o.clearance, scene.obstacles)))
    return plans, entry


__all__ = ["SHIFTS", "GroupTask", "SharedAirError", "free_simulations", "group_task", "onto_landings",
           "plan_shared_group",
           "symmetries", "trace_in_flow"]

"""One database simulation (§3.1): gas under a drawn force field, traced and annotated."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field

import numpy as np

from ..fields import ForceField
from ..gas import GasSimulator, GridSpec, sample_velocity
from ..geometry import Obstacle, obstacle_from_dict, voxelize
from .config import BuildConfig, draw_simulation
from .trace import TracerModel, TrajectoryRecorder, annotate, inside, seed_points


@dataclass
class SimulationResult:
    """Traced trajectories of one simulation.

    trajectories[i]: (n_i, 3) float32 metres, one point per frame from frame 0;
    annotations[i]: (n_i,) uint8, 0 laminar / 1 vortex (trace.annotate).
    """

    index: int
    trajectories: list[np.ndarray]
    annotations: list[np.ndarray]
    forces: ForceField
    obstacles: list[Obstacle]
    seconds: float
    stats: dict = field(default_factory=dict)
    release: np.ndarray | None = None  # (n_traj,) int64: frame at which each trajectory was released

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Flat arrays (no pickles) for a partial-result file."""
        lengths = np.array([len(t) for t in self.trajectories], np.int64)
        pts = np.concatenate(self.trajectories) if self.trajectories else np.zeros((0, 3), np.float32)
        lab = np.concatenate(self.annotations) if self.annotations else np.zeros(0, np.uint8)
        meta = {"index": self.index, "forces": self.forces.to_dict(),
                "obstacles": [o.to_dict() for o in self.obstacles], "seconds": self.seconds, "stats": self.stats}
        release = np.zeros(len(lengths), np.int64) if self.release is None else np.asarray(self.release, np.int64)
        return {"lengths": lengths, "points": pts.astype(np.float32), "labels": lab.astype(np.uint8),
                "release": release,
                "meta": np.frombuffer(json.dumps(meta).encode(), np.uint8)}

    @classmethod
    def from_arrays(cls, d) -> "SimulationResult":
        meta = json.loads(bytes(d["meta"]).decode())
        ends = np.cumsum(d["lengths"])
        starts = ends - d["lengths"]
        trajs = [d["points"][a:b] for a, b in zip(starts, ends)]
        labs = [d["labels"][a:b] for a, b in zip(starts, ends)]
        return cls(meta["index"], trajs, labs, ForceField.from_dict(meta["forces"]),
                   [obstacle_from_dict(o) for o in meta["obstacles"]], meta["seconds"], meta.get("stats", {}),
                   np.asarray(d["release"], np.int64))


def run_simulation(config: BuildConfig, index: int) -> SimulationResult:
    """Simulate, trace and annotate simulation ``index`` of ``config``.

    The gas runs one step per frame (dt = 1/fps), first ``warmup`` seconds unrecorded
    so that the drawn forces have set the air moving; the tracers advance between
    consecutive fields with the air velocity linear in time over the frame.  A wave of
    tracers is released from the seed voxels at frame 0 and, when ``release_interval``
    is positive, again every ``release_interval`` seconds (see docs/design.md).
    """
    t_start = time.perf_counter()
    forces, obstacles = draw_simulation(config, index)
    lo, hi = np.asarray(config.domain[0], float), np.asarray(config.domain[1], float)
    res = (config.res,) * 3
    grid = GridSpec(res=res, lower=tuple(lo), upper=tuple(hi))
    solid = voxelize(obstacles, res, lo, hi)
    sim = GasSimulator(grid, dt=config.dt, solid=solid if solid.any() else None, advection=config.advection,
                       confinement=config.confinement)
    centres = np.ascontiguousarray(grid.cell_centres().reshape(-1, 3))
    tracer = TracerModel.for_style(config.style)
    dx = grid.dx

    seeds = seed_points(res, lo, hi, config.seed_stride, solid)
    warm = int(round(config.warmup * config.fps))
    every = int(round(config.release_interval * config.fps))
    release_frames = [0] if every <= 0 else list(range(0, config.frames - config.min_segment, every))
    waves: list[tuple[int, TrajectoryRecorder]] = []
    x = np.zeros((0, 3))
    v = np.zeros((0, 3))
    damping = float(np.exp(-config.air_damping * config.dt))
    max_speed = 0.0
    for step in range(1, warm + config.frames):
        frame = step - warm  # the recorded frame this step ends on (negative: warm-up)
        t0 = (step - 1) * config.dt
        prev = (sim.u.copy(), sim.v.copy(), sim.w.copy())
        if frame - 1 in release_frames:  # release a wave at the start of this step
            rec = TrajectoryRecorder(len(seeds), config.frames - (frame - 1))
            air0 = sample_velocity(*prev, dx, lo, np.ascontiguousarray(seeds))
            rec.record(seeds, inside(seeds, lo, hi, solid, dx), annotate(seeds, t0, forces, dx,
                                                                         config.vortex_threshold))
            waves.append((frame - 1, rec))
            x = np.concatenate([x, seeds])
            v = np.concatenate([v, tracer.initial_velocity(air0)])
        force = forces.evaluate(centres, t0).reshape(*res, 3)
        sim.step(force)
        if damping != 1.0:
            sim.u *= damping
            sim.v *= damping
            sim.w *= damping
        max_speed = max(max_speed, float(np.abs(sim.u).max()), float(np.abs(sim.v).max()),
                        float(np.abs(sim.w).max()))
        if frame < 1 or not waves:
            continue
        cur = (sim.u, sim.v, sim.w)

        def air(points, s, prev=prev, cur=cur):
            p = np.ascontiguousarray(points, dtype=np.float64)
            a = sample_velocity(*prev, dx, lo, p)
            if s <= 0.0:
                return a
            b = sample_velocity(*cur, dx, lo, p)
            return (1.0 - s) * a + s * b

        live = np.concatenate([r.alive for _, r in waves])
        if live.any():
            x[live], v[live] = tracer.advance(x[live], v[live], air, config.dt, config.tracer_substeps)
        ok = inside(x, lo, hi, solid, dx) & live
        t1 = step * config.dt
        labels = np.zeros(len(x), np.uint8)
        if ok.any():
            labels[ok] = annotate(x[ok], t1, forces, dx, config.vortex_threshold)
        for k, (_, r) in enumerate(waves):
            sl = slice(k * len(seeds), (k + 1) * len(seeds))
            r.record(x[sl], ok[sl], labels[sl])
        if not ok.any() and frame > release_frames[-1]:
            break
    trajs, labs, release = [], [], []
    for start, r in waves:
        t_, l_ = r.finish(min_points=2)
        trajs += t_
        labs += l_
        release += [start] * len(t_)
    stats = {"max_air_speed": max_speed, "seeds": int(len(seeds)), "waves": len(waves),
             "mean_length": float(np.mean([len(t) for t in trajs])) if trajs else 0.0}
    return SimulationResult(index, trajs, labs, forces, obstacles, time.perf_counter() - t_start, stats,
                            np.asarray(release, np.int64))

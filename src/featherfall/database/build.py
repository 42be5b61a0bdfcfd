"""Build the motion database (§3): simulations in parallel (Dask), then segments, SVD, trees.

Resumable: every finished simulation is saved as ``<out>.partial/sim_NNNN.npz``
(atomically) together with the config digest; a rerun of the same build loads
those and simulates only the rest.  The final file is written atomically and the
partial folder is removed only after it is in place.  Everything after the
simulations is deterministic, so a build that was killed and rerun gives the same
arrays as an uninterrupted one (only ``build_seconds`` and memory figures differ).
"""

from __future__ import annotations

import json
import os
import resource
import shutil
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable

import numpy as np

from .compress import SegmentBasis, canonicalize
from .config import BuildConfig
from .connect import connection_table
from .segment import Segment, default_group_lengths, group_segments, segment_trajectories
from .simulate import SimulationResult, run_simulation
from .store import FORMAT_VERSION, SegmentGroup, save_database
from .tsvq import SegmentTree


class OutputError(ValueError):
    """The output path cannot be written; nothing was changed."""


def check_output(out: Path) -> None:
    """Refuse an output path that cannot be written, before any work starts."""
    out = Path(out)
    if out.exists() and out.is_dir():
        raise OutputError(f"--out {out}: is a folder; give a file path such as {out / 'motion.npz'}")
    parent = out.parent if str(out.parent) else Path(".")
    if not parent.exists():
        raise OutputError(f"--out {out}: folder {parent} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputError(f"--out {out}: folder {parent} is not writable")
    if out.exists() and not os.access(out, os.W_OK):
        raise OutputError(f"--out {out}: file is not writable")


def _maxrss_bytes() -> int:
    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024


def _simulation_task(config_json: str, index: int, threads: int) -> dict[str, np.ndarray]:
    """Dask task: one simulation, returned as plain arrays (the client writes the file)."""
    import numba

    from threadpoolctl import threadpool_limits

    numba.set_num_threads(max(1, min(threads, numba.config.NUMBA_NUM_THREADS)))
    cfg = BuildConfig.model_validate_json(config_json)
    with threadpool_limits(1):  # BLAS threads would fight Numba's workers (docs/design.md, gas)
        arrays = run_simulation(cfg, index).to_arrays()
    arrays["maxrss"] = np.array([_maxrss_bytes()], np.int64)
    return arrays


class PartialStore:
    """Finished simulations of an interrupted build, kept beside the output."""

    def __init__(self, out: Path, config: BuildConfig):
        self.dir = Path(str(out) + ".partial")
        self.config = config

    def open(self) -> list[int]:
        """Create or validate the folder; returns the indices already finished."""
        stamp = self.dir / "config.json"
        if self.dir.exists():
            try:
                old = json.loads(stamp.read_text()).get("digest")
            except (OSError, json.JSONDecodeError):
                old = None
            if old != self.config.digest():
                shutil.rmtree(self.dir)
        self.dir.mkdir(exist_ok=True)
        stamp.write_text(json.dumps({"digest": self.config.digest(), "config": self.config.model_dump(mode="json")}))
        return sorted(int(p.stem.split("_")[1]) for p in self.dir.glob("sim_*.npz"))

    def path(self, index: int) -> Path:
        return self.dir / f"sim_{index:04d}.npz"

    def save(self, index: int, arrays: dict[str, np.ndarray]) -> None:
        tmp = self.dir / f".sim_{index:04d}.tmp.npz"
        np.savez(tmp, **arrays)
        os.replace(tmp, self.path(index))

    def load(self, index: int) -> tuple[SimulationResult, int]:
        with np.load(self.path(index), allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
        return SimulationResult.from_arrays(d), int(d.get("maxrss", np.array([0]))[0])

    def remove(self) -> None:
        shutil.rmtree(self.dir, ignore_errors=True)


@dataclass
class _Runner:
    """Runs simulations in process (workers=0) or on a Dask cluster."""

    config: BuildConfig
    workers: int
    scheduler: str | None
    client: object = None
    cluster: object = None
    threads: int = 1

    def __enter__(self):
        if self.scheduler or self.workers > 0:
            import dask
            from distributed import Client, LocalCluster

            dask.config.set({"distributed.worker.daemon": False, "logging.distributed": "error"})
            if self.scheduler:
                self.client = Client(self.scheduler, timeout="30s")
                self.threads = 1
            else:
                cores = os.cpu_count() or 1
                self.threads = max(1, cores // self.workers)
                # worker processes inherit an ignored SIGINT: Ctrl-C reaches only this process, which
                # keeps the finished simulations and shuts the cluster down (no tracebacks from workers)
                previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
                try:
                    self.cluster = LocalCluster(n_workers=self.workers, threads_per_worker=1, processes=True,
                                                dashboard_address=None, silence_logs=40)
                finally:
                    signal.signal(signal.SIGINT, previous)
                self.client = Client(self.cluster)
        return self

    def __exit__(self, *exc):
        if self.client is not None:
            self.client.close()
        if self.cluster is not None:
            self.cluster.close()

    def run(self, indices: list[int]) -> Iterable[tuple[int, dict[str, np.ndarray]]]:
        cfg_json = self.config.model_dump_json()
        if self.client is None:
            from threadpoolctl import threadpool_limits

            for i in indices:
                with threadpool_limits(1):
                    arrays = run_simulation(self.config, i).to_arrays()
                arrays["maxrss"] = np.array([_maxrss_bytes()], np.int64)
                yield i, arrays
            return
        from distributed import as_completed

        futures = {self.client.submit(_simulation_task, cfg_json, i, self.threads, pure=False, key=f"sim-{i}-"
                                      f"{self.config.digest()}"): i for i in indices}
        for fut in as_completed(futures):
            yield futures[fut], fut.result()


def _canonical_groups(config: BuildConfig, results: list[SimulationResult]):
    """Segment every trajectory, group by length, canonicalise (§3.2).

    Returns {length: dict(points (n, L, 3) canonical, source (n, 3): simulation, trajectory, first frame
    (in simulation frames), origin (n, 3), yaw (n,), annotation (n, L))}.
    """
    trajs, labs, owners = [], [], []
    for r in results:
        for j, (t, a) in enumerate(zip(r.trajectories, r.annotations)):
            trajs.append(np.asarray(t, float))
            labs.append(a)
            owners.append((r.index, j, 0 if r.release is None else int(r.release[j])))
    segs = segment_trajectories(trajs, min_length=config.min_segment, max_length=config.max_segment)
    lengths = default_group_lengths(config.min_segment, config.max_segment, config.n_groups)
    grouped = group_segments(segs, group_lengths=lengths)
    out = {}
    for length in sorted(grouped):
        gs: list[Segment] = grouped[length]
        if not gs:
            continue
        pts = np.stack([trajs[s.trajectory][s.start:s.start + length] for s in gs])
        canon = np.empty_like(pts)
        yaw = np.empty(len(gs))
        for i in range(len(gs)):
            canon[i], _, yaw[i] = canonicalize(pts[i])
        out[length] = {
            "points": canon,
            "source": np.array([(owners[s.trajectory][0], owners[s.trajectory][1],
                                 owners[s.trajectory][2] + s.start) for s in gs], np.int64),
            "origin": pts[:, 0, :],
            "yaw": yaw,
            "annotation": np.stack([labs[s.trajectory][s.start:s.start + length] for s in gs]),
        }
    return out, len(trajs)


def novelty(existing: dict, new: dict, threshold_m: float) -> tuple[int, int]:
    """Saturation measure: how many of ``new``'s canonical segments lie farther than
    ``threshold_m`` (RMS pointwise distance, metres) from every ``existing`` segment of
    the same length.  Returns (novel, total)."""
    from sklearn.neighbors import NearestNeighbors

    novel = total = 0
    for length, g in new.items():
        x = g["points"].reshape(len(g["points"]), -1)
        total += len(x)
        if length not in existing or len(existing[length]["points"]) == 0:
            novel += len(x)
            continue
        ref = existing[length]["points"].reshape(len(existing[length]["points"]), -1)
        d, _ = NearestNeighbors(n_neighbors=1).fit(ref).kneighbors(x)
        novel += int(np.sum(d[:, 0] / np.sqrt(length) > threshold_m))
    return novel, total


def _compress_and_cluster(config: BuildConfig, grouped: dict, progress: Callable[[str], None]):
    groups, summaries = [], []
    for k, length in enumerate(sorted(grouped)):
        g = grouped[length]
        if len(g["points"]) < 2:
            continue  # an SVD and a tree of one segment carry nothing
        progress(f"compressing and clustering group {k + 1}/{len(grouped)} (length {length}, "
                 f"{len(g['points'])} segments)")
        basis = SegmentBasis(energy=config.svd_energy).fit(g["points"])
        tree = SegmentTree(n_initial=config.tree_initial_clusters, branching=config.tree_branching,
                           seed=config.seed).fit(basis.coeffs_)
        groups.append(SegmentGroup(length, basis.mean_, basis.basis_, basis.coeffs_.astype(np.float32),
                                   g["source"], g["origin"], g["yaw"], g["annotation"], tree))
        err = basis.reconstruction_error_m_
        summaries.append({"length": int(length), "segments": int(len(g["points"])), "rank": int(basis.rank_),
                          "energy_kept": float(basis.energy_kept_),
                          "reconstruction_error_m": {"rms": float(err["rms"]), "max": float(err["max"])},
                          "tree_depth": int(tree.depth_), "tree_nodes": int(tree.n_nodes),
                          "top_level": int(len(tree.top_level_))})
    return groups, summaries


def representative_connections(config: BuildConfig, groups: list[SegmentGroup]) -> tuple[dict, dict]:
    """The §4 lookup table over the top-level representatives of every group.

    Returns (header entry, arrays under ``connect/``): for representative k its group,
    tree node and segment index; cost[i, j] (m, +inf = not connectible) and the rigid
    transform (rotation, translation) that lays the head window of j onto the tail window
    of i, all in the canonical frames of the stored segments.
    """
    rep_group, rep_node, rep_seg, shapes = [], [], [], []
    for gi, g in enumerate(groups):
        for node in g.tree.top_level_:
            seg = int(g.tree.node_representative_[node])
            rep_group.append(gi)
            rep_node.append(int(node))
            rep_seg.append(seg)
            shapes.append(g.canonical(seg)[0])
    vertical = config.connection_vertical_only if config.connection_vertical_only is not None \
        else config.style != "streamline"
    cost, rot, trans = connection_table(shapes, config.connection_window, method="pca", vertical_only=vertical,
                                        threshold=config.connection_threshold_m)
    meta = {"window": config.connection_window, "method": "pca", "vertical_only": vertical,
            "threshold_m": config.connection_threshold_m, "representatives": len(shapes),
            "connectible_share": float(np.isfinite(cost).mean()) if len(shapes) else 0.0}
    arrays = {"connect/rep_group": np.array(rep_group, np.int32), "connect/rep_node": np.array(rep_node, np.int32),
              "connect/rep_segment": np.array(rep_seg, np.int32), "connect/cost": cost,
              "connect/rotation": rot.astype(np.float32), "connect/translation": trans.astype(np.float32)}
    return meta, arrays


@dataclass
class BuildReport:
    path: Path
    info: dict
    resumed: int = 0
    simulated: int = 0
    notes: list[str] = field(default_factory=list)


def build_database(config: BuildConfig, out: str | Path, *, workers: int = 2, scheduler: str | None = None,
                   until_saturated: bool = False, progress=None) -> BuildReport:
    """Build the database of ``config`` into ``out`` (§3).

    ``progress``: an object with ``start(total)``, ``advance(n=1)``, ``set_total(total)``
    and ``message(text)`` (the CLI passes a Rich display), or None for silence.
    """
    t0 = time.perf_counter()
    out = Path(out)
    check_output(out)
    prog = progress or _Silent()
    partial = PartialStore(out, config)
    done = set(partial.open())
    results: dict[int, SimulationResult] = {}
    worker_rss: list[int] = []
    for i in sorted(done):
        results[i], rss = partial.load(i)
        worker_rss.append(rss)
    report = BuildReport(out, {}, resumed=len(done))

    def simulate(indices: list[int]) -> None:
        todo = [i for i in indices if i not in results]
        prog.advance(len(indices) - len(todo))
        if not todo:
            return
        with runner_cm:
            for i, arrays in runner.run(todo):
                worker_rss.append(int(arrays.pop("maxrss")[0]))
                partial.save(i, arrays)
                results[i] = SimulationResult.from_arrays(arrays)
                report.simulated += 1
                prog.advance(1)

    runner = _Runner(config, workers, scheduler)
    runner_cm = _Lazy(runner)
    saturation = None
    try:
        if not until_saturated:
            prog.start(config.simulations, "simulations")
            simulate(list(range(config.simulations)))
            used = list(range(config.simulations))
        else:
            prog.start(config.saturation_batch * 2, "simulations (until saturated)")
            saturation = {"threshold_m": config.saturation_threshold_m, "fraction": config.saturation_fraction,
                          "batch": config.saturation_batch, "curve": [], "saturated": False}
            existing: dict = {}
            n = 0
            while n < config.max_simulations:
                batch = list(range(n, min(n + config.saturation_batch, config.max_simulations)))
                prog.set_total(batch[-1] + 1 + (config.saturation_batch if batch[-1] + 1 < config.max_simulations
                                                else 0))
                simulate(batch)
                new, _ = _canonical_groups(config, [results[i] for i in batch])
                nov, tot = novelty(existing, new, config.saturation_threshold_m)
                n = batch[-1] + 1
                frac = nov / tot if tot else 0.0
                saturation["curve"].append({"simulations": n, "new_segments": tot, "novel": nov,
                                            "novel_fraction": frac})
                prog.message(f"{n} simulations: {100 * frac:.1f}% of new segments are novel")
                for length, g in new.items():
                    if length in existing:
                        existing[length] = {"points": np.concatenate([existing[length]["points"], g["points"]])}
                    else:
                        existing[length] = {"points": g["points"]}
                if len(saturation["curve"]) > 1 and frac < config.saturation_fraction:
                    saturation["saturated"] = True
                    break
            used = list(range(n))
            prog.set_total(n)
    except KeyboardInterrupt:
        # an interrupted synchronous call leaves Dask's event loop logging spurious errors on shutdown
        import logging

        for name in ("tornado.application", "distributed", "asyncio"):
            logging.getLogger(name).setLevel(logging.CRITICAL)
        raise
    finally:
        runner_cm.close()

    prog.message("segmenting trajectories")
    ordered = [results[i] for i in used]
    grouped, n_traj = _canonical_groups(config, ordered)
    groups, summaries = _compress_and_cluster(config, grouped, prog.message)
    if not groups:
        raise OutputError("the build produced no segments: simulations too short for min_segment")
    n_seg = sum(g.n for g in groups)
    vortex_share = float(np.mean(np.concatenate([g.annotation.ravel() for g in groups])))
    meta = {
        "format_version": FORMAT_VERSION,
        "style": config.style,
        "fps": config.fps,
        "config": config.model_dump(mode="json"),
        "simulations": len(used),
        "trajectories": n_traj,
        "segments": n_seg,
        "groups": summaries,
        "annotation_share_vortex": vortex_share,
        "simulation_details": [{"index": r.index, "forces": r.forces.to_dict(),
                                "obstacles": [o.to_dict() for o in r.obstacles],
                                "seconds": r.seconds, "stats": r.stats} for r in ordered],
        "saturation": saturation,
        "build_seconds": time.perf_counter() - t0,
        "peak_memory_bytes": _maxrss_bytes() + (max(worker_rss) if worker_rss and workers else 0),
        "connection": None,
    }
    prog.message("connection-cost table between top-level representatives (Eq. 1)")
    conn_meta, conn_arrays = representative_connections(config, groups)
    meta["connection"] = conn_meta
    prog.message(f"writing {out}")
    size = save_database(out, meta, groups, conn_arrays)
    partial.remove()
    from .store import MotionDatabase

    report.info = MotionDatabase.load(out).info()
    report.info["bytes"] = size
    return report


class _Lazy:
    """Enter the runner (start a Dask cluster) only when a simulation must run."""

    def __init__(self, runner: _Runner):
        self.runner = runner
        self.entered = False

    def __enter__(self):
        if not self.entered:
            self.runner.__enter__()
            self.entered = True
        return self.runner

    def __exit__(self, *exc):
        return False

    def close(self):
        if self.entered:
            self.runner.__exit__(None, None, None)
            self.entered = False


class _Silent:
    def start(self, total, label=""):
        pass

    def set_total(self, total):
        pass

    def advance(self, n=1):
        pass

    def message(self, text):
        pass


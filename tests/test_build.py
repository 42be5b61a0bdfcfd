"""Database build: contents, determinism across Dask, kill-and-resume, saturation, the file format."""

import os
import signal
import subprocess
import sys
import time
import zipfile

import numpy as np
import pytest

from featherfall.database.build import build_database
from featherfall.database.config import make_config
from featherfall.database.simulate import run_simulation
from featherfall.database.store import FORMAT_VERSION, DatabaseFormatError, MotionDatabase, yaw_matrix
from featherfall.database.compress import canonicalize

from conftest import run_cli

INFO_KEYS = {"format_version", "style", "simulations", "trajectories", "segments", "groups", "bytes",
             "build_seconds", "saturation"}
GROUP_KEYS = {"length", "segments", "rank", "energy_kept", "reconstruction_error_m", "tree_depth"}


def arrays_of(path):
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files if k != "featherfall_motion_database"}


def assert_same_database(a, b, exact_stats=True):
    """Same arrays, bit for bit, and the same header but for timings (and, across different
    thread counts, the last digits of the diagnostic air-speed maximum)."""
    da, db = arrays_of(a), arrays_of(b)
    assert sorted(da) == sorted(db)
    for k in da:
        np.testing.assert_array_equal(da[k], db[k], err_msg=k)
    ma, mb = MotionDatabase.load(a).meta, MotionDatabase.load(b).meta
    for m in (ma, mb):
        for k in ("build_seconds", "peak_memory_bytes"):
            m.pop(k)
        for d in m["simulation_details"]:
            d.pop("seconds")
    if not exact_stats:
        for da_, db_ in zip(ma["simulation_details"], mb["simulation_details"]):
            assert da_["stats"].pop("max_air_speed") == pytest.approx(db_["stats"].pop("max_air_speed"), rel=1e-9)
    assert ma == mb


def test_tiny_database_contents(tiny_db):
    db = MotionDatabase.load(tiny_db)
    info = db.info()
    assert INFO_KEYS <= set(info)
    assert info["format_version"] == FORMAT_VERSION and info["style"] == "feather"
    assert info["simulations"] == 2
    assert info["segments"] == sum(g["segments"] for g in info["groups"]) == sum(g.n for g in db.groups)
    cfg = db.meta["config"]
    for g, gi in zip(db.groups, info["groups"]):
        assert GROUP_KEYS <= set(gi)
        assert cfg["min_segment"] <= g.length <= cfg["max_segment"]
        assert g.annotation.shape == (g.n, g.length)
        assert set(np.unique(g.annotation)) <= {0, 1}
        assert gi["energy_kept"] >= cfg["svd_energy"]
        assert gi["tree_depth"] >= 1


def test_segments_reconstruct_their_source_trajectories(tiny_db):
    """Each stored segment, decompressed and placed back with its origin and yaw, matches the
    trajectory recomputed from its (simulation, trajectory, start) source, within the recorded
    SVD error (float32 storage adds < 1e-5 m)."""
    db = MotionDatabase.load(tiny_db)
    cfg = make_config("tiny")
    sims = {i: run_simulation(cfg, i) for i in range(cfg.simulations)}
    for g, gi in zip(db.groups, db.meta["groups"]):
        pick = np.linspace(0, g.n - 1, 15).astype(int)
        world = g.world(pick)
        for w, i in zip(world, pick):
            sim, traj, frame = (int(v) for v in g.source[i])
            start = frame - int(sims[sim].release[traj])  # source frames count from the simulation's frame 0
            assert start >= 0
            truth = sims[sim].trajectories[traj][start:start + g.length]
            err = np.linalg.norm(w - truth, axis=1).max()
            assert err <= gi["reconstruction_error_m"]["max"] + 1e-4
            np.testing.assert_array_equal(g.annotation[i], sims[sim].annotations[traj][start:start + g.length])


def test_yaw_matrix_matches_canonicalize():
    rng = np.random.default_rng(0)
    seg = np.cumsum(rng.normal(size=(12, 3)), axis=0)
    _, r, yaw = canonicalize(seg)
    np.testing.assert_allclose(yaw_matrix(yaw)[0], r, atol=1e-12)


def test_dask_build_equals_in_process_build(tmp_path, tiny_db):
    out = tmp_path / "dask.npz"
    build_database(make_config("tiny"), out, workers=1)
    assert_same_database(out, tiny_db, exact_stats=False)


def _kill_config(tmp_path):
    cfg = tmp_path / "slow.toml"
    cfg.write_text("res = 16\nframes = 100\nsimulations = 3\nseed = 7\n")
    return cfg


def test_killed_build_resumes_to_the_same_file(tmp_path):
    cfg = _kill_config(tmp_path)
    ref = tmp_path / "ref.npz"
    r = run_cli("build-db", "--preset", "tiny", "--config", cfg, "--out", ref, "--workers", "0", "--quiet")
    assert r.returncode == 0, r.stderr
    out = tmp_path / "killed.npz"
    partial = tmp_path / "killed.npz.partial"
    proc = subprocess.Popen([sys.executable, "-m", "featherfall.cli", "build-db", "--preset", "tiny", "--config",
                             str(cfg), "--out", str(out), "--workers", "0", "--quiet"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + 300
    while time.time() < deadline and not list(partial.glob("sim_*.npz")):
        time.sleep(0.01)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    done = list(partial.glob("sim_*.npz"))
    assert 1 <= len(done) < 3, "the kill should land between simulations"
    assert not out.exists()
    r = run_cli("build-db", "--preset", "tiny", "--config", cfg, "--out", out, "--workers", "0", "--quiet")
    assert r.returncode == 0, r.stderr
    assert f"resumed {len(done)}" in r.stdout
    assert not partial.exists()
    assert_same_database(out, ref)


def test_until_saturated_records_the_curve(tmp_path):
    out = tmp_path / "sat.npz"
    cfg = make_config("tiny", max_simulations=4, saturation_fraction=0.9)
    rep = build_database(cfg, out, workers=0, until_saturated=True)
    sat = rep.info["saturation"]
    curve = sat["curve"]
    assert len(curve) >= 2
    assert curve[0]["novel_fraction"] == 1.0  # the first batch has nothing to compare against
    assert [c["simulations"] for c in curve] == list(range(1, len(curve) + 1))
    assert rep.info["simulations"] == curve[-1]["simulations"]
    assert sat["saturated"] == (curve[-1]["novel_fraction"] < 0.9)
    r = run_cli("db-info", out)
    assert r.returncode == 0 and "saturation" in r.stdout


def test_novelty_counts_far_segments():
    from featherfall.database.build import novelty

    a = np.zeros((5, 10, 3))
    b = np.zeros((3, 10, 3))
    b[0] += 1.0  # 1 m away everywhere: novel
    b[1] += 0.01
    nov, tot = novelty({10: {"points": a}}, {10: {"points": b}, 12: {"points": np.zeros((2, 12, 3))}}, 0.1)
    assert (nov, tot) == (1 + 2, 5)


def test_reader_refuses_foreign_and_truncated_files(tmp_path, tiny_db):
    text = tmp_path / "notes.txt"
    text.write_text("hello")
    with pytest.raises(DatabaseFormatError, match="notes.txt"):
        MotionDatabase.load(text)
    other = tmp_path / "other.npz"
    np.savez(other, a=np.arange(3))
    with pytest.raises(DatabaseFormatError, match="not a featherfall motion database"):
        MotionDatabase.load(other)
    trunc = tmp_path / "trunc.npz"
    trunc.write_bytes(tiny_db.read_bytes()[: tiny_db.stat().st_size // 2])
    with pytest.raises(DatabaseFormatError, match="trunc.npz"):
        MotionDatabase.load(trunc)


def test_reader_refuses_unknown_version(tmp_path, tiny_db):
    import json

    d = dict(np.load(tiny_db, allow_pickle=False))
    meta = json.loads(bytes(d["featherfall_motion_database"]).decode())
    meta["format_version"] = 99
    d["featherfall_motion_database"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    bad = tmp_path / "v99.npz"
    np.savez(bad, **d)
    with pytest.raises(DatabaseFormatError, match="format_version 99"):
        MotionDatabase.load(bad)


def test_no_pickles_in_file(tiny_db):
    with zipfile.ZipFile(tiny_db) as z:
        for name in z.namelist():
            with z.open(name) as fh:
                header = fh.read(128)
            assert b"'O'" not in header and b"|O" not in header, name


def test_connection_table_stored_for_top_level_representatives(tiny_db):
    from featherfall.database.connect import connection_cost

    db = MotionDatabase.load(tiny_db)
    conn = db.meta["connection"]
    cost = db.array("connect/cost")
    groups, nodes, segs = (db.array(f"connect/rep_{k}") for k in ("group", "node", "segment"))
    assert cost.shape == (conn["representatives"],) * 2 == (sum(len(g.tree.top_level_) for g in db.groups),) * 2
    assert conn["vertical_only"] is True  # feather style: falling stays falling
    for gi, node, seg in zip(groups, nodes, segs):
        assert db.groups[gi].tree.node_representative_[node] == seg
    w = conn["window"]
    rng = np.random.default_rng(0)
    for i, j in rng.integers(0, len(cost), size=(20, 2)):
        a = db.groups[groups[i]].canonical(segs[i])[0][-w:]
        b = db.groups[groups[j]].canonical(segs[j])[0][:w]
        r, t, c = connection_cost(a, b, method="pca", vertical_only=True)
        if c <= conn["threshold_m"]:
            assert cost[i, j] == pytest.approx(c, rel=1e-9)
            np.testing.assert_allclose(db.array("connect/rotation")[i, j], r, atol=1e-6)
        else:
            assert np.isinf(cost[i, j])


def test_build_on_a_running_scheduler(tmp_path, tiny_db):
    """--scheduler: the simulations run on an existing Dask cluster (here a local one started by
    the test, reached only through its address) and give the same database."""
    from distributed import LocalCluster

    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        out = tmp_path / "remote.npz"
        build_database(make_config("tiny"), out, scheduler=cluster.scheduler_address)
    assert_same_database(out, tiny_db, exact_stats=False)

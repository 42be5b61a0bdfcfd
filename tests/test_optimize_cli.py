"""`featherfall optimize`: outputs, report keys, mismatched plans, Ctrl-C and resume."""

import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from conftest import constraint, feather_scene, run_cli

from test_solver import SMALL, SMALL_B, SMALL_STARTS

KEYS = {"iterations", "cost", "terms", "constraints", "max_constraint_error", "vortices", "coherence_before",
        "coherence_after", "seconds", "peak_memory_bytes"}


@pytest.fixture(scope="module")
def planned(tmp_path_factory):
    d = tmp_path_factory.mktemp("opt")
    scene = d / "small.toml"
    scene.write_text(SMALL)
    r = run_cli("plan", scene, "--out", d, "--no-picture")
    assert r.returncode == 0, r.stderr
    return scene, d


def test_optimize_writes_the_plan_layout_and_the_report(planned, tmp_path):
    scene, d = planned
    out = tmp_path / "o"
    r = run_cli("optimize", scene, "--plan", d / "plan.npz", "--out", out, "--gas-spacing", "1.0",
                "--particles-per-object", "3", "--outer", "2", "--iterations", "3")
    assert r.returncode == 0, r.stderr
    with np.load(out / "optimized.npz", allow_pickle=False) as z, np.load(d / "plan.npz") as p:
        for k in ("names", "fps", "positions", "velocities", "orientations", "annotations"):
            assert z[k].shape == p[k].shape and z[k].dtype == p[k].dtype, k
    sec = json.loads((out / "report.json").read_text())["optimization"]
    assert KEYS <= set(sec)
    assert len(sec["cost"]) == len(sec["terms"]) == sec["iterations"] + len(sec["pass_starts"])
    assert sec["cost"][-1] <= sec["cost"][0]
    assert all(c["satisfied"] for c in sec["constraints"])
    assert not (out / "optimize.checkpoint.npz").exists()
    # the style guard held the optimised path within the plausibility goals (or the plan's score)
    g = sec["style_guard"]
    from featherfall.spacetime.solver import OptimiseOptions

    assert g["limit"] == max(OptimiseOptions().style_guard_limit, g["plan"], g["start"]) and g["final"] <= g["limit"]
    judged = json.loads((out / "report.json").read_text())["plausibility"]["optimized.npz"]
    assert judged["passed"] or g["limit"] > 1.0
    assert isinstance(sec["field"]["plan_vortex_stretches_1s"], int)
    assert sec["air"] == [] and sec["accepted_air_steps"] == 0  # the air stage is off by default


def test_the_air_stage_is_tried_and_reported(planned, tmp_path):
    scene, d = planned
    out = tmp_path / "o"
    r = run_cli("optimize", scene, "--plan", d / "plan.npz", "--out", out, "--gas-spacing", "1.0",
                "--particles-per-object", "3", "--outer", "2", "--air-stage")
    assert r.returncode == 0, r.stderr
    sec = json.loads((out / "report.json").read_text())["optimization"]
    assert [a["pass"] for a in sec["air"]] == [1, 2]
    assert sec["air_stage"] is True
    assert sec["accepted_air_steps"] == sum(a["kept"] for a in sec["air"])
    for a in sec["air"]:
        assert a["samples"] > 0
        assert a["kept"] == (a["E_after"] is not None and a["E_after"] < a["E_before"])
        assert f"air stage, pass {a['pass']}: {'kept' if a['kept'] else 'not kept'}" in r.stdout
    assert all(c["satisfied"] for c in sec["constraints"])


def test_a_plan_of_another_scene_is_refused(planned, tmp_path):
    scene, d = planned
    other = tmp_path / "other.toml"
    other.write_text(SMALL.replace("name = 'b'", "name = 'c'").replace("object = 'b'", "object = 'c'"))
    r = run_cli("optimize", other, "--plan", d / "plan.npz", "--out", tmp_path / "o")
    assert r.returncode == 2
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "plan.npz" in lines[0] and "not in the scene" in lines[0]


def _resumable(planned, out):
    scene, d = planned
    return [sys.executable, "-m", "featherfall.cli", "optimize", str(scene), "--plan", str(d / "plan.npz"),
            "--out", str(out), "--gas-spacing", "1.0", "--particles-per-object", "3", "--outer", "3",
            "--iterations", "3"]


@pytest.fixture(scope="module")
def uninterrupted(planned, tmp_path_factory):
    """The run the interrupted ones are compared with: the same command, left alone."""
    out = tmp_path_factory.mktemp("whole")
    r = subprocess.run(_resumable(planned, out), capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    return out


def _same_run(a, b):
    """Two runs' optimized.npz equal bit for bit, and their reports' histories equal."""
    with np.load(a / "optimized.npz") as za, np.load(b / "optimized.npz") as zb:
        assert za.files == zb.files
        for k in za.files:
            assert np.array_equal(za[k], zb[k]), k
    ra, rb = (json.loads((d / "report.json").read_text())["optimization"] for d in (a, b))
    for k in ("cost", "terms", "pass_starts", "iterations", "vortices", "wind", "style_guard", "notes"):
        assert ra[k] == rb[k], k


def _read_until(proc, text, deadline, seen=""):
    while time.time() < deadline and text not in seen:
        line = proc.stderr.readline()
        if not line:
            break
        seen += line
    return seen


def test_ctrl_c_writes_the_best_iterate_and_the_rerun_ends_as_the_uninterrupted_run(planned, uninterrupted,
                                                                                 tmp_path):
    out = tmp_path / "o"
    cmd = _resumable(planned, out)
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    seen = _read_until(proc, "iteration 3:", time.time() + 300)  # a fresh clone compiles its kernels first
    assert "iteration 3:" in seen, seen[-2000:]
    proc.send_signal(signal.SIGINT)
    stdout, _ = proc.communicate(timeout=120)
    assert proc.returncode == 130, stdout
    assert "interrupted" in stdout
    assert (out / "optimized.npz").exists() and (out / "optimize.checkpoint.npz").exists()
    sec = json.loads((out / "report.json").read_text())["optimization"]
    assert sec["interrupted"] and all(c["satisfied"] for c in sec["constraints"])
    # the same command again goes on from the last boundary between stages that the run reached
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert "resuming from" in r.stderr and "pass " in r.stderr.split("resuming from")[1].splitlines()[0]
    assert json.loads((out / "report.json").read_text())["optimization"]["resumed"] is True
    assert not (out / "optimize.checkpoint.npz").exists()
    _same_run(out, uninterrupted)


def test_a_kill_9_after_a_pass_resumes_to_the_uninterrupted_run_bit_for_bit(planned, uninterrupted, tmp_path):
    """SIGKILL (no handler runs) once the first pass has ended: its checkpoint, the solver's whole
    state, is on disk, and the same command resumes at the second pass and writes what the run left
    alone wrote (it used to carry only positions and velocities and end 0.11 mm away)."""
    out = tmp_path / "o"
    cmd = _resumable(planned, out)
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    seen = _read_until(proc, "pass 1 done", time.time() + 300)
    assert "pass 1 done" in seen, seen[-2000:]
    proc.kill()
    proc.communicate(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    ck = out / "optimize.checkpoint.npz"
    from featherfall.spacetime.checkpoint import SolverState

    with np.load(ck) as z:
        st = SolverState.from_arrays(z)
    assert (st.outer, st.phase) >= (1, 0)
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert "resuming from" in r.stderr
    sec = json.loads((out / "report.json").read_text())["optimization"]
    assert sec["resumed"] is True and all(c["satisfied"] for c in sec["constraints"])
    assert not ck.exists()
    _same_run(out, uninterrupted)


def test_a_checkpoint_of_the_old_layout_is_said_and_passed_over(planned, tmp_path):
    """A checkpoint that holds only positions and velocities (the layout before the whole state) is
    not resumed from: it could not give the uninterrupted run."""
    scene, d = planned
    out = tmp_path / "o"
    out.mkdir()
    from featherfall.scene import load_scene
    from featherfall.spacetime.run import CHECKPOINT, _digest
    from featherfall.spacetime.solver import OptimiseOptions

    opts = OptimiseOptions(outer=1, iterations=2)
    digest = _digest(load_scene(scene), d / "plan.npz", opts, {"gas_spacing": 1.0, "ppo": 3})
    with np.load(d / "plan.npz") as p:
        np.savez(out / CHECKPOINT, X=p["positions"], V=p["velocities"], outer=np.int64(0), digest=np.array(digest))
    r = run_cli("optimize", scene, "--plan", d / "plan.npz", "--out", out, "--gas-spacing", "1.0",
                "--particles-per-object", "3", "--outer", "1", "--iterations", "2")
    assert r.returncode == 0, r.stderr
    said = [ln for ln in (r.stdout + r.stderr).splitlines() if "older layout" in ln]
    assert len(said) == 1 and CHECKPOINT in said[0], r.stdout + r.stderr
    sec = json.loads((out / "report.json").read_text())["optimization"]
    assert not sec["resumed"] and "older layout" in sec["checkpoint_not_resumed"]


def test_constraints_no_motion_can_meet_are_reported_by_name(tmp_path):
    text = feather_scene("jump", 24, SMALL_STARTS, constraint("a", 22, position=(1.6, 2.5, 1.7))
                         + constraint("a", 23, position=(3.6, 2.5, 3.6)) + SMALL_B, seed=4)
    scene = tmp_path / "jump.toml"
    scene.write_text(text)
    r = run_cli("plan", scene, "--out", tmp_path, "--no-picture")
    assert r.returncode in (0, 2), r.stderr  # planning may fail to honour the jump; it still writes
    r = run_cli("optimize", scene, "--plan", tmp_path / "plan.npz", "--out", tmp_path, "--gas-spacing", "1.0",
                "--particles-per-object", "3", "--outer", "1", "--iterations", "2")
    assert r.returncode == 0, r.stderr
    assert "constraint[0]" in r.stderr and "constraint[1]" in r.stderr and "no physical motion" in r.stderr
    sec = json.loads((tmp_path / "report.json").read_text())["optimization"]
    bad = sec["infeasible_constraints"]
    assert len(bad) == 1 and bad[0]["object"] == "a" and bad[0]["frames"] == [22, 23]
    assert all(c["satisfied"] for c in sec["constraints"])  # the best compromise still meets them


def test_a_scene_past_the_old_cap_of_127_objects_optimises(tmp_path):
    """135 feathers (the particles' kind was 8 bits wide: 127 objects at most) through
    `featherfall optimize` on a coarse gas, from a plan written directly (free falls side by side)."""
    from featherfall.planning import write_plan
    from featherfall.planning.plan import Plan
    from conftest import free_fall_path

    frames, n = 12, 135
    rng = np.random.default_rng(3)
    starts = np.column_stack([rng.uniform(0.5, 3.5, n), rng.uniform(2.8, 3.6, n), rng.uniform(0.5, 3.5, n)])
    centres, vels = free_fall_path(frames, (0.0, 0.0, 0.0))
    P = starts[None] + centres[:, None]
    V = np.repeat(vels[:, None], n, axis=1)
    names = [f"f{i:03d}" for i in range(n)]
    cons = "".join(constraint(names[i], frames - 1, position=P[-1, i], radius=0.05) for i in range(0, n, 9))
    scene = tmp_path / "many.toml"
    scene.write_text(feather_scene("many", frames, dict(zip(names, map(tuple, starts))), cons, seed=2))
    q = np.zeros((frames, n, 4))
    q[..., 0] = 1
    npz, _ = write_plan(Plan(names, 30.0, P, V, q, np.zeros((frames, n), np.int8), {}), tmp_path)
    r = run_cli("optimize", scene, "--plan", npz, "--out", tmp_path / "o", "--gas-spacing", "1.0",
                "--particles-per-object", "1", "--outer", "1", "--iterations", "2")
    assert r.returncode == 0, r.stderr
    with np.load(tmp_path / "o" / "optimized.npz") as z:
        assert z["positions"].shape == (frames, n, 3) and np.isfinite(z["positions"]).all()
    sec = json.loads((tmp_path / "o" / "report.json").read_text())["optimization"]
    assert sec["particles"]["objects"] == n
    assert len(sec["constraints"]) >= n and all(c["satisfied"] for c in sec["constraints"])


def test_an_unreadable_checkpoint_is_said_and_passed_over(planned, tmp_path):
    """A damaged checkpoint is not resumed from, and the command says so in one line (it used to be
    treated as none without a word)."""
    scene, d = planned
    out = tmp_path / "o"
    out.mkdir()
    (out / "optimize.checkpoint.npz").write_bytes(b"PK\x03\x04 cut short")
    r = run_cli("optimize", scene, "--plan", d / "plan.npz", "--out", out, "--gas-spacing", "1.0",
                "--particles-per-object", "3", "--outer", "1", "--iterations", "2")
    assert r.returncode == 0, r.stderr
    said = [ln for ln in (r.stdout + r.stderr).splitlines() if "unreadable checkpoint" in ln]
    assert len(said) == 1 and "optimize.checkpoint.npz" in said[0]
    sec = json.loads((out / "report.json").read_text())["optimization"]
    assert not sec["resumed"] and "unreadable checkpoint" in sec["checkpoint_not_resumed"]

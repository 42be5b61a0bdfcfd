"""`featherfall run`: the stages in order, each output kept, resume after the last finished
stage, --from / --until, and one-line errors that leave earlier outputs alone."""

import json

import numpy as np
import pytest

from featherfall.pipeline import PipelineError, RunOptions, run_pipeline

from conftest import run_cli
from test_solver import SMALL

FAST = RunOptions(outer=1, iterations=2, window=12, gas_spacing=1.0, particles_per_object=3)
CLI_FAST = ["--outer", "1", "--iterations", "2", "--window", "12", "--gas-spacing", "1.0",
            "--particles-per-object", "3"]


def digests(out):
    import hashlib

    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(out.iterdir())
            if p.is_file() and p.name not in ("report.json", "run.json")}


@pytest.fixture(scope="module")
def done(tmp_path_factory):
    d = tmp_path_factory.mktemp("run")
    scene = d / "small.toml"
    scene.write_text(SMALL)
    out = d / "out"
    res = run_pipeline(scene, out, FAST, until="export")
    return scene, out, res


def test_every_stage_runs_in_order_and_keeps_its_output(done):
    scene, out, res = done
    assert list(res) == ["plan", "optimize", "rotate", "export"]
    assert all(r["status"] == "done" for r in res.values())
    for f in ("plan.npz", "plan.png", "optimized.npz", "animation.npz", "animation.usdc", "animation.glb"):
        assert (out / f).exists(), f
    rep = json.loads((out / "report.json").read_text())
    assert {"optimization", "rotation", "run"} <= set(rep) and "constraints" in rep
    # every motion file has its plausibility entry, and the picture of them is drawn
    assert set(rep["plausibility"]) == {"plan.npz", "optimized.npz", "animation.npz"}
    assert (out / "plausibility.png").stat().st_size > 10_000
    with np.load(out / "animation.npz") as a, np.load(out / "optimized.npz") as o:
        # the default rotation flies the objects along the optimised paths: they sway about them
        # by centimetres, and are exactly on them at their start frames
        d = np.linalg.norm(a["positions"] - o["positions"], axis=-1)
        assert d.max() < 0.4 and np.all(d[0] == 0.0)
        assert rep["rotation"]["constraints_satisfied"]
        q = a["orientations"]
        np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-9)


def test_a_rerun_skips_finished_stages_and_from_reruns_the_rest(done):
    scene, out, _ = done
    before = digests(out)
    res = run_pipeline(scene, out, FAST, until="export")
    assert all(r["status"] == "skipped" for r in res.values())
    assert digests(out) == before
    res = run_pipeline(scene, out, FAST, start="rotate", until="export")
    assert list(res) == ["rotate", "export"] and all(r["status"] == "done" for r in res.values())
    after = digests(out)
    assert after["plan.npz"] == before["plan.npz"] and after["optimized.npz"] == before["optimized.npz"]
    # a changed rotation option reruns rotate and what follows, not the stages before it
    res = run_pipeline(scene, out, RunOptions(**{**FAST.__dict__, "rotation_mode": "quasi-steady"}), until="export")
    assert [s for s, r in res.items() if r["status"] == "done"] == ["rotate", "export"]


def test_the_air_stage_option_is_recorded_only_when_on():
    """Runs recorded before the option existed (no key) stay up to date; turning it on reruns optimize."""
    off = FAST.for_stage("optimize")
    assert "air_stage" not in off
    on = RunOptions(**{**FAST.__dict__, "air_stage": True}).for_stage("optimize")
    assert on == {**off, "air_stage": True}


def test_the_run_passes_the_air_stage_to_the_optimisation(done, tmp_path):
    scene, out, _ = done
    opts = RunOptions(**{**FAST.__dict__, "outer": 2, "air_stage": True})
    res = run_pipeline(scene, tmp_path / "air", opts, until="optimize")
    assert res["optimize"]["status"] == "done"
    sec = json.loads((tmp_path / "air" / "report.json").read_text())["optimization"]
    assert [a["pass"] for a in sec["air"]] == [1, 2]


def test_a_changed_rotation_key_reruns_from_rotate(done, tmp_path):
    import shutil

    scene, out, _ = done
    out2 = tmp_path / "out"
    shutil.copytree(out, out2)
    run_pipeline(scene, out2, FAST, until="export")  # up to date with FAST (earlier tests may have changed it)
    assert all(r["status"] == "skipped" for r in run_pipeline(scene, out2, FAST, until="export").values())
    before = json.loads((out2 / "run.json").read_text())
    a = "name = 'a'\nmodel = 'feather'\n"
    text = SMALL.replace(a, a + "rotation = 'quasi-steady'\n")
    assert text != SMALL
    scene.write_text(text)  # the same file, edited (the scene's digest covers its path); put back below
    try:
        _rotation_key_reruns(scene, out2, before)
    finally:
        scene.write_text(SMALL)


def _rotation_key_reruns(keyed, out2, before):
    res = run_pipeline(keyed, out2, FAST, until="export")
    assert [s for s, r in res.items() if r["status"] == "done"] == ["rotate", "export"]
    assert "quasi-steady by scene key" in res["rotate"]["summary"]
    after = json.loads((out2 / "run.json").read_text())
    assert after["scene"] == before["scene"]  # the planning digest leaves the keys out ...
    for stage in ("plan", "optimize"):
        assert after["stages"][stage] == before["stages"][stage]
    assert after["stages"]["rotate"]["scene"] != before["stages"]["rotate"]["scene"]  # ... rotate's has them
    rep = json.loads((out2 / "report.json").read_text())["rotation"]
    assert {o["object"]: o["mode"] for o in rep["objects"]} == {"a": "quasi-steady", "b": "flight"}
    assert all(r["status"] == "skipped" for r in run_pipeline(keyed, out2, FAST, until="export").values())


def test_from_a_stage_whose_input_is_missing_or_of_another_scene_is_refused(done, tmp_path):
    scene, out, _ = done
    before = digests(out)
    with pytest.raises(PipelineError, match="animation.npz: missing"):
        run_pipeline(scene, tmp_path / "empty", FAST, start="export")
    other = tmp_path / "other.toml"
    other.write_text(SMALL.replace("name = 'b'", "name = 'c'").replace("object = 'b'", "object = 'c'"))
    with pytest.raises(PipelineError, match="not in the scene"):
        run_pipeline(other, out, FAST, start="optimize")
    assert digests(out) == before
    with pytest.raises(PipelineError, match="--from 'shade'"):
        run_pipeline(scene, out, FAST, start="shade")


def test_the_run_command(tmp_path):
    scene = tmp_path / "small.toml"
    scene.write_text(SMALL)
    out = tmp_path / "o"
    r = run_cli("run", scene, "--out", out, "--until", "rotate", *CLI_FAST)
    assert r.returncode == 0, r.stderr
    assert "rotate" in r.stdout and (out / "animation.npz").exists()
    r = run_cli("run", scene, "--out", out, "--from", "export", "--until", "shade")
    assert r.returncode == 2
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "--until 'shade'" in lines[0]
    r = run_cli("export", scene, "--out", out)
    assert r.returncode == 0, r.stderr
    assert (out / "animation.glb").exists() and (out / "animation.usdc").exists()


def test_render_stage_and_command(done):
    scene, out, _ = done
    res = run_pipeline(scene, out, FAST, start="render")
    assert res["render"]["status"] == "done"
    for f in ("preview.mp4", "contact_sheet.png", "trajectories.png"):
        assert (out / f).exists(), f
    r = run_cli("render", out)  # the scene comes from run.json
    assert r.returncode == 0, r.stderr
    assert "preview.mp4" in r.stdout
    r = run_cli("render", out / "nowhere")
    assert r.returncode == 2 and len([ln for ln in r.stderr.splitlines() if ln.strip()]) == 1

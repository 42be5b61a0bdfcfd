"""The gallery scenes (paper §7, Figs. 4–9; docs/gallery/): each plans with every constraint met,
and a reduced end-to-end run (a coarse gas, one short pass) goes through every stage."""

import importlib.util
import json
from pathlib import Path

import pytest

from featherfall.pipeline import RunOptions, run_pipeline
from featherfall.planning import plan_scene
from featherfall.scene import load_scene

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("gallery", ROOT / "scripts" / "gallery.py")
gallery = importlib.util.module_from_spec(spec)
spec.loader.exec_module(gallery)
NAMES = [g[0] for g in gallery.GALLERY]


def test_the_gallery_has_one_scene_per_figure():
    assert len(NAMES) == 7 and len(set(NAMES)) == 7
    for n in NAMES:
        assert (ROOT / "scenes" / f"{n}.toml").exists(), n


@pytest.mark.parametrize("name", NAMES)
def test_every_gallery_scene_plans_with_its_constraints_met(name):
    scene = load_scene(ROOT / "scenes" / f"{name}.toml")
    r = plan_scene(scene, workers=1).report
    assert r["status"] == "reached", name
    assert all(c["satisfied"] for c in r["constraints"]), name


def test_a_reduced_gallery_scene_runs_end_to_end(tmp_path):
    opts = RunOptions(outer=1, iterations=1, window=60, gas_spacing=1.0, particles_per_object=3)
    res = run_pipeline(ROOT / "scenes" / "two_constraints.toml", tmp_path, opts)
    assert [r["status"] for r in res.values()] == ["done"] * 5
    rep = json.loads((tmp_path / "report.json").read_text())
    assert all(c["satisfied"] for c in rep["optimization"]["constraints"])
    for f in ("preview.mp4", "animation.usdc", "animation.glb", "contact_sheet.png"):
        assert (tmp_path / f).exists(), f

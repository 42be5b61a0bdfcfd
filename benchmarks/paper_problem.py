"""The paper-scale optimisation problem for the kernel benchmarks: ``scenes/letters25.toml``
(25 leaves of 5 particles, 2744 gas particles at 4/14 m, 300 frames) from a given plan file, or
planned afresh into a temporary folder (about 2 s) when none is given."""

from __future__ import annotations

import tempfile
from pathlib import Path

from featherfall.planning import plan_scene, write_plan
from featherfall.scene import load_scene
from featherfall.spacetime.problem import OptimisationProblem

ROOT = Path(__file__).resolve().parents[1]


def paper_problem(plan: str | Path | None = None) -> OptimisationProblem:
    scene = load_scene(ROOT / "scenes" / "letters25.toml")
    if plan is None:
        plan, _ = write_plan(plan_scene(scene, workers=2), Path(tempfile.mkdtemp(prefix="ff-plan-")))
    return OptimisationProblem.from_plan(scene, plan, gas_spacing=4.0 / 14, particles_per_object=5)

"""The optimisation problem built from a scene and its plan."""

import numpy as np
import pytest

from featherfall.planning import PlanFileError, plan_scene, write_plan
from featherfall.scene import load_scene, parse_scene
from featherfall.spacetime.problem import OptimisationProblem

from conftest import ROOT


@pytest.fixture(scope="module")
def two_objects(tmp_path_factory):
    text = (ROOT / "scenes" / "two_constraints.toml").read_text()
    scene = load_scene(ROOT / "scenes" / "two_constraints.toml")
    out = tmp_path_factory.mktemp("plan")
    npz, _ = write_plan(plan_scene(scene), out)
    return scene, npz, text


def test_problem_follows_the_plan(two_objects):
    scene, npz, _ = two_objects
    prob = OptimisationProblem.from_plan(scene, npz, gas_spacing=0.5, particles_per_object=5)
    F = scene.frames
    assert prob.X0.shape == prob.V0.shape == (F, len(prob.m), 3)
    assert prob.n_gas == 8 ** 3  # 4 m / 0.5 m per axis
    # gas on its lattice at rest at every frame
    gas = prob.kind == 0
    np.testing.assert_array_equal(prob.X0[:, gas], np.broadcast_to(prob.X0[0, gas], prob.X0[:, gas].shape))
    assert np.all(prob.V0[:, gas] == 0)
    # objects: centres are the planned path, cluster masses sum to the object's mass
    np.testing.assert_allclose(prob.centres(prob.X0), prob.planned, atol=1e-12)
    for o, obj in enumerate(scene.objects):
        assert prob.m[prob.members[o]].sum() == pytest.approx(obj.mass)
        assert np.all(prob.kind[prob.members[o]] == o + 1)
    # the plan meets the scene's constraints, so the initial variables already do
    assert max(v["excess"] for v in prob.constraints.violations(prob.X0, prob.V0)) < 1e-5


def test_a_plan_of_another_scene_is_refused(two_objects):
    _, npz, text = two_objects
    other = parse_scene(text.replace("frames = 300", "frames = 400"))  # same objects, another length
    with pytest.raises(PlanFileError, match="frames"):
        OptimisationProblem.from_plan(other, npz)


def test_the_default_wind_lattice_is_spaced_like_the_gas(two_objects):
    """wind_lattice_nodes: one node per gas spacing along the box (9 for 0.5 m, 15 for 4/14 m in
    a 4 m box), so every gas particle of the starting lattice sits at the centre of a wind cell."""
    from featherfall.spacetime.solver import wind_lattice_nodes

    scene, npz, _ = two_objects
    for spacing, nodes in ((0.5, 9), (4.0 / 14, 15)):
        prob = OptimisationProblem.from_plan(scene, npz, gas_spacing=spacing)
        assert prob.gas_spacing == spacing
        assert wind_lattice_nodes(prob) == nodes
        cell = 4.0 / (nodes - 1)
        frac = (prob.X0[0, prob.kind == 0] / cell) % 1.0
        np.testing.assert_allclose(frac, 0.5, atol=1e-9)

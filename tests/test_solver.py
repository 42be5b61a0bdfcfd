"""The spacetime solver: a motion that already obeys SPH and the constraints stays put;
constraints hold after optimisation; the cost never increases within a pass; both methods."""

import numpy as np
import pytest

from featherfall.planning import plan_scene, write_plan
from featherfall.planning.plan import Plan
from featherfall.scene import parse_scene
from featherfall.sph import SPHParams, frame_step, make_object_cluster
from featherfall.spacetime.problem import OptimisationProblem
from featherfall.spacetime.solver import OptimiseOptions, optimise

from conftest import constraint, feather_scene

FRAMES = 20


def free_fall_scene_and_plan(tmp_path):
    p = SPHParams.for_spacing(4.0 / 14, dt_frame=1 / 30)
    c = make_object_cluster((2.0, 3.5, 2.0), 0.2, 0.003, 5, 0)
    x, v = c.x.copy(), np.zeros_like(c.x)
    centres, vels = [x.mean(0)], [v.mean(0)]
    for _ in range(FRAMES - 1):
        x, v = frame_step(x, v, c.m, c.kind, p)
        centres.append(x.mean(0))
        vels.append(v.mean(0))
    centres, vels = np.array(centres), np.array(vels)
    end = centres[-1]
    scene = parse_scene(feather_scene("fall", FRAMES, {"a": (2.0, 3.5, 2.0)}, constraint("a", FRAMES - 1, position=end)))
    q = np.zeros((FRAMES, 1, 4))
    q[..., 0] = 1
    plan = Plan(["a"], 30.0, centres[:, None], vels[:, None], q, np.zeros((FRAMES, 1), np.int8), {})
    npz, _ = write_plan(plan, tmp_path)
    return scene, npz


@pytest.mark.parametrize("method", ["pgd", "lbfgs"])
def test_a_free_fall_that_meets_its_constraints_is_left_where_it_is(tmp_path, method):
    scene, npz = free_fall_scene_and_plan(tmp_path)
    prob = OptimisationProblem.from_plan(scene, npz, gas_spacing=None)
    res = optimise(prob, OptimiseOptions(method=method, outer=2, iterations=5))
    assert res.cost[0] < 1e-20
    np.testing.assert_allclose(res.X, prob.X0, atol=1e-12)
    np.testing.assert_allclose(res.V, prob.V0, atol=1e-12)


SMALL_STARTS = {"a": (1.5, 3.0, 1.5), "b": (2.5, 3.0, 2.5)}
SMALL_B = (constraint("b", 23, position=(2.4, 2.4, 2.6), radius=0.05)
           + constraint("b", 12, velocity=(0.0, -0.5, 0.0), radius=0.2))
SMALL = feather_scene("small", 24, SMALL_STARTS, constraint("a", 23, position=(1.6, 2.5, 1.7)) + SMALL_B, seed=4)


@pytest.mark.parametrize("method", ["pgd", "lbfgs"])
def test_constraints_hold_and_cost_falls_on_a_small_multi_object_scene(tmp_path, method):
    scene = parse_scene(SMALL)
    npz, _ = write_plan(plan_scene(scene), tmp_path)
    prob = OptimisationProblem.from_plan(scene, npz, gas_spacing=1.0, particles_per_object=3)
    opts = OptimiseOptions(method=method, outer=2, iterations=4)
    res = optimise(prob, opts)
    tol = 1e-6 * 4.0
    for v in prob.constraints.violations(res.X, res.V):
        assert v["excess"] <= tol, v
    assert res.cost[-1] < res.cost[0]
    # monotone within each pass (the objective changes between passes: new vortices, radii)
    per_pass = len(res.cost) - 1
    assert per_pass >= 1
    assert np.all(np.diff(res.cost[1: 1 + min(per_pass, opts.iterations)]) <= 1e-12)
    assert set(res.terms[0]) == {"E_x", "E_v", "E_c"}

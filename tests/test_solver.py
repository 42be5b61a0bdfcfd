"""The spacetime solver: a motion that already obeys SPH and the constraints stays put;
constraints hold after optimisation; the cost never increases within a pass; both methods."""

import numpy as np
import pytest

from featherfall.planning import plan_scene, write_plan
from featherfall.planning.plan import Plan
from featherfall.scene import parse_scene
from featherfall.spacetime.problem import OptimisationProblem
from featherfall.spacetime.solver import wind_lattice_nodes, OptimiseOptions, optimise

from conftest import constraint, feather_scene, free_fall_path

FRAMES = 20


def free_fall_scene_and_plan(tmp_path):
    centres, vels = free_fall_path(FRAMES, (2.0, 3.5, 2.0))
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
    assert set(res.terms[0]) == {"E_x", "E_v", "E_c", "E_s", "E_u"}
    if res.wind is not None:  # the default wind lattice is spaced like the gas (here 1 m in a 4 m box)
        n = wind_lattice_nodes(prob)
        assert n == 5 and res.wind.values.shape[1:4] == (n, n, n)


@pytest.mark.parametrize("failure", ["nan", "blowup"])
def test_a_sph_blow_up_is_rejected_and_the_run_goes_on_from_the_last_good_iterate(tmp_path, monkeypatch, failure):
    """Three SPH predictions during the run fail (NaN, or speeds far beyond any flow): those
    trial steps are rejected, the run goes on, E never rises and the constraints hold."""
    from featherfall.spacetime import predictor as pred_mod

    scene = parse_scene(SMALL)
    npz, _ = write_plan(plan_scene(scene), tmp_path)
    prob = OptimisationProblem.from_plan(scene, npz, gas_spacing=1.0, particles_per_object=3)
    real = pred_mod.SPHPredictor.__call__
    calls = {"n": 0}

    def flaky(self, x, v, frame):
        xt, vt = real(self, x, v, frame)
        calls["n"] += 1
        if calls["n"] in (70, 120, 170):  # trial steps after the first full evaluations
            if failure == "nan":
                xt[0, 0] = np.nan
            else:
                vt *= 1e4
        return xt, vt

    monkeypatch.setattr(pred_mod.SPHPredictor, "__call__", flaky)
    res = optimise(prob, OptimiseOptions(outer=2, iterations=4))
    assert res.rejected_steps >= 1
    assert np.all(np.isfinite(res.X)) and np.all(np.isfinite(res.V))
    assert np.all(np.isfinite(res.cost))
    starts = set(res.pass_starts)
    within = [res.cost[i + 1] - res.cost[i] for i in range(len(res.cost) - 1) if i + 1 not in starts]
    assert max(within) <= 1e-9 * res.cost[0]
    assert res.cost[-1] < res.cost[0]
    for v in prob.constraints.violations(res.X, res.V):
        assert v["excess"] <= 4e-6, v


def test_a_ctrl_c_stops_at_the_next_check_with_a_consistent_iterate_and_the_handler_is_restored(tmp_path):
    import os
    import signal

    scene = parse_scene(SMALL)
    npz, _ = write_plan(plan_scene(scene), tmp_path)
    prob = OptimisationProblem.from_plan(scene, npz, gas_spacing=1.0, particles_per_object=3)
    before = signal.getsignal(signal.SIGINT)
    seen = []

    def progress(info):
        seen.append(info["iteration"])
        if info["iteration"] == 2 and seen.count(2) == 1:
            os.kill(os.getpid(), signal.SIGINT)  # delivered to this (main) thread like a Ctrl-C

    res = optimise(prob, OptimiseOptions(outer=3, iterations=50), progress=progress)
    assert res.interrupted
    assert res.iterations < 10  # it stopped at the next check, not after three passes of 50 steps
    for v in prob.constraints.violations(res.X, res.V):
        assert v["excess"] <= 1e-6 * 4.0, v
    assert signal.getsignal(signal.SIGINT) is before


def test_an_interrupt_wrapped_by_a_compiled_call_is_recognised():
    from featherfall.spacetime.solver import _interrupt_in_chain

    try:
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as inner:
            raise SystemError("returned a result with an exception set") from inner
    except SystemError as exc:
        assert _interrupt_in_chain(exc)
    assert not _interrupt_in_chain(SystemError("other"))
    assert not _interrupt_in_chain(None)


def test_the_window_steps_preconditioner_is_a_time_smoothing_of_the_objects_gradient_alone():
    """P = (I + λL)⁻¹ along time on the object particles' components (against the dense inverse),
    the gas's unchanged, symmetric and positive semi-definite (so −P g is a descent direction),
    a constant over time kept, and the exact constraints' masking applied after it."""
    from featherfall.spacetime.constraints import Ball, ConstraintSet
    from featherfall.spacetime.solver import time_smoother

    rng = np.random.default_rng(0)
    frames, lam = 12, 8.0
    kind = np.array([0, 1, 1, 1, 0, 2, 2])  # two gas particles, objects of 3 and 2 particles
    shape = (frames, len(kind), 3)
    P = time_smoother(kind, frames, shape, lam)
    L = np.diag(np.r_[1.0, np.full(frames - 2, 2.0), 1.0]) - np.eye(frames, k=1) - np.eye(frames, k=-1)
    A = np.linalg.inv(np.eye(frames) + lam * L)
    g, h = rng.normal(size=2 * np.prod(shape)), rng.normal(size=2 * np.prod(shape))
    out = P(g)
    for half in range(2):
        gi = g[half * np.prod(shape):(half + 1) * np.prod(shape)].reshape(shape)
        oi = out[half * np.prod(shape):(half + 1) * np.prod(shape)].reshape(shape)
        np.testing.assert_allclose(oi[:, kind > 0], np.einsum("ij,jnc->inc", A, gi[:, kind > 0]), atol=1e-12)
        np.testing.assert_array_equal(oi[:, kind == 0], gi[:, kind == 0])
    assert g @ P(h) == pytest.approx(h @ P(g), rel=1e-12)
    assert g @ P(g) > 0
    const = np.tile(rng.normal(size=(1, len(kind), 3)), (frames, 1, 1))
    flat = np.concatenate([const.ravel(), const.ravel()])
    np.testing.assert_allclose(P(flat), flat, atol=1e-12)
    # an exactly constrained centre keeps a zero gradient after the smoothing
    members = [np.array([1, 2, 3]), np.array([5, 6])]
    weights = [np.full(3, 1 / 3), np.full(2, 0.5)]
    cs = ConstraintSet([Ball(0, 4, "position", np.zeros(3), 0.0)], members, weights)
    Pc = time_smoother(kind, frames, shape, lam, cs, first=0)
    gx = Pc(g)[:np.prod(shape)].reshape(shape)
    np.testing.assert_allclose(weights[0] @ gx[4, members[0]], 0.0, atol=1e-12)
    assert time_smoother(kind, frames, shape, 0.0)(g) is g  # λ = 0: plain gradient steps

"""The solver's schedule: the needed forces read from the predictions E was evaluated with, the wind
refit warm-started from the previous field, the object candidate tried with a refitted field, the
trust region that follows the candidates, and the convergence test.

Truths: a uniform field is recovered exactly from predictions made under any other uniform field
(SPH forces are Galilean invariant); a warm-started solve reaches the cold solve's answer; without
gas the object model is the SPH predictor, so a candidate from predictions made under another
field equals the candidate from predictions made under its own; without gas a candidate goes as
modelled, so the trust region must grow past what a fixed one allows."""

import numpy as np
import pytest
import scipy.sparse as sp

from featherfall.planning import plan_scene, write_plan
from featherfall.scene import parse_scene
from featherfall.spacetime.objectstep import object_step
from featherfall.spacetime.problem import OptimisationProblem
from featherfall.spacetime.solver import Objective, OptimiseOptions, optimise
from featherfall.spacetime.vortexfit import estimate_forces, needed_forces
from featherfall.spacetime.windfit import fit_wind

from conftest import constraint, feather_scene
from test_objectstep import FRAMES, START, _problem
from test_vortexfit import _simulate


def test_needed_forces_from_predictions_under_a_field_recover_a_uniform_field():
    from featherfall.sph import frame_step

    e = np.array([0.4, -0.2, 0.3])
    X, V, gas, p = _simulate(lambda x: np.tile(e, (len(x), 1)))
    for g in (None, np.array([-1.0, 2.5, 0.7])):
        ext = None if g is None else [np.tile(g, (len(X[0]), 1)) for _ in X]
        pred = np.zeros_like(V)
        for j in range(1, len(X)):
            pred[j] = frame_step(X[j - 1], V[j - 1], gas.m, gas.kind, p, external=None if ext is None else ext[j])[1]
        F = needed_forces(V, pred, ext, p.dt_frame)
        assert np.all(F[0] == 0)
        np.testing.assert_allclose(F[1:], np.broadcast_to(e, F[1:].shape), atol=1e-8)
        if g is None:  # no field: the same numbers as the estimate's own SPH pass
            np.testing.assert_allclose(F, estimate_forces(X, V, gas.m, gas.kind, p), rtol=0, atol=1e-12)


def test_a_wind_refit_started_from_the_previous_field_reaches_the_same_field():
    from featherfall.spacetime import windfit

    rng = np.random.default_rng(3)
    dt, F, n = 1 / 30, 16, 300
    domain = ((0.0, 0.0, 0.0), (4.0, 4.0, 4.0))
    X = rng.uniform(0, 4, size=(F, n, 3))
    forces = rng.normal(size=(F, n, 3))
    kw = dict(nodes=5, frames_per_node=5, smoothness=1e-2, rtol=1e-10)
    cold = fit_wind(X, forces, dt, domain, **kw)
    moved = forces + 0.01 * rng.normal(size=forces.shape)  # the next pass: a slightly different need
    ref = fit_wind(X, moved, dt, domain, **kw)
    warm = fit_wind(X, moved, dt, domain, initial=cold, **kw)
    np.testing.assert_allclose(warm.values, ref.values, atol=1e-7 * np.abs(ref.values).max())
    # the start is read: without iterations the solve returns it, the exact answer or not
    d = np.arange(1.0, 9.0)
    A = [sp.diags(d, format="csr")]
    B = np.ones((8, 3))
    exact = B / d[:, None]
    np.testing.assert_array_equal(windfit._block_cg(A, B, rtol=1e-12, maxiter=0, x0=exact), exact)
    assert not np.any(windfit._block_cg(A, B, rtol=1e-12, maxiter=0, x0=np.zeros_like(B)))


def _glide_problem(tmp_path, velocity=(0.3, -0.5, 0.1)):
    """One leaf without gas planned on a straight glide from START (not a free fall)."""
    t = np.arange(FRAMES)[:, None] / 30.0
    v = np.repeat(np.asarray([velocity], float), FRAMES, axis=0)
    v[0] = 0.0
    return _problem(tmp_path, np.asarray(START) + t * np.asarray(velocity), v)


def test_a_candidate_from_predictions_under_another_field_equals_the_candidate_under_its_own(tmp_path):
    prob = _glide_problem(tmp_path)
    X, V = prob.X0, prob.V0
    n = X.shape[1]
    rng = np.random.default_rng(5)
    # fields varying from frame to frame, the same on the cluster's particles (a rigid cluster moves with its mean)
    old = [np.tile(rng.normal(scale=2.0, size=3), (n, 1)) for _ in range(FRAMES)]
    new = [np.tile(rng.normal(scale=2.0, size=3) + [0.0, 9.0, 0.0], (n, 1)) for _ in range(FRAMES)]
    opts = OptimiseOptions()
    cs = prob.constraints

    def predictions(field):
        obj = Objective(prob, opts, field, cache_frames=2)
        obj.refresh_neighbours(X)
        keep = {}
        obj.window(X, V, 0, FRAMES - 1).evaluate(X, V, grad=False, keep=keep)
        return obj, keep

    obj, under_new = predictions(new)
    _, under_old = predictions(old)
    kw = dict(trust_x=0.05, trust_v=0.3, iterations=50)  # solved to convergence: the same minimiser
    own = object_step(prob, X, V, under_new, new, obj.w, opts.c32, opts.w, cs, cs, **kw)
    corrected = object_step(prob, X, V, under_old, new, obj.w, opts.c32, opts.w, cs, cs, external_base=old, **kw)
    # the corrected predictions are exact at the current iterate: the same model cost there ...
    assert abs(corrected.model_before - own.model_before) <= 1e-12 * own.model_before
    # ... and the same model everywhere, so the same candidate (to the solver's tolerance)
    assert abs(corrected.model_after - own.model_after) <= 1e-6 * own.model_after
    np.testing.assert_allclose(corrected.X, own.X, atol=1e-5)
    np.testing.assert_allclose(corrected.V, own.V, atol=1e-4)
    # without the correction the candidate is another one: the test can tell them apart
    plain = object_step(prob, X, V, under_old, new, obj.w, opts.c32, opts.w, cs, cs, **kw)
    assert np.abs(plain.X - own.X).max() > 1e-3


def test_the_trust_region_grows_while_candidates_go_as_modelled(tmp_path):
    """An upward glide far from the free fall; no gas, no field, no path balls (a first radius
    above the drop): three candidates of a fixed 5 cm region move the leaf at most 15 cm, the
    growing region (5, 10, 20 cm) further."""
    prob = _glide_problem(tmp_path, velocity=(1.0, 1.0, 0.0))
    moved = {}
    for cap in (0.05, 0.8):
        opts = OptimiseOptions(outer=1, object_rounds=3, object_min_gain=0.0, wind=False, path_radius=1.0,
                               object_trust=0.05, object_trust_max=cap)
        res = optimise(prob, opts)
        assert res.accepted_object_steps == 3
        assert np.all(np.diff(res.cost) <= 0)
        moved[cap] = float(np.abs(res.X - prob.X0).max())
    assert moved[0.05] <= 0.15 + 1e-9
    assert moved[0.8] > 0.2


def test_the_style_guard_keeps_every_accepted_iterate_within_the_style(tmp_path):
    """A guard whose score binds (the leaf's largest departure from its plan over 8 cm): with it
    every accepted iterate scores at most 1 and the object candidates are cut back to it, while
    the same optimisation without it moves the leaf further; E still falls monotonically."""
    prob = _glide_problem(tmp_path, velocity=(1.0, 1.0, 0.0))
    planned = prob.centres(prob.X0)

    def score(c):
        return float(np.linalg.norm(c - planned, axis=2).max()) / 0.08

    opts = OptimiseOptions(outer=1, object_rounds=3, object_min_gain=0.0, wind=False, path_radius=1.0,
                           object_trust=0.05, object_trust_max=0.8, style_guard_limit=1.0)
    free = optimise(prob, opts)
    assert free.style_guard is None
    assert score(prob.centres(free.X)) > 1.5
    seen = []
    res = optimise(prob, opts, style=score, on_iterate=lambda X, V, k: seen.append(score(prob.centres(X))))
    assert seen and max(seen) <= 1.0
    g = res.style_guard
    assert g["limit"] == 1.0 and g["plan"] == 0.0 and g["final"] <= 1.0
    assert g["cut_candidates"] + g["refused_candidates"] >= 1
    assert res.accepted_object_steps >= 1 and np.all(np.diff(res.cost) <= 0)
    # the option turns it off
    off = optimise(prob, OptimiseOptions(**{**opts.__dict__, "style_guard": False}), style=score)
    assert off.style_guard is None and score(prob.centres(off.X)) > 1.5
    # a lower limit holds the leaf closer still
    low = optimise(prob, OptimiseOptions(**{**opts.__dict__, "style_guard_limit": 0.5}), style=score)
    assert low.style_guard["limit"] == 0.5 and score(prob.centres(low.X)) <= 0.5


def test_the_style_guard_holds_the_window_steps_too(tmp_path):
    """Window steps alone (no object stage): every accepted step keeps the guard's score within its
    limit, which binds (the unguarded steps go beyond it)."""
    prob = _glide_problem(tmp_path, velocity=(1.0, 1.0, 0.0))
    planned = prob.centres(prob.X0)
    opts = OptimiseOptions(outer=1, object_rounds=0, iterations=6, window=12, wind=False, path_radius=1.0,
                           style_guard_limit=1.0)
    free = optimise(prob, opts)
    reach = float(np.linalg.norm(prob.centres(free.X) - planned, axis=2).max())
    assert reach > 0

    def score(c):
        return float(np.linalg.norm(c - planned, axis=2).max()) / (0.5 * reach)

    seen = []
    res = optimise(prob, opts, style=score, on_iterate=lambda X, V, k: seen.append(score(prob.centres(X))))
    assert seen and max(seen) <= 1.0
    assert res.style_guard["refused_window_steps"] >= 1
    assert np.all(np.diff(res.cost) <= 0)


SMALL = feather_scene("small", 24, {"a": (1.5, 3.0, 1.5), "b": (2.5, 3.0, 2.5)},
                      constraint("a", 23, position=(1.6, 2.5, 1.7)) + constraint("b", 23, position=(2.4, 2.4, 2.6)),
                      seed=4)


def test_the_optimisation_stops_once_converged_and_not_before_the_balls_are_dropped(tmp_path):
    scene = parse_scene(SMALL)
    npz, _ = write_plan(plan_scene(scene), tmp_path)
    prob = OptimisationProblem.from_plan(scene, npz, gas_spacing=1.0, particles_per_object=3)
    # balls of 5 and 20 cm in passes 1 and 2, dropped from pass 3: the earliest pass that can converge
    loose = optimise(prob, OptimiseOptions(outer=6, tol=0.99))
    assert loose.converged and len(loose.pass_starts) == 3
    never = optimise(prob, OptimiseOptions(outer=4, tol=0.0))
    assert not never.converged and len(never.pass_starts) == 4
    for res in (loose, never):
        for v in prob.constraints.violations(res.X, res.V):
            assert v["excess"] <= 4e-6, v


def test_the_commands_show_the_solver_defaults():
    from featherfall.cli import _OPT_DEFAULTS
    from featherfall.pipeline import RunOptions

    o = OptimiseOptions()
    for name in ("outer", "tol", "object_rounds", "iterations"):
        if hasattr(_OPT_DEFAULTS, name):
            assert getattr(_OPT_DEFAULTS, name) == getattr(o, name), name
        assert getattr(RunOptions(), name) == getattr(o, name), name
    with pytest.raises(ValueError, match="tol"):
        OptimiseOptions(tol=1.5)

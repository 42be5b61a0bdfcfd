"""The measures of what bounds the SPH residual (spacetime.bounds) and of how alike nearby objects
move (motion.coherence.pair_velocity_differences), against the SPH predictor, closed forms and a
direct search over fields."""

from types import SimpleNamespace

import numpy as np
import pytest
from scipy.optimize import minimize

from featherfall.motion.coherence import database_pair_differences, pair_velocity_differences
from featherfall.spacetime.bounds import drag_particle_step, residual_floor, still_air_residual
from featherfall.sph.model import SPHParams

FPS, SUB = 30.0, 5
VT = 1.2
K = SPHParams.drag_coefficient(VT)


def test_drag_particle_step_is_the_object_stage_model_in_still_air(tmp_path):
    """The object stage's model of a cluster (objectstep: gravity, the field, quadratic drag
    against the Shepard air, the predictor's substeps) with the air at rest and every particle in
    its reach is the drag particle's step."""
    from featherfall.spacetime.objectstep import object_chains
    from featherfall.spacetime.solver import OptimiseOptions

    from test_objectstep import _predicted, _small

    prob = _small(tmp_path)
    X, V = prob.constraints.project(prob.X0, prob.V0)
    opts = OptimiseOptions()
    obj, keep, _ = _predicted(prob, X, V, opts)
    rng = np.random.default_rng(3)
    for _, _, ch in object_chains(prob, X, V, keep, None, obj.w, opts.c32, opts.w, prob.constraints):
        ch.W, ch.ok, ch.lo, ch.hi = np.zeros_like(ch.W), np.ones_like(ch.ok), None, None
        n = len(ch.c) - 1
        c0, u0 = ch.c[:-1], ch.u[:-1] + rng.normal(0, 0.5, (n, 3))
        ext = rng.normal(0, 1.0, (n, 3))
        cm, um, _ = ch.model(c0, u0, ext)
        c1, u1 = drag_particle_step(c0, u0, np.full(n, ch.k), prob.params.dt_frame, prob.params.substeps,
                                    external=ext)
        assert ch.k > 0
        np.testing.assert_allclose(c1, cm, atol=1e-13)
        np.testing.assert_allclose(u1, um, atol=1e-13)


def _exact_speed(s0, t):
    """The speed after t of a straight fall from s0 with ds/dt = g (1 − s²/V_t²): tanh below V_t,
    coth above."""
    a = 9.81 / VT
    if s0 < VT:
        return VT * np.tanh(a * t + np.arctanh(s0 / VT))
    return VT / np.tanh(a * t + np.arctanh(VT / s0))


def _straight_fall(speed, frames=12):
    t = np.arange(frames) / FPS
    P = np.zeros((frames, 1, 3))
    P[:, 0, 1] = 3.0 - speed * t
    V = np.zeros_like(P)
    V[:, 0, 1] = -speed
    return P, V


def test_a_fall_at_the_terminal_speed_leaves_no_residual():
    P, V = _straight_fall(VT)
    r = still_air_residual(P, V, FPS, K, substeps=SUB)
    assert np.max(r) < 1e-28


@pytest.mark.parametrize("speed", [0.6, 0.9, 1.6])
def test_a_steady_fall_away_from_the_terminal_speed_needs_the_gravity_drag_difference(speed):
    """A leaf held at speed s needs what the free fall would change its speed by in a frame (the
    closed form of ds/dt = g (1 − s²/V_t²), which the model's substeps converge to: within 6 % with
    the optimisation's five, 0.1 % with 400); the best field of size B removes B Δt of it."""
    P, V = _straight_fall(speed)
    need = abs(_exact_speed(speed, 1 / FPS) - speed)
    np.testing.assert_allclose(np.sqrt(still_air_residual(P, V, FPS, K, substeps=400)), need, rtol=1e-3)
    r = np.sqrt(still_air_residual(P, V, FPS, K, substeps=SUB))
    np.testing.assert_allclose(r, need, rtol=0.06)
    for B in (1.0, 2.5):
        rb = np.sqrt(still_air_residual(P, V, FPS, K, substeps=SUB, bound=B))
        np.testing.assert_allclose(rb, np.maximum(0.0, r - B / FPS), atol=1e-15)


def test_no_field_of_the_bound_does_better_than_the_floor():
    """A direct search over a constant field per frame, |f| ≤ B, never leaves less than the floor
    (the drag damps the field's effect, so the floor is a lower bound), and comes within 20 % of
    it (the bound is tight: the damping takes ~10 % of the field's effect over a frame)."""
    rng = np.random.default_rng(7)
    B = 2.5
    for _ in range(6):
        c0 = rng.normal(0, 1, (1, 3))
        u0 = rng.normal(0, 1.0, (1, 3)) + np.array([0, -1.0, 0])
        u1 = u0 + rng.normal(0, 0.25, (1, 3))
        P = np.stack([c0, c0 + u0 / FPS])
        V = np.stack([u0, u1])
        floor = float(still_air_residual(P, V, FPS, K, substeps=SUB, bound=B)[0, 0])

        def left(z):
            f = B * np.tanh(np.linalg.norm(z)) * z / max(np.linalg.norm(z), 1e-12)
            _, u = drag_particle_step(c0, u0, np.array([K]), 1 / FPS, SUB, external=f[None])
            return float(np.sum((u1 - u) ** 2))

        best = min(minimize(left, rng.normal(0, 1, 3), method="Nelder-Mead",
                            options={"xatol": 1e-10, "fatol": 1e-16, "maxiter": 4000}).fun for _ in range(3))
        assert floor - 1e-12 <= best <= 1.2 * floor


def test_residual_floor_counts_only_the_active_transitions():
    P, V = _straight_fall(0.6, frames=5)
    P = np.repeat(P, 2, axis=1)
    V = np.repeat(V, 2, axis=1)
    act = np.ones((4, 2), bool)
    act[:, 1] = False
    f = residual_floor(P, V, FPS, [K, K], substeps=SUB, active=act)
    single = residual_floor(P[:, :1], V[:, :1], FPS, K, substeps=SUB)
    assert f["transitions"] == 4
    np.testing.assert_allclose(f["residual"], single["residual"])
    assert f["drop"][0] == 1.0 and f["drop"][1] < f["drop"][2] < f["drop"][3]
    np.testing.assert_allclose(f["rms_m_s2"], np.sqrt(f["residual"][0] / 4) * FPS)


def test_pair_differences_of_a_translating_group_are_zero_and_of_a_shear_its_rate():
    rng = np.random.default_rng(1)
    x = rng.uniform(0, 1, (6, 3))
    X = np.repeat(x[None], 3, axis=0)
    V = np.broadcast_to(np.array([0.3, -1.0, 0.2]), X.shape).copy()
    same = pair_velocity_differences(X, V)
    assert all(r in (None, 0.0) for r in same["rms_m_s"]) and sum(same["pairs"]) > 0
    # two objects 0.4 m apart across a shear of 2 /s: |Δv| = 0.8 m/s; a third 3 m away pairs with none
    X = np.array([[[0, 0, 0], [0, 0.4, 0], [5, 5, 5]]], float)
    V = np.zeros_like(X)
    V[0, :2, 0] = 2.0 * X[0, :2, 1]
    out = pair_velocity_differences(X, V)
    b = out["edges_m"].index(0.3)
    assert out["pairs"][b] == 1 and sum(out["pairs"]) == 1
    np.testing.assert_allclose(out["rms_m_s"][b], 0.8)
    # an object not live is left out
    assert sum(pair_velocity_differences(X, V, live=np.array([[True, False, True]]))["pairs"]) == 0


def test_database_pairs_are_taken_within_one_simulation_and_frame():
    """Tracers of the same simulation at the same frame pair; another simulation's never does."""
    L, dt = 10, 1 / FPS
    t = np.arange(L) * dt

    def seg(x0, v):
        return x0 + np.outer(t, v)

    world = np.stack([seg(np.zeros(3), [0, -1, 0]), seg(np.array([0.15, 0, 0]), [0.5, -1, 0]),
                      seg(np.array([0.05, 0, 0]), [3, -1, 0])])
    group = SimpleNamespace(n=3, source=np.array([[0, 0, 0], [0, 1, 0], [1, 0, 0]]), world=lambda idx=None: world)
    out = database_pair_differences(SimpleNamespace(fps=FPS, groups=[group]))
    # the first two (0.15 m apart at first, drifting apart by 0.5 m/s) differ by 0.5 m/s at every frame
    got = [(r, n) for r, n in zip(out["rms_m_s"], out["pairs"]) if n]
    assert sum(n for _, n in got) == L - 4
    for r, _ in got:
        np.testing.assert_allclose(r, 0.5)


def test_the_shipped_leaf_database_moves_alike_near_and_apart_far():
    from featherfall.database.store import MotionDatabase, shipped_database

    out = database_pair_differences(MotionDatabase.load(shipped_database("leaf")))
    r = dict(zip(out["edges_m"], out["rms_m_s"]))
    assert r[0.1] < r[0.5] < r[1.0]


def test_the_script_measures_a_plan_and_the_database(tmp_path, capsys):
    """scripts/residual_bounds.py on a planned scene: both measures for the plan and the database,
    the drops growing with the field's bound, the pairs counted."""
    import importlib.util
    import json
    from pathlib import Path

    from featherfall.planning import plan_scene, write_plan
    from featherfall.scene import parse_scene

    from conftest import feather_scene

    text = feather_scene("four", 40, {"a": (1.5, 3.0, 1.5), "b": (1.8, 3.0, 1.6), "c": (2.2, 3.1, 2.0),
                                      "d": (2.5, 3.0, 2.4)})
    (tmp_path / "four.toml").write_text(text)
    write_plan(plan_scene(parse_scene(text)), tmp_path)
    script = Path(__file__).resolve().parents[1] / "scripts" / "residual_bounds.py"
    spec = importlib.util.spec_from_file_location("residual_bounds", script)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.main([str(tmp_path / "four.toml"), str(tmp_path), "--segments", "200",
                     "--json", str(tmp_path / "b.json")]) == 0
    out = json.loads((tmp_path / "b.json").read_text())
    assert "optimized.npz" not in out
    for name in ("plan.npz", "database"):
        drop = out[name]["floor"]["drop"]
        assert drop[0] == 1.0 and all(a <= b for a, b in zip(drop, drop[1:]))
        assert out[name]["floor"]["transitions"] > 0
        assert len(out[name]["pairs"]["rms_m_s"]) == len(out[name]["pairs"]["edges_m"]) - 1
    assert sum(out["plan.npz"]["pairs"]["pairs"]) > 0
    assert "still-air floor" in capsys.readouterr().out

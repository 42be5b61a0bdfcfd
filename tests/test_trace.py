"""Tracers against analytic flows; annotation rule; seeding and stopping."""

import math

import numpy as np
import pytest

from featherfall.database.trace import (TracerModel, TrajectoryRecorder, annotate, inside, seed_points)
from featherfall.fields import ForceField, SpacetimeVortex, Wind
from featherfall.gas import GasSimulator, GridSpec

OMEGA = 1.0  # rad/s about the vertical axis through (2, *, 2)
CENTRE = np.array([2.0, 0.0, 2.0])


def rotation(points):
    r = points - CENTRE
    return np.stack([-OMEGA * r[:, 2], np.zeros(len(r)), OMEGA * r[:, 0]], axis=1)


def exact_rotation(x0, t):
    r = x0 - CENTRE
    c, s = math.cos(OMEGA * t), math.sin(OMEGA * t)
    return CENTRE + np.stack([c * r[:, 0] - s * r[:, 2], r[:, 1], s * r[:, 0] + c * r[:, 2]], axis=1)


def trace(model, x0, air, frames, dt=1 / 30, substeps=2):
    x, v = x0.copy(), model.initial_velocity(air(x0, 0.0))
    for _ in range(frames):
        x, v = model.advance(x, v, air, dt, substeps=substeps)
    return x, v


def test_streamline_follows_solid_rotation():
    """Stated error: after one revolution (188 frames at 30 fps, 2 RK2 sub-steps per frame) the
    tracer is within 4e-4 m of the exact position on a circle of radius 1 m (Heun's phase error,
    (omega h)^3 / 6 per step, predicts 2.9e-4), and the error falls as h^2."""
    x0 = np.array([[3.0, 1.0, 2.0], [2.0, 2.0, 2.5], [2.5, 3.0, 1.2]])
    frames = round(2 * math.pi / OMEGA * 30)
    exact = exact_rotation(x0, frames / 30)
    model = TracerModel.for_style("streamline")
    err2 = np.linalg.norm(trace(model, x0, lambda p, s: rotation(p), frames)[0] - exact, axis=1).max()
    err4 = np.linalg.norm(trace(model, x0, lambda p, s: rotation(p), frames, substeps=4)[0] - exact, axis=1).max()
    assert err2 < 4e-4
    assert 3.5 < err2 / err4 < 4.5


def test_streamline_through_gas_grid_sampling():
    """The same flow stored on a 32^3 MAC grid: trilinear sampling of a linear field is exact, so
    the traced circle matches the analytic one as closely as with the analytic velocity (the
    integration error alone, stated above)."""
    grid = GridSpec(res=(32, 32, 32), lower=(0, 0, 0), upper=(4, 4, 4))
    sim = GasSimulator(grid, dt=1 / 30, confinement=0.0)
    sim.set_velocity_from_function(rotation)
    x0 = np.array([[2.8, 1.0, 2.0], [2.0, 2.0, 2.6]])
    frames = 60
    model = TracerModel.for_style("streamline")
    x, _ = trace(model, x0, lambda p, s: sim.velocity_at(p), frames)
    x_ref, _ = trace(model, x0, lambda p, s: rotation(p), frames)
    np.testing.assert_allclose(x, x_ref, atol=1e-10)
    assert np.linalg.norm(x - exact_rotation(x0, frames / 30), axis=1).max() < 1e-4


@pytest.mark.parametrize("style", ["feather", "leaf"])
def test_inertial_tracer_relaxes_to_air_plus_settling(style):
    m = TracerModel.for_style(style)
    assert m.tau == pytest.approx(m.terminal_speed / (2 * 9.81))
    air_u = np.array([0.7, 0.2, -0.3])
    air = lambda p, s: np.tile(air_u, (len(p), 1))
    x0 = np.zeros((1, 3))
    v0 = np.zeros((1, 3))
    x, v = x0.copy(), v0.copy()
    t = 0.0
    dt = 1 / 30
    target = air_u + np.array([0.0, -m.terminal_speed, 0.0])
    for _ in range(5):
        x, v = m.advance(x, v, air, dt, substeps=2)
        t += dt
        # analytic solution of dv/dt = (target - v) / tau with v(0) = 0
        np.testing.assert_allclose(v[0], target * (1 - math.exp(-t / m.tau)), rtol=1e-10, atol=1e-12)
        xt = target * (t - m.tau * (1 - math.exp(-t / m.tau)))
        np.testing.assert_allclose(x[0], xt, rtol=1e-10, atol=1e-12)


def test_unknown_style():
    with pytest.raises(ValueError, match="style 'dust'"):
        TracerModel.for_style("dust")


def test_seed_points_uniform_subset_and_solids():
    res = (16, 16, 16)
    p = seed_points(res, (0, 0, 0), (4, 4, 4), 4)
    assert len(p) == 4 ** 3
    # spacing of 4 cells = 1 m, centred: offsets symmetric about the middle of the box
    xs = np.unique(np.round(p[:, 0], 9))
    np.testing.assert_allclose(np.diff(xs), 1.0)
    assert abs((xs[0] - 0) - (4 - xs[-1])) <= 0.25 + 1e-9
    solid = np.zeros(res, bool)
    solid[:8] = True
    q = seed_points(res, (0, 0, 0), (4, 4, 4), 4, solid)
    assert len(q) == len(p) // 2 and np.all(q[:, 0] > 2.0)


def test_inside_domain_and_obstacle():
    solid = np.zeros((8, 8, 8), bool)
    solid[3:5, 3:5, 3:5] = True
    pts = np.array([[0.1, 0.1, 0.1], [2.0, 2.0, 2.0], [-0.01, 1, 1], [1, 4.01, 1], [1, 1, 1]])
    ok = inside(pts, (0, 0, 0), (4, 4, 4), solid, 0.5)
    assert ok.tolist() == [True, False, False, False, True]


def test_annotation_rule():
    vort = SpacetimeVortex((1.0, 1.0, 1.0), (1.0, 3.0, 1.0), strength=2.0, core_radius=0.1)
    wind = Wind((1, 0, 0), 0.3, (3.5, 2.0, 3.5), 0.5)
    ff = ForceField([vort], [wind])
    pts = np.array([[1.2, 2.0, 1.0],   # 0.2 m from the vortex axis: strong vortex force
                    [3.5, 2.0, 3.5],   # at the gust centre, far from the vortex
                    [3.9, 0.1, 0.1]])  # far from both
    lab = annotate(pts, 1.0, ff, dx=0.05, vortex_threshold=0.05)
    assert lab.tolist() == [1, 0, 0]
    fv = np.linalg.norm(ff.vortex_part(pts, 1.0), axis=1)
    fw = np.linalg.norm(ff.wind_part(pts, 1.0), axis=1)
    assert fv[0] > fw[0] and fw[1] > fv[1]


def test_recorder_stops_dead_tracers_for_good():
    rec = TrajectoryRecorder(2, 4)
    p = np.zeros((2, 3))
    rec.record(p, np.array([True, True]), np.zeros(2, np.uint8))
    rec.record(p + 1, np.array([True, False]), np.ones(2, np.uint8))
    rec.record(p + 2, np.array([True, True]), np.zeros(2, np.uint8))  # the dead one stays dead
    trajs, labs = rec.finish(min_points=1)
    assert [len(t) for t in trajs] == [3, 1]
    assert labs[0].tolist() == [0, 1, 0]

"""Hard constraints on object centres: projection is exact, minimal, rigid and idempotent."""

import numpy as np
import pytest

from featherfall.scene import parse_scene
from featherfall.spacetime.constraints import Ball, ConstraintSet, PathInfluence

from conftest import constraint, feather_scene


def setup(rng, frames=5, clusters=((0, 1, 2), (3, 4, 5, 6))):
    n = 8  # particle 7 is gas
    X = rng.normal(size=(frames, n, 3))
    V = rng.normal(size=(frames, n, 3))
    members = [np.array(c) for c in clusters]
    masses = rng.uniform(0.5, 2.0, n)
    weights = [masses[m] / masses[m].sum() for m in members]
    return X, V, members, weights, masses


def test_projection_meets_exact_and_radius_constraints_rigidly():
    rng = np.random.default_rng(0)
    X, V, members, weights, _ = setup(rng)
    balls = [Ball(0, 2, "position", np.array([1.0, 2.0, 3.0]), 0.0),
             Ball(1, 2, "position", np.array([0.0, 0.0, 0.0]), 0.1),
             Ball(1, 4, "velocity", np.array([0.2, -0.3, 0.0]), 0.0)]
    cs = ConstraintSet(balls, members, weights)
    Xp, Vp = cs.project(X, V)
    assert all(v["excess"] <= 1e-12 for v in cs.violations(Xp, Vp))
    np.testing.assert_allclose(cs.centre(Xp, 0, 2), [1.0, 2.0, 3.0], atol=1e-12)
    # rigid: each cluster moved by one vector; the gas particle and other frames untouched
    d = Xp[2, members[1]] - X[2, members[1]]
    np.testing.assert_allclose(d, np.broadcast_to(d[0], d.shape), atol=1e-14)
    np.testing.assert_array_equal(Xp[:, 7], X[:, 7])
    np.testing.assert_array_equal(Xp[[0, 1, 3, 4]], X[[0, 1, 3, 4]])
    # idempotent, and the radius-0.1 centre lands on the sphere, on the segment towards the target
    Xq, Vq = cs.project(Xp, Vp)
    np.testing.assert_array_equal(Xq, Xp)
    c_before, c_after = cs.centre(X, 1, 2), cs.centre(Xp, 1, 2)
    if np.linalg.norm(c_before) > 0.1:
        assert np.linalg.norm(c_after) == pytest.approx(0.1, abs=1e-12)
        assert np.linalg.norm(np.cross(c_before, c_after)) < 1e-12


def test_projection_is_the_nearest_feasible_translation():
    """Among random feasible translations of the cluster, none is closer than the projection."""
    rng = np.random.default_rng(1)
    X, V, members, weights, _ = setup(rng)
    target, r = np.array([0.5, 0.5, 0.5]), 0.3
    cs = ConstraintSet([Ball(0, 1, "position", target, r)], members, weights)
    Xp, _ = cs.project(X, V)
    moved = np.linalg.norm(Xp[1, members[0]] - X[1, members[0]])
    c = cs.centre(X, 0, 1)
    for _ in range(2000):
        q = target + r * rng.uniform(-1, 1, 3)
        if np.linalg.norm(q - target) > r:
            continue
        assert np.linalg.norm(np.broadcast_to(q - c, (len(members[0]), 3))) >= moved - 1e-12


def test_intersecting_balls_on_one_frame():
    rng = np.random.default_rng(2)
    X, V, members, weights, _ = setup(rng)
    balls = [Ball(0, 3, "position", np.array([0.0, 0.0, 0.0]), 0.5),
             Ball(0, 3, "position", np.array([0.8, 0.0, 0.0]), 0.5)]
    cs = ConstraintSet(balls, members, weights, tolerance=1e-10)
    Xp, Vp = cs.project(X, V)
    assert all(v["excess"] <= 1e-9 for v in cs.violations(Xp, Vp))


def test_masked_gradient_keeps_exact_centres_fixed():
    rng = np.random.default_rng(3)
    X, V, members, weights, _ = setup(rng)
    cs = ConstraintSet([Ball(1, 2, "position", np.zeros(3), 0.0), Ball(0, 1, "velocity", np.ones(3), 0.0)],
                       members, weights)
    Xp, Vp = cs.project(X, V)
    gX, gV = rng.normal(size=X.shape), rng.normal(size=V.shape)
    cs.mask_gradient(gX, gV)
    for step in (0.1, 1.0):
        X2, V2 = Xp - step * gX, Vp - step * gV
        np.testing.assert_allclose(cs.centre(X2, 1, 2), 0.0, atol=1e-12)
        np.testing.assert_allclose(cs.centre(V2, 0, 1), 1.0, atol=1e-12)


def test_from_scene_and_path_influence():
    path = "[[path]]\nobject = 'a'\nframes = [5, 7]\npoints = [[1.2, 2.8, 1.0], [1.3, 2.7, 1.0], [1.4, 2.6, 1.0]]\n" \
           "radius = 0.05\n"
    scene = parse_scene(feather_scene("c", 20, {"a": (1.0, 3.0, 1.0)},
                                      constraint("a", 19, position=(2.0, 1.0, 2.0), radius=0.1) + path))
    cs = ConstraintSet.from_scene(scene, [np.array([0, 1, 2])], np.ones(3))
    kinds = sorted((b.frame, b.kind, b.radius) for b in cs.balls)
    assert kinds == [(0, "position", 0.0), (5, "position", 0.05), (6, "position", 0.05), (7, "position", 0.05),
                     (19, "position", 0.1)]
    planned = np.zeros((20, 1, 3))
    pi = PathInfluence(planned, r0=0.02, growth=2.0, r_max=0.1)
    assert [pi.radius(k) for k in range(4)] == [0.02, 0.04, 0.08, None]
    assert len(pi.balls(0, skip={(0, 0)})) == 19 and pi.balls(3) == []

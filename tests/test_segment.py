"""Tests for featherfall.database.segment (§3.2 segmentation and grouping)."""

import itertools

import numpy as np
import pytest

from featherfall.database.segment import (
    Segment,
    curvature,
    cut_candidates,
    cut_points,
    default_group_lengths,
    feature_mask,
    group_segments,
    segment_trajectories,
)


def _random_rotation(rng):
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    return q


@pytest.mark.parametrize("radius", [0.05, 0.7, 3.0])
@pytest.mark.parametrize("n_per_turn", [12, 200])
def test_circle_curvature_is_inverse_radius(radius, n_per_turn):
    rng = np.random.default_rng(1)
    t = np.arange(2 * n_per_turn) * 2 * np.pi / n_per_turn
    pts = radius * np.stack([np.cos(t), np.sin(t), np.zeros_like(t)], axis=1)
    pts = pts @ _random_rotation(rng).T + rng.normal(size=3)
    k = curvature(pts)
    assert k.shape == (len(t),)
    np.testing.assert_allclose(k, 1.0 / radius, rtol=0.01)


def test_circle_uneven_sampling_within_one_percent():
    r = 0.4
    rng = np.random.default_rng(2)
    t = np.cumsum(rng.uniform(0.02, 0.03, size=400))
    pts = r * np.stack([np.cos(t), np.zeros_like(t), np.sin(t)], axis=1)
    np.testing.assert_allclose(curvature(pts), 1.0 / r, rtol=0.01)


def test_straight_line_curvature_zero_and_rest_frames():
    rng = np.random.default_rng(3)
    d = rng.normal(size=3)
    s = np.cumsum(rng.uniform(0.001, 0.05, size=100))
    pts = s[:, None] * d + rng.normal(size=3)
    assert np.all(np.abs(curvature(pts)) < 1e-6)
    # frames at rest (repeated positions) give finite zero curvature there
    rest = np.concatenate([pts[:10], np.repeat(pts[10:11], 5, axis=0), pts[11:]])
    k = curvature(rest)
    assert np.all(np.isfinite(k))
    assert np.all(k[10:15] == 0.0)
    assert curvature(pts[:2]).tolist() == [0.0, 0.0]


def _runs_and_turns(rng, n_runs=8, step=0.01, turn_radius=0.02):
    """Straight runs joined by tight turns in the XZ plane; returns points and a
    boolean mask of the frames at the turns (the known features)."""
    pts = [np.zeros(3)]
    turn = [False]
    heading = 0.0
    for i in range(n_runs):
        for _ in range(int(rng.integers(30, 60))):
            pts.append(pts[-1] + step * np.array([np.cos(heading), 0.0, np.sin(heading)]))
            turn.append(False)
        if i == n_runs - 1:
            break
        angle = rng.uniform(0.5, 1.0) * np.pi * rng.choice([-1, 1])
        n_arc = max(3, int(np.ceil(abs(angle) * turn_radius / step)))
        dphi = angle / n_arc
        for _ in range(n_arc):
            heading += dphi
            pts.append(pts[-1] + 2 * turn_radius * np.sin(abs(dphi) / 2)
                       * np.array([np.cos(heading - dphi / 2), 0.0, np.sin(heading - dphi / 2)]))
            turn.append(True)
    pts = np.asarray(pts)
    turn = np.asarray(turn)
    # the frame where a turn starts also bends: it is part of the feature
    turn[:-1] |= turn[1:]
    pts += rng.normal(scale=2e-5, size=pts.shape)  # measurement-like jitter on the straights
    return pts, turn


@pytest.mark.parametrize("seed", range(5))
def test_cuts_avoid_features_and_are_local_minima(seed):
    rng = np.random.default_rng(seed)
    pts, turn = _runs_and_turns(rng)
    k = curvature(pts)
    feats = feature_mask(k, feature_quantile=0.75)
    assert feats[turn].all(), "every known turn frame must be classified as a feature"
    lo, hi = 20, 60
    b = cut_points(k, min_length=lo, max_length=hi)
    n = len(k)
    assert b[0] == 0 and b[-1] == n - 1 and b == sorted(set(b))
    cuts = np.asarray(b[1:-1])
    assert not turn[cuts].any(), "a cut fell inside a known turn"
    assert not feats[cuts].any(), "a cut fell inside a feature run"
    assert np.all(k[cuts] <= k[cuts - 1]) and np.all(k[cuts] <= k[cuts + 1])
    lengths = np.diff(b) + 1
    assert np.all((lengths >= lo) & (lengths <= hi)), lengths


def _objective(k, b, lo, hi):
    """(lost frames, summed normalised curvature at cuts) of boundaries b."""
    L = np.diff(b) + 1
    lost = int(np.sum(np.where(L < lo, L, np.maximum(L - hi, 0))))
    return lost, float(np.sum(k[list(b[1:-1])]) / k.max())


def _brute_force(k, lo, hi):
    """Best objective over every subset of candidate cuts."""
    cand = cut_candidates(k, feature_mask(k)).tolist()
    n = len(k)
    return min(
        _objective(k, [0, *sub, n - 1], lo, hi)
        for r in range(len(cand) + 1)
        for sub in itertools.combinations(cand, r)
    )


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("lo,hi", [(4, 9), (7, 8), (11, 12)])
def test_dp_matches_brute_force_on_small_trajectories(seed, lo, hi):
    rng = np.random.default_rng(100 + seed)
    k = np.abs(rng.normal(size=28)) * rng.uniform(0.2, 5)
    cand = cut_candidates(k, feature_mask(k))
    assert len(cand) <= 14
    b = cut_points(k, min_length=lo, max_length=hi)
    assert set(b[1:-1]) <= set(cand.tolist())
    got, best = _objective(k, b, lo, hi), _brute_force(k, lo, hi)
    assert got[0] == best[0]
    assert got[1] == pytest.approx(best[1], abs=1e-9)


def test_no_candidates_gives_single_segment():
    k = np.linspace(0.0, 1.0, 50)  # monotone: no interior local minimum
    assert cut_points(k, min_length=5, max_length=10) == [0, 49]
    assert cut_points(np.zeros(1), min_length=5, max_length=10) == [0]
    assert cut_points(np.zeros(0), min_length=5, max_length=10) == []


def test_segment_trajectories_cover_frames_with_shared_boundaries():
    rng = np.random.default_rng(7)
    trajs = [_runs_and_turns(rng, n_runs=4)[0] for _ in range(3)] + [np.zeros((1, 3))]
    segs = segment_trajectories(trajs, min_length=20, max_length=60)
    for t, traj in enumerate(trajs[:3]):
        mine = [s for s in segs if s.trajectory == t]
        assert mine[0].start == 0
        assert mine[-1].stop == len(traj)
        for a, c in zip(mine[:-1], mine[1:]):
            assert c.start == a.stop - 1  # one shared frame
        assert mine[0].take(trajs).shape == (mine[0].length, 3)
    assert not [s for s in segs if s.trajectory == 3]


def test_group_truncates_to_prefix_of_exact_length():
    rng = np.random.default_rng(8)
    trajs = [rng.normal(size=(200, 3)) for _ in range(3)]
    segs = [Segment(int(rng.integers(3)), int(rng.integers(0, 50)), int(rng.integers(3, 120)))
            for _ in range(200)]
    glens = [10, 17, 30, 60]
    groups = group_segments(segs, group_lengths=glens)
    assert list(groups) == sorted(groups) and set(groups) <= set(glens)
    kept = 0
    for g, members in groups.items():
        for s in members:
            assert s.length == g
            assert s.take(trajs).shape == (g, 3)
        kept += len(members)
    # independent recount: each original goes to max{g <= length}, short ones dropped
    expect: dict[int, list] = {}
    for s in segs:
        fits = [g for g in glens if g <= s.length]
        if fits:
            expect.setdefault(max(fits), []).append(s)
    assert kept == sum(len(v) for v in expect.values()) == sum(s.length >= 10 for s in segs)
    for g, originals in expect.items():
        for orig, trunc in zip(originals, groups[g]):
            assert (orig.trajectory, orig.start) == (trunc.trajectory, trunc.start)
            np.testing.assert_array_equal(trunc.take(trajs), orig.take(trajs)[:g])


def test_default_group_lengths():
    g = default_group_lengths(20, 80, 5)
    assert g[0] == 20 and g[-1] == 80 and g == sorted(set(g)) and len(g) == 5
    ratios = np.diff(np.log(g))
    assert np.ptp(ratios) < 0.1
    assert default_group_lengths(20, 80, 1) == [20]
    assert default_group_lengths(10, 11, 6) == [10, 11]

"""The planner's validity checker: the fast kernel agrees with the exact signed distances."""

import numpy as np

from featherfall.geometry import Box, Cylinder
from featherfall.geometry import Workspace, _min_margin


def test_kernel_matches_numpy_clearance():
    rng = np.random.default_rng(0)
    obs = [Box((1.0, 0.0, 1.0), (1.5, 2.0, 3.0)), Cylinder((3.0, 0.0, 2.0), (0.3, 1.0, 0.1), 0.3, 2.5)]
    ws = Workspace(np.zeros(3), np.full(3, 4.0), obs, 0.1, 0.05)
    for _ in range(200):
        p = rng.uniform(-0.2, 4.2, (rng.integers(1, 6), 3))
        ref = ws.clearance_of(p).min()
        got = _min_margin(p, ws.lower, ws.upper, 0.1, 0.05, ws._boxes, ws._cyls)
        if ref >= 0:
            assert abs(got - ref) < 1e-12
        else:
            assert got < 0  # the kernel stops at the first violation


def test_dense_polyline_check_catches_a_thin_wall_between_frames():
    wall = Box((1.95, 0.0, 0.0), (2.05, 4.0, 4.0))
    ws = Workspace(np.zeros(3), np.full(3, 4.0), [wall], 0.01, 0.0)
    # two samples on either side of the wall: both valid, the piece between crosses it
    pts = np.array([[1.8, 2.0, 2.0], [2.2, 2.0, 2.0]])
    assert np.all(ws.clearance_of(pts) >= 0)
    assert not ws.valid_polyline(pts)
    assert ws.valid_polyline(np.array([[1.8, 2.0, 2.0], [1.8, 3.0, 2.0]]))


def _numpy_valid_polyline(ws, p, step):
    """The dense check written with NumPy: every piece cut into the same number of equal parts
    (the most any piece needs), every sample's clearance non-negative."""
    p = np.asarray(p, float)
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1) if len(p) > 1 else np.zeros(0)
    n = int(np.max(np.ceil(seg / step))) if len(seg) else 1
    if n > 1:
        s = (np.arange(n) / n)[None, :, None]
        p = np.concatenate([(p[:-1, None] + s * (p[1:] - p[:-1])[:, None]).reshape(-1, 3), p[-1:]])
    return bool(ws.clearance_of(p).min() >= 0)


def test_dense_polyline_check_matches_a_numpy_subdivision():
    rng = np.random.default_rng(4)
    obs = [Box((1.0, 0.0, 1.0), (1.5, 2.0, 3.0)), Cylinder((3.0, 0.0, 2.0), (0.0, 1.0, 0.0), 0.3, 2.5)]
    ws = Workspace(np.zeros(3), np.full(3, 4.0), obs, 0.06, 0.05)
    verdicts = []
    for _ in range(400):
        start = rng.uniform(0.1, 3.9, 3)
        p = start + np.cumsum(rng.normal(0, 0.12, (rng.integers(1, 30), 3)), axis=0)
        want = _numpy_valid_polyline(ws, p, 0.03)
        assert ws.valid_polyline(p) == want
        verdicts.append(want)
    assert 0.1 < np.mean(verdicts) < 0.9  # both outcomes exercised
    assert ws.valid_polyline(np.array([[0.5, 2.0, 0.5]]))
    assert ws.valid_polyline(np.zeros((0, 3)))

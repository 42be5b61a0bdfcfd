"""Tests for featherfall.database.tsvq (§3.2 tree-structured vector quantisation)."""

import io
import time

import numpy as np
import pytest

from featherfall.database.tsvq import SegmentTree


def _clustered(rng, n=600, d=12, k=25):
    """Clustered points with a decaying per-dimension spread, like SVD coefficients."""
    centres = rng.normal(size=(k, d)) * 3.0 * np.geomspace(1, 0.1, d)
    return centres[rng.integers(0, k, n)] + rng.normal(size=(n, d)) * np.geomspace(1, 0.05, d)


@pytest.fixture(scope="module")
def data():
    return _clustered(np.random.default_rng(0))


@pytest.fixture(scope="module")
def tree(data):
    return SegmentTree(n_initial=8, branching=2, seed=0).fit(data)


def test_every_segment_in_exactly_one_leaf(tree, data):
    leaves = np.flatnonzero(tree.node_n_children_ == 0)
    assert np.all(tree.node_segment_[leaves] >= 0)
    assert np.all(tree.node_segment_[tree.node_n_children_ > 0] == -1)
    np.testing.assert_array_equal(np.sort(tree.node_segment_[leaves]), np.arange(len(data)))
    assert np.all(tree.node_count_[leaves] == 1)
    assert tree.node_parent_[0] == -1 and len(tree.top_level_) == 8
    np.testing.assert_array_equal(tree.node_parent_[tree.top_level_], 0)
    np.testing.assert_array_equal(tree.subtree_segments(0).size, len(data))


def test_structure_and_representatives(tree, data):
    for node in range(tree.n_nodes):
        members = tree.subtree_segments(node)
        np.testing.assert_allclose(tree.node_centroid_[node], data[members].mean(axis=0), atol=1e-12)
        rep = tree.node_representative_[node]
        assert rep in members
        # representative: the member nearest to the centroid
        dist = np.linalg.norm(data[members] - tree.node_centroid_[node], axis=1)
        assert np.linalg.norm(data[rep] - tree.node_centroid_[node]) == pytest.approx(dist.min())
        kids = tree.children(node)
        if kids.size:
            np.testing.assert_array_equal(tree.node_parent_[kids], node)
            np.testing.assert_array_equal(tree.node_depth_[kids], tree.node_depth_[node] + 1)
            kid_members = np.concatenate([tree.subtree_segments(c) for c in kids])
            np.testing.assert_array_equal(np.sort(kid_members), np.sort(members))
            assert node == 0 or kids.size == 2
    assert tree.depth_ == tree.node_depth_.max()


def _recall(tree, queries, beam):
    return float(np.mean([tree.query(q, beam=beam) == tree.query_brute(q) for q in queries]))


def test_descent_recall_against_brute_force(tree, data):
    rng = np.random.default_rng(1)
    idx = rng.integers(0, len(data), 300)
    queries = data[idx] + rng.normal(scale=0.05, size=(300, data.shape[1]))
    r1, r4 = _recall(tree, queries, 1), _recall(tree, queries, 4)
    # measured on this data: beam 1 -> 0.967, beam 4 -> 1.0
    assert r1 >= 0.93
    assert r4 >= 0.98
    assert r4 >= r1
    # a beam never returns a farther segment than the greedy descent
    for q in queries[:50]:
        d1 = np.linalg.norm(data[tree.query(q, beam=1)] - q)
        d4 = np.linalg.norm(data[tree.query(q, beam=4)] - q)
        assert d4 <= d1 + 1e-12


def test_query_of_data_point_is_exact(tree, data):
    exact4 = [np.linalg.norm(data[tree.query(x, beam=4)] - x) == 0.0 for x in data]
    exact1 = [np.linalg.norm(data[tree.query(x, beam=1)] - x) == 0.0 for x in data]
    assert all(exact4)  # measured 1.0 on this data
    assert np.mean(exact1) >= 0.98  # measured 0.997; greedy descent does not guarantee it
    assert all(tree.query_brute(x) == i for i, x in enumerate(data))


def test_round_trip_through_npz(tree, data):
    buf = io.BytesIO()
    np.savez(buf, **tree.to_arrays())
    buf.seek(0)
    with np.load(buf, allow_pickle=False) as z:
        back = SegmentTree.from_arrays(dict(z))
    rng = np.random.default_rng(2)
    queries = data[rng.integers(0, len(data), 100)] + rng.normal(scale=0.1, size=(100, data.shape[1]))
    for q in queries:
        for beam in (1, 4):
            assert back.query(q, beam=beam) == tree.query(q, beam=beam)
    for node in (0, *tree.top_level_):
        np.testing.assert_array_equal(back.subtree_segments(node), tree.subtree_segments(node))
    assert back.depth_ == tree.depth_


def test_deterministic_for_fixed_seed(tree, data):
    again = SegmentTree(n_initial=8, branching=2, seed=0).fit(data)
    a, b = tree.to_arrays(), again.to_arrays()
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])


@pytest.mark.parametrize("n", [1, 2, 5])
def test_tiny_groups(n):
    X = np.random.default_rng(3).normal(size=(n, 4))
    t = SegmentTree().fit(X)
    leaves = t.node_segment_[t.node_n_children_ == 0]
    np.testing.assert_array_equal(np.sort(leaves), np.arange(n))
    assert all(t.query(x) == i for i, x in enumerate(X))


def test_identical_points_terminate():
    X = np.ones((40, 5))
    X[30:] = 2.0  # two distinct values, many duplicates
    t = SegmentTree(n_initial=8, branching=3).fit(X)
    leaves = t.node_segment_[t.node_n_children_ == 0]
    np.testing.assert_array_equal(np.sort(leaves), np.arange(40))
    assert np.all(t.node_n_children_[t.node_n_children_ > 0] >= 1)
    assert np.all(X[t.query(X[0])] == 1.0) and np.all(X[t.query(X[35])] == 2.0)


def test_zero_dimensional_coefficients():
    # a rank-0 SVD group (all segments identical) gives (n, 0) coefficients
    t = SegmentTree().fit(np.zeros((12, 0)))
    np.testing.assert_array_equal(np.sort(t.node_segment_[t.node_n_children_ == 0]), np.arange(12))
    assert 0 <= t.query(np.zeros(0), beam=4) < 12


def test_fit_time_2000_by_20():
    X = _clustered(np.random.default_rng(4), n=2000, d=20, k=40)
    t0 = time.perf_counter()
    tree = SegmentTree().fit(X)
    elapsed = time.perf_counter() - t0
    assert tree.node_n_children_.size == 2 * 2000 - 1 - (8 - 2)  # binary below 8 top clusters
    assert elapsed < 10.0  # measured ~0.6 s on 2 cores

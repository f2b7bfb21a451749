from __future__ import annotations

import numpy as np

from lt3d.metrics.matching import FP, IGNORED, TP, greedy_match, processing_order


def test_distance_bit_identical_to_numpy_norm() -> None:
    """The devkit's np.linalg.norm of a 2-vector, with this machine's BLAS rounding."""
    rng = np.random.default_rng(0)
    p = rng.normal(0, 30, (5000, 2))
    g = rng.normal(0, 30, (5000, 2))
    # One sample per pair: each prediction sees exactly its GT.
    idx = np.arange(5000)
    status, match, dist = greedy_match(idx, p, g, np.ones(5000, bool), None, idx, idx + 1, 1e9)
    ref = np.array([np.linalg.norm(p[i] - g[i]) for i in range(5000)])
    assert (status == TP).all() and (match == idx).all()
    assert np.array_equal(dist, ref)  # bit for bit


def test_processing_order_matches_python_sort() -> None:
    score = np.array([0.5, 0.9, 0.5, 0.1, 0.9, 0.5])
    expected = [i for _, i in sorted((s, i) for i, s in enumerate(score))[::-1]]
    assert processing_order(score).tolist() == expected == [4, 1, 5, 2, 0, 3]


def test_second_chance_and_ties() -> None:
    # GT at x = 0 and 1; predictions at 0.4 (first) and 0.45: the second takes the untaken GT.
    gt = np.array([[0.0, 0.0], [1.0, 0.0]])
    pred = np.array([[0.4, 0.0], [0.45, 0.0]])
    z = np.zeros(2, dtype=np.int64)
    status, match, _ = greedy_match(z, pred, gt, np.ones(2, bool), None, np.array([0]),
                                    np.array([2]), 1.0)
    assert status.tolist() == [TP, TP] and match.tolist() == [0, 1]
    # Two GT at the same distance: the first in list order wins.
    gt2 = np.array([[1.0, 0.0], [-1.0, 0.0]])
    status, match, _ = greedy_match(z[:1], np.zeros((1, 2)), gt2, np.ones(2, bool), None,
                                    np.array([0]), np.array([2]), 2.0)
    assert match.tolist() == [0]
    # Strict threshold: a distance equal to the threshold is not a match.
    status, _, _ = greedy_match(z[:1], np.array([[2.0, 0.0]]), np.zeros((1, 2)),
                                np.ones(1, bool), None, np.array([0]), np.array([1]), 2.0)
    assert status.tolist() == [FP]


def test_lca_ignore_takes_no_gt() -> None:
    # One sibling GT at x = 0; two class-C predictions near it: both ignored, none consumes it.
    gt = np.array([[0.0, 0.0]])
    pred = np.array([[0.1, 0.0], [0.2, 0.0]])
    z = np.zeros(2, dtype=np.int64)
    fine = np.array([False])
    sibling = np.array([True])
    status, match, _ = greedy_match(z, pred, gt, fine, sibling, np.array([0]), np.array([1]), 0.5)
    assert status.tolist() == [IGNORED, IGNORED] and match.tolist() == [0, 0]
    status, _, _ = greedy_match(z, pred, gt, fine, None, np.array([0]), np.array([1]), 0.5)
    assert status.tolist() == [FP, FP]
    # Beyond the threshold the sibling does not help.
    status, _, _ = greedy_match(z[:1], np.array([[0.6, 0.0]]), gt, fine, sibling, np.array([0]),
                                np.array([1]), 0.5)
    assert status.tolist() == [FP]

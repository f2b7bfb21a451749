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


def test_match_class_equals_greedy_match_per_threshold_and_level() -> None:
    """One pass over thresholds and LCA levels = one greedy_match call per (threshold, level)."""
    from lt3d.metrics.matching import DISTANT, FINE, SIBLING, match_class

    rng = np.random.default_rng(4)
    n_samples, n_gt, n_pred = 40, 600, 3000
    gt_sample = np.sort(rng.integers(0, n_samples, n_gt))
    gt_xy = np.round(rng.uniform(0, 12, (n_gt, 2)), 1)  # rounded: many equal distances
    role = rng.choice([FINE, SIBLING, DISTANT], n_gt).astype(np.int8)
    pred_sample = rng.integers(0, n_samples, n_pred)
    pred_xy = np.round(rng.uniform(0, 12, (n_pred, 2)), 1)
    start = np.searchsorted(gt_sample, np.arange(n_samples), side="left")
    end = np.searchsorted(gt_sample, np.arange(n_samples), side="right")
    ths = (0.5, 1.0, 2.0, 4.0)
    status, match, dist = match_class(pred_sample, pred_xy, gt_xy, role, start, end, ths,
                                      (0, 1, 2))
    fine = role == FINE
    masks = {0: None, 1: role == SIBLING, 2: role != FINE}
    for li, lca in enumerate((0, 1, 2)):
        for k, d in enumerate(ths):
            s, m, dd = greedy_match(pred_sample, pred_xy, gt_xy, fine, masks[lca], start, end, d)
            assert np.array_equal(status[li, k], s), (lca, d)
            assert np.array_equal(match[li, k], m), (lca, d)
            tp = s == TP
            assert np.array_equal(dist[k][tp], dd[tp])
    assert (status == IGNORED).any() and (status == TP).any() and (status == FP).any()


def test_rows_by_class_and_subset() -> None:
    from lt3d.metrics.boxes import EvalBoxes
    from lt3d.metrics.kernels import rows_by_class

    rng = np.random.default_rng(1)
    n = 1000
    cls = rng.integers(0, 7, n)
    keep = rng.random(n) < 0.6
    rows, rank, offsets = rows_by_class(cls, keep, 7)
    kept = np.flatnonzero(keep)
    for c in range(7):
        r = rows[offsets[c] : offsets[c + 1]]
        assert np.array_equal(r, kept[cls[kept] == c])
        assert np.array_equal(kept[rank[offsets[c] : offsets[c + 1]]], r)
    vals = rng.normal(size=(n, 13))
    ints = rng.integers(-5, 100, (6, n))
    b = EvalBoxes(ints[0], ints[1], ints[2], ints[3], vals[:, 12], vals[:, 0:3], vals[:, 3:6],
                  vals[:, 6:10], vals[:, 10:12], ints[4], ints[5], vals[:, 2] * 2)
    for sel in (keep, kept, kept[::-1], np.array([-1, 0, 3])):
        s = b.subset(sel)
        for f in ("sample", "order", "index_in_sample", "cls", "score", "xyz", "wlh", "quat",
                  "vel", "attr", "num_pts", "ego_dist"):
            assert np.array_equal(getattr(s, f), getattr(b, f)[sel]), f

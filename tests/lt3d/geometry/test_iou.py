from __future__ import annotations

import math

import numpy as np
import pytest

from lt3d.geometry import box_area_2d, iou_2d, iou_2d_pairs

CASES = [
    # [0,2]^2 and [1,3]^2: intersection 1 x 1 = 1, union 4 + 4 - 1 = 7.
    ("overlap", [0, 0, 2, 2], [1, 1, 3, 3], 1 / 7),
    ("identical", [0, 0, 2, 3], [0, 0, 2, 3], 1.0),
    # [0,4]x[0,2] contains [1,3]x[0,1]: 2 / 8.
    ("contained", [0, 0, 4, 2], [1, 0, 3, 1], 0.25),
    # Sharing only an edge: zero-width intersection.
    ("touching", [0, 0, 1, 1], [1, 0, 2, 1], 0.0),
    ("disjoint", [0, 0, 1, 1], [5, 5, 6, 6], 0.0),
    ("zero-area", [1, 1, 1, 3], [0, 0, 2, 4], 0.0),
    ("zero-area-self", [1, 1, 1, 3], [1, 1, 1, 3], 0.0),
    ("inverted", [2, 2, 0, 0], [0, 0, 2, 2], 0.0),
    ("nan", [math.nan] * 4, [0, 0, 2, 2], 0.0),
]


@pytest.mark.parametrize(("a", "b", "expected"), [c[1:] for c in CASES],
                         ids=[c[0] for c in CASES])
def test_iou_cases(a: list[float], b: list[float], expected: float) -> None:
    assert iou_2d([a], [b])[0, 0] == pytest.approx(expected, abs=1e-15)
    assert iou_2d([b], [a])[0, 0] == pytest.approx(expected, abs=1e-15)
    assert iou_2d_pairs([a], [b])[0] == pytest.approx(expected, abs=1e-15)


def test_matrix_shape_and_consistency() -> None:
    rng = np.random.default_rng(0)
    xy = rng.uniform(0, 100, (7, 2))
    a = np.column_stack([xy, xy + rng.uniform(1, 30, (7, 2))])
    xy = rng.uniform(0, 100, (5, 2))
    b = np.column_stack([xy, xy + rng.uniform(1, 30, (5, 2))])
    m = iou_2d(a, b)
    assert m.shape == (7, 5)
    assert ((m >= 0) & (m <= 1)).all()
    np.testing.assert_array_equal(m, iou_2d(b, a).T)
    np.testing.assert_allclose(np.diag(iou_2d(a, a)), 1.0)
    i, j = np.meshgrid(np.arange(7), np.arange(5), indexing="ij")
    np.testing.assert_array_equal(iou_2d_pairs(a[i.ravel()], b[j.ravel()]).reshape(7, 5), m)


def test_empty() -> None:
    assert iou_2d(np.zeros((0, 4)), np.zeros((3, 4))).shape == (0, 3)
    assert iou_2d(np.zeros((2, 4)), np.zeros((0, 4))).shape == (2, 0)
    assert iou_2d([], []).shape == (0, 0)
    assert iou_2d_pairs(np.zeros((0, 4)), np.zeros((0, 4))).shape == (0,)
    assert box_area_2d(np.zeros((0, 4))).shape == (0,)


def test_area_and_rejects() -> None:
    np.testing.assert_array_equal(
        box_area_2d([[0, 0, 2, 3], [2, 2, 0, 0], [math.nan, 0, 1, 1]]), [6, 0, 0])
    with pytest.raises(ValueError, match=r"expected shape \(N, 4\)"):
        iou_2d([[0, 0, 1]], [[0, 0, 1, 1]])
    with pytest.raises(ValueError, match="as boxes_a"):
        iou_2d_pairs([[0, 0, 1, 1]], [[0, 0, 1, 1], [0, 0, 1, 1]])

from __future__ import annotations

import numpy as np
import pytest

from lt3d.fusion.match import CAMERA_ORDER, assign, camera_order
from lt3d.fusion.params import load_preset
from lt3d.geometry import Boxes3D


def test_assign_is_optimal_not_greedy() -> None:
    # Greedy (best pair first) takes (0, 0) = 0.9 and leaves row 1 unmatched (total 0.9);
    # the optimum is (0, 1) + (1, 0) = 0.8 + 0.8 = 1.6.
    w = np.array([[0.9, 0.8], [0.8, 0.0]])
    rows, cols = assign(w, w > 0.5)
    assert rows.tolist() == [0, 1] and cols.tolist() == [1, 0]


def test_assign_objectives_differ() -> None:
    # Sum of IoU prefers two matches (0.55 + 0.6 = 1.15 > 0.9); sum of IoU - 0.5 prefers the
    # single good one (0.4 > 0.05 + 0.1).
    iou = np.array([[0.9, 0.55], [0.6, 0.0]])
    ok = iou > 0.5
    assert assign(iou, ok)[1].tolist() == [1, 0]
    rows, cols = assign(iou - 0.5, ok)
    assert rows.tolist() == [0] and cols.tolist() == [0]


def test_assign_ties_go_to_the_lower_row() -> None:
    w = np.full((3, 1), 0.7)
    assert assign(w, w > 0.5)[0].tolist() == [0]
    w = np.array([[0.0, 0.7], [0.7, 0.7], [0.7, 0.0]])
    rows, cols = assign(w, w > 0.5)
    assert rows.tolist() == [0, 1] and cols.tolist() == [1, 0]


def test_assign_empty_and_disallowed() -> None:
    for shape in [(0, 0), (0, 3), (2, 0)]:
        rows, cols = assign(np.zeros(shape), np.zeros(shape, bool))
        assert rows.size == 0 and cols.size == 0
    rows, _ = assign(np.ones((2, 2)), np.zeros((2, 2), bool))
    assert rows.size == 0
    with pytest.raises(ValueError, match="shape"):
        assign(np.ones((2, 2)), np.ones((2, 3), bool))


def test_camera_order() -> None:
    chans = ["CAM_BACK", "X_CAM", "CAM_FRONT_LEFT", "A_CAM", "CAM_FRONT"]
    order = camera_order(chans)
    assert [chans[i] for i in order] == ["CAM_FRONT_LEFT", "CAM_FRONT", "CAM_BACK", "A_CAM",
                                         "X_CAM"]
    assert CAMERA_ORDER[0] == "CAM_FRONT_LEFT" and len(CAMERA_ORDER) == 6


def test_match_sample_with_no_camera() -> None:
    from lt3d.fusion.match import match_sample

    boxes = Boxes3D(np.array([[10.0, 0, 0]]), np.ones((1, 3)), np.array([[1.0, 0, 0, 0]]))
    m = match_sample(boxes, ["car"], None, [], np.zeros((0, 4)), [], load_preset("mmlf"))
    assert m.projected.shape == (1, 0) and m.match.shape == (1, 0)

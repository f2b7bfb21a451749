"""AP by distance: 10 m bins over each class's whole evaluation range (issue 16 item 1)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lt3d.metrics import breakdowns as bd
from lt3d.metrics.boxes import EvalBoxes
from lt3d.metrics.evaluate import evaluate_boxes
from lt3d.metrics.inputs import SplitGT
from lt3d.metrics.presets import load_preset

PRESET = load_preset("lt3d")
NAMES = PRESET.class_names
INF = math.inf


def _boxes(rows: list[tuple[str, float]], scores: list[float] | None = None) -> EvalBoxes:
    n = len(rows)
    xyz = np.array([[x, 0.0, 0.0] for _, x in rows]).reshape(n, 3)
    gt = scores is None
    return EvalBoxes(
        sample=np.zeros(n, dtype=np.int64), order=np.arange(n, dtype=np.int64),
        index_in_sample=np.arange(n, dtype=np.int64),
        cls=np.array([NAMES.index(c) for c, _ in rows], dtype=np.int64),
        score=np.full(n, np.nan) if gt else np.array(scores), xyz=xyz, wlh=np.ones((n, 3)),
        quat=np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)), vel=np.zeros((n, 2)),
        attr=np.full(n, -1, dtype=np.int64), num_pts=np.full(n, 5 if gt else -1, dtype=np.int64),
        ego_dist=np.abs(xyz[:, 0]),
    )


def test_distance_bins() -> None:
    assert bd.distance_bins(50.0) == ((0, 10), (10, 20), (20, 30), (30, 40), (40, 50), (0, INF))
    assert bd.distance_bins(30.0) == ((0, 10), (10, 20), (20, 30), (0, INF))
    assert bd.distance_bins(35.0)[-2:] == ((30.0, 35.0), (0.0, INF))  # the last ends at range
    with pytest.raises(ValueError):
        bd.distance_bins(0.0)


def test_bins_reach_each_class_range() -> None:
    # car (50 m) GT at 45 m and 5 m; adult (40 m) at 35 m; barrier (30 m) at 25 m.
    gt = _boxes([("car", 45.0), ("car", 5.0), ("adult", 35.0), ("barrier", 25.0)])
    pred = _boxes([("car", 45.1), ("adult", 35.1), ("barrier", 25.1)], [0.9, 0.8, 0.7])
    split = SplitGT(["s0"], np.zeros((1, 3)), gt, [f"g{i}" for i in range(len(gt))],
                    [None] * len(gt), _boxes([]))
    res = evaluate_boxes(pred, split, PRESET)
    rows = bd.ap_by_distance(res, split).to_pylist()
    d = {(r["bin_lo_m"], r["bin_hi_m"], r["class_name"]): r for r in rows}
    ranges = PRESET.class_range()
    for c in NAMES:  # each class: its own bins, up to its range, and the full range
        got = [(lo, hi) for lo, hi, cls in d if cls == c]
        assert got == list(bd.distance_bins(ranges[c])), c
    assert d[(40.0, 50.0, "car")]["num_gt"] == 1 and d[(40.0, 50.0, "car")]["ap"] == 1.0
    assert d[(30.0, 40.0, "adult")]["ap"] == 1.0
    assert (40.0, 50.0, "adult") not in d and (30.0, 40.0, "barrier") not in d
    assert d[(0.0, 10.0, "car")]["ap"] == 0.0 and d[(0.0, 10.0, "car")]["num_gt"] == 1
    # every kept GT box is in one finite bin of its class: nothing beyond 30 m is left out
    for c in ("car", "adult", "barrier"):
        finite = sum(r["num_gt"] for (lo, hi, cls), r in d.items() if cls == c and hi != INF)
        assert finite == d[(0.0, INF, c)]["num_gt"] > 0
    assert d[(0.0, INF, "car")]["ap"] == res.summary["mean_dist_aps"]["car"]
    # explicit bins still give every class those bins
    fixed = bd.ap_by_distance(res, split, ((0.0, 10.0), (0.0, INF))).to_pylist()
    assert len(fixed) == 2 * len(NAMES)

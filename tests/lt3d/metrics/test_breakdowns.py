from __future__ import annotations

import math

import numpy as np
import pyarrow as pa

from lt3d.metrics import breakdowns as bd
from lt3d.metrics.boxes import EvalBoxes
from lt3d.metrics.evaluate import evaluate_boxes
from lt3d.metrics.inputs import SplitGT
from lt3d.metrics.outputs import eval_tables
from lt3d.metrics.presets import load_preset

PRESET = load_preset("lt3d")
NAMES = PRESET.class_names


def _boxes(rows: list[tuple[str, float, float]], scores: list[float] | None = None) -> EvalBoxes:
    n = len(rows)
    xyz = np.array([[x, y, 0.0] for _, x, y in rows]).reshape(n, 3)
    gt = scores is None
    return EvalBoxes(
        sample=np.zeros(n, dtype=np.int64), order=np.arange(n, dtype=np.int64),
        index_in_sample=np.arange(n, dtype=np.int64),
        cls=np.array([NAMES.index(c) for c, *_ in rows], dtype=np.int64),
        score=np.full(n, np.nan) if gt else np.array(scores), xyz=xyz, wlh=np.ones((n, 3)),
        quat=np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)), vel=np.zeros((n, 2)),
        attr=np.full(n, -1, dtype=np.int64), num_pts=np.full(n, 5 if gt else -1, dtype=np.int64),
        ego_dist=np.hypot(xyz[:, 0], xyz[:, 1]),
    )


def _split(gt: EvalBoxes, vis: list[str | None]) -> SplitGT:
    return SplitGT(["s0"], np.zeros((1, 3)), gt, [f"g{i}" for i in range(len(gt))], vis,
                   _boxes([]))


def test_confusion_within_superclass() -> None:
    gt = _boxes([("adult", 5.0, 0.0), ("child", 8.0, 0.0), ("child", 12.0, 0.0),
                 ("car", 20.0, 0.0)])
    # child GT at 8 predicted as adult, child GT at 12 as child, adult as adult; a car predicted
    # on the adult is another superclass (ignored); a far prediction matches nothing (ignored).
    pred = _boxes([("adult", 5.1, 0.0), ("adult", 8.1, 0.0), ("child", 12.1, 0.0),
                   ("car", 5.2, 0.0), ("adult", 30.0, 0.0)], [0.9, 0.8, 0.7, 0.6, 0.5])
    res = evaluate_boxes(pred, _split(gt, [None] * 4), PRESET)
    t = bd.confusion(res).to_pylist()
    cell = {(r["gt_class"], r["pred_class"]): r for r in t}
    assert cell[("child", "adult")]["count"] == 1 and cell[("child", "child")]["count"] == 1
    assert cell[("child", "adult")]["fraction"] == 0.5
    assert cell[("adult", "adult")]["fraction"] == 1.0
    assert cell[("car", "car")]["count"] == 0 and math.isnan(cell[("car", "car")]["fraction"])
    assert {r["superclass"] for r in t} == {"vehicle", "pedestrian", "movable"}


def test_distance_visibility_superclass() -> None:
    gt = _boxes([("car", 5.0, 0.0), ("car", 15.0, 0.0), ("adult", 25.0, 0.0)])
    pred = _boxes([("car", 5.1, 0.0), ("adult", 25.1, 0.0)], [0.9, 0.8])
    split = _split(gt, ["v80-100", "v0-40", "v80-100"])
    res = evaluate_boxes(pred, split, PRESET)
    d = {(r["bin_lo_m"], r["bin_hi_m"], r["class_name"]): r
         for r in bd.ap_by_distance(res, split).to_pylist()}
    assert d[(0.0, 10.0, "car")]["ap"] == 1.0 and d[(0.0, 10.0, "car")]["num_gt"] == 1
    assert d[(10.0, 20.0, "car")]["ap"] == 0.0 and d[(10.0, 20.0, "car")]["num_gt"] == 1
    assert d[(20.0, 30.0, "adult")]["ap"] == 1.0
    full = d[(0.0, float("inf"), "car")]
    assert full["num_gt"] == 2 and full["ap"] == res.summary["mean_dist_aps"]["car"]
    _, eval_gt = eval_tables(res, split)
    v = {(r["visibility_level"], r["class_name"]): r
         for r in bd.recall_by_visibility(eval_gt).to_pylist()}
    assert v[("v80-100", "(all)")]["recall"] == 1.0 and v[("v0-40", "car")]["recall"] == 0.0
    assert math.isnan(v[("v40-60", "(all)")]["recall"])
    s = {r["superclass"]: r for r in bd.recall_by_superclass(res, eval_gt).to_pylist()}
    assert s["vehicle"]["recall"] == 0.5 and s["pedestrian"]["recall"] == 1.0
    assert isinstance(eval_gt, pa.Table)

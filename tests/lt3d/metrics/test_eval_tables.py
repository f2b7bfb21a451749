"""The per-box tables (eval_detections, eval_gt), built column-wise, against a per-box reference.

:func:`lt3d.metrics.outputs.eval_tables` builds every column with Arrow ``take``s of the matching's
arrays (no Python object per box). The reference here is the earlier row-by-row construction
(object arrays, TP errors recomputed from the boxes), on random scenes with ties, siblings,
filtered boxes and both presets: the tables must be equal, value for value (NaN for NaN).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from lt3d.io.parquet import conform
from lt3d.io.schemas import EVAL_THRESHOLDS, threshold_suffix
from lt3d.metrics.arith import norm2_array
from lt3d.metrics.boxes import EvalBoxes
from lt3d.metrics.evaluate import EvalResult, evaluate_boxes, tp_errors
from lt3d.metrics.inputs import SplitGT
from lt3d.metrics.matching import TP
from lt3d.metrics.outputs import eval_tables
from lt3d.metrics.presets import load_preset

_STATUS = np.array(["FP", "TP", "ignored"], dtype=object)


def _reference(res: EvalResult, split: SplitGT) -> tuple[pa.Table, pa.Table]:
    """The tables built box by box, as lt3d did before the column-wise version."""
    preset = res.preset
    names = preset.class_names
    keep_g = np.nonzero(res.gt_keep)[0]
    pred, gt = res.pred, res.gt
    n, m = len(pred), len(gt)
    tokens = np.array(split.sample_tokens, dtype=object)
    gt_tokens = np.array(list(split.gt_tokens), dtype=object)[keep_g] if m else np.zeros(0, object)
    det: dict[str, Any] = {
        "row": np.arange(n, dtype=np.int64),
        "sample_token": tokens[pred.sample] if n else [],
        "detection_index": pred.index_in_sample.astype(np.int32),
        "class_name": np.array(names, dtype=object)[pred.cls] if n else [],
        "score": pred.score,
        "ego_dist_m": pred.ego_dist,
    }
    gtd: dict[str, Any] = {
        "annotation_token": gt_tokens,
        "sample_token": tokens[gt.sample] if m else [],
        "class_name": np.array(names, dtype=object)[gt.cls] if m else [],
        "ego_dist_m": gt.ego_dist,
        "visibility_level": np.array(split.gt_visibility, dtype=object)[keep_g] if m else [],
        "num_pts": gt.num_pts,
    }
    errors = {k: np.full(n, np.nan)
              for k in ("trans_err", "scale_err", "orient_err", "vel_err", "attr_err")}
    has_err = np.zeros(n, dtype=bool)
    for d in EVAL_THRESHOLDS:
        sfx = threshold_suffix(d)
        tp = np.zeros(n, dtype=bool)
        gt_tok = np.full(n, None, dtype=object)
        lca_status = {1: np.full(n, None, dtype=object), 2: np.full(n, None, dtype=object)}
        matched = np.zeros(m, dtype=bool)
        pred_row = np.full(m, None, dtype=object)
        if d in preset.dist_ths:
            for c in names:
                r0 = res.results[(c, d, 0)]
                is_tp = r0.status == TP
                tp[r0.pred_rows[is_tp]] = True
                gt_tok[r0.pred_rows[is_tp]] = gt_tokens[r0.match[is_tp]]
                matched[r0.match[is_tp]] = True
                pred_row[r0.match[is_tp]] = r0.pred_rows[is_tp]
                if d == preset.dist_th_tp and is_tp.any():
                    rows = r0.pred_rows[is_tp]
                    dx = pred.xyz[rows, :2] - gt.xyz[r0.match[is_tp], :2]
                    e = tp_errors(pred, gt, rows, r0.match[is_tp], norm2_array(dx[:, 0], dx[:, 1]),
                                  preset.tax.info[c].yaw_period_rad)
                    for k, v in e.items():
                        errors[k][rows] = v
                    has_err[rows] = True
                for lca in (1, 2):
                    if lca in preset.lca_levels:
                        r = res.results[(c, d, lca)]
                        lca_status[lca][r.pred_rows] = _STATUS[r.status]
        det[f"tp_{sfx}"] = tp
        det[f"gt_token_{sfx}"] = gt_tok
        det[f"lca1_{sfx}"] = lca_status[1]
        det[f"lca2_{sfx}"] = lca_status[2]
        gtd[f"matched_{sfx}"] = matched
        gtd[f"pred_row_{sfx}"] = pa.array(list(pred_row), pa.int64())
    for k, v in errors.items():
        det[k] = pa.array(v, mask=~has_err)

    def arr(v: Any) -> pa.Array:
        if isinstance(v, pa.Array | pa.ChunkedArray):
            return v
        if isinstance(v, np.ndarray) and v.dtype == object:
            return pa.array(list(v), pa.string())
        return pa.array(v)

    return (pa.table({k: arr(v) for k, v in det.items()}),
            pa.table({k: arr(v) for k, v in gtd.items()}))


def _world(seed: int, preset_name: str, n_samples: int = 30) -> tuple[EvalBoxes, SplitGT]:
    """Random GT and predictions near them (siblings, ties, far boxes, NaN velocities)."""
    preset = load_preset(preset_name)
    names = preset.class_names
    rng = np.random.default_rng(seed)

    def boxes(n: int, sample: np.ndarray, xy: np.ndarray, cls: np.ndarray, gt: bool) -> EvalBoxes:
        order = np.lexsort((np.arange(n), sample))
        sample, xy, cls = sample[order], xy[order], cls[order]
        first = np.searchsorted(sample, sample, side="left")
        yaw = rng.uniform(-np.pi, np.pi, n)
        vel = rng.normal(0, 2, (n, 2))
        vel[rng.random(n) < 0.1] = np.nan
        xyz = np.column_stack([xy, rng.uniform(0, 2, n)])
        return EvalBoxes(
            sample=sample, order=np.arange(n, dtype=np.int64),
            index_in_sample=(np.arange(n) - first).astype(np.int64), cls=cls.astype(np.int64),
            score=(np.full(n, np.nan) if gt else np.round(rng.random(n), 2)), xyz=xyz,
            wlh=rng.uniform(0.5, 4, (n, 3)),
            quat=np.column_stack([np.cos(yaw / 2), np.zeros(n), np.zeros(n), np.sin(yaw / 2)]),
            vel=vel, attr=rng.integers(-1, len(preset.attributes), n),
            num_pts=(rng.integers(0, 4, n) if gt else np.full(n, -1)).astype(np.int64),
            ego_dist=np.hypot(xy[:, 0], xy[:, 1]),
        )

    g = int(n_samples * 12)
    g_sample = rng.integers(0, n_samples, g)
    g_xy = rng.uniform(-60, 60, (g, 2))
    g_cls = rng.integers(0, len(names), g)
    gt = boxes(g, g_sample, g_xy, g_cls, True)
    k = g * 2
    src = rng.integers(0, g, k)
    p_xy = gt.xyz[src, :2] + rng.normal(0, 1.2, (k, 2))
    p_cls = np.where(rng.random(k) < 0.7, gt.cls[src], rng.integers(0, len(names), k))
    far = rng.random(k) < 0.2
    p_xy[far] = rng.uniform(-60, 60, (int(far.sum()), 2))
    pred = boxes(k, gt.sample[src], p_xy, p_cls, False)
    tokens = [f"{i:032x}" for i in range(n_samples)]
    split = SplitGT(tokens, np.zeros((n_samples, 3)), gt, [f"ann{i:06d}" for i in range(g)],
                    [[None, "v0-40", "v80-100"][i % 3] for i in range(g)],
                    boxes(0, np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros(0, np.int64),
                          True))
    return pred, split


def _equal(a: pa.Table, b: pa.Table, name: str) -> None:
    a, b = conform(a, name), conform(b, name)
    assert a.schema == b.schema and a.num_rows == b.num_rows
    for col in a.column_names:
        x, y = a.column(col).combine_chunks(), b.column(col).combine_chunks()
        assert x.is_null().equals(y.is_null()), col
        if pa.types.is_floating(x.type):
            assert np.array_equal(x.to_numpy(zero_copy_only=False),
                                  y.to_numpy(zero_copy_only=False), equal_nan=True), col
        else:
            assert x.equals(y), col


@pytest.mark.parametrize("preset_name", ["nuscenes", "lt3d"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_tables_equal_the_per_box_reference(preset_name: str, seed: int) -> None:
    pred, split = _world(seed, preset_name)
    preset = load_preset(preset_name)
    res = evaluate_boxes(pred, split, preset)
    det, gt = eval_tables(res, split)
    assert 0 < det.num_rows < len(pred) and 0 < gt.num_rows < len(split.gt)  # filters at work
    assert 0 < sum(det.column("tp_2_0m").to_pylist()) < det.num_rows
    ref_det, ref_gt = _reference(res, split)
    _equal(det, ref_det, "eval_detections")
    _equal(gt, ref_gt, "eval_gt")


def test_tables_of_an_evaluation_without_predictions() -> None:
    pred, split = _world(3, "lt3d", 5)
    preset = load_preset("lt3d")
    res = evaluate_boxes(pred.subset(np.zeros(len(pred), dtype=bool)), split, preset)
    det, gt = eval_tables(res, split)
    assert det.num_rows == 0 and gt.num_rows > 0
    ref_det, ref_gt = _reference(res, split)
    _equal(det, ref_det, "eval_detections")
    _equal(gt, ref_gt, "eval_gt")


def test_tables_of_an_evaluation_without_gt() -> None:
    pred, split = _world(4, "nuscenes", 5)
    no_gt = SplitGT(split.sample_tokens, split.ego_xyz, split.gt.subset(np.zeros(len(split.gt),
                                                                                 dtype=bool)),
                    [], [], split.racks)
    res = evaluate_boxes(pred, no_gt, load_preset("nuscenes"))
    det, gt = eval_tables(res, no_gt)
    assert det.num_rows > 0 and gt.num_rows == 0
    ref_det, ref_gt = _reference(res, no_gt)
    _equal(det, ref_det, "eval_detections")
    _equal(gt, ref_gt, "eval_gt")


def test_per_box_tables_are_written_on_request(tmp_path: Path) -> None:
    import json

    from lt3d.io.ingest.nuscenes import ingest_nuscenes
    from lt3d.metrics.run import run_evaluate

    golden = Path(__file__).parents[2] / "golden" / "nuscenes"
    index = json.loads((golden / "index.json").read_text())
    case = golden / "case_small"
    ingest_nuscenes(case / "dataroot", index["version"], tmp_path / "store", name="small")
    sub = case / "submission.json"
    for per_box in (True, False):
        out = tmp_path / f"out-{per_box}"
        run_evaluate(sub, "small", index["eval_set"], "nuscenes", out, tmp_path / "store",
                     ("visibility",), {"kind": "test"}, per_box=per_box)
        files = {p.name for p in out.iterdir() if not p.name.startswith(".")}
        per = {"eval_detections.parquet", "eval_gt.parquet"}
        assert files - per == {"metrics_summary.json", "metrics_details.parquet",
                               "breakdown_visibility.parquet", "_manifest.json"}
        assert (per <= files) == per_box
        listed = json.loads((out / "_manifest.json").read_text())["files"]
        assert set(listed) == files - {"_manifest.json"}
    same = [pq.read_table(tmp_path / f"out-{b}" / "breakdown_visibility.parquet")
            for b in (True, False)]
    assert repr(same[0].to_pylist()) == repr(same[1].to_pylist())  # NaN where no GT


@pytest.mark.parametrize("preset_name", ["nuscenes", "lt3d"])
def test_classes_matched_in_threads_give_the_same_result(preset_name: str,
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    from lt3d.metrics import evaluate

    pred, split = _world(7, preset_name, 40)
    preset = load_preset(preset_name)
    one = evaluate_boxes(pred, split, preset)
    monkeypatch.setattr(evaluate, "PARALLEL_MIN_PREDICTIONS", 0)
    monkeypatch.setattr(evaluate.os, "sched_getaffinity", lambda pid: {0, 1, 2, 3})
    many = evaluate_boxes(pred, split, preset)
    one.summary.pop("eval_time")
    many.summary.pop("eval_time")
    assert repr(one.summary) == repr(many.summary)
    assert list(one.results) == list(many.results)
    for key, r in one.results.items():
        s = many.results[key]
        for f in ("pred_rows", "status", "match"):
            assert np.array_equal(getattr(r, f), getattr(s, f)), (key, f)
        assert repr(r.md.as_dict()) == repr(s.md.as_dict()), key
    _equal(eval_tables(one, split)[0], eval_tables(many, split)[0], "eval_detections")

"""Write an evaluation: metrics_summary.json, metrics_details.parquet and the SQL tables."""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from lt3d.io.parquet import write_table
from lt3d.io.schemas import EVAL_THRESHOLDS, threshold_suffix
from lt3d.metrics import breakdowns as bd
from lt3d.metrics.arith import norm2_array
from lt3d.metrics.evaluate import EvalResult, tp_errors
from lt3d.metrics.inputs import SplitGT
from lt3d.metrics.matching import TP

_STATUS = np.array(["FP", "TP", "ignored"], dtype=object)


def details_table(res: EvalResult) -> pa.Table:
    """The 101-point curves of every (class, threshold, LCA level)."""
    rows: dict[str, list[Any]] = {k: [] for k in ("class_name", "dist_th_m", "lca")}
    curves: dict[str, list[list[float]]] = {}
    for (c, d, lca), r in res.results.items():
        rows["class_name"].append(c)
        rows["dist_th_m"].append(d)
        rows["lca"].append(lca)
        for k, v in r.md.as_dict().items():
            curves.setdefault(k, []).append(v)
    return pa.table({**rows, **curves})


def eval_tables(res: EvalResult, split: SplitGT) -> tuple[pa.Table, pa.Table]:
    """``eval_detections`` and ``eval_gt`` of an evaluation."""
    preset = res.preset
    names = preset.class_names
    keep_g = np.nonzero(res.gt_keep)[0]
    pred = res.pred
    gt = res.gt
    n, m = len(pred), len(gt)
    tokens = np.array(split.sample_tokens, dtype=object)
    gt_tokens = np.array(split.gt_tokens, dtype=object)[keep_g] if m else np.zeros(0, object)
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
    errors = {
        k: np.full(n, np.nan)
        for k in ("trans_err", "scale_err", "orient_err", "vel_err", "attr_err")
    }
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
                    dist = norm2_array(dx[:, 0], dx[:, 1])
                    e = tp_errors(
                        pred, gt, rows, r0.match[is_tp], dist, preset.tax.info[c].yaw_period_rad
                    )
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
    return pa.table({k: _arr(v) for k, v in det.items()}), pa.table(
        {k: _arr(v) for k, v in gtd.items()}
    )


def _arr(v: Any) -> pa.Array:
    if isinstance(v, pa.Array | pa.ChunkedArray):
        return v
    if isinstance(v, np.ndarray) and v.dtype == object:
        return pa.array(list(v), pa.string())
    return pa.array(v)


BREAKDOWNS = ("confusion", "distance", "visibility", "superclass")


def write_evaluation(
    res: EvalResult, split: SplitGT, out_dir: str | Path, breakdowns: tuple[str, ...] = ()
) -> dict[str, Path]:
    """Write every output into ``out_dir`` at once: all files appear only if all were written.

    ``breakdowns`` adds ``breakdown_<name>.parquet`` for each of :data:`BREAKDOWNS` named.
    """
    out = Path(out_dir)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    try:
        det, gt = eval_tables(res, split)
        files = {
            "metrics_summary.json": tmp / "metrics_summary.json",
            "metrics_details.parquet": tmp / "metrics_details.parquet",
            "eval_detections.parquet": tmp / "eval_detections.parquet",
            "eval_gt.parquet": tmp / "eval_gt.parquet",
        }
        files["metrics_summary.json"].write_text(json.dumps(res.summary, indent=2) + "\n")
        write_table(details_table(res), files["metrics_details.parquet"], "metrics_details")
        write_table(det, files["eval_detections.parquet"], "eval_detections")
        write_table(gt, files["eval_gt.parquet"], "eval_gt")
        for name in breakdowns:
            if name not in BREAKDOWNS:
                raise ValueError(f"unknown breakdown {name!r}; expected one of {BREAKDOWNS}")
            table = {
                "confusion": lambda: bd.confusion(res),
                "distance": lambda: bd.ap_by_distance(res, split),
                "visibility": lambda: bd.recall_by_visibility(gt),
                "superclass": lambda: bd.recall_by_superclass(res, gt),
            }[name]()
            files[f"breakdown_{name}.parquet"] = tmp / f"breakdown_{name}.parquet"
            write_table(table, files[f"breakdown_{name}.parquet"], f"breakdown_{name}")
        out.mkdir(exist_ok=True)
        final = {}
        for name, path in files.items():
            os.replace(path, out / name)
            final[name] = out / name
        return final
    finally:
        shutil.rmtree(tmp, ignore_errors=True)

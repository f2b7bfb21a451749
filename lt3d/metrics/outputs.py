"""Write an evaluation: metrics_summary.json, metrics_details.parquet and the SQL tables."""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from lt3d.errors import InputError
from lt3d.io.parquet import write_table
from lt3d.io.schemas import EVAL_THRESHOLDS, threshold_suffix
from lt3d.io.store import staged_dir, write_manifest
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


def check_output_dir(out_dir: str | Path) -> Path:
    """Refuse an output folder that an evaluation must not replace; return it as a Path.

    The outputs are committed as a whole folder that replaces ``out_dir`` (so that files of an
    earlier evaluation, such as its ``breakdown_*.parquet``, never stay beside the new ones).
    Hence ``out_dir`` must be absent, an empty folder or an earlier evaluation's output (it has
    ``metrics_summary.json``); a file, or a folder holding anything else, is refused rather than
    deleted.

    Raises:
        InputError: ``out_dir`` is a file (or a link), or a non-empty folder that is not an
            evaluation output.
    """
    out = Path(out_dir)
    if out.is_symlink() or (out.exists() and not out.is_dir()):
        got = "a symbolic link" if out.is_symlink() else "a file"
        raise InputError(
            f"expected a folder (or nothing) to write the evaluation into, got {got}",
            file=str(out), field="--out",
        )
    if out.is_dir() and not (out / "metrics_summary.json").is_file():
        try:
            has_files = next(out.iterdir(), None) is not None
        except OSError as exc:
            raise InputError(f"cannot read the output folder: {exc.strerror}",
                             file=str(out), field="--out") from None
        if has_files:
            raise InputError(
                "expected an empty folder or an earlier evaluation's output (with "
                "metrics_summary.json), got a folder holding other files; writing the "
                "evaluation would replace them, so choose another --out",
                file=str(out), field="--out",
            )
    return out


def write_evaluation(
    res: EvalResult, split: SplitGT, out_dir: str | Path, breakdowns: tuple[str, ...] = (),
    manifest: Mapping[str, Any] | None = None,
) -> dict[str, Path]:
    """Write every output into ``out_dir`` at once: all files appear only if all were written.

    The files are built in a staging folder beside ``out_dir`` that then replaces ``out_dir``
    as a whole (:func:`lt3d.io.store.staged_dir`): the folder holds exactly this evaluation's
    files, none of an earlier one. ``out_dir`` must pass :func:`check_output_dir`.

    ``breakdowns`` adds ``breakdown_<name>.parquet`` for each of :data:`BREAKDOWNS` named.
    ``manifest`` (the pipeline's record of the evaluation) is written last as
    ``_manifest.json``, with ``files``: the output files' names, in the same commit.
    """
    out = check_output_dir(out_dir)
    for name in breakdowns:
        if name not in BREAKDOWNS:
            raise ValueError(f"unknown breakdown {name!r}; expected one of {BREAKDOWNS}")
    names: list[str] = []
    with staged_dir(out) as tmp:
        det, gt = eval_tables(res, split)
        (tmp / "metrics_summary.json").write_text(json.dumps(res.summary, indent=2) + "\n")
        write_table(details_table(res), tmp / "metrics_details.parquet", "metrics_details")
        write_table(det, tmp / "eval_detections.parquet", "eval_detections")
        write_table(gt, tmp / "eval_gt.parquet", "eval_gt")
        names += ["metrics_summary.json", "metrics_details.parquet", "eval_detections.parquet",
                  "eval_gt.parquet"]
        for name in breakdowns:
            table = {
                "confusion": lambda: bd.confusion(res),
                "distance": lambda: bd.ap_by_distance(res, split),
                "visibility": lambda: bd.recall_by_visibility(gt),
                "superclass": lambda: bd.recall_by_superclass(res, gt),
            }[name]()
            write_table(table, tmp / f"breakdown_{name}.parquet", f"breakdown_{name}")
            names.append(f"breakdown_{name}.parquet")
        if manifest is not None:
            write_manifest(tmp / "_manifest.json", {**manifest, "files": sorted(names)})
    return {name: out / name for name in names}

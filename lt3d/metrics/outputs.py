"""Write an evaluation: metrics_summary.json, metrics_details.parquet and the SQL tables."""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt
import pyarrow as pa

from lt3d.errors import InputError
from lt3d.io.parquet import write_table
from lt3d.io.schemas import EVAL_THRESHOLDS, threshold_suffix
from lt3d.io.store import staged_dir, write_manifest
from lt3d.metrics.gt import LazyTokens, SplitGT

if TYPE_CHECKING:  # the evaluation's modules load the kernels: imported where used
    from lt3d.metrics.evaluate import EvalResult

#: The lca1/lca2 status strings, by status code (FP, TP, IGNORED).
_STATUS = pa.array(["FP", "TP", "ignored"], pa.string())
_ERROR_COLUMNS = ("trans_err", "scale_err", "orient_err", "vel_err", "attr_err")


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


def _take(values: pa.Array, idx: npt.NDArray[np.integer[Any]]) -> pa.Array:
    """``values[idx]`` as an Arrow array, null where ``idx < 0`` (no Python object per row)."""
    if len(values) == 0:  # nothing to point at: every index is -1
        return pa.nulls(len(idx), values.type)
    return values.take(pa.array(idx, mask=idx < 0))


def _gt_tokens(split: SplitGT) -> pa.Array:
    """The annotation tokens of the split's GT as an Arrow array (read once, not per box)."""
    tokens = split.gt_tokens
    if isinstance(tokens, LazyTokens):
        return tokens.arrow()
    return pa.array(list(tokens), pa.string())


def eval_tables(res: EvalResult, split: SplitGT) -> tuple[pa.Table, pa.Table]:
    """``eval_detections`` and ``eval_gt`` of an evaluation.

    Built column by column from the matching's arrays: strings are Arrow ``take``s of the few
    distinct values (sample tokens, class names, statuses, GT tokens), never a Python object
    per box.
    """
    from lt3d.metrics.matching import TP

    preset = res.preset
    names = pa.array(preset.class_names, pa.string())
    keep_g = np.flatnonzero(res.gt_keep)
    gt = res.gt
    sample_tokens = pa.array(split.sample_tokens, pa.string())
    pred_cls = res.pred_column("cls")
    n, m = len(pred_cls), len(gt)
    gt_tokens = _gt_tokens(split).take(pa.array(keep_g)) if m else pa.array([], pa.string())
    det: dict[str, Any] = {
        "row": np.arange(n, dtype=np.int64),
        "sample_token": _take(sample_tokens, res.pred_column("sample")),
        "detection_index": res.pred_column("index_in_sample").astype(np.int32),
        "class_name": _take(names, pred_cls),
        "score": res.pred_column("score"),
        "ego_dist_m": res.pred_column("ego_dist"),
    }
    visibility = pa.array(split.gt_visibility, pa.string())
    gtd: dict[str, Any] = {
        "annotation_token": gt_tokens,
        "sample_token": _take(sample_tokens, gt.sample),
        "class_name": _take(names, gt.cls),
        "ego_dist_m": gt.ego_dist,
        "visibility_level": visibility.take(pa.array(keep_g)) if m else pa.nulls(0, pa.string()),
        "num_pts": gt.num_pts,
    }
    errors = {k: np.full(n, np.nan) for k in _ERROR_COLUMNS}
    has_err = np.zeros(n, dtype=bool)
    levels = [lca for lca in (1, 2) if lca in preset.lca_levels]
    for d in EVAL_THRESHOLDS:
        sfx = threshold_suffix(d)
        if d not in preset.dist_ths:  # not evaluated: no TP, no match, no status
            det[f"tp_{sfx}"] = np.zeros(n, dtype=bool)
            for k in (f"gt_token_{sfx}", f"lca1_{sfx}", f"lca2_{sfx}"):
                det[k] = pa.nulls(n, pa.string())
            gtd[f"matched_{sfx}"] = np.zeros(m, dtype=bool)
            gtd[f"pred_row_{sfx}"] = pa.nulls(m, pa.int64())
            continue
        gt_of_pred = np.full(n, -1, dtype=np.int32)  # matched GT row of a TP (LCA 0)
        pred_of_gt = np.full(m, -1, dtype=np.int64)  # eval_detections row matching a GT
        status = {lca: np.full(n, -1, dtype=np.int8) for lca in levels}
        for c in preset.class_names:
            r0 = res.results[(c, d, 0)]
            is_tp = r0.status == TP
            tp_rows = r0.pred_rows[is_tp]
            tp_gt = r0.match[is_tp]
            gt_of_pred[tp_rows] = tp_gt
            pred_of_gt[tp_gt] = tp_rows
            if d == preset.dist_th_tp and r0.tp_errors is not None and len(tp_rows):
                for k in _ERROR_COLUMNS:
                    errors[k][tp_rows] = r0.tp_errors[k]
                has_err[tp_rows] = True
            for lca in levels:
                r = res.results[(c, d, lca)]
                status[lca][r.pred_rows] = r.status
        det[f"tp_{sfx}"] = gt_of_pred >= 0
        det[f"gt_token_{sfx}"] = _take(gt_tokens, gt_of_pred)
        for lca in (1, 2):  # null where the level is not evaluated
            det[f"lca{lca}_{sfx}"] = (_take(_STATUS, status[lca]) if lca in status
                                      else pa.nulls(n, pa.string()))
        gtd[f"matched_{sfx}"] = pred_of_gt >= 0
        gtd[f"pred_row_{sfx}"] = pa.array(pred_of_gt, pa.int64(), mask=pred_of_gt < 0)
    for k, v in errors.items():
        det[k] = pa.array(v, mask=~has_err)
    return pa.table(det), pa.table(gtd)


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
    manifest: Mapping[str, Any] | None = None, *, per_box: bool = True,
) -> dict[str, Path]:
    """Write every output into ``out_dir`` at once: all files appear only if all were written.

    The files are built in a staging folder beside ``out_dir`` that then replaces ``out_dir``
    as a whole (:func:`lt3d.io.store.staged_dir`): the folder holds exactly this evaluation's
    files, none of an earlier one. ``out_dir`` must pass :func:`check_output_dir`.

    ``per_box`` writes the per-box tables ``eval_detections.parquet`` and ``eval_gt.parquet``
    (:func:`eval_tables`; the largest files, for SQL). ``breakdowns`` adds
    ``breakdown_<name>.parquet`` for each of :data:`BREAKDOWNS` named. ``manifest`` (the
    pipeline's record of the evaluation) is written last as ``_manifest.json``, with ``files``:
    the output files' names, in the same commit.
    """
    from lt3d.metrics import breakdowns as bd

    out = check_output_dir(out_dir)
    for name in breakdowns:
        if name not in BREAKDOWNS:
            raise ValueError(f"unknown breakdown {name!r}; expected one of {BREAKDOWNS}")
    names: list[str] = []
    with staged_dir(out) as tmp:
        gt: pa.Table | None = None
        if per_box or {"visibility", "superclass"} & set(breakdowns):
            det, gt = eval_tables(res, split)
        (tmp / "metrics_summary.json").write_text(json.dumps(res.summary, indent=2) + "\n")
        write_table(details_table(res), tmp / "metrics_details.parquet", "metrics_details")
        names += ["metrics_summary.json", "metrics_details.parquet"]
        if per_box:
            write_table(det, tmp / "eval_detections.parquet", "eval_detections")
            write_table(gt, tmp / "eval_gt.parquet", "eval_gt")
            names += ["eval_detections.parquet", "eval_gt.parquet"]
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

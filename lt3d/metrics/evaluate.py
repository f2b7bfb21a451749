"""The detection evaluation: filters, matching, curves and the summary (devkit-exact).

``evaluate_boxes`` is pure (arrays in, results out). It reproduces nuscenes-devkit 1.2.0 for the
``nuscenes`` preset and the nuscenes-lt3d fork's hierarchy mode for the ``lt3d`` preset (shared
spec metrics.md sections 1 and 3).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np
import numpy.typing as npt

from lt3d.metrics.arith import norm2_array
from lt3d.metrics.boxes import EvalBoxes, points_in_boxes, yaw_of
from lt3d.metrics.curves import MetricData, calc_ap, calc_tp, metric_data
from lt3d.metrics.inputs import SplitGT
from lt3d.metrics.kernels import rows_by_class
from lt3d.metrics.matching import (
    DISTANT,
    FINE,
    IGNORED,
    SIBLING,
    TP,
    match_class,
    processing_order,
)
from lt3d.metrics.presets import EvalPreset
from lt3d.typing import NDArrayBool, NDArrayF64, NDArrayI64

GROUP_NAMES = ("Many", "Medium", "Few")
# The devkit's TP_METRICS order (data_classes.py / constants.py).
_TP_ORDER = ("trans_err", "scale_err", "orient_err", "vel_err", "attr_err")


def filter_boxes(boxes: EvalBoxes, racks: EvalBoxes, preset: EvalPreset) -> NDArrayBool:
    """The devkit's ``filter_eval_boxes``: which boxes are kept.

    Kept iff ``ego_dist < class_range[class]`` (strict), ``num_pts != 0`` (predictions carry
    -1), and, for the bike-rack classes, the centre is in no bike rack of the sample.
    """
    ranges = np.array([preset.tax.range_m(c) for c in preset.class_names])
    keep = boxes.ego_dist < ranges[boxes.cls]
    keep &= boxes.num_pts != 0
    rack_cls = [
        preset.class_names.index(c) for c in preset.bike_rack_classes if c in preset.class_names
    ]
    bikes = np.nonzero(np.isin(boxes.cls, rack_cls) & keep)[0]
    if len(bikes) and len(racks):
        # All (bike, rack) pairs within a sample.
        order = np.argsort(racks.sample, kind="stable")
        rs = racks.sample[order]
        lo = np.searchsorted(rs, boxes.sample[bikes], side="left")
        hi = np.searchsorted(rs, boxes.sample[bikes], side="right")
        counts = hi - lo
        if counts.sum():
            bike_rep = np.repeat(bikes, counts)
            # Concatenated ranges lo[i]..hi[i], vectorised.
            ends = np.cumsum(counts)
            within = np.arange(int(ends[-1])) - np.repeat(ends - counts, counts)
            rack_idx = order[np.repeat(lo, counts) + within]
            inside = points_in_boxes(
                boxes.xyz[bike_rep], racks.xyz[rack_idx], racks.wlh[rack_idx], racks.quat[rack_idx]
            )
            keep[np.unique(bike_rep[inside])] = False
    return np.asarray(keep, dtype=np.bool_)


def _angle_diff(x: NDArrayF64, y: NDArrayF64, period: NDArrayF64) -> NDArrayF64:
    diff = np.mod(x - y + period / 2, period) - period / 2
    return np.asarray(np.where(diff > np.pi, diff - 2 * np.pi, diff), dtype=np.float64)


def tp_errors(
    pred: EvalBoxes, gt: EvalBoxes, p: NDArrayI64, g: NDArrayI64, dist: NDArrayF64, period: float
) -> dict[str, NDArrayF64]:
    """The five TP errors of matched pairs (pred rows ``p``, GT rows ``g``), devkit formulas."""
    dv = pred.vel[p] - gt.vel[g]
    sa, sr = gt.wlh[g], pred.wlh[p]
    mn = np.minimum(sa, sr)
    vol_a = sa[:, 0] * sa[:, 1] * sa[:, 2]
    vol_r = sr[:, 0] * sr[:, 1] * sr[:, 2]
    inter = mn[:, 0] * mn[:, 1] * mn[:, 2]
    iou = inter / (vol_a + vol_r - inter)
    per = np.full(len(p), period)
    orient = np.abs(_angle_diff(yaw_of(gt.quat[g]), yaw_of(pred.quat[p]), per))
    ga, pa_ = gt.attr[g], pred.attr[p]
    acc = np.where(ga < 0, np.nan, (ga == pa_).astype(float))
    return {
        "trans_err": dist,
        "vel_err": norm2_array(dv[:, 0], dv[:, 1]),
        "scale_err": 1 - iou,
        "orient_err": orient,
        "attr_err": 1 - acc,
    }


@dataclass
class ClassThresholdResult:
    """Matching of one (class, threshold, LCA level)."""

    md: MetricData
    pred_rows: NDArrayI64  # rows of the filtered predictions, in processing order
    status: npt.NDArray[np.int8]  # FP / TP / IGNORED per row of pred_rows
    match: npt.NDArray[np.int32]  # GT row (TP) or the GT that made it ignored, else -1
    #: The TP errors of the TPs (rows ``pred_rows[status == TP]``, in that order), as the
    #: curves used them; None when there is no TP (or no GT of the class).
    tp_errors: dict[str, NDArrayF64] | None = None


class EvalResult:
    """Everything an evaluation computed.

    Attributes:
        preset: the preset.
        pred: the predictions kept by the filters (built on first use from the unfiltered
            boxes, which are then released).
        gt: the GT kept by the filters.
        pred_keep: (N,) which of the submitted predictions the filters kept.
        gt_keep: (G,) which of the split's GT the filters kept.
        results: the matching and curves of each (class, threshold, LCA level).
        summary: the metrics_summary document.
    """

    def __init__(
        self,
        preset: EvalPreset,
        pred_all: EvalBoxes,
        gt: EvalBoxes,
        pred_keep: NDArrayBool,
        gt_keep: NDArrayBool,
        results: dict[tuple[str, float, int], ClassThresholdResult],
        summary: dict[str, Any] | None = None,
    ) -> None:
        self.preset = preset
        self._pred_all: EvalBoxes | None = pred_all
        self._pred: EvalBoxes | None = None
        self.gt = gt
        self.pred_keep = pred_keep
        self.gt_keep = gt_keep
        self.results = results
        self.summary: dict[str, Any] = summary if summary is not None else {}

    @property
    def pred(self) -> EvalBoxes:
        """The predictions kept by the filters."""
        if self._pred is None:
            assert self._pred_all is not None
            self._pred = self._pred_all.subset(self.pred_keep)
            self._pred_all = None
        return self._pred

    def pred_column(self, name: str) -> npt.NDArray[Any]:
        """One field of :attr:`pred` (e.g. ``"score"``), without building the whole table."""
        if self._pred is not None:
            return np.asarray(getattr(self._pred, name))
        assert self._pred_all is not None
        return np.asarray(getattr(self._pred_all, name)[self.pred_keep])


@dataclass(frozen=True)
class _ClassContext:
    """What every class's matching shares (the filtered GT, by sample; the predictions' buckets)."""

    levels: tuple[int, ...]
    hierarchy: bool
    gt_cls: NDArrayI64
    gt_parent: NDArrayI64
    parent_code: NDArrayI64
    gt_xy: NDArrayF64
    gt_start: NDArrayI64
    gt_end: NDArrayI64
    n_samples: int
    by_class: NDArrayI64
    by_class_rank: NDArrayI64
    offsets: NDArrayI64


#: Below this many filtered predictions the classes are matched one after another.
PARALLEL_MIN_PREDICTIONS = 200_000
#: At most this many threads match classes at once.
MAX_THREADS = 4

T = TypeVar("T")


def _map_classes(fn: Callable[[int], T], n: int, sizes: list[int]) -> list[T]:
    """``[fn(0), ..., fn(n - 1)]``, on a few threads when the work is large.

    The matching kernel and numpy's sorts and arithmetic release the GIL, so the classes run
    side by side; the largest are started first. The result does not depend on the order.
    """
    try:
        cpus = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        cpus = os.cpu_count() or 1
    threads = min(MAX_THREADS, cpus, n)
    if threads < 2 or sum(sizes) < PARALLEL_MIN_PREDICTIONS:
        return [fn(i) for i in range(n)]
    from concurrent.futures import ThreadPoolExecutor

    order = sorted(range(n), key=lambda i: -sizes[i])
    with ThreadPoolExecutor(max_workers=threads, thread_name_prefix="lt3d-match") as pool:
        futures = {i: pool.submit(fn, i) for i in order}
        return [futures[i].result() for i in range(n)]


def evaluate_boxes(pred_all: EvalBoxes, split: SplitGT, preset: EvalPreset) -> EvalResult:
    """Evaluate predictions against the split's GT under a preset.

    Per class, the filtered predictions are taken in the devkit's processing order and matched
    at every threshold and LCA level in one pass (:func:`~lt3d.metrics.matching.match_class`);
    the filtered prediction table itself is only built if :attr:`EvalResult.pred` is used.
    """
    t0 = time.perf_counter()
    pred_keep = filter_boxes(pred_all, split.racks, preset)
    gt_keep = filter_boxes(split.gt, split.racks, preset)
    gt = split.gt.subset(gt_keep)
    n_samples = len(split.sample_tokens)
    tax = preset.tax
    names = preset.class_names
    levels = tuple(preset.lca_levels)
    hierarchy = levels != (0,)
    parents = [str(tax.parent(c)) for c in names]
    parent_code = np.array([sorted(set(parents)).index(p) for p in parents])
    gt_cls = gt.cls
    gt_parent = parent_code[gt_cls] if len(gt) else np.zeros(0, dtype=np.int64)
    gt_xy = np.ascontiguousarray(gt.xyz[:, :2])
    gt_start = np.searchsorted(gt.sample, np.arange(n_samples), side="left").astype(np.int64)
    gt_end = np.searchsorted(gt.sample, np.arange(n_samples), side="right").astype(np.int64)
    # Filtered predictions by class (ascending row), and their rows among the filtered ones.
    by_class, by_class_rank, offsets = rows_by_class(pred_all.cls, pred_keep, len(names))
    ctx = _ClassContext(levels, hierarchy, gt_cls, gt_parent, parent_code, gt_xy, gt_start,
                        gt_end, n_samples, by_class, by_class_rank, offsets)
    sizes = np.diff(offsets)
    per_class = _map_classes(
        lambda c_idx: _match_one_class(c_idx, pred_all, gt, preset, ctx),
        len(names), [int(x) for x in sizes],
    )
    results: dict[tuple[str, float, int], ClassThresholdResult] = {}
    for part in per_class:  # in the preset's class order, whatever order they ran in
        results.update(part)
    res = EvalResult(preset, pred_all, gt, pred_keep, gt_keep, results)
    res.summary = summarize(res)
    res.summary["eval_time"] = time.perf_counter() - t0
    return res


def _match_one_class(
    c_idx: int, pred_all: EvalBoxes, gt: EvalBoxes, preset: EvalPreset, ctx: _ClassContext,
) -> dict[tuple[str, float, int], ClassThresholdResult]:
    """The matching and curves of class ``c_idx`` at every threshold and LCA level."""
    c = preset.class_names[c_idx]
    tax = preset.tax
    levels = ctx.levels
    hierarchy = ctx.hierarchy
    gt_cls, gt_parent, parent_code = ctx.gt_cls, ctx.gt_parent, ctx.parent_code
    gt_xy, gt_start, gt_end, n_samples = ctx.gt_xy, ctx.gt_start, ctx.gt_end, ctx.n_samples
    by_class, by_class_rank, offsets = ctx.by_class, ctx.by_class_rank, ctx.offsets
    results: dict[tuple[str, float, int], ClassThresholdResult] = {}
    lo, hi = offsets[c_idx], offsets[c_idx + 1]
    rows = by_class[lo:hi]
    rows_score = pred_all.score[rows]
    proc = processing_order(rows_score)
    rows = rows[proc]
    rows_score = rows_score[proc]
    out_rows = by_class_rank[lo:hi][proc]  # rows among the filtered predictions
    fine = gt_cls == c_idx
    npos = int(np.count_nonzero(fine))
    period = tax.info[c].yaw_period_rad
    if hierarchy:
        role = np.where(fine, FINE, np.where(gt_parent == parent_code[c_idx], SIBLING, DISTANT))
        g_rows = np.arange(len(gt), dtype=np.int64)
        c_xy, c_start, c_end = gt_xy, gt_start, gt_end
    else:  # only this class's GT take part: match against them alone
        g_rows = np.flatnonzero(fine)
        c_xy = gt_xy[g_rows]
        g_sample = gt.sample[g_rows]
        c_start = np.searchsorted(g_sample, np.arange(n_samples), side="left")
        c_end = np.searchsorted(g_sample, np.arange(n_samples), side="right")
        role = np.full(len(g_rows), FINE)
    status_all, match_all, dist_all = match_class(
        pred_all.sample[rows],
        pred_all.xyz[rows, :2],
        c_xy,
        role.astype(np.int8),
        c_start,
        c_end,
        preset.dist_ths,
        levels,
    )
    # The TPs (and so their errors) are the same at every LCA level.
    tp_cache: dict[int, tuple[dict[str, NDArrayF64], NDArrayF64]] = {}
    for li, lca in enumerate(levels):
        for k, d in enumerate(preset.dist_ths):
            status = status_all[li, k]
            match = match_all[li, k]
            if not hierarchy and len(g_rows):
                match = np.where(match >= 0, g_rows[np.maximum(match, 0)], -1)
            is_tp = status == TP
            errs: dict[str, NDArrayF64] | None = None
            if npos == 0 or not is_tp.any():
                md = MetricData.no_predictions()
            else:
                if k not in tp_cache:
                    tp_p = rows[is_tp]
                    tp_cache[k] = (
                        tp_errors(pred_all, gt, tp_p, match[is_tp], dist_all[k][is_tp],
                                  period),
                        pred_all.score[tp_p],
                    )
                errs, tp_conf = tp_cache[k]
                keep = status != IGNORED
                md = metric_data(is_tp[keep].astype(float), rows_score[keep], npos, errs,
                                 tp_conf)
            results[(c, d, lca)] = ClassThresholdResult(
                md, out_rows, status, np.asarray(match, dtype=np.int32), errs
            )
    return results


def gt_warnings(
    split: SplitGT, preset: EvalPreset, where: str, gt_keep: NDArrayBool | None = None
) -> list[str]:
    """Why the metrics of an evaluation on this GT say nothing about the predictions.

    Args:
        split: the evaluated split's GT.
        preset: the preset (its classes are the evaluated ones).
        where: names the split in the messages, e.g. ``split 'val' of dataset 'lyft'``.
        gt_keep: which GT boxes the filters kept (:attr:`EvalResult.gt_keep`), if known.

    Returns:
        One message when the split has no GT box of the evaluated classes (every AP is 0, as
        the devkit computes it, whatever the predictions), or when the filters (class range,
        points, bike racks) keep none; else nothing.
    """
    names = preset.class_names
    if len(split.gt) == 0:
        return [
            f"{where} has no GT box of the {len(names)} classes the {preset.name} preset "
            f"evaluates (taxonomy {preset.taxonomy}): every AP is 0 whatever the predictions; "
            "check the raw categories' mapping (lt3d info DATASET; re-ingest with --taxonomy)"
        ]
    if gt_keep is not None and not gt_keep.any():
        return [
            f"{where}: none of its {len(split.gt)} GT boxes of the evaluated classes is kept "
            "by the filters (class range, LiDAR/radar points, bike racks): every AP is 0 "
            "whatever the predictions"
        ]
    return []


def _dist_key(d: float) -> str:
    return str(float(d))


def summarize(res: EvalResult) -> dict[str, Any]:
    """The metrics_summary document (devkit keys and nesting, plus hierarchy and groups)."""
    preset = res.preset
    tax = preset.tax
    names = preset.class_names
    tp_d = preset.dist_th_tp

    def level(lca: int) -> tuple[dict[str, dict[str, float]], dict[str, float], float]:
        label_aps = {
            c: {
                _dist_key(d): calc_ap(
                    res.results[(c, d, lca)].md, preset.min_recall, preset.min_precision
                )
                for d in preset.dist_ths
            }
            for c in names
        }
        mean_dist = {c: float(np.mean(list(label_aps[c].values()))) for c in names}
        return label_aps, mean_dist, float(np.mean(list(mean_dist.values())))

    label_aps, mean_dist_aps, mean_ap = level(0)
    label_tp: dict[str, dict[str, float]] = {}
    for c in names:
        md = res.results[(c, tp_d, 0)].md
        undefined = tax.info[c].undefined_tp_errors
        label_tp[c] = {
            m: (float("nan") if m in undefined else calc_tp(md, preset.min_recall, m))
            for m in _TP_ORDER
        }
    tp_errors = {m: float(np.nanmean([label_tp[c][m] for c in names])) for m in _TP_ORDER}
    tp_scores = {m: max(0.0, 1.0 - tp_errors[m]) for m in _TP_ORDER}
    total = float(preset.mean_ap_weight * mean_ap + np.sum(list(tp_scores.values())))
    nd_score = total / float(preset.mean_ap_weight + len(tp_scores))
    out: dict[str, Any] = {
        "label_aps": label_aps,
        "mean_dist_aps": mean_dist_aps,
        "mean_ap": mean_ap,
        "label_tp_errors": label_tp,
        "tp_errors": tp_errors,
        "tp_scores": tp_scores,
        "nd_score": nd_score,
        "eval_time": 0.0,
        "cfg": preset.devkit_cfg(),
    }
    if preset.lca_levels != (0,):
        hierarchy: dict[str, Any] = {}
        for lca in preset.lca_levels:
            aps, _, _ = level(lca)
            # The LT3D per-class table averages LCA1 in the order 1.0, 0.5, 2.0, 4.0.
            ds = list(preset.dist_ths)
            if lca == 1 and len(ds) >= 2:
                ds[0], ds[1] = ds[1], ds[0]
            mean_d = {c: float(np.mean([aps[c][_dist_key(d)] for d in ds])) for c in names}
            hierarchy[f"LCA{lca}"] = {
                "label_aps": aps,
                "mean_dist_aps": mean_d,
                "mean_ap": float(np.mean([mean_d[c] for c in tax.classes])),
            }
        out["hierarchy"] = hierarchy
        groups: dict[str, Any] = {}
        for g in (*GROUP_NAMES, "All"):
            members = tax.classes if g == "All" else tax.classes_in_group(g)
            groups[g] = {
                f"LCA{lca}": (
                    float(np.mean([hierarchy[f"LCA{lca}"]["mean_dist_aps"][c] for c in members]))
                    if members
                    else float("nan")
                )
                for lca in preset.lca_levels
            }
            groups[g]["classes"] = list(members)
        out["groups"] = groups
    out["preset"] = {
        "name": preset.name,
        "version": preset.version,
        "config_hash": preset.config_hash(),
        "description": preset.description,
    }
    return out

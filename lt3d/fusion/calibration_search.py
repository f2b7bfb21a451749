"""The calibration search: candidate parameters scored on a split, tuned class by class.

:class:`Scorer` scores a candidate: one class's LCA0 AP, or the mean LCA0 AP of all classes. A
candidate that changes only parameters the score rules read after matching (:data:`_RESCORABLE`)
re-applies the library's score rules to matches computed once (:class:`_Matched`); for a
per-class step only the LiDAR boxes that class can touch are re-scored, against that class's GT
alone. Any other candidate is fused by :func:`lt3d.fusion.fuse`. :func:`tune_temperature` (per
class ``tau_2d``, ``tau_3d``, ``prior`` over their grids, then ``w``) and :func:`tune_linear` (the
reference's per-class ``factor`` hill-climb) run the greedy search
(:func:`lt3d.fusion.calibrate.calibrate` orchestrates it).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import replace
from typing import Any, Protocol

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from lt3d.fusion import api
from lt3d.fusion.calibration_artifact import PER_CLASS_TEMPERATURE
from lt3d.fusion.calibration_inputs import FusionInputs, fuse_tables
from lt3d.fusion.params import FusionParams, resolve_params
from lt3d.metrics.boxes import EvalBoxes
from lt3d.metrics.curves import MetricData, calc_ap, metric_data
from lt3d.metrics.evaluate import evaluate_boxes, filter_boxes, tp_errors
from lt3d.metrics.inputs import boxes_from_detections
from lt3d.metrics.matching import IGNORED, TP, greedy_match, processing_order
from lt3d.typing import NDArrayF64, NDArrayI64

log = logging.getLogger(__name__)


_RESCORABLE = frozenset({"tau_2d", "tau_3d", "prior", "factor", "w"})
"""Parameters the score rules read after matching; changing only these keeps every match."""


class _Matched:
    """The split's LiDAR boxes matched once to the 2D detections (as ``fuse`` does).

    The projection, gates and assignment depend on none of :data:`_RESCORABLE`, so a candidate
    only re-applies the library's own score rules (:func:`lt3d.fusion.api.fuse_late`) to the
    stored matches, for all boxes or for those a class's step can touch.
    """

    def __init__(self, data: api.LateData) -> None:
        self.data = data
        self.keep = data.keep
        self.book = data.book
        self._rows: dict[str, NDArrayI64] = {}

    def code(self, cls: str) -> int:
        """The code of a class in the code book, -1 if no detection has it."""
        i = int(np.searchsorted(self.book, cls))
        return i if i < self.book.size and self.book[i] == cls else -1

    def class_rows(self, cls: str) -> NDArrayI64:
        """The gated LiDAR rows whose fused class can be ``cls``.

        Those of that class or matched to a 2D detection of it (a fused box takes the LiDAR
        class or a matched 2D class).
        """
        if cls not in self._rows:
            d, c = self.data, self.code(cls)
            hit = d.cls3 == c
            m = d.match
            hit[m.row[d.cls2[m.det] == c]] = True
            self._rows[cls] = np.nonzero(hit & self.keep)[0]
        return self._rows[cls]

    def rescore(self, params: FusionParams, rows: NDArrayI64 | None = None
                ) -> tuple[NDArrayF64, NDArrayI64]:
        """Fused score and class code of every LiDAR row, or of ``rows`` (sorted)."""
        f = api.fuse_late(self.data, params, rows)
        return f.score, f.class_code


def detected_classes(lidar: pa.Table, camera: pa.Table | None) -> set[str]:
    """The classes of the LiDAR detections and of the camera ones of samples with LiDAR rows."""
    found = set(pc.unique(lidar.column("class_name")).to_pylist())
    if camera is not None:
        cam = camera.filter(pc.is_in(camera.column("sample_token"),
                                     value_set=pc.unique(lidar.column("sample_token"))))
        found |= set(pc.unique(cam.column("class_name")).to_pylist())
    return found


class Scorer:
    """Scores candidate parameters: one class's LCA0 AP, or the mean LCA0 AP of all classes.

    Candidates that change only :data:`_RESCORABLE` parameters of a late-fusion method re-score
    the stored matches (:class:`_Matched`); any other candidate is fused by :func:`fuse`.
    """

    def __init__(self, method: str, inputs: FusionInputs,
                 overrides: Mapping[str, Any] | None = None,
                 prepared: tuple[pa.Table, api.LateData] | None = None) -> None:
        self.method = method
        self.inputs = inputs
        self.base = resolve_params(method, overrides)
        self.lca0 = replace(inputs.preset, lca_levels=(0,))
        self.candidates = 0
        gt_cls = inputs.gt.gt.cls
        self.npos = {c: int((gt_cls == i).sum()) for i, c in enumerate(inputs.preset.class_names)}
        self._subsets: dict[str, tuple[pa.Table, pa.Table | None, pa.Table]] = {}
        self._class_samples: dict[str, list[str]] = {}
        self._gt: dict[int, tuple[EvalBoxes, NDArrayI64, NDArrayI64]] = {}
        self._present: set[str] | None = None
        self._cboxes: dict[str, tuple[NDArrayI64, EvalBoxes]] = {}
        self.same_taxonomy = inputs.lidar_entry.taxonomy == inputs.preset.taxonomy and (
            inputs.camera_entry is None or inputs.camera_entry.taxonomy == inputs.preset.taxonomy
        )
        self.matched: _Matched | None = None
        cam = inputs.camera
        if (self.same_taxonomy and self.base.method == "late" and cam is not None
                and inputs.camera_entry is not None
                and inputs.camera_entry.table == "detections_2d"):
            # The split-order table boxes_from_detections builds, so box i is LiDAR row i.
            split_tokens = pa.array(list(inputs.gt.sample_tokens), type=pa.string())
            found = pc.index_in(inputs.lidar.column("sample_token").cast(pa.string()),
                                value_set=split_tokens)
            if found.null_count == 0:
                sample = np.asarray(found.to_numpy(zero_copy_only=False), dtype=np.int64)
                det = inputs.lidar.column("detection_index").to_numpy()
                order = np.lexsort((det, sample))
                lidar = inputs.lidar.take(pa.array(order))
                boxes = boxes_from_detections(lidar, inputs.gt, self.lca0,
                                              inputs.lidar_entry.taxonomy, "lidar").boxes
                if len(boxes) == lidar.num_rows:
                    self.boxes = boxes
                    if prepared is not None and np.array_equal(order, np.arange(order.size)):
                        self.matched = _Matched(prepared[1])  # the same rows, matched
                    else:
                        self.matched = _Matched(api.prepare_late(lidar, cam, inputs.sensors,
                                                                    self.base))
                    # Evaluation class code of each code-book class (-1: not evaluated).
                    names = list(self.lca0.class_names)
                    self.code = np.array([names.index(str(c)) if str(c) in names else -1
                                          for c in self.matched.book], dtype=np.int64)

    def _class_gt(self, idx: int) -> tuple[EvalBoxes, NDArrayI64, NDArrayI64]:
        """The split's GT of one class kept by the filters, and each sample's run of it."""
        if idx not in self._gt:
            gt = self.inputs.gt
            boxes = gt.gt.subset(np.nonzero(gt.gt.cls == idx)[0])
            boxes = boxes.subset(filter_boxes(boxes, gt.racks, self.lca0))
            n = np.arange(len(gt.sample_tokens))
            start = np.searchsorted(boxes.sample, n, side="left").astype(np.int64)
            end = np.searchsorted(boxes.sample, n, side="right").astype(np.int64)
            self._gt[idx] = (boxes, start, end)
        return self._gt[idx]

    def _class_boxes(self, cls: str, idx: int) -> tuple[NDArrayI64, EvalBoxes]:
        """The rows a step on ``cls`` re-scores, and their boxes (class ``cls``).

        The rows whose fused class can be ``cls``, less those the filters drop as boxes of
        ``cls``.
        """
        if cls not in self._cboxes:
            assert self.matched is not None
            rows = self.matched.class_rows(cls)
            boxes = replace(self.boxes.subset(rows), cls=np.full(rows.size, idx, dtype=np.int64))
            kept = np.nonzero(filter_boxes(boxes, self.inputs.gt.racks, self.lca0))[0]
            self._cboxes[cls] = (rows[kept], boxes.subset(kept))
        return self._cboxes[cls]

    def _lca0_ap(self, pred: EvalBoxes, idx: int, cls: str) -> float:
        """``evaluate_boxes(pred, gt, lca0).summary["mean_dist_aps"][cls]``, for one class.

        ``pred``: predictions of that class only, all kept by the filters. The same arithmetic
        on that class alone: the greedy match at each distance (LCA0: against the class's GT
        only), the curves, the AP.
        """
        p = self.lca0
        gt, start, end = self._class_gt(idx)
        rows = np.nonzero(pred.cls == idx)[0]
        rows = rows[processing_order(pred.score[rows])]
        fine = np.ones(len(gt), dtype=bool)
        npos = len(gt)
        period = p.tax.info[cls].yaw_period_rad
        aps = []
        for d in p.dist_ths:
            status, match, dist = greedy_match(pred.sample[rows], pred.xyz[rows, :2],
                                               gt.xyz[:, :2], fine, None, start, end, d)
            is_tp = status == TP
            if npos == 0 or not is_tp.any():
                md = MetricData.no_predictions()
            else:
                keep = status != IGNORED
                tp_p = rows[is_tp]
                errs = tp_errors(pred, gt, tp_p, match[is_tp], dist[is_tp], period)
                md = metric_data(is_tp[keep].astype(float), pred.score[rows][keep], npos, errs,
                                 pred.score[tp_p])
            aps.append(calc_ap(md, p.min_recall, p.min_precision))
        return float(np.mean(aps))

    def _fast(self, params: Mapping[str, Any]) -> bool:
        return self.matched is not None and set(params) <= _RESCORABLE

    def _samples(self, cls: str) -> list[str]:
        """The samples with a LiDAR or camera detection of ``cls``."""
        if cls not in self._class_samples:
            inp = self.inputs
            found = set(inp.lidar.filter(pc.field("class_name") == cls)
                        .column("sample_token").to_pylist())
            if inp.camera is not None:
                found |= set(inp.camera.filter(pc.field("class_name") == cls)
                             .column("sample_token").to_pylist())
            self._class_samples[cls] = sorted(found)
        return self._class_samples[cls]

    def _subset(self, cls: str) -> tuple[pa.Table, pa.Table | None, pa.Table]:
        """The inputs restricted to the samples with a LiDAR or camera detection of ``cls``."""
        if cls not in self._subsets:
            inp = self.inputs
            if not self.same_taxonomy:
                self._subsets[cls] = (inp.lidar, inp.camera, inp.sensors)
            else:
                sel = pc.field("sample_token").isin(pa.array(self._samples(cls), pa.string()))
                self._subsets[cls] = (
                    inp.lidar.filter(sel),
                    inp.camera.filter(sel) if inp.camera is not None else None,
                    inp.sensors.filter(sel),
                )
        return self._subsets[cls]

    def has_detections(self, cls: str) -> bool:
        """Whether some sample with LiDAR rows has a LiDAR or camera detection of ``cls``."""
        if self._present is None:
            inp = self.inputs
            if not self.same_taxonomy:
                self._present = set(inp.preset.class_names) if inp.lidar.num_rows else set()
            else:
                self._present = detected_classes(inp.lidar, inp.camera)
        return cls in self._present

    def class_ap(self, params: Mapping[str, Any], cls: str) -> float:
        """The LCA0 AP of class ``cls`` with the candidate overrides ``params``."""
        self.candidates += 1
        idx = self.lca0.class_names.index(cls)
        if self._fast(params):
            assert self.matched is not None
            rows, boxes = self._class_boxes(cls, idx)
            score, code = self.matched.rescore(resolve_params(self.method, params), rows)
            sel = code == self.matched.code(cls)
            return self._lca0_ap(replace(boxes.subset(sel), score=score[sel]), idx, cls)
        else:
            lidar, camera, sensors = self._subset(cls)
            fused = fuse_tables(self.method, lidar, camera, self.inputs.camera_entry, sensors,
                                 params)
            if self.same_taxonomy:
                fused = fused.filter(pc.field("class_name") == cls)
            sub = boxes_from_detections(fused, self.inputs.gt, self.lca0,
                                        self.inputs.lidar_entry.taxonomy, "fused detections")
            boxes = sub.boxes.subset(sub.boxes.cls == idx)
        res = evaluate_boxes(boxes, self.inputs.gt, self.lca0)
        return float(res.summary["mean_dist_aps"][cls])

    def mean_ap(self, params: Mapping[str, Any]) -> float:
        """The mean LCA0 AP over all classes with the candidate overrides ``params``."""
        self.candidates += 1
        if self._fast(params):
            assert self.matched is not None
            score, code = self.matched.rescore(resolve_params(self.method, params))
            boxes = replace(self.boxes, score=score, cls=self.code[code]).subset(
                self.matched.keep)
            res = evaluate_boxes(boxes, self.inputs.gt, self.lca0)
        else:
            res = self.inputs.evaluate(self.inputs.fuse(self.method, params), self.lca0)
        return float(res.summary["mean_ap"])


class CandidateScorer(Protocol):
    """What the searches need of a scorer (:class:`Scorer`; on AV2, ``Av2Scorer``)."""

    method: str
    npos: dict[str, int]
    candidates: int

    def has_detections(self, cls: str) -> bool:
        """Whether the split has a LiDAR or camera detection of ``cls``."""

    def class_ap(self, params: Mapping[str, Any], cls: str) -> float:
        """The AP of class ``cls`` with the candidate overrides ``params``."""

    def mean_ap(self, params: Mapping[str, Any]) -> float:
        """The mean AP over all classes with the candidate overrides ``params``."""


def copy_params(params: Mapping[str, Any]) -> dict[str, Any]:
    """A copy of overrides, per-class tables copied too."""
    return {k: dict(v) if isinstance(v, Mapping) else v for k, v in params.items()}


def _with(params: Mapping[str, Any], table: str, cls: str | None, value: float) -> dict[str, Any]:
    out = copy_params(params)
    if cls is None:
        out[table] = value
    else:
        out[table] = {**out.get(table, {}), cls: value}
    return out


def tune_temperature(
    scorer: CandidateScorer, base: FusionParams, order: list[str],
    grid: Mapping[str, list[float]],
    initial: Mapping[str, Any],
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """The temperature search (module docstring): the tuned overrides and every step."""
    params: dict[str, Any] = copy_params(initial)
    steps: list[dict[str, Any]] = []
    tables = [t for t in PER_CLASS_TEMPERATURE if t in grid]
    for cls in order:
        if scorer.npos[cls] == 0 or not scorer.has_detections(cls):
            steps.append({"class": cls, "skipped": "no GT" if scorer.npos[cls] == 0
                          else "no detections"})
            continue
        for table in tables:
            current = base.class_value(table, cls) if table not in params or cls not in params[
                table] else float(params[table][cls])
            best_ap = scorer.class_ap(params, cls)
            best = current
            tried = [[current, best_ap]]
            for v in grid[table]:
                if v == current:
                    continue
                ap = scorer.class_ap(_with(params, table, cls, v), cls)
                tried.append([v, ap])
                if ap > best_ap:
                    best, best_ap = v, ap
            params = _with(params, table, cls, best)
            steps.append({"class": cls, "param": table, "value": best, "ap": best_ap,
                          "start": current, "tried": tried})
            log.info("calibrate %s %s[%s] = %s (AP %.4f)", scorer.method, table, cls, best,
                     best_ap)
    if "w" in grid:
        current = base.w
        best_ap = scorer.mean_ap(params)
        best = current
        tried = [[current, best_ap]]
        for v in grid["w"]:
            if v == current:
                continue
            ap = scorer.mean_ap(_with(params, "w", None, v))
            tried.append([v, ap])
            if ap > best_ap:
                best, best_ap = v, ap
        params = _with(params, "w", None, best)
        steps.append({"class": None, "param": "w", "value": best, "mean_ap": best_ap,
                      "start": current, "tried": tried})
    return params, steps


def tune_linear(
    scorer: CandidateScorer, base: FusionParams, order: list[str],
    grid: Mapping[str, Any],
    initial: Mapping[str, Any],
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """The linear-factor hill-climb (module docstring): the tuned overrides and steps."""
    params: dict[str, Any] = copy_params(initial)
    steps: list[dict[str, Any]] = []
    step = float(grid["factor_step"])
    lo, hi = float(grid["factor_min"]), float(grid["factor_max"])
    for cls in order:
        if scorer.npos[cls] == 0 or not scorer.has_detections(cls):
            steps.append({"class": cls, "skipped": "no GT" if scorer.npos[cls] == 0
                          else "no detections"})
            continue
        start = base.class_value("factor", cls)
        cur, best_ap = start, scorer.class_ap(params, cls)
        tried = [[cur, best_ap]]

        for direction in (1.0, -1.0):
            moved = False
            for _ in range(int(grid["max_steps"])):
                nxt = round(cur + direction * step, 6)
                if not (lo <= nxt <= hi) or nxt <= 0:
                    break
                ap = scorer.class_ap(_with(params, "factor", cls, nxt), cls)
                tried.append([nxt, ap])
                if not ap > best_ap:
                    break
                cur, best_ap, moved = nxt, ap, True
            if moved:  # climbed up: the reference does not try the other direction
                break
        params = _with(params, "factor", cls, cur)
        steps.append({"class": cls, "param": "factor", "value": cur, "ap": best_ap,
                      "start": start, "tried": tried})
        log.info("calibrate %s factor[%s] = %s (AP %.4f)", scorer.method, cls, cur, best_ap)
    return params, steps


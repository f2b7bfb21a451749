"""Calibration of the late-fusion parameters: greedy, class by class, on a split's LCA0 AP.

The paper (lt3d_reference.md section 8) tunes the per-class temperature tau_c and prior p(c)
"greedily on val, class by class in order of cardinality, maximising that class's AP", and
grid-searches w; the reference code (section 4b) hill-climbs a per-class linear factor with step
0.1. :func:`calibrate` does both, by the preset's ``calibration`` rule:

- ``temperature`` (``mmlf``, ``agreement-only``): for each class, most train-split annotations
  first, ``tau_2d[c]`` over its grid, then ``prior[c]`` over its grid (each keeping the value that
  maximises the class's LCA0 AP, the current value winning ties); then the global ``w`` over its
  grid, maximising the mean LCA0 AP over all classes.
- ``linear`` (``mmlf-reference``): for each class in the same order, the reference tuning's 1-D
  hill-climb on ``factor[c]`` from the preset's value: +step while the AP improves, else -step
  while it improves. Unlike the reference, every candidate is fused from the unchanged inputs
  (the reference fuses each iteration on top of the previous one's scores), with the other
  classes' factors at their current values and the multi-camera maximum kept.

Grids are data (``data/calibration.toml``) and may be overridden. The inputs (LiDAR and camera
cache entries, the sensors, the split's GT) are read once and never modified; each candidate is
fused in memory from them. Projection and matching depend on none of the tuned parameters
(tau, p, factor, w), so they are done once per split and a candidate only re-applies the
library's score rules (:func:`lt3d.fusion.late_fusion.fuse_sample`) to the stored matches; other
candidates go through :func:`lt3d.fusion.fuse`. A per-class step re-scores only the samples
holding a LiDAR or 2D detection of that class (fusion is per sample and a fused box takes the
LiDAR or the 2D class, so the class's fused boxes are exactly those) and scores only that class,
at LCA0 (the tests check both shortcuts against a full fusion and evaluation). A final check
compares the All mAP (LCA0) of the calibrated and uncalibrated parameters on the split:
calibration that would lower it (tuning one class can move another class's boxes, through the
best-camera choice) is rejected: the artifact says so and its ``params`` are empty.

The result is a versioned JSON artifact ``<store>/calibration/<key>.json`` (written atomically;
the key hashes the method and its preset, the input keys, the dataset fingerprint, the splits,
the grids and the evaluation preset). A second call with the same inputs reads it (``cached``).
Its ``params`` are overrides for :func:`lt3d.fusion.fuse` or ``run_fuse(..., calibration=KEY)``.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import time
import tomllib
import uuid
from collections.abc import Mapping
from dataclasses import dataclass, replace
from datetime import UTC, datetime
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pyarrow as pa
import pyarrow.compute as pc

import lt3d
from lt3d.detections.cache import CacheEntry, DetectionCache, canonical_json
from lt3d.errors import InputError, UnknownName
from lt3d.fusion import api
from lt3d.fusion.api import fuse
from lt3d.fusion.late_fusion import fuse_sample
from lt3d.fusion.match import SampleMatch, camera_order, match_sample
from lt3d.fusion.params import FusionParams, resolve_params
from lt3d.geometry.camera import CameraBatch
from lt3d.io.store import Dataset, Store
from lt3d.metrics.evaluate import EvalResult, evaluate_boxes
from lt3d.metrics.inputs import SplitGT, boxes_from_detections, load_split_gt
from lt3d.metrics.presets import EvalPreset
from lt3d.metrics.presets import load_preset as load_eval_preset
from lt3d.typing import NDArrayF64, NDArrayI64

log = logging.getLogger(__name__)

CALIBRATION_VERSION = 1
"""Version of the algorithm and of the artifact's layout (part of the key)."""

SCHEMA = "lt3d.calibration"
_KEY_CHARS = frozenset("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789._-")
_PER_CLASS_TEMPERATURE = ("tau_2d", "tau_3d", "prior")


def default_grid(calibration: str) -> dict[str, Any]:
    """The shipped grid of a calibration rule (``temperature`` or ``linear``)."""
    text = resources.files("lt3d.fusion").joinpath("data", "calibration.toml").read_text()
    doc = tomllib.loads(text)
    if calibration not in doc:
        raise UnknownName(f"no calibration grid for {calibration!r}")
    return dict(doc[calibration])


def _check_grid(calibration: str, grid: Mapping[str, Any]) -> dict[str, Any]:
    origin = "calibration grid"
    out: dict[str, Any] = {}
    if calibration == "temperature":
        allowed = (*_PER_CLASS_TEMPERATURE, "w")
        for k, v in grid.items():
            if k not in allowed:
                raise InputError(f"expected grid keys of {list(allowed)}, got {k!r}",
                                 file=origin, field=k)
            if not isinstance(v, list | tuple) or not v or not all(
                isinstance(x, int | float) and not isinstance(x, bool) and np.isfinite(x)
                for x in v
            ):
                raise InputError(f"expected a non-empty list of numbers, got {v!r}",
                                 file=origin, field=k)
            out[k] = [float(x) for x in v]
    else:
        need = {"factor_step": float, "factor_min": float, "factor_max": float, "max_steps": int}
        for k in grid:
            if k not in need:
                raise InputError(f"expected grid keys of {sorted(need)}, got {k!r}",
                                 file=origin, field=k)
        for k, typ in need.items():
            v = grid.get(k)
            if isinstance(v, bool) or not isinstance(v, int | float) or (
                typ is int and not isinstance(v, int)
            ):
                raise InputError(f"expected a number, got {v!r}", file=origin, field=k)
            out[k] = typ(v)
        if not out["factor_step"] > 0 or not 0 <= out["factor_min"] <= out["factor_max"]:
            raise InputError("expected factor_step > 0 and 0 <= factor_min <= factor_max",
                             file=origin, field="factor_step")
    return out


@dataclass(frozen=True)
class CalibrationResult:
    """A calibration artifact.

    Attributes:
        key: the artifact's key (``<method>-<16 hex>``).
        path: its JSON file.
        status: ``computed`` or ``cached``.
        artifact: the whole document (see :func:`calibrate`).
    """

    key: str
    path: Path
    status: str
    artifact: Mapping[str, Any]

    @property
    def method(self) -> str:
        """The fusion method calibrated."""
        return str(self.artifact["method"])

    @property
    def params(self) -> dict[str, Any]:
        """Overrides of the method's preset (empty if the calibration was rejected)."""
        out: dict[str, Any] = json.loads(json.dumps(self.artifact["params"]))  # a deep copy
        return out

    @property
    def before(self) -> dict[str, float]:
        """All/Many/Medium/Few mAP (LCA0) of the uncalibrated method on the tuned split."""
        return dict(self.artifact["before"])

    @property
    def after(self) -> dict[str, float]:
        """The same with the calibrated parameters (as tuned; see ``accepted``)."""
        return dict(self.artifact["after"])


def _calibration_dir(store: Store) -> Path:
    return store.root / "calibration"


def load_calibration(key: str, store: Store | str | Path | None = None) -> CalibrationResult:
    """A stored calibration artifact by key (or by the path of its JSON file).

    Raises:
        UnknownName: no such artifact.
        InputError: the file is not a calibration artifact of this version.
    """
    st = store if isinstance(store, Store) else Store(store)
    path = Path(key)
    if not (path.suffix == ".json" and path.is_file()):
        if not key or not set(key) <= _KEY_CHARS:
            raise UnknownName(f"no calibration {key!r}")
        path = _calibration_dir(st) / f"{key}.json"
        if not path.is_file():
            raise UnknownName(f"no calibration {key!r} in store {st.root}")
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise InputError(f"cannot read calibration artifact: {exc}", file=str(path)) from None
    if not isinstance(doc, dict) or doc.get("schema") != SCHEMA:
        raise InputError(f"expected a {SCHEMA} document", file=str(path), field="schema")
    if doc.get("version") != CALIBRATION_VERSION:
        raise InputError(f"expected version {CALIBRATION_VERSION}, got {doc.get('version')!r}",
                         file=str(path), field="version")
    return CalibrationResult(str(doc["key"]), path, "cached", doc)


def _write_atomic(path: Path, doc: Mapping[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}")
    tmp.write_text(json.dumps(doc, indent=2, sort_keys=True) + "\n")
    os.replace(tmp, path)


@dataclass(frozen=True)
class FusionInputs:
    """The tables a split's fusion needs, read once (never modified).

    Attributes:
        dataset: the dataset.
        split: the evaluated split.
        lidar_entry: the LiDAR cache entry.
        camera_entry: the camera cache entry (2D, or camera 3D for ``mmf``), if any.
        lidar: its detections.
        camera: the camera detections, if any.
        sensors: the cameras' ``sensors`` rows.
        preset: the evaluation preset.
        gt: the split's GT under the preset.
    """

    dataset: Dataset
    split: str
    lidar_entry: CacheEntry
    camera_entry: CacheEntry | None
    lidar: pa.Table
    camera: pa.Table | None
    sensors: pa.Table
    preset: EvalPreset
    gt: SplitGT

    def fuse(self, method: str, params: Mapping[str, Any] | None) -> pa.Table:
        """The fused detections of the whole split."""
        return _fuse_tables(method, self.lidar, self.camera, self.camera_entry, self.sensors,
                            params)

    def evaluate(self, detections: pa.Table, preset: EvalPreset | None = None) -> EvalResult:
        """Evaluate a ``detections_3d`` table of the split (in memory)."""
        p = preset or self.preset
        sub = boxes_from_detections(detections, self.gt, p, self.lidar_entry.taxonomy,
                                    f"fused {self.lidar_entry.key}")
        return evaluate_boxes(sub.boxes, self.gt, p)


def _fuse_tables(
    method: str,
    lidar: pa.Table,
    camera: pa.Table | None,
    camera_entry: CacheEntry | None,
    sensors: pa.Table,
    params: Mapping[str, Any] | None,
) -> pa.Table:
    is2d = camera_entry is not None and camera_entry.table == "detections_2d"
    is3d = camera_entry is not None and camera_entry.table == "detections_3d"
    return fuse(method, lidar, camera if is2d else None, camera if is3d else None, sensors,
                params).detections


def load_inputs(
    dataset: str,
    split: str,
    lidar_key: str,
    camera_key: str | None,
    store: Store | str | Path | None = None,
    preset: str = "lt3d",
) -> FusionInputs:
    """Read the fusion inputs of a split and its GT once.

    Raises:
        UnknownName: an unknown dataset, key or preset.
        InputError: the LiDAR entry does not hold 3D detections.
    """
    st = store if isinstance(store, Store) else Store(store)
    ds = st.open_dataset(dataset)
    cache = DetectionCache(st)
    lidar_entry = cache.get(lidar_key)
    if lidar_entry.table != "detections_3d":
        raise InputError(f"expected LiDAR 3D detections, got {lidar_entry.table}",
                         record=lidar_key, field="lidar")
    cam_entry = cache.get(camera_key) if camera_key else None
    sensors = ds.read("sensors")
    sensors = sensors.filter(pc.field("modality") == "camera")
    p = load_eval_preset(preset)
    return FusionInputs(
        dataset=ds,
        split=split,
        lidar_entry=lidar_entry,
        camera_entry=cam_entry,
        lidar=cache.open(lidar_entry.key),
        camera=cache.open(cam_entry.key) if cam_entry else None,
        sensors=sensors,
        preset=p,
        gt=load_split_gt(ds, split, p),
    )


def group_maps(summary: Mapping[str, Any], lca: str = "LCA0") -> dict[str, float]:
    """All/Many/Medium/Few mAP of an ``lt3d`` summary at one LCA level."""
    return {g: float(v[lca]) for g, v in summary["groups"].items()}


def class_order(inputs: FusionInputs, train_split: str) -> tuple[list[str], list[int], str]:
    """The classes by decreasing annotation count in ``train_split`` (taxonomy order on ties).

    Falls back to the evaluated split when ``train_split`` is unknown, empty or has no GT.

    Returns:
        The classes, their counts and the split counted.
    """
    names = list(inputs.preset.class_names)
    counted = train_split
    try:
        gt = load_split_gt(inputs.dataset, train_split, inputs.preset).gt
    except InputError:
        gt = inputs.gt.gt
        counted = inputs.split
    if len(gt) == 0:
        gt, counted = inputs.gt.gt, inputs.split
    cls = gt.cls[gt.cls >= 0]
    counts = np.bincount(cls, minlength=len(names)) if len(cls) else np.zeros(len(names))
    order = sorted(range(len(names)), key=lambda i: (-int(counts[i]), i))
    return [names[i] for i in order], [int(counts[i]) for i in order], counted


_RESCORABLE = frozenset({"tau_2d", "tau_3d", "prior", "factor", "w"})
"""Parameters the score rules read after matching; changing only these keeps every match."""


class _Matched:
    """The split's LiDAR boxes matched once to the 2D detections (as ``fuse`` does).

    The projection, gates and assignment depend on none of :data:`_RESCORABLE`, so a candidate
    only re-applies the score rules (:func:`lt3d.fusion.late_fusion.fuse_sample`, the library's
    own) sample by sample on the stored matches.
    """

    def __init__(self, base: FusionParams, lidar: pa.Table, camera_2d: pa.Table,
                 sensors: pa.Table) -> None:
        p = base
        self.tokens = api._strings(lidar, "sample_token")
        self.cls3 = api._strings(lidar, "class_name")
        self.s3 = api._floats(lidar, "score")
        self.l3 = api._nullable_floats(lidar, "logit", "lidar")
        boxes = api._boxes(lidar, "lidar")
        self.keep = api._gate(self.s3, p.lidar_score_gate, p.lidar_score_threshold)
        s2_all = api._floats(camera_2d, "score")
        l2_all = api._nullable_floats(camera_2d, "logit", "camera_2d")
        keep2 = api._gate(s2_all, p.camera_score_gate, p.camera_score_threshold)
        c2d = camera_2d.filter(pa.array(keep2))
        tok2 = api._strings(c2d, "sample_token")
        ch2 = api._strings(c2d, "channel")
        self.cls2 = api._strings(c2d, "class_name")
        self.s2 = s2_all[keep2]
        self.l2 = l2_all[keep2]
        xyxy2 = np.column_stack(
            [api._floats(c2d, f) for f in ("x1_px", "y1_px", "x2_px", "y2_px")]
        ).reshape(-1, 4)
        cams = sensors.filter(sensors.column("camera_intrinsic").is_valid())
        batch = CameraBatch.from_columns(cams) if cams.num_rows else None
        cam_ch = api._strings(cams, "channel")
        cam_groups = api._groups(api._strings(cams, "sample_token"))
        det_groups = api._groups(tok2)
        none = np.zeros(0, dtype=np.int64)
        self.samples: dict[str, tuple[NDArrayI64, SampleMatch, NDArrayI64]] = {}
        for sample, rows_all in api._groups(self.tokens).items():
            rows = rows_all[self.keep[rows_all]]
            if rows.size == 0:
                continue
            crow = cam_groups.get(sample, none)
            crow = crow[camera_order([str(c) for c in cam_ch[crow]])]
            slot = {str(c): i for i, c in enumerate(cam_ch[crow])}
            drow = det_groups.get(sample, none)
            cam_of_det = np.array([slot[str(c)] for c in ch2[drow]], dtype=np.int64)
            batch_s = api._subset_batch(batch, crow) if batch is not None and crow.size else None
            m = match_sample(boxes.subset(rows), self.cls3[rows], batch_s, cam_of_det,
                             xyxy2[drow], self.cls2[drow], p)
            self.samples[sample] = (rows, m, drow)

    def rescore(self, params: FusionParams, samples: list[str] | None = None
                ) -> tuple[NDArrayF64, npt.NDArray[np.object_]]:
        """Fused score and class of every LiDAR row (rows of other samples: unchanged)."""
        score = self.s3.copy()
        cls = self.cls3.astype(object)
        for sample in self.samples if samples is None else samples:
            if sample not in self.samples:
                continue
            rows, m, drow = self.samples[sample]
            f = fuse_sample(m, self.cls3[rows], self.s3[rows], self.l3[rows], self.cls2[drow],
                            self.s2[drow], self.l2[drow], params)
            score[rows] = f.score
            cls[rows] = f.class_name
        return score, cls


class _Scorer:
    """Scores candidate parameters: one class's LCA0 AP, or the mean LCA0 AP of all classes.

    Candidates that change only :data:`_RESCORABLE` parameters of a late-fusion method re-score
    the stored matches (:class:`_Matched`); any other candidate is fused by :func:`fuse`.
    """

    def __init__(self, method: str, inputs: FusionInputs,
                 overrides: Mapping[str, Any] | None = None) -> None:
        self.method = method
        self.inputs = inputs
        self.base = resolve_params(method, overrides)
        self.lca0 = replace(inputs.preset, lca_levels=(0,))
        self.candidates = 0
        gt_cls = inputs.gt.gt.cls
        self.npos = {c: int((gt_cls == i).sum()) for i, c in enumerate(inputs.preset.class_names)}
        self._subsets: dict[str, tuple[pa.Table, pa.Table | None, pa.Table]] = {}
        self._class_samples: dict[str, list[str]] = {}
        self.same_taxonomy = inputs.lidar_entry.taxonomy == inputs.preset.taxonomy and (
            inputs.camera_entry is None or inputs.camera_entry.taxonomy == inputs.preset.taxonomy
        )
        self.matched: _Matched | None = None
        cam = inputs.camera
        if (self.same_taxonomy and self.base.method == "late" and cam is not None
                and inputs.camera_entry is not None
                and inputs.camera_entry.table == "detections_2d"):
            # The split-order table boxes_from_detections builds, so box i is LiDAR row i.
            index = {t: i for i, t in enumerate(inputs.gt.sample_tokens)}
            tokens = inputs.lidar.column("sample_token").to_pylist()
            if all(t in index for t in tokens):
                sample = np.array([index[t] for t in tokens], dtype=np.int64)
                det = inputs.lidar.column("detection_index").to_numpy()
                lidar = inputs.lidar.take(pa.array(np.lexsort((det, sample))))
                boxes = boxes_from_detections(lidar, inputs.gt, self.lca0,
                                              inputs.lidar_entry.taxonomy, "lidar").boxes
                if len(boxes) == lidar.num_rows:
                    self.boxes = boxes
                    self.matched = _Matched(self.base, lidar, cam, inputs.sensors)
                    self.code = {c: i for i, c in enumerate(self.lca0.class_names)}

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
        return bool(self._subset(cls)[0].num_rows > 0)

    def class_ap(self, params: Mapping[str, Any], cls: str) -> float:
        self.candidates += 1
        idx = self.lca0.class_names.index(cls)
        if self._fast(params):
            assert self.matched is not None
            score, names = self.matched.rescore(resolve_params(self.method, params),
                                                self._samples(cls))
            mask = self.matched.keep & (names == cls)
            boxes = replace(self.boxes, score=score,
                            cls=np.full(len(score), idx, dtype=np.int64)).subset(mask)
        else:
            lidar, camera, sensors = self._subset(cls)
            fused = _fuse_tables(self.method, lidar, camera, self.inputs.camera_entry, sensors,
                                 params)
            if self.same_taxonomy:
                fused = fused.filter(pc.field("class_name") == cls)
            sub = boxes_from_detections(fused, self.inputs.gt, self.lca0,
                                        self.inputs.lidar_entry.taxonomy, "fused detections")
            boxes = sub.boxes.subset(sub.boxes.cls == idx)
        res = evaluate_boxes(boxes, self.inputs.gt, self.lca0)
        return float(res.summary["mean_dist_aps"][cls])

    def mean_ap(self, params: Mapping[str, Any]) -> float:
        self.candidates += 1
        if self._fast(params):
            assert self.matched is not None
            score, names = self.matched.rescore(resolve_params(self.method, params))
            code = np.array([self.code[str(c)] for c in names], dtype=np.int64)
            boxes = replace(self.boxes, score=score, cls=code).subset(self.matched.keep)
            res = evaluate_boxes(boxes, self.inputs.gt, self.lca0)
        else:
            res = self.inputs.evaluate(self.inputs.fuse(self.method, params), self.lca0)
        return float(res.summary["mean_ap"])


def _copy(params: Mapping[str, Any]) -> dict[str, Any]:
    return {k: dict(v) if isinstance(v, Mapping) else v for k, v in params.items()}


def _with(params: Mapping[str, Any], table: str, cls: str | None, value: float) -> dict[str, Any]:
    out = _copy(params)
    if cls is None:
        out[table] = value
    else:
        out[table] = {**out.get(table, {}), cls: value}
    return out


def _tune_temperature(
    scorer: _Scorer, base: FusionParams, order: list[str], grid: Mapping[str, list[float]],
    initial: Mapping[str, Any],
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    params: dict[str, Any] = _copy(initial)
    steps: list[dict[str, Any]] = []
    tables = [t for t in _PER_CLASS_TEMPERATURE if t in grid]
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


def _tune_linear(
    scorer: _Scorer, base: FusionParams, order: list[str], grid: Mapping[str, Any],
    initial: Mapping[str, Any],
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    params: dict[str, Any] = _copy(initial)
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


def calibration_key(
    method: str,
    inputs: FusionInputs,
    train_split: str,
    grid: Mapping[str, Any],
    params: Mapping[str, Any] | None = None,
) -> tuple[str, dict[str, Any]]:
    """The artifact key and the facts it hashes (``params``: the fixed overrides, if any)."""
    base = resolve_params(method, params)
    p = inputs.preset
    facts = {
        "calibration_version": CALIBRATION_VERSION,
        "method": method,
        "fusion_preset": {"name": base.name, "version": base.version,
                          "config_hash": base.config_hash()},
        "dataset": {"name": inputs.dataset.name, "fingerprint": inputs.dataset.fingerprint},
        "split": inputs.split,
        "train_split": train_split,
        "lidar": inputs.lidar_entry.key,
        "camera": inputs.camera_entry.key if inputs.camera_entry else None,
        "grid": dict(grid),
        "eval_preset": {"name": p.name, "version": p.version, "config_hash": p.config_hash()},
    }
    if params:
        facts["params"] = json.loads(canonical_json(dict(params)))
    digest = hashlib.sha256(canonical_json(facts).encode()).hexdigest()[:16]
    return f"{method}-{digest}", facts


def calibrate(
    method: str,
    dataset: str,
    split: str,
    lidar_key: str,
    camera_key: str,
    store: Store | str | Path | None = None,
    *,
    grid: Mapping[str, Any] | None = None,
    train_split: str = "mini_train",
    inputs: FusionInputs | None = None,
    params: Mapping[str, Any] | None = None,
) -> CalibrationResult:
    """Calibrate a late-fusion method's per-class parameters on ``split`` (module docstring).

    Args:
        method: a late-fusion preset (``mmlf``, ``agreement-only``: temperature calibration;
            ``mmlf-reference``: linear factors).
        dataset: the dataset.
        split: the tuned (and evaluated) split.
        lidar_key: cache key of the LiDAR 3D detections of ``split``.
        camera_key: cache key of the 2D detections of ``split``.
        store: the store.
        grid: the search grid (default: ``data/calibration.toml`` for the preset's rule).
        train_split: the split whose annotation counts order the classes.
        inputs: the inputs already loaded by :func:`load_inputs` (must match the other args).
        params: fixed overrides of the preset (e.g. ``{"w": 0.5}``) the tuning starts from and
            keeps; they are part of the key and of the artifact's ``params``.

    Returns:
        The artifact: ``params`` (overrides of the preset), ``steps`` (every value tried and its
        AP), ``order`` and ``counts``, ``before``/``after`` (All/Many/Medium/Few mAP at LCA0 on
        ``split``), ``accepted``, ``runtime_s``, ``candidates`` (parameter sets scored) and the
        keyed facts.

    Raises:
        InputError: not a late-fusion method, a bad grid, a missing camera entry.
        UnknownName: an unknown method, dataset or key.
    """
    t0 = time.perf_counter()
    overrides = _copy(params or {})
    base = resolve_params(method, overrides)
    if base.method != "late":
        raise InputError(f"expected a late-fusion method to calibrate, got {method!r}",
                         field="method")
    g = _check_grid(base.calibration, grid if grid is not None else default_grid(
        base.calibration))
    st = store if isinstance(store, Store) else Store(store)
    if inputs is None:
        inputs = load_inputs(dataset, split, lidar_key, camera_key, st)
    if inputs.camera_entry is None or inputs.camera_entry.table != "detections_2d":
        raise InputError("expected a 2D detections entry to calibrate with", record=camera_key,
                         field="camera")
    if load_eval_preset("lt3d").taxonomy != base.taxonomy:
        raise InputError(f"expected the fusion taxonomy {base.taxonomy} to be evaluated",
                         field="taxonomy")
    key, facts = calibration_key(method, inputs, train_split, g, overrides)
    path = _calibration_dir(st) / f"{key}.json"
    if path.is_file():
        found = load_calibration(str(path), st)
        log.info("%s: cached", key)
        return CalibrationResult(key, path, "cached", found.artifact)
    # The full fusion first: it validates the inputs (``fuse``'s errors) before any shortcut.
    before = group_maps(inputs.evaluate(inputs.fuse(method, overrides or None)).summary)
    order, counts, counted = class_order(inputs, train_split)
    scorer = _Scorer(method, inputs, overrides)
    if base.calibration == "temperature":
        tuned, steps = _tune_temperature(scorer, base, order, g, overrides)
    else:
        tuned, steps = _tune_linear(scorer, base, order, g, overrides)
    after = group_maps(inputs.evaluate(inputs.fuse(method, tuned)).summary)
    accepted = not after["All"] < before["All"]
    doc = {
        "schema": SCHEMA,
        "version": CALIBRATION_VERSION,
        "key": key,
        **facts,
        "order": order,
        "counts": dict(zip(order, counts, strict=True)),
        "counted_split": counted,
        "tuned_params": tuned,
        "params": tuned if accepted else overrides,
        "fused_config_hash": resolve_params(method, tuned if accepted else overrides or None
                                            ).config_hash(),
        "accepted": accepted,
        "before": before,
        "after": after,
        "steps": steps,
        "candidates": scorer.candidates,
        "runtime_s": time.perf_counter() - t0,
        "lt3d_version": lt3d.__version__,
        "created_at": datetime.now(UTC).isoformat(timespec="seconds"),
    }
    _write_atomic(path, doc)
    log.info("%s: computed (All mAP %.4f -> %.4f, %d candidates, %.1f s)", key, before["All"],
             after["All"], scorer.candidates, doc["runtime_s"])
    return CalibrationResult(key, path, "computed", doc)

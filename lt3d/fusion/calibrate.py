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
(tau, p, factor, w), so they are done once per split (:func:`lt3d.fusion.api.prepare_late`) and
a candidate only re-applies the library's score rules (:func:`lt3d.fusion.api.fuse_late`) to the
stored matches; other candidates go through :func:`lt3d.fusion.fuse`. A per-class step
re-scores only the LiDAR boxes of that class or matched to a 2D detection of it (a fused box
takes the LiDAR or a matched 2D class, so the class's fused boxes are among those) and scores
only that class against that class's GT, at LCA0 (the tests check these shortcuts against a
full fusion and evaluation). A final check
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
import time
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, replace
from datetime import UTC, datetime
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

import lt3d
from lt3d.detections.cache import CacheEntry, DetectionCache, canonical_json
from lt3d.errors import InputError, UnknownName
from lt3d.fusion import api
from lt3d.fusion.api import fuse
from lt3d.fusion.params import FusionParams, resolve_params
from lt3d.io.parquet import read_columns
from lt3d.io.store import Dataset, Store, in_split, write_json_atomic
from lt3d.metrics.boxes import EvalBoxes
from lt3d.metrics.curves import MetricData, calc_ap, metric_data
from lt3d.metrics.evaluate import EvalResult, evaluate_boxes, filter_boxes, tp_errors
from lt3d.metrics.inputs import SplitGT, boxes_from_detections, load_split_gt
from lt3d.metrics.matching import IGNORED, TP, greedy_match, processing_order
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




def _cached(path: Path, store: Store) -> CalibrationResult | None:
    """The stored artifact at ``path``, or None (absent, or damaged: then reported)."""
    if not path.is_file():
        return None
    try:
        found = load_calibration(str(path), store)
    except InputError as exc:
        log.warning("%s; computing it again", exc)
        return None
    log.info("%s: cached", found.key)
    return CalibrationResult(found.key, path, "cached", found.artifact)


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


def _split_class_counts(
    dataset: Dataset, split: str, preset: EvalPreset
) -> tuple[NDArrayI64, int]:
    """Annotations per evaluated class in a split, and the number of GT boxes.

    What ``load_split_gt(dataset, split, preset).gt`` gives, reading only two columns.

    Raises:
        InputError: where ``load_split_gt`` would (no sample in the split, a sample without a
            LIDAR_TOP pose, an annotation with several attributes, an unreadable table).
    """
    names = list(preset.class_names)
    if (dataset.manifest.get("warnings") or {}).get("annotations_with_several_attributes"):
        gt = load_split_gt(dataset, split, preset).gt  # its attribute check
        cls = gt.cls[gt.cls >= 0]
        return np.bincount(cls, minlength=len(names)).astype(np.int64), len(gt)
    samples = dataset.read("samples")
    samples = samples.filter(in_split(samples.column("splits"), split))
    if samples.num_rows == 0:
        raise InputError(f"no sample of dataset {dataset.name!r} is in split {split!r}",
                         field="split")
    ego = np.column_stack(
        [samples.column(c).to_numpy() for c in ("ego_tx_m", "ego_ty_m", "ego_tz_m")]
    )
    if np.isnan(ego).any():
        raise InputError("sample has no LIDAR_TOP key-frame ego pose", field="lidar_token")
    class_col = f"class_{preset.taxonomy.replace('-', '_')}"
    table = read_columns(dataset.table_path("annotations"), "annotations",
                         ["sample_token", class_col], dictionary=["sample_token", class_col])
    counts = np.zeros(len(names), dtype=np.int64)
    n_gt = 0
    values = pa.array(names, type=pa.string())
    tokens = samples.column("sample_token")
    for tok, cls in zip(table.column("sample_token").chunks, table.column(class_col).chunks,
                        strict=True):
        in_split_ = _positions(tok, tokens) >= 0
        valid = np.asarray(cls.is_valid().to_numpy(zero_copy_only=False), dtype=bool)
        n_gt += int((in_split_ & valid).sum())
        code = _positions(cls, values)
        code = code[in_split_ & (code >= 0)]
        counts += np.bincount(code, minlength=len(names))
    return counts, n_gt


def _positions(chunk: pa.Array, values: pa.Array | pa.ChunkedArray) -> NDArrayI64:
    """Per row of a string chunk (dictionary-encoded or not): its index in ``values``, or -1."""
    if isinstance(chunk.type, pa.DictionaryType):
        pos = pc.index_in(chunk.dictionary, value_set=values).fill_null(-1)
        lut = np.append(pos.to_numpy(zero_copy_only=False).astype(np.int64), -1)
        idx = chunk.indices.fill_null(len(chunk.dictionary)).to_numpy(zero_copy_only=False)
        return np.asarray(lut[idx], dtype=np.int64)
    pos = pc.index_in(chunk.cast(pa.string()), value_set=values).fill_null(-1)
    return np.asarray(pos.to_numpy(zero_copy_only=False), dtype=np.int64)


def class_order(inputs: FusionInputs, train_split: str) -> tuple[list[str], list[int], str]:
    """The classes by decreasing annotation count in ``train_split`` (taxonomy order on ties).

    Falls back to the evaluated split when ``train_split`` is unknown, empty or has no GT.

    Returns:
        The classes, their counts and the split counted.
    """
    names = list(inputs.preset.class_names)
    counted = train_split
    try:
        counts, n_gt = _split_class_counts(inputs.dataset, train_split, inputs.preset)
    except InputError:
        counts, n_gt = np.zeros(len(names), dtype=np.int64), 0
    if n_gt == 0:
        counted = inputs.split
        cls = inputs.gt.gt.cls[inputs.gt.gt.cls >= 0]
        counts = np.bincount(cls, minlength=len(names)).astype(np.int64)
    order = sorted(range(len(names)), key=lambda i: (-int(counts[i]), i))
    return [names[i] for i in order], [int(counts[i]) for i in order], counted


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


class _Scorer:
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
                found = set(pc.unique(inp.lidar.column("class_name")).to_pylist())
                if inp.camera is not None:
                    cam = inp.camera.filter(pc.is_in(
                        inp.camera.column("sample_token"),
                        value_set=pc.unique(inp.lidar.column("sample_token"))))
                    found |= set(pc.unique(cam.column("class_name")).to_pylist())
                self._present = found
        return cls in self._present

    def class_ap(self, params: Mapping[str, Any], cls: str) -> float:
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
            score, code = self.matched.rescore(resolve_params(self.method, params))
            boxes = replace(self.boxes, score=score, cls=self.code[code]).subset(
                self.matched.keep)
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
    dataset: Dataset,
    split: str,
    lidar_entry: CacheEntry,
    camera_entry: CacheEntry | None,
    preset: EvalPreset,
    train_split: str,
    grid: Mapping[str, Any],
    params: Mapping[str, Any] | None = None,
) -> tuple[str, dict[str, Any]]:
    """The artifact key and the facts it hashes (``params``: the fixed overrides, if any).

    Only manifests and presets go in: a cached calibration is found without reading any table.
    """
    base = resolve_params(method, params)
    p = preset
    facts = {
        "calibration_version": CALIBRATION_VERSION,
        "method": method,
        "fusion_preset": {"name": base.name, "version": base.version,
                          "config_hash": base.config_hash()},
        "dataset": {"name": dataset.name, "fingerprint": dataset.fingerprint},
        "split": split,
        "train_split": train_split,
        "lidar": lidar_entry.key,
        "camera": camera_entry.key if camera_entry else None,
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
    force: bool = False,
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
        force: recompute even when the artifact is stored.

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
    if inputs is not None:
        ds, lidar_entry, cam_entry = inputs.dataset, inputs.lidar_entry, inputs.camera_entry
        eval_preset = inputs.preset
    else:  # the manifests only, until the key is known not to be cached
        ds = st.open_dataset(dataset)
        cache = DetectionCache(st)
        lidar_entry = cache.get(lidar_key)
        if lidar_entry.table != "detections_3d":
            raise InputError(f"expected LiDAR 3D detections, got {lidar_entry.table}",
                             record=lidar_key, field="lidar")
        cam_entry = cache.get(camera_key) if camera_key else None
        eval_preset = load_eval_preset("lt3d")
    if cam_entry is None or cam_entry.table != "detections_2d":
        raise InputError("expected a 2D detections entry to calibrate with", record=camera_key,
                         field="camera")
    if load_eval_preset("lt3d").taxonomy != base.taxonomy:
        raise InputError(f"expected the fusion taxonomy {base.taxonomy} to be evaluated",
                         field="taxonomy")
    key, facts = calibration_key(method, ds, split, lidar_entry, cam_entry, eval_preset,
                                 train_split, g, overrides)
    path = _calibration_dir(st) / f"{key}.json"
    found = None if force else _cached(path, st)
    if found is not None:
        return found
    with st.lock("calibration", key):  # one writer per key; a waiter then finds it cached
        found = None if force else _cached(path, st)
        if found is not None:
            return found
        if inputs is None:
            inputs = load_inputs(dataset, split, lidar_key, camera_key, st)
        # The full fusion first: it validates the inputs (``fuse``'s errors) before any shortcut.
        prepared: tuple[pa.Table, api.LateData] | None = None
        if inputs.camera is not None:
            # What ``inputs.fuse`` does, keeping the matches for the search and the final fusion.
            lidar = api._conform(inputs.lidar, "detections_3d", "lidar")
            api._finite(lidar, ("score",), "lidar")
            camera = api._conform(inputs.camera, "detections_2d", "camera_2d")
            prepared = (lidar, api.prepare_late(lidar, camera, inputs.sensors, base))
            fused = api.fuse_prepared(prepared[0], prepared[1], base).detections
        else:
            fused = inputs.fuse(method, overrides or None)
        before = group_maps(inputs.evaluate(fused).summary)
        order, counts, counted = class_order(inputs, train_split)
        scorer = _Scorer(method, inputs, overrides, prepared)
        if base.calibration == "temperature":
            tuned, steps = _tune_temperature(scorer, base, order, g, overrides)
        else:
            tuned, steps = _tune_linear(scorer, base, order, g, overrides)
        if prepared is not None:  # the tuned parameters change no match
            fused = api.fuse_prepared(prepared[0], prepared[1], resolve_params(method, tuned))
            after = group_maps(inputs.evaluate(fused.detections).summary)
        else:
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
        write_json_atomic(path, doc)
        log.info("%s: computed (All mAP %.4f -> %.4f, %d candidates, %.1f s)", key, before["All"],
                 after["All"], scorer.candidates, doc["runtime_s"])
        return CalibrationResult(key, path, "computed", doc)

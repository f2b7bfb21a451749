"""Calibration on an Argoverse 2 dataset: candidates scored with AV2's own per-class AP.

:func:`lt3d.fusion.calibrate.calibrate` of an ``av2-lt3d`` late-fusion method (``mmlf-av2``)
scores its candidates with an AV2 preset (default ``av2-lt3d``) instead of the nuScenes-style
``lt3d`` kernels: a class's AP is :func:`lt3d.metrics.av2.official.evaluate_av2`'s ``AP`` of that
category (3D centre distance, first-picker assignment, the cap of detections per sweep and
category, ROI from the logs' maps, VOC-envelope AP over 101 recalls, the mean over the
thresholds 0.5 / 1 / 2 / 4 m, within the preset's range), and the global ``w`` step maximises
its average AP over the categories. The fused boxes go to their sweeps' ego frames as
``lt3d evaluate --preset av2-lt3d`` takes them (:func:`lt3d.detections.formats.av2.av2_table`),
against the split's GT of the ingested dataset (``<dataset>/av2/annotations.parquet``).

The shortcut (the tests check it against ``evaluate_av2`` on the whole fused table): av2's
evaluation is per category throughout (the cap, the assignment and the AP of a category read
only that category's boxes, the ROI only each box's own vertices), so a class's AP is
``evaluate_av2`` of that class's fused rows and GT alone. Late fusion keeps the LiDAR box of
each kept row and changes only its score and class, and the tuned parameters change no match
(:class:`lt3d.fusion.calibration_search._Matched`): the LiDAR boxes are taken to the ego frame
once, in the order :func:`av2_table` puts a fused table in (sample, then ``detection_index``,
which fusion keeps), and a candidate re-scores the rows its class can touch and evaluates them.

Before / after (the acceptance check): the average AP (``All``) and, where the train logs give
them, the Many / Medium / Few means of the official per-category AP (groups from the
``train_split`` logs' box counts, :func:`lt3d.metrics.av2.hierarchy.av2_groups`).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from lt3d.detections.cache import CacheEntry
from lt3d.fusion import api
from lt3d.fusion.calibration_inputs import fuse_tables, open_entries
from lt3d.fusion.calibration_search import _Matched, detected_classes
from lt3d.fusion.params import resolve_params
from lt3d.io.store import Dataset, Store
from lt3d.metrics.av2.config import Av2Preset, load_av2_preset
from lt3d.metrics.av2.official import AVERAGE, Av2Result, evaluate_av2
from lt3d.metrics.av2.roi import Av2Roi
from lt3d.typing import NDArrayI64

#: The AV2 preset a calibration scores with when none is named.
DEFAULT_PRESET = "av2-lt3d"


@dataclass(frozen=True)
class Av2FusionInputs:
    """An AV2 split's fusion inputs and GT, read once (never modified).

    Attributes:
        dataset: the dataset (of ``lt3d ingest av2``).
        split: the tuned split.
        lidar_entry: the LiDAR cache entry.
        camera_entry: the 2D camera cache entry, if any.
        lidar: its detections.
        camera: the camera detections, if any.
        sensors: the cameras' ``sensors`` rows.
        preset: the AV2 evaluation preset (ROI as the preset says).
        gts: the split's GT boxes (av2's ``gts`` table, ego frame).
        roi: the logs' ROI (None with ROI filtering off).
    """

    dataset: Dataset
    split: str
    lidar_entry: CacheEntry
    camera_entry: CacheEntry | None
    lidar: pa.Table
    camera: pa.Table | None
    sensors: pa.Table
    preset: Av2Preset
    gts: pa.Table
    roi: Av2Roi | None

    def fuse(self, method: str, params: Mapping[str, Any] | None) -> pa.Table:
        """The fused detections of the whole split."""
        return fuse_tables(method, self.lidar, self.camera, self.camera_entry, self.sensors,
                           params)

    def boxes(self, detections: pa.Table) -> pa.Table:
        """A ``detections_3d`` table of the split as av2's ego-frame ``dts`` table."""
        from lt3d.detections.formats.av2 import av2_table
        from lt3d.detections.tables import Detections3D
        from lt3d.io.av2.boxes import validate_av2_boxes

        origin = f"fused {self.lidar_entry.key}"
        dets = Detections3D.from_arrow(detections, self.lidar_entry.taxonomy, origin=origin)
        return validate_av2_boxes(av2_table(dets, self.dataset), "dts", origin)

    def evaluate(self, detections: pa.Table) -> Av2Result:
        """``evaluate_av2`` of a ``detections_3d`` table of the split (no per-box tables)."""
        return self.evaluate_boxes(self.boxes(detections), self.gts)

    def evaluate_boxes(self, dts: pa.Table, gts: pa.Table) -> Av2Result:
        """``evaluate_av2`` of an ego-frame ``dts`` table against ``gts`` (no per-box tables)."""
        return evaluate_av2(dts, gts, self.preset, self.roi, dts_origin="fused detections",
                            gts_origin=f"split {self.split} of dataset {self.dataset.name}",
                            per_box=False)


def load_av2_inputs(
    dataset: str,
    split: str,
    lidar_key: str,
    camera_key: str | None,
    store: Store | str | Path | None = None,
    preset: str = DEFAULT_PRESET,
) -> Av2FusionInputs:
    """Read an AV2 split's fusion inputs, its GT and its logs' ROI once.

    Raises:
        UnknownName: an unknown dataset, key or preset.
        InputError: not an AV2 dataset, a split without logs, a LiDAR entry without 3D boxes,
            a log without its map (ROI filtering on).
    """
    from lt3d.metrics.av2.run import _split_gt

    st = store if isinstance(store, Store) else Store(store)
    ds, cache, lidar_entry, cam_entry = open_entries(st, dataset, lidar_key, camera_key)
    cfg = load_av2_preset(preset)
    gts, _, _ = _split_gt(ds, split)
    roi = None
    if cfg.eval_only_roi_instances:
        logs = sorted(pc.unique(gts.column("log_id")).to_pylist())
        roi = Av2Roi.from_store(Path(ds.path) / "av2", logs)
    sensors = ds.read("sensors")
    return Av2FusionInputs(
        dataset=ds, split=split, lidar_entry=lidar_entry, camera_entry=cam_entry,
        lidar=cache.open(lidar_entry.key), camera=cache.open(cam_entry.key) if cam_entry else None,
        sensors=sensors.filter(pc.field("modality") == "camera"), preset=cfg, gts=gts, roi=roi,
    )


def av2_class_order(inputs: Av2FusionInputs, train_split: str
                    ) -> tuple[list[str], list[int], str]:
    """The preset's categories by decreasing GT box count in ``train_split`` (preset order on ties).

    The counts of :func:`lt3d.metrics.av2.run.train_split_counts` (the ``av2-lt3d`` groups'
    counts); the evaluated split's when ``train_split`` has no log or no box.

    Returns:
        The categories, their counts and the split counted.
    """
    from lt3d.metrics.av2.run import train_split_counts

    names = list(inputs.preset.categories)
    counted = train_split
    found = train_split_counts(inputs.dataset, train_split)
    if not found or not any(found.get(c, 0) for c in names):
        counted = inputs.split
        found = _category_counts(inputs.gts)
    order = sorted(range(len(names)), key=lambda i: (-int(found.get(names[i], 0)), i))
    return [names[i] for i in order], [int(found.get(names[i], 0)) for i in order], counted


def _category_counts(gts: pa.Table) -> dict[str, int]:
    return {str(v["values"]): int(v["counts"])
            for v in pc.value_counts(gts.column("category")).to_pylist()}


def av2_groups_of(inputs: Av2FusionInputs, train_split: str) -> dict[str, str]:
    """Many / Medium / Few of each category from the ``train_split`` logs (empty: no log)."""
    from lt3d.metrics.av2.hierarchy import av2_groups
    from lt3d.metrics.av2.run import train_split_counts

    counts = train_split_counts(inputs.dataset, train_split)
    return {} if counts is None else av2_groups(counts, inputs.preset.taxonomy)


def av2_group_maps(res: Av2Result, groups: Mapping[str, str]) -> dict[str, float]:
    """``All`` (av2's average AP) and the mean AP of each non-empty Many / Medium / Few group."""
    out = {"All": float(res.metrics[AVERAGE]["AP"])}
    for g in ("Many", "Medium", "Few"):
        aps = [res.metrics[c]["AP"] for c in res.preset.categories if groups.get(c) == g]
        if aps:
            out[g] = float(np.mean(aps))
    return out


class Av2Scorer:
    """Scores candidate parameters on an AV2 split: a category's AP, or the average AP.

    The interface of :class:`lt3d.fusion.calibration_search.Scorer` (``npos``,
    ``has_detections``, ``class_ap``, ``mean_ap``, ``candidates``), with av2's metric (module
    docstring). Candidates that change only re-scorable parameters of a late fusion re-score the
    stored matches; any other candidate is fused by :func:`lt3d.fusion.fuse`.
    """

    def __init__(self, method: str, inputs: Av2FusionInputs,
                 overrides: Mapping[str, Any] | None = None,
                 prepared: tuple[pa.Table, api.LateData] | None = None) -> None:
        from lt3d.fusion.calibration_search import _RESCORABLE

        self.method = method
        self.inputs = inputs
        self.base = resolve_params(method, overrides)
        self.candidates = 0
        self._rescorable = _RESCORABLE
        counts = _category_counts(inputs.gts)
        self.npos = {c: counts.get(c, 0) for c in inputs.preset.categories}
        self._gts: dict[str, pa.Table] = {}
        self._present: set[str] | None = None
        self.matched: _Matched | None = None
        if prepared is not None and self.base.method == "late":
            lidar, data = prepared
            self.matched = _Matched(data)
            self.dts = inputs.boxes(lidar)  # the LiDAR boxes in av2_table's order
            self.position = _table_positions(lidar, inputs.lidar_entry.taxonomy,
                                             inputs.dataset)

    def _class_gts(self, cls: str) -> pa.Table:
        if cls not in self._gts:
            gts = self.inputs.gts
            self._gts[cls] = gts.filter(pc.equal(gts.column("category"), cls))
        return self._gts[cls]

    def _fast(self, params: Mapping[str, Any]) -> bool:
        return self.matched is not None and set(params) <= self._rescorable

    def _rows_table(self, rows: NDArrayI64, score: Any, category: pa.Array) -> pa.Table:
        """``dts`` of LiDAR ``rows`` with new scores and categories, in av2_table's order."""
        pos = self.position[rows]
        order = np.argsort(pos, kind="stable")
        t = self.dts.take(pa.array(pos[order]))
        t = t.set_column(t.schema.get_field_index("score"), "score",
                         pa.array(np.asarray(score, dtype=np.float64)[order], pa.float64()))
        return t.set_column(t.schema.get_field_index("category"), "category",
                            category.take(pa.array(order)))

    def has_detections(self, cls: str) -> bool:
        """Whether some sample with LiDAR rows has a LiDAR or camera detection of ``cls``."""
        if self._present is None:
            self._present = detected_classes(self.inputs.lidar, self.inputs.camera)
        return cls in self._present

    def class_ap(self, params: Mapping[str, Any], cls: str) -> float:
        """av2's AP of category ``cls`` with the candidate overrides ``params``."""
        self.candidates += 1
        if self._fast(params):
            assert self.matched is not None
            rows = self.matched.class_rows(cls)
            score, code = self.matched.rescore(resolve_params(self.method, params), rows)
            sel = np.flatnonzero(code == self.matched.code(cls))
            dts = self._rows_table(rows[sel], score[sel],
                                   pa.array(np.full(sel.size, cls, dtype=object), pa.string()))
        else:
            fused = self.inputs.fuse(self.method, params)
            dts = self.inputs.boxes(fused.filter(pc.field("class_name") == cls))
        res = self.inputs.evaluate_boxes(dts, self._class_gts(cls))
        return float(res.metrics[cls]["AP"])

    def mean_ap(self, params: Mapping[str, Any]) -> float:
        """av2's average AP over the categories with the candidate overrides ``params``."""
        self.candidates += 1
        if self._fast(params):
            assert self.matched is not None
            score, code = self.matched.rescore(resolve_params(self.method, params))
            rows = np.flatnonzero(self.matched.keep)
            book = pa.array([str(c) for c in self.matched.book], pa.string())
            dts = self._rows_table(rows, score[rows], book.take(pa.array(code[rows])))
            res = self.inputs.evaluate_boxes(dts, self.inputs.gts)
        else:
            res = self.inputs.evaluate(self.inputs.fuse(self.method, params))
        return float(res.metrics[AVERAGE]["AP"])


def _table_positions(lidar: pa.Table, taxonomy: str, dataset: Dataset) -> NDArrayI64:
    """Each LiDAR row's position in :func:`av2_table`'s order of the same table."""
    from lt3d.detections.formats.common import canonical_order
    from lt3d.detections.tables import Detections3D

    dets = Detections3D.from_arrow(lidar, taxonomy, origin="lidar")
    order = canonical_order(dets, dataset.read("samples", columns=["sample_token"]))
    pos = np.empty(order.size, dtype=np.int64)
    pos[order] = np.arange(order.size)
    return pos

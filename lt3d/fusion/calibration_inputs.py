"""The inputs of a calibration, read once: detections, cameras and GT, and the class order.

:func:`load_inputs` reads a split's LiDAR and camera cache entries, the cameras' sensors rows
and the split's GT under the evaluation preset (:class:`FusionInputs`, never modified; every
candidate is fused in memory from them); :func:`class_order` orders the classes by their
train-split annotation count.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from lt3d.detections.cache import CacheEntry, DetectionCache
from lt3d.errors import InputError
from lt3d.fusion.api import fuse
from lt3d.io.parquet import read_columns
from lt3d.io.store import Dataset, Store, in_split
from lt3d.metrics.evaluate import EvalResult, evaluate_boxes
from lt3d.metrics.inputs import SplitGT, boxes_from_detections, load_split_gt
from lt3d.metrics.presets import EvalPreset
from lt3d.metrics.presets import load_preset as load_eval_preset
from lt3d.typing import NDArrayI64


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
        return fuse_tables(method, self.lidar, self.camera, self.camera_entry, self.sensors,
                            params)

    def evaluate(self, detections: pa.Table, preset: EvalPreset | None = None) -> EvalResult:
        """Evaluate a ``detections_3d`` table of the split (in memory)."""
        p = preset or self.preset
        sub = boxes_from_detections(detections, self.gt, p, self.lidar_entry.taxonomy,
                                    f"fused {self.lidar_entry.key}")
        return evaluate_boxes(sub.boxes, self.gt, p)


def fuse_tables(
    method: str,
    lidar: pa.Table,
    camera: pa.Table | None,
    camera_entry: CacheEntry | None,
    sensors: pa.Table,
    params: Mapping[str, Any] | None,
) -> pa.Table:
    """The fused detections of ``method`` (the camera entry's kind picks 2D or 3D input)."""
    is2d = camera_entry is not None and camera_entry.table == "detections_2d"
    is3d = camera_entry is not None and camera_entry.table == "detections_3d"
    return fuse(method, lidar, camera if is2d else None, camera if is3d else None, sensors,
                params).detections


def open_entries(st: Store, dataset: str, lidar_key: str, camera_key: str | None
                 ) -> tuple[Dataset, DetectionCache, CacheEntry, CacheEntry | None]:
    """The dataset, the cache and the LiDAR (3D) and camera entries, from their manifests.

    Raises:
        InputError: the LiDAR entry does not hold 3D detections.
    """
    ds = st.open_dataset(dataset)
    cache = DetectionCache(st)
    lidar_entry = cache.get(lidar_key)
    if lidar_entry.table != "detections_3d":
        raise InputError(f"expected LiDAR 3D detections, got {lidar_entry.table}",
                         record=lidar_key, field="lidar")
    cam_entry = cache.get(camera_key) if camera_key else None
    return ds, cache, lidar_entry, cam_entry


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
    ds, cache, lidar_entry, cam_entry = open_entries(st, dataset, lidar_key, camera_key)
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


def split_class_counts(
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
        counts, n_gt = split_class_counts(inputs.dataset, train_split, inputs.preset)
    except InputError:
        counts, n_gt = np.zeros(len(names), dtype=np.int64), 0
    if n_gt == 0:
        counted = inputs.split
        cls = inputs.gt.gt.cls[inputs.gt.gt.cls >= 0]
        counts = np.bincount(cls, minlength=len(names)).astype(np.int64)
    order = sorted(range(len(names)), key=lambda i: (-int(counts[i]), i))
    return [names[i] for i in order], [int(counts[i]) for i in order], counted


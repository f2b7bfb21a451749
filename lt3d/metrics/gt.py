"""The evaluated split's GT, read from the ingested store (no compiled kernel needed).

:func:`load_split_gt` builds the GT lists as nuscenes-devkit's ``load_gt`` does. This module
imports neither numba nor the kernels, so that the evaluation can read the GT while the kernels
load in another thread (:func:`lt3d.metrics.run.run_evaluate`); :mod:`lt3d.metrics.inputs`
re-exports its names.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, overload

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from lt3d.errors import InputError
from lt3d.io.parquet import read_columns
from lt3d.io.store import Dataset, in_split
from lt3d.metrics.boxes import EvalBoxes, ego_distance
from lt3d.metrics.presets import EvalPreset
from lt3d.typing import NDArrayF64, NDArrayI64


@dataclass(frozen=True)
class SplitGT:
    """The evaluated split: its samples (in sample-table order) and their GT.

    Attributes:
        sample_tokens: (S,) tokens of the split's samples.
        ego_xyz: (S, 3) ego position at each sample's LIDAR_TOP key frame.
        gt: GT boxes of the evaluated classes, grouped by sample in table order.
        gt_tokens: (G,) annotation token of each GT box.
        gt_visibility: (G,) visibility level (None where unknown).
        racks: bike racks of the split's samples (all of them, any number of points).
    """

    sample_tokens: list[str]
    ego_xyz: NDArrayF64
    gt: EvalBoxes
    gt_tokens: Sequence[str]
    gt_visibility: list[str | None]
    racks: EvalBoxes


class LazyTokens(Sequence[str]):
    """The annotation tokens of some rows of an annotations file, read on first use."""

    def __init__(self, path: Path, rows: NDArrayI64) -> None:
        self._path = path
        self._rows = rows
        self._array: pa.Array | None = None
        self._tokens: list[str] | None = None

    def arrow(self) -> pa.Array:
        """The tokens as one Arrow string array (read once; no Python object per token)."""
        if self._array is None:
            col = read_columns(self._path, "annotations", ["annotation_token"])
            self._array = col.column("annotation_token").take(pa.array(self._rows)).combine_chunks()
        return self._array

    def _load(self) -> list[str]:
        if self._tokens is None:
            self._tokens = self.arrow().to_pylist()
        return self._tokens

    def __len__(self) -> int:
        return len(self._rows)

    @overload
    def __getitem__(self, i: int) -> str: ...
    @overload
    def __getitem__(self, i: slice) -> list[str]: ...
    def __getitem__(self, i: int | slice) -> str | list[str]:
        return self._load()[i]


def _dictionary_positions(chunk: pa.Array, values: pa.ChunkedArray | pa.Array) -> NDArrayI64:
    """Per row of a dictionary-encoded string chunk: its position in ``values``, -1 if absent."""
    pos = pc.index_in(chunk.dictionary, value_set=values).fill_null(-1)
    table = np.append(pos.to_numpy(zero_copy_only=False).astype(np.int64), -1)
    idx = chunk.indices.fill_null(len(chunk.dictionary)).to_numpy(zero_copy_only=False)
    return np.asarray(table[idx], dtype=np.int64)


def _empty_boxes() -> EvalBoxes:
    z = np.zeros(0, dtype=np.int64)
    f = np.zeros(0)
    return EvalBoxes(
        z,
        z,
        z,
        z,
        f,
        np.zeros((0, 3)),
        np.zeros((0, 3)),
        np.zeros((0, 4)),
        np.zeros((0, 2)),
        z,
        z,
        f,
    )


_GT_COLUMNS = [
    "annotation_token",
    "sample_token",
    "table_index",
    "raw_category",
    "class_nuscenes_lt3d",
    "class_nuscenes_detection",
    "tx_m",
    "ty_m",
    "tz_m",
    "length_m",
    "width_m",
    "height_m",
    "qw",
    "qx",
    "qy",
    "qz",
    "vx_m_per_s",
    "vy_m_per_s",
    "num_lidar_pts",
    "num_radar_pts",
    "visibility_level",
    "attribute_name",
    "attribute_names",
]


def load_split_gt(dataset: Dataset, split: str, preset: EvalPreset) -> SplitGT:
    """GT of a split as the devkit's ``load_gt`` builds it.

    The split's samples are those whose scene is in the split, in sample-table order; a sample's
    GT list is its annotations of an evaluated class in table order;
    ``num_pts = num_lidar_pts + num_radar_pts``; the attribute is '' when there is none.

    Raises:
        InputError: the split is empty or unknown, a sample has no LIDAR_TOP key-frame pose, or
            a GT annotation has more than one attribute.
    """
    samples = dataset.read("samples")
    samples = samples.filter(in_split(samples.column("splits"), split))
    if samples.num_rows == 0:
        raise InputError(
            f"no sample of dataset {dataset.name!r} is in split {split!r}",
            file=str(dataset.table_path("samples")),
            field="split",
        )
    tokens = samples.column("sample_token").to_pylist()
    ego = np.column_stack(
        [samples.column(c).to_numpy() for c in ("ego_tx_m", "ego_ty_m", "ego_tz_m")]
    )
    if np.isnan(ego).any():
        bad = tokens[int(np.nonzero(np.isnan(ego).any(axis=1))[0][0])]
        raise InputError(
            "sample has no LIDAR_TOP key-frame ego pose",
            file=str(dataset.table_path("samples")),
            record=bad,
            field="lidar_token",
        )
    class_col = f"class_{preset.taxonomy.replace('-', '_')}"
    # Read the columns the evaluator uses (strings with few distinct values dictionary-encoded),
    # keep the split's rows; the unique annotation tokens are read later, only if needed.
    path = dataset.table_path("annotations")
    cheap = [c for c in _GT_COLUMNS if c not in ("annotation_token", "attribute_names")]
    dict_cols = ["sample_token", "raw_category", "class_nuscenes_lt3d",
                 "class_nuscenes_detection", "visibility_level", "attribute_name"]
    table = read_columns(path, "annotations", cheap, dictionary=dict_cols)
    split_tokens = samples.column("sample_token")
    sample_of_row = np.concatenate([
        _dictionary_positions(chunk, split_tokens)
        for chunk in table.column("sample_token").chunks
    ]) if table.num_rows else np.zeros(0, dtype=np.int64)
    file_rows = np.nonzero(sample_of_row >= 0)[0]
    ann = table.take(pa.array(file_rows))
    del table
    ann = pa.table({
        c: (ann.column(c).cast(pa.string()) if c in dict_cols else ann.column(c))
        for c in cheap
    })
    ann = ann.append_column("_sample", pa.array(sample_of_row[file_rows]))
    ann = ann.append_column("_row", pa.array(file_rows))
    racks = ann.filter(pc.equal(ann.column("raw_category"), preset.bike_rack_category))
    gt = ann.filter(pc.is_valid(ann.column(class_col)))
    # Sample order, then table order (the annotations table is in table order).
    order = np.lexsort((gt.column("table_index").to_numpy(), gt.column("_sample").to_numpy()))
    gt = gt.take(order)
    gt_rows = gt.column("_row").to_numpy()
    if (dataset.manifest.get("warnings") or {}).get("annotations_with_several_attributes"):
        names = read_columns(path, "annotations", ["attribute_names"]).column("attribute_names")
        n_attr = pc.list_value_length(names.take(pa.array(gt_rows))).to_numpy(
            zero_copy_only=False
        )
        if (n_attr > 1).any():
            i = int(np.nonzero(n_attr > 1)[0][0])
            token = read_columns(path, "annotations", ["annotation_token"]).column(
                "annotation_token"
            )[int(gt_rows[i])].as_py()
            raise InputError(
                "GT annotation has more than one attribute",
                file=str(path),
                record=token,
                field="attribute_names",
            )
    classes = list(preset.class_names)
    attrs = list(preset.attributes)
    return SplitGT(
        sample_tokens=tokens,
        ego_xyz=ego,
        gt=_boxes_from_table(gt, class_col, classes, attrs, ego),
        gt_tokens=LazyTokens(path, gt_rows),
        gt_visibility=gt.column("visibility_level").to_pylist(),
        racks=_boxes_from_table(racks, None, classes, attrs, ego),
    )


def _boxes_from_table(
    t: Any, class_col: str | None, classes: list[str], attrs: list[str], ego: NDArrayF64
) -> EvalBoxes:
    if t.num_rows == 0:
        return _empty_boxes()
    sample = t.column("_sample").to_numpy().astype(np.int64)

    def col(name: str) -> NDArrayF64:
        return np.asarray(t.column(name).to_numpy(), dtype=np.float64)

    xyz = np.column_stack([col("tx_m"), col("ty_m"), col("tz_m")])
    if class_col is not None:
        cls = pc.index_in(t.column(class_col), value_set=pa.array(classes))
        cls_np = cls.to_numpy(zero_copy_only=False)
        cls_np = np.where(np.isnan(cls_np.astype(float)), -1, cls_np).astype(np.int64)
    else:
        cls_np = np.full(t.num_rows, -1, dtype=np.int64)
    attr = pc.index_in(t.column("attribute_name"), value_set=pa.array(attrs))
    attr_np = np.asarray(attr.fill_null(-1).to_numpy(zero_copy_only=False), dtype=np.int64)
    # Position within the sample's list.
    first = np.searchsorted(sample, sample, side="left")
    return EvalBoxes(
        sample=sample,
        order=np.arange(t.num_rows, dtype=np.int64),
        index_in_sample=np.arange(t.num_rows, dtype=np.int64) - first,
        cls=cls_np,
        score=np.full(t.num_rows, np.nan),
        xyz=xyz,
        wlh=np.column_stack([col("width_m"), col("length_m"), col("height_m")]),
        quat=np.column_stack([col("qw"), col("qx"), col("qy"), col("qz")]),
        vel=np.column_stack([col("vx_m_per_s"), col("vy_m_per_s")]),
        attr=attr_np,
        num_pts=(
            t.column("num_lidar_pts").to_numpy().astype(np.int64)
            + t.column("num_radar_pts").to_numpy().astype(np.int64)
        ),
        ego_dist=ego_distance(xyz, ego[sample]),
    )

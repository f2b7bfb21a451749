"""Evaluation inputs: the split's GT from the store and a nuScenes submission JSON.

Both become :class:`~lt3d.metrics.boxes.EvalBoxes` in the devkit's list orders. The submission
is read by the one reader of the format, :func:`lt3d.io.submission.read_submission` (its
docstring holds the rules, shared with ``lt3d detections import nusc``: what nuscenes-devkit
1.2.0 refuses, with errors that name the sample token and field, plus zero-norm quaternions and
non-positive sizes, which the devkit accepts and then crashes or computes on). Evaluation adds
the devkit's rules about the split and the preset: every sample of the split and no other, at
most ``max_boxes_per_sample`` boxes per sample, class and attribute names of the preset. What
the devkit accepts stays accepted with the same numbers: integer and numeric-string scores, a
missing score (-1), NaN velocities, exactly 500 boxes, empty samples.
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
from lt3d.io.jsonparse.fastjson import SubmissionArrays
from lt3d.io.parquet import read_columns
from lt3d.io.store import Dataset, in_split
from lt3d.io.submission import VALUE_CHECKS, positions_in_lists, read_submission
from lt3d.metrics.boxes import EvalBoxes, ego_distance
from lt3d.metrics.kernels import CHECKS, check_predictions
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
        self._tokens: list[str] | None = None

    def _load(self) -> list[str]:
        if self._tokens is None:
            col = read_columns(self._path, "annotations", ["annotation_token"])
            self._tokens = col.column("annotation_token").take(pa.array(self._rows)).to_pylist()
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


@dataclass(frozen=True)
class Submission:
    """Predictions of a submission, in the devkit's concatenation order.

    Attributes:
        meta: the submission's ``meta`` block.
        boxes: the predictions (``sample`` indexes the split's samples).
        sample_order: (S_sub,) split-sample index of each submitted sample, in file order.
    """

    meta: dict[str, Any]
    boxes: EvalBoxes
    sample_order: list[int]


def load_submission(path: str | Path, split: SplitGT, preset: EvalPreset) -> Submission:
    """Read and validate a nuScenes detection submission against the split.

    The file is read by :func:`lt3d.io.submission.read_submission` (the format's rules; the
    one-pass compiled parser, and Python's json for the files it cannot vouch for).

    Raises:
        InputError: a file that breaks the format's rules (malformed, ``results`` not a mapping,
            no ``meta``, a field of the wrong shape, NaN in score/translation/size/rotation, a
            zero-norm quaternion, a non-positive size, a box whose ``sample_token`` is not its
            results key, ...), a split sample missing, a sample not in the split, more than
            ``max_boxes_per_sample`` boxes, an unknown class or attribute. Each names the sample
            token (and the box as ``token[i]``) and the field.
    """
    return _from_arrays(read_submission(path), split, preset, str(path))


def _load_slow(path: str, split: SplitGT, preset: EvalPreset) -> Submission:
    """:func:`load_submission` through the exact reader only (same result, slower)."""
    return _from_arrays(read_submission(path, fast=False), split, preset, str(path))


def _prediction_boxes(
    sample: NDArrayI64,
    index_in_sample: NDArrayI64,
    cls: NDArrayI64,
    score: NDArrayF64,
    xyz: NDArrayF64,
    wlh: NDArrayF64,
    quat: NDArrayF64,
    vel: NDArrayF64,
    attr: NDArrayI64,
    split: SplitGT,
    origin: str,
) -> EvalBoxes:
    """Predictions as EvalBoxes (concatenation order), their values checked."""
    n = len(sample)
    sample = np.ascontiguousarray(sample, dtype=np.int64)
    bad, ego_dist = check_predictions(score, xyz, wlh, quat, vel, sample, split.ego_xyz)
    boxes = EvalBoxes(
        sample=sample,
        order=np.arange(n, dtype=np.int64),
        index_in_sample=index_in_sample,
        cls=cls,
        score=score,
        xyz=xyz,
        wlh=wlh,
        quat=quat,
        vel=vel,
        attr=attr,
        num_pts=np.full(n, -1, dtype=np.int64),
        ego_dist=ego_dist,
    )
    _check_values(boxes, bad, split, origin)
    return boxes


def boxes_from_detections(
    table: pa.Table, split: SplitGT, preset: EvalPreset, taxonomy: str, origin: str
) -> Submission:
    """Predictions from a ``detections_3d`` table (e.g. a cache entry) instead of a JSON file.

    Classes of ``taxonomy`` are translated to the preset's taxonomy through the raw categories
    (:func:`lt3d.taxonomy.class_translation`); boxes of classes without a counterpart are
    dropped. Attributes are the preset's (null is ''), as in a submission: the entry scores as
    its nuScenes export does. Samples of the split without detections are empty; a sample
    outside the split or an attribute the preset does not know is an error.
    """
    from lt3d.taxonomy import class_translation

    names = table.column("class_name").to_pylist()
    if taxonomy != preset.taxonomy:
        tr = class_translation(taxonomy, preset.taxonomy)
        names = [tr.get(c) for c in names]
    index = {t: i for i, t in enumerate(split.sample_tokens)}
    tokens = table.column("sample_token").to_pylist()
    bad = [t for t in tokens if t not in index]
    if bad:
        raise InputError("sample is not in the evaluated split", file=origin, record=bad[0],
                         field="sample_token")
    keep = np.array([c is not None for c in names], dtype=bool)
    classes = {c: i for i, c in enumerate(preset.class_names)}
    cls = np.array([classes.get(c, -1) if c is not None else -1 for c in names], dtype=np.int64)
    unknown = np.nonzero(keep & (cls < 0))[0]
    if len(unknown):
        raise InputError(f"unknown class {names[int(unknown[0])]!r}", file=origin,
                         record=tokens[int(unknown[0])], field="class_name")
    attr = _attribute_codes(table, preset, origin, tokens)
    sample = np.array([index[t] for t in tokens], dtype=np.int64)
    # The devkit's concatenation order: split sample order, then list order.
    order = np.lexsort((table.column("detection_index").to_numpy(), sample))
    order = order[keep[order]]

    def col(*c: str) -> NDArrayF64:
        stacked = np.column_stack(
            [np.asarray(table.column(x).to_numpy(), dtype=np.float64) for x in c]
        )
        return np.asarray(stacked.reshape(table.num_rows, len(c))[order], dtype=np.float64)

    s = sample[order]
    n = len(order)
    first = np.searchsorted(s, s, side="left")
    xyz = col("tx_m", "ty_m", "tz_m")
    boxes = _prediction_boxes(
        s, np.arange(n, dtype=np.int64) - first, cls[order], col("score")[:, 0], xyz,
        col("width_m", "length_m", "height_m"), col("qw", "qx", "qy", "qz"),
        col("vx_m_per_s", "vy_m_per_s"), attr[order], split, origin,
    )
    per = np.bincount(s, minlength=len(split.sample_tokens)) if n else np.zeros(1)
    if per.max(initial=0) > preset.max_boxes_per_sample:
        i = int(np.argmax(per))
        raise InputError(f"expected at most {preset.max_boxes_per_sample} boxes per sample, "
                         f"got {int(per[i])}", file=origin, record=split.sample_tokens[i],
                         field="sample_token")
    return Submission(meta={"source": origin}, boxes=boxes,
                      sample_order=list(range(len(split.sample_tokens))))


def _attribute_codes(
    table: pa.Table, preset: EvalPreset, origin: str, tokens: list[str]
) -> NDArrayI64:
    """(N,) index into the preset's attributes of each row's ``attribute_name`` (-1: none)."""
    if "attribute_name" not in table.column_names:
        return np.full(table.num_rows, -1, dtype=np.int64)
    col = table.column("attribute_name").combine_chunks()
    col = col.cast(pa.string()) if pa.types.is_dictionary(col.type) else col
    enc = col.dictionary_encode()
    lookup = {a: i for i, a in enumerate(preset.attributes)}
    lookup[""] = -1
    words = enc.dictionary.to_pylist()
    codes = np.array([lookup.get(w, -2) for w in words] + [-1], dtype=np.int64)
    idx = enc.indices.fill_null(len(words)).to_numpy(zero_copy_only=False)
    out = np.asarray(codes[idx], dtype=np.int64)
    bad = np.flatnonzero(out == -2)
    if len(bad):
        i = int(bad[0])
        index = table.column("detection_index")[i].as_py()
        raise InputError(
            f"unknown attribute_name {col[i].as_py()!r}; expected '' or one of "
            f"{list(preset.attributes)}",
            file=origin,
            record=f"{tokens[i]}[{index}]",
            field="attribute_name",
        )
    return out


def _check_samples(keys: list[str], split: SplitGT, path: str) -> dict[str, int]:
    index = {t: i for i, t in enumerate(split.sample_tokens)}
    for token in keys:
        if token not in index:
            raise InputError(
                "sample is not in the evaluated split", file=path, record=token, field="results"
            )
    present = set(keys)
    missing = [t for t in split.sample_tokens if t not in present]
    if missing:
        raise InputError(
            f"{len(missing)} sample(s) of the split missing from the submission",
            file=path,
            record=missing[0],
            field="results",
        )
    return index


def _name_codes(names: list[str], vocab: tuple[str, ...], empty: int | None) -> NDArrayI64:
    """Vocabulary code of each interned name (``empty``: the code of ''; -2: not in ``vocab``)."""
    lookup = {v: i for i, v in enumerate(vocab)}
    if empty is not None:
        lookup[""] = empty
    return np.array([lookup.get(w, -2) for w in names], dtype=np.int64)


def _from_arrays(
    a: SubmissionArrays, split: SplitGT, preset: EvalPreset, path: str
) -> Submission:
    """The fast reader's arrays -> validated boxes (no Python object per box)."""
    index = _check_samples(a.sample_keys, split, path)
    keys = a.sample_keys
    n = len(a)
    per_sample = np.bincount(a.box_sample, minlength=len(keys)) if n else np.zeros(len(keys))
    over = np.nonzero(per_sample > preset.max_boxes_per_sample)[0]
    if len(over):
        raise InputError(
            f"expected at most {preset.max_boxes_per_sample} boxes per sample, "
            f"got {int(per_sample[over[0]])}",
            file=path,
            record=keys[int(over[0])],
            field="results",
        )
    iis = positions_in_lists(a)

    def where(i: int) -> str:
        return f"{keys[int(a.box_sample[i])]}[{int(iis[i])}]"

    cls = _name_codes(a.names, preset.class_names, None)[a.name]
    bad = np.flatnonzero(cls == -2)
    if len(bad):
        i = int(bad[0])
        raise InputError(
            f"unknown detection_name {a.names[int(a.name[i])]!r}; expected one of "
            f"{list(preset.class_names)}",
            file=path,
            record=where(i),
            field="detection_name",
        )
    attr = _name_codes(a.names, preset.attributes, -1)[a.attr]
    bad = np.flatnonzero(attr == -2)
    if len(bad):
        i = int(bad[0])
        raise InputError(
            f"unknown attribute_name {a.names[int(a.attr[i])]!r}; expected '' or one of "
            f"{list(preset.attributes)}",
            file=path,
            record=where(i),
            field="attribute_name",
        )
    sample = np.array([index[k] for k in keys], dtype=np.int64)[a.box_sample]
    boxes = _prediction_boxes(
        sample, iis, cls, a.score, a.xyz, a.wlh, a.quat, a.vel, attr, split, path
    )
    meta = a.meta if isinstance(a.meta, dict) else {"meta": a.meta}
    return Submission(meta=meta, boxes=boxes, sample_order=[index[k] for k in keys])


# The same checks as the reader's (a cache entry does not go through it), with its messages.
_CHECK_ERRORS = {name: (field, message) for name, field, message in VALUE_CHECKS}


def _check_values(b: EvalBoxes, bad: NDArrayI64, split: SplitGT, path: str) -> None:
    """Raise for the first failed check of :data:`~lt3d.metrics.kernels.CHECKS` (in order)."""
    for check, first in zip(CHECKS, bad.tolist(), strict=True):
        if first >= 0:
            field, message = _CHECK_ERRORS[check]
            token = split.sample_tokens[int(b.sample[first])]
            raise InputError(
                message, file=path, record=f"{token}[{int(b.index_in_sample[first])}]",
                field=field,
            )

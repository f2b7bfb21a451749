"""nuScenes submission JSON (3D, LiDAR or camera): ``{"meta": ..., "results": {token: [box]}}``.

Import (:func:`read_nusc`): the file is read by the one reader of the format,
:func:`lt3d.io.submission.read_submission`, which ``lt3d evaluate`` uses too; its docstring holds
the rules (``meta`` required, a missing score is -1, NaN velocities accepted, ...). The import
adds its own: every results key is a sample of the dataset in the split (samples without boxes
may be absent), every ``detection_name`` a class of the taxonomy. ``size`` is nuScenes'
``[w, l, h]``; an empty ``attribute_name`` becomes null; ``detection_index`` is the position in
the sample's list.

Export (:func:`write_nusc`): every sample of the split in sample-table order (``[]`` where none),
boxes by ``detection_index``; numbers are written in their shortest round-trip form, NaN
velocities as ``NaN`` (as Python's json writes them, and as the devkit reads them), no attribute
as ``""``. Same table, same bytes. Import -> export -> import gives the same table.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from lt3d.detections.formats.common import (
    check_output_file,
    concat_text,
    first,
    json_numbers,
    json_strings,
    not_in_split,
    remap,
    split_sample_positions,
    text,
)
from lt3d.detections.lookup import check_taxonomy, dataset_samples
from lt3d.detections.tables import Detections3D, DetectionValueError
from lt3d.errors import InputError
from lt3d.io.jsonparse.fastjson import SubmissionArrays
from lt3d.io.store import Dataset, write_bytes_atomic
from lt3d.io.submission import box_record, positions_in_lists, read_submission

#: The modality flags of a submission's ``meta`` block (nuScenes detection challenge).
META_FLAGS = ("use_camera", "use_lidar", "use_radar", "use_map", "use_external")

# Container field -> nuScenes submission field.
_FIELDS = {
    "score": "detection_score",
    "class_name": "detection_name",
    "tx_m/ty_m/tz_m": "translation",
    "length_m": "size",
    "width_m": "size",
    "height_m": "size",
    "qw/qx/qy/qz": "rotation",
    "vx_m_per_s/vy_m_per_s": "velocity",
}


@dataclass(frozen=True)
class NuscFile:
    """An imported submission: its detections and its ``meta`` block (as in the file)."""

    detections: Detections3D
    meta: Any


def read_nusc(
    path: str | Path, dataset: Dataset, split: str, taxonomy: str = "nuscenes-lt3d"
) -> Detections3D:
    """Import a nuScenes submission JSON (see the module docstring).

    Args:
        path: the submission file.
        dataset: the dataset the sample tokens must belong to.
        split: the split every sample of the file must be in.
        taxonomy: the taxonomy the detection names must be classes of.

    Raises:
        InputError: bad input, naming the file, the record (``<sample_token>[<i>]``) and field.
    """
    return read_nusc_file(path, dataset, split, taxonomy).detections


def read_nusc_file(
    path: str | Path, dataset: Dataset, split: str, taxonomy: str = "nuscenes-lt3d"
) -> NuscFile:
    """:func:`read_nusc`, with the file's ``meta`` block."""
    origin = str(path)
    check_taxonomy(dataset, taxonomy)
    arrays = read_submission(path)
    return NuscFile(from_submission(arrays, dataset, split, taxonomy, origin), arrays.meta)


def from_submission(
    a: SubmissionArrays, dataset: Dataset, split: str, taxonomy: str, origin: str
) -> Detections3D:
    """The boxes of a read submission as detections of ``dataset`` (the import's own rules).

    Raises:
        InputError: a sample not of the dataset or not in the split, a class not of the
            taxonomy (naming the file, the record and the field).
    """
    keys = a.sample_keys
    key_arr = pa.array(keys, pa.string())
    pos, scenes, in_split = split_sample_positions(dataset, split, key_arr)
    bad = first(~np.asarray(pos.is_valid().to_numpy(zero_copy_only=False)))
    if bad is not None:
        raise InputError(
            f"expected a sample token of dataset {dataset.name!r}, got an unknown one",
            file=origin,
            record=keys[bad],
            field="results",
        )
    bad = first(~np.asarray(in_split.to_numpy(zero_copy_only=False)))
    if bad is not None:
        raise InputError(
            f"expected a sample of split {split!r}, {not_in_split(dataset, keys[bad])}",
            file=origin,
            record=keys[bad],
            field="results",
        )
    n = len(a)
    box_sample = pa.array(np.asarray(a.box_sample, dtype=np.int64))
    names = pa.array(a.names, pa.string())
    attrs = names.take(pa.array(np.asarray(a.attr, dtype=np.int64)))

    def col(values: Any) -> Any:
        return np.ascontiguousarray(values, dtype=np.float64)

    table = pa.table({
        "sample_token": key_arr.take(box_sample),
        "scene_token": scenes.combine_chunks().take(box_sample),
        "detection_index": positions_in_lists(a),
        "class_name": names.take(pa.array(np.asarray(a.name, dtype=np.int64))),
        "score": col(a.score),
        "tx_m": col(a.xyz[:, 0]), "ty_m": col(a.xyz[:, 1]), "tz_m": col(a.xyz[:, 2]),
        "width_m": col(a.wlh[:, 0]), "length_m": col(a.wlh[:, 1]), "height_m": col(a.wlh[:, 2]),
        "qw": col(a.quat[:, 0]), "qx": col(a.quat[:, 1]), "qy": col(a.quat[:, 2]),
        "qz": col(a.quat[:, 3]),
        "vx_m_per_s": col(a.vel[:, 0]), "vy_m_per_s": col(a.vel[:, 1]),
        "attribute_name": pc.if_else(pc.equal(attrs, ""), pa.scalar(None, pa.string()), attrs),
        "logit": pa.nulls(n, pa.float64()),
    })
    try:
        return Detections3D.from_arrow(table, taxonomy, origin=origin)
    except DetectionValueError as exc:
        raise remap(exc, origin, _FIELDS, box_record(a, exc.row)) from None


def default_meta(modality: str) -> dict[str, bool]:
    """The submission ``meta`` block of a LiDAR-only or camera-only detector."""
    return {
        "use_camera": modality == "camera",
        "use_lidar": modality == "lidar",
        "use_radar": False,
        "use_map": False,
        "use_external": False,
    }


def nusc_bytes(dets: Detections3D, sample_tokens: Sequence[str], meta: Mapping[str, Any]) -> bytes:
    """A nuScenes submission of ``dets`` with one entry per sample of ``sample_tokens``.

    Args:
        dets: the detections; every sample must be in ``sample_tokens``.
        sample_tokens: the samples to list, in order (those without detections get ``[]``).
        meta: the ``meta`` block.

    Raises:
        InputError: a detection of a sample not in ``sample_tokens``.
    """
    tokens = pa.array(list(sample_tokens), pa.string())
    pos = pc.index_in(dets.sample_token, value_set=tokens)
    bad = first(~np.asarray(pos.is_valid().to_numpy(zero_copy_only=False)))
    if bad is not None:
        raise InputError(
            "expected a detection of a listed sample, got one of another sample",
            record=dets.records([bad])[0],
            field="sample_token",
        )
    pos_np = np.asarray(pos.to_numpy(zero_copy_only=False), dtype=np.int64)
    order = np.lexsort((dets.detection_index, pos_np))
    d = dets.take(order)
    pos_np = pos_np[order]
    box = (
        concat_text(
            '{"sample_token":',
            json_strings(d.sample_token),
            ',"translation":[',
            json_numbers(d.tx_m),
            ",",
            json_numbers(d.ty_m),
            ",",
            json_numbers(d.tz_m),
            '],"size":[',
            json_numbers(d.width_m),
            ",",
            json_numbers(d.length_m),
            ",",
            json_numbers(d.height_m),
            '],"rotation":[',
            json_numbers(d.qw),
            ",",
            json_numbers(d.qx),
            ",",
            json_numbers(d.qy),
            ",",
            json_numbers(d.qz),
            '],"velocity":[',
            json_numbers(d.vx_m_per_s),
            ",",
            json_numbers(d.vy_m_per_s),
            '],"detection_name":',
            json_strings(d.class_name),
            ',"detection_score":',
            json_numbers(d.score),
            ',"attribute_name":',
            json_strings(d.attribute_name, null='""'),
            "}",
        )
        if len(d)
        else pa.array([], pa.large_string())
    )
    counts = np.bincount(pos_np, minlength=len(tokens))
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    lists = pa.LargeListArray.from_arrays(pa.array(offsets), box)
    per_sample = pc.binary_join(lists, text(",")).to_pylist()
    entries = ",".join(
        f"{json.dumps(t)}:[{boxes}]" for t, boxes in zip(sample_tokens, per_sample, strict=True)
    )
    head = json.dumps(dict(meta), sort_keys=True, separators=(",", ":"))
    return f'{{"meta":{head},"results":{{{entries}}}}}\n'.encode()


def write_nusc(
    dets: Detections3D,
    path: str | Path,
    dataset: Dataset,
    split: str,
    *,
    meta: Mapping[str, Any] | None = None,
) -> Path:
    """Export to a nuScenes submission JSON listing every sample of the split.

    Args:
        dets: the detections (of samples of the split).
        path: the output file (written atomically).
        dataset: the dataset of the detections.
        split: the split whose samples the submission lists, in sample-table order.
        meta: the ``meta`` block; default a LiDAR-only detector's (:func:`default_meta`).

    Raises:
        InputError: a detection of a sample not in the split, or ``path`` is a directory.
    """
    path = check_output_file(path)
    samples = dataset_samples(dataset, split)
    tokens = samples.filter(samples.column("in_split")).column("sample_token").to_pylist()
    data = nusc_bytes(dets, tokens, meta if meta is not None else default_meta("lidar"))
    return write_bytes_atomic(path, data)

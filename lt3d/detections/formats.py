"""Import and export of detection files.

Imports (each validates against the dataset and the taxonomy, and raises
:class:`~lt3d.errors.InputError` naming the file, the record and the field; nothing is returned
on error):

* :func:`read_nusc`: a nuScenes submission JSON (3D, LiDAR or camera):
  ``{"meta": ..., "results": {sample_token: [box, ...]}}``. Read by the streaming columnar reader
  of :mod:`lt3d.metrics.fastjson` (no Python object per box); files it cannot vouch for are
  re-read with Python's ``json`` to give the exact error. ``size`` is nuScenes' ``[w, l, h]``;
  an empty ``attribute_name`` becomes null; ``detection_index`` is the position in the sample's
  list. The results key names the sample; a box's own ``sample_token`` field, if present, must
  be that key. Refused: a sample token not in the dataset or not in the split, a duplicate key,
  a box whose ``sample_token`` is not its results key, a class not in
  the taxonomy, a missing or non-numeric score, vectors of the wrong length, NaN or infinite
  score / translation / size / rotation, a non-positive size, a zero quaternion, an infinite
  velocity (NaN velocities are accepted, as the devkit accepts them).
* :func:`read_coco`: a COCO results JSON ``[{image_id, category_id, bbox: [x, y, w, h], score}]``
  (2D). Images are identified by file name (``image_id`` is a string matched against the
  dataset's ``sensors.file_path``, exactly or by base name when that is unique) or through an
  image list (:func:`load_image_list`). Category ids map through a category list
  (:func:`load_categories`), by default the taxonomy's classes numbered from 1 in ``classes``
  order (COCO ids start at 1). ``x2 = x + w``, ``y2 = y + h``.
* :func:`read_txt`: the reference code's per-image text files,
  ``<dir>/<sample_token>@<CAM>.txt`` with lines ``cls_id x1 y1 x2 y2 score``; ``cls_id`` is
  0-based in the taxonomy's ``classes`` order (for ``nuscenes-lt3d``, the 18-class LT3D order).
  Lines are split on whitespace, so the last line parses the same with or without a final
  newline. (The reference parser drops the last character of ``score``, assuming a newline: on a
  last line without one it loses a digit. We do not reproduce that.) Blank lines are skipped;
  files not ending in ``.txt`` are ignored.

Exports (same table, same bytes; written atomically):

* :func:`write_nusc`: every sample of the split in sample-table order (``[]`` where none), boxes
  by ``detection_index``; numbers are written in their shortest round-trip form, NaN velocities
  as ``NaN`` (as Python's json writes them, and as the devkit reads them), no attribute as ``""``.
* :func:`write_coco`: one object per box, ``image_id`` the image's ``file_path`` (so that
  :func:`read_coco` matches it back), ``bbox = [x1, y1, x2 - x1, y2 - y1]``.

Round trips: import -> export -> import gives the same table. For COCO this rests on
``x1 + (x2 - x1) == x2`` in floating point, which holds whenever ``0 <= x1 <= x2`` (every box
inside the image); a box that starts left of (above) the image, ``x1 < 0 < x2``, may come back
with ``x2`` one ulp off: ``[x, y, w, h]`` cannot represent every such box exactly.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, TypeGuard

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from lt3d.detections.lookup import camera_images, check_taxonomy, dataset_samples, image_key
from lt3d.detections.tables import Detections2D, Detections3D, DetectionValueError, positions_within
from lt3d.errors import InputError
from lt3d.io.store import Dataset, write_bytes_atomic
from lt3d.metrics.fastjson import FastPathError, RawSubmission, read_submission_columns
from lt3d.taxonomy import load_taxonomy
from lt3d.typing import NDArrayF64, NDArrayI64

FORMATS = ("nusc", "coco", "txt")

# Container field -> nuScenes submission field, COCO field, txt field.
_NUSC_FIELDS = {
    "score": "detection_score",
    "class_name": "detection_name",
    "tx_m/ty_m/tz_m": "translation",
    "length_m": "size",
    "width_m": "size",
    "height_m": "size",
    "qw/qx/qy/qz": "rotation",
    "vx_m_per_s/vy_m_per_s": "velocity",
}
_COCO_FIELDS = {
    "score": "score",
    "class_name": "category_id",
    "x1_px": "bbox",
    "y1_px": "bbox",
    "x2_px": "bbox",
    "y2_px": "bbox",
}
_TXT_FIELDS = {
    "score": "score",
    "class_name": "cls_id",
    "x1_px": "x1",
    "y1_px": "y1",
    "x2_px": "x2",
    "y2_px": "y2",
}


# -- shared helpers ------------------------------------------------------------------------------
def _is_number(v: Any) -> TypeGuard[int | float]:
    return isinstance(v, int | float) and not isinstance(v, bool)


class _DuplicateKey(Exception):
    def __init__(self, key: str) -> None:
        self.key = key


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in pairs:
        if k in out:
            raise _DuplicateKey(k)
        out[k] = v
    return out


def _load_json(path: Path, what: str) -> Any:
    try:
        return json.loads(path.read_bytes(), object_pairs_hook=_no_duplicates)
    except OSError as exc:
        raise InputError(f"cannot read {what}: {exc.strerror}", file=str(path)) from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(
            f"expected a JSON {what}, got malformed JSON ({exc})", file=str(path)
        ) from None
    except _DuplicateKey as exc:
        raise InputError(
            f"expected unique keys, got {exc.key!r} twice", file=str(path), record=exc.key
        ) from None




def check_output_file(path: str | Path) -> Path:
    """Refuse an export target that is a folder (the export writes one file, atomically).

    Raises:
        InputError: ``path`` is an existing directory.
    """
    path = Path(path)
    if path.is_dir():
        raise InputError("expected a file to write the export to, got a directory",
                         file=str(path), field="--out")
    return path


def _split_sample_positions(dataset: Dataset, split: str, tokens: Any) -> tuple[Any, Any, Any]:
    """Per token: its samples-table row (null if unknown), its scene, whether it is in the split."""
    samples = dataset_samples(dataset, split)
    pos = pc.index_in(tokens, value_set=samples.column("sample_token"))
    in_split = samples.column("in_split").combine_chunks().take(pos)
    return pos, samples.take(pc.fill_null(pos, 0)).column("scene_token"), in_split


def _first(mask: Any) -> int | None:
    hits = np.nonzero(np.asarray(mask))[0]
    return int(hits[0]) if len(hits) else None


def _remap(
    exc: DetectionValueError, origin: str, fields: Mapping[str, str], record: str
) -> InputError:
    return InputError(
        exc.reason, file=origin, record=record, field=fields.get(exc.field or "", exc.field)
    )


# -- nuScenes submission JSON --------------------------------------------------------------------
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
    path = Path(path)
    origin = str(path)
    check_taxonomy(dataset, taxonomy)
    try:
        raw = read_submission_columns(path)
        score = "detection_score" if "detection_score" in raw.boxes.column_names else "score"
        if raw.boxes.column(score).null_count:
            raise FastPathError("missing or NaN scores: the exact reader names them")
    except FastPathError:
        raw = _read_nusc_slow(path)
    except OSError as exc:
        raise InputError(f"cannot read detections: {exc.strerror}", file=origin) from None
    return _nusc_from_raw(raw, dataset, split, taxonomy, origin)


def _nusc_from_raw(
    raw: RawSubmission, dataset: Dataset, split: str, taxonomy: str, origin: str
) -> Detections3D:
    keys = raw.sample_keys
    if len(set(keys)) != len(keys):
        seen: set[str] = set()
        dup = ""
        for k in keys:
            if k in seen:
                dup = k
                break
            seen.add(k)
        raise InputError(
            "expected unique sample tokens, got this one twice",
            file=origin,
            record=dup,
            field="results",
        )
    key_arr = pa.array(keys, pa.string())
    pos, scenes, in_split = _split_sample_positions(dataset, split, key_arr)
    bad = _first(~np.asarray(pos.is_valid().to_numpy(zero_copy_only=False)))
    if bad is not None:
        raise InputError(
            f"expected a sample token of dataset {dataset.name!r}, got an unknown one",
            file=origin,
            record=keys[bad],
            field="results",
        )
    bad = _first(~np.asarray(in_split.to_numpy(zero_copy_only=False)))
    if bad is not None:
        raise InputError(
            f"expected a sample of split {split!r}, got a sample of another split",
            file=origin,
            record=keys[bad],
            field="results",
        )
    t = raw.boxes
    n = t.num_rows
    box_sample = pa.array(raw.box_sample, pa.int64())
    per_sample = np.bincount(raw.box_sample, minlength=len(keys)) if n else np.zeros(len(keys))
    starts = np.concatenate([[0], np.cumsum(per_sample)[:-1]]).astype(np.int64)
    index = np.arange(n, dtype=np.int64) - starts[raw.box_sample]

    def where(i: int) -> str:
        return f"{keys[int(raw.box_sample[i])]}[{int(index[i])}]"

    c = _box_columns(raw.boxes, where, origin)
    table = pa.table({
        "sample_token": key_arr.take(box_sample),
        "scene_token": scenes.combine_chunks().take(box_sample),
        "detection_index": index,
        "class_name": c["detection_name"],
        "score": c["detection_score"],
        "tx_m": c["tx"], "ty_m": c["ty"], "tz_m": c["tz"],
        "length_m": c["l"], "width_m": c["w"], "height_m": c["h"],
        "qw": c["qw"], "qx": c["qx"], "qy": c["qy"], "qz": c["qz"],
        "vx_m_per_s": c["vx"], "vy_m_per_s": c["vy"],
        "attribute_name": c["attribute_name"],
        "logit": pa.nulls(n, pa.float64()),
    })
    try:
        return Detections3D.from_arrow(table, taxonomy, origin=origin)
    except DetectionValueError as exc:
        raise _remap(exc, origin, _NUSC_FIELDS, where(exc.row)) from None


_VECTORS = (
    ("translation", ("tx", "ty", "tz")),
    ("size", ("w", "l", "h")),
    ("rotation", ("qw", "qx", "qy", "qz")),
    ("velocity", ("vx", "vy")),
)
# The box layout of the exact reader (one list column per vector, as in the JSON).
_LIST_SCHEMA = pa.schema(
    [(name, pa.list_(pa.float64())) for name, _ in _VECTORS]
    + [("detection_name", pa.string()), ("detection_score", pa.float64()),
       ("attribute_name", pa.string())]
)


def _strings(col: Any) -> Any:
    col = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    return col.cast(col.type.value_type) if pa.types.is_dictionary(col.type) else col


def _box_columns(t: pa.Table, where: Callable[[int], str], origin: str) -> dict[str, Any]:
    """Flat box columns of a reader's box table (either layout).

    The fast reader gives one column per number (``tx, ty, tz, w, l, h, qw, ..., vx, vy,
    score``) or, in its older form and in the exact reader, one list column per vector
    (``translation``, ...). Returns float64 numpy arrays named ``tx ... vy`` (NaN where null)
    and Arrow arrays ``detection_name``, ``detection_score`` and ``attribute_name`` ('' -> null).

    Raises:
        InputError: a vector of the wrong length, a missing detection_name.
    """
    n = t.num_rows
    out: dict[str, Any] = {}
    if "translation" in t.column_names:
        for field, parts in _VECTORS:
            col = t.column(field).combine_chunks()
            lens = pc.list_value_length(col).fill_null(-1).to_numpy(zero_copy_only=False)
            bad = _first(lens != len(parts))
            if bad is not None:
                raise InputError(f"expected {len(parts)} numbers, got {col[bad].as_py()!r:.60}",
                                 file=origin, record=where(bad), field=field)
            flat = pc.list_flatten(col).to_numpy(zero_copy_only=False).astype(np.float64)
            flat = flat.reshape(n, len(parts))
            for k, part in enumerate(parts):
                out[part] = np.ascontiguousarray(flat[:, k])
        out["detection_score"] = t.column("detection_score")
    else:
        for _, parts in _VECTORS:
            for part in parts:
                col = t.column(part)
                out[part] = np.asarray(col.to_numpy(), dtype=np.float64) if n else np.zeros(0)
        out["detection_score"] = t.column("score")
    names = _strings(t.column("detection_name"))
    bad = _first(~np.asarray(names.is_valid().to_numpy(zero_copy_only=False)))
    if bad is not None:
        raise InputError("expected a detection_name, got none", file=origin, record=where(bad),
                         field="detection_name")
    attrs = _strings(t.column("attribute_name"))
    out["detection_name"] = names
    out["attribute_name"] = pc.if_else(pc.equal(attrs, ""), pa.scalar(None, pa.string()), attrs)
    return out


def _read_nusc_slow(path: Path) -> RawSubmission:
    """The exact reader (Python's json): gives the exact error for odd files."""
    origin = str(path)
    doc = _load_json(path, "submission")
    if not isinstance(doc, dict):
        raise InputError(f"expected a JSON object, got {type(doc).__name__}", file=origin)
    results = doc.get("results")
    if not isinstance(results, dict):
        raise InputError(
            f"expected 'results' to map sample tokens to box lists, got {type(results).__name__}",
            file=origin,
            field="results",
        )
    cols: dict[str, list[Any]] = {name: [] for name in _LIST_SCHEMA.names}
    box_sample: list[int] = []
    for k, (token, boxes) in enumerate(results.items()):
        if not isinstance(boxes, list):
            raise InputError(
                f"expected a list of boxes, got {type(boxes).__name__}",
                file=origin,
                record=token,
                field="results",
            )
        for i, b in enumerate(boxes):
            where = f"{token}[{i}]"
            if not isinstance(b, dict):
                raise InputError(
                    f"expected a box object, got {type(b).__name__}", file=origin, record=where
                )
            if "sample_token" in b and b["sample_token"] != token:
                raise InputError(
                    f"expected the box's results key {token!r}, got {b['sample_token']!r:.80}",
                    file=origin,
                    record=where,
                    field="sample_token",
                )
            for field in ("translation", "size", "rotation", "velocity"):
                value = b.get(field)
                if not isinstance(value, list) or not all(_is_number(x) for x in value):
                    raise InputError(
                        f"expected a list of numbers, got {value!r:.60}",
                        file=origin,
                        record=where,
                        field=field,
                    )
                cols[field].append([float(x) for x in value])
            name = b.get("detection_name")
            if not isinstance(name, str):
                raise InputError(
                    f"expected a class name, got {name!r:.60}",
                    file=origin,
                    record=where,
                    field="detection_name",
                )
            score = b.get("detection_score")
            if not _is_number(score):
                raise InputError(
                    f"expected a number, got {score!r:.60}",
                    file=origin,
                    record=where,
                    field="detection_score",
                )
            attr = b.get("attribute_name")
            if attr is not None and not isinstance(attr, str):
                raise InputError(
                    f"expected a string, got {attr!r:.60}",
                    file=origin,
                    record=where,
                    field="attribute_name",
                )
            cols["detection_name"].append(name)
            cols["detection_score"].append(float(score))
            cols["attribute_name"].append(attr)
            box_sample.append(k)
    boxes_table = pa.table({n: pa.array(cols[n], _LIST_SCHEMA.field(n).type) for n in cols})
    return RawSubmission(
        meta=doc.get("meta"),
        has_results=True,
        sample_keys=list(results),
        box_sample=np.asarray(box_sample, dtype=np.int64),
        boxes=boxes_table,
    )


def default_meta(modality: str) -> dict[str, bool]:
    """The submission ``meta`` block of a LiDAR-only or camera-only detector."""
    return {
        "use_camera": modality == "camera",
        "use_lidar": modality == "lidar",
        "use_radar": False,
        "use_map": False,
        "use_external": False,
    }


def _json_numbers(values: NDArrayF64) -> Any:
    """(N,) floats as JSON number text: shortest round-trip form, NaN as ``NaN``."""
    s = pc.cast(pa.array(np.ascontiguousarray(values, dtype=np.float64)), pa.large_string())
    integral = pc.match_substring_regex(s, r"^-?[0-9]+$")
    s = pc.if_else(integral, pc.binary_join_element_wise(s, _L(".0"), _L("")), s)
    for arrow_text, json_text in (("nan", "NaN"), ("inf", "Infinity"), ("-inf", "-Infinity")):
        s = pc.if_else(pc.equal(s, arrow_text), _L(json_text), s)
    return s


def _L(text: str) -> Any:
    return pa.scalar(text, pa.large_string())


def _json_strings(values: Any, null: str = "null") -> Any:
    """(N,) Arrow strings as JSON string literals (escaped once per distinct value)."""
    enc = values.dictionary_encode()
    texts = [json.dumps(v) if v is not None else null for v in enc.dictionary.to_pylist()]
    lit = pa.array(texts, pa.large_string()).take(enc.indices)
    if values.null_count:
        lit = pc.fill_null(lit, _L(null))
    return lit


def _concat_text(*parts: Any) -> Any:
    return pc.binary_join_element_wise(*(_L(p) if isinstance(p, str) else p for p in parts), _L(""))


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
    bad = _first(~np.asarray(pos.is_valid().to_numpy(zero_copy_only=False)))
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
        _concat_text(
            '{"sample_token":',
            _json_strings(d.sample_token),
            ',"translation":[',
            _json_numbers(d.tx_m),
            ",",
            _json_numbers(d.ty_m),
            ",",
            _json_numbers(d.tz_m),
            '],"size":[',
            _json_numbers(d.width_m),
            ",",
            _json_numbers(d.length_m),
            ",",
            _json_numbers(d.height_m),
            '],"rotation":[',
            _json_numbers(d.qw),
            ",",
            _json_numbers(d.qx),
            ",",
            _json_numbers(d.qy),
            ",",
            _json_numbers(d.qz),
            '],"velocity":[',
            _json_numbers(d.vx_m_per_s),
            ",",
            _json_numbers(d.vy_m_per_s),
            '],"detection_name":',
            _json_strings(d.class_name),
            ',"detection_score":',
            _json_numbers(d.score),
            ',"attribute_name":',
            _json_strings(d.attribute_name, null='""'),
            "}",
        )
        if len(d)
        else pa.array([], pa.large_string())
    )
    counts = np.bincount(pos_np, minlength=len(tokens))
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    lists = pa.LargeListArray.from_arrays(pa.array(offsets), box)
    per_sample = pc.binary_join(lists, _L(",")).to_pylist()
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


# -- categories and image lists ------------------------------------------------------------------
def default_categories(taxonomy: str, start: int = 1) -> dict[int, str]:
    """Category ids of the taxonomy's classes, numbered from ``start`` in ``classes`` order."""
    return {start + i: c for i, c in enumerate(load_taxonomy(taxonomy).classes)}


def load_categories(path: str | Path) -> dict[int, str]:
    """Read a category list: category id -> class name.

    Accepted: a COCO ``categories`` list ``[{"id": 1, "name": "car"}, ...]``, an object holding
    one (``{"categories": [...]}``, e.g. a COCO annotation file), or a mapping
    ``{"1": "car", ...}``.

    Raises:
        InputError: another shape, a non-integer id, a non-string name or a duplicate id.
    """
    path = Path(path)
    origin = str(path)
    doc = _load_json(path, "category list")
    if isinstance(doc, dict) and "categories" in doc:
        doc = doc["categories"]
    pairs: list[tuple[Any, Any, str]] = []
    if isinstance(doc, list):
        for i, c in enumerate(doc):
            if not isinstance(c, dict):
                raise InputError(
                    f"expected a category object, got {c!r:.60}", file=origin, record=f"[{i}]"
                )
            pairs.append((c.get("id"), c.get("name"), f"[{i}]"))
    elif isinstance(doc, dict):
        pairs = [(k, v, k) for k, v in doc.items()]
    else:
        raise InputError(f"expected a list of categories, got {type(doc).__name__}", file=origin)
    out: dict[int, str] = {}
    for cid, name, where in pairs:
        try:
            key = int(cid) if not isinstance(cid, bool | float) else None
        except (TypeError, ValueError):
            key = None
        if key is None:
            raise InputError(
                f"expected an integer category id, got {cid!r:.40}",
                file=origin,
                record=where,
                field="id",
            )
        if not isinstance(name, str):
            raise InputError(
                f"expected a class name, got {name!r:.40}", file=origin, record=where, field="name"
            )
        if key in out:
            raise InputError(
                f"expected unique category ids, got {key} twice",
                file=origin,
                record=where,
                field="id",
            )
        out[key] = name
    return out


class _ImageIndex:
    """Camera images of the dataset by file path, base name and ``<sample>@<channel>``."""

    def __init__(self, dataset: Dataset) -> None:
        self.dataset = dataset
        self.table = camera_images(dataset)
        paths = self.table.column("file_path").to_pylist()
        self.by_path = {p: i for i, p in enumerate(paths)}
        self.by_base: dict[str, int] = {}
        for i, p in enumerate(paths):
            base = p.rsplit("/", 1)[-1]
            self.by_base[base] = -1 if base in self.by_base else i
        keys = image_key(self.table.column("sample_token"), self.table.column("channel"))
        self.by_key = {k: i for i, k in enumerate(keys.to_pylist())}

    def by_file_name(self, name: str) -> int | None:
        if name in self.by_path:
            return self.by_path[name]
        row = self.by_base.get(name.replace("\\", "/").rsplit("/", 1)[-1])
        return row if row is not None and row >= 0 else None


def load_image_list(path: str | Path, dataset: Dataset) -> dict[str, int]:
    """Read an image list: image id -> row of :func:`~lt3d.detections.lookup.camera_images`.

    Accepted: a list of image objects (or ``{"images": [...]}``, as in a COCO annotation file),
    each with ``id`` and either ``sample_token`` + ``channel`` or ``file_name``; or a mapping
    ``{"<id>": {"sample_token": ..., "channel": ...}}``. Ids are compared as text, so ``7`` and
    ``"7"`` are the same image.

    Raises:
        InputError: another shape, a duplicate id, or an image that matches no camera record.
    """
    return _load_image_list(Path(path), _ImageIndex(dataset))


def _load_image_list(path: Path, index: _ImageIndex) -> dict[str, int]:
    origin = str(path)
    doc = _load_json(path, "image list")
    if isinstance(doc, dict) and isinstance(doc.get("images"), list):
        doc = doc["images"]
    items: list[tuple[Any, Any]]
    if isinstance(doc, list):
        items = [(d.get("id") if isinstance(d, dict) else None, d) for d in doc]
    elif isinstance(doc, dict):
        items = list(doc.items())
    else:
        raise InputError(f"expected a list of images, got {type(doc).__name__}", file=origin)
    out: dict[str, int] = {}
    for i, (iid, entry) in enumerate(items):
        where = f"[{i}]" if isinstance(doc, list) else str(iid)
        if not isinstance(entry, dict) or not (isinstance(iid, str) or _is_number(iid)):
            raise InputError(
                "expected an image object with an id and sample_token + channel or file_name",
                file=origin,
                record=where,
            )
        if "sample_token" in entry or "channel" in entry:
            key = f"{entry.get('sample_token')}@{entry.get('channel')}"
            row, field = index.by_key.get(key), "sample_token/channel"
        else:
            name = entry.get("file_name")
            row = index.by_file_name(name) if isinstance(name, str) else None
            field = "file_name"
        if row is None:
            raise InputError(
                f"expected an image of dataset {index.dataset.name!r}, got one that matches no "
                "camera record",
                file=origin,
                record=f"image {iid!r}",
                field=field,
            )
        if str(iid) in out:
            raise InputError(
                f"expected unique image ids, got {iid!r} twice",
                file=origin,
                record=where,
                field="id",
            )
        out[str(iid)] = row
    return out


def _build_2d(
    rows: NDArrayI64,
    index: _ImageIndex,
    classes: list[str],
    box: NDArrayF64,
    score: NDArrayF64,
) -> pa.Table:
    img = index.table.take(pa.array(rows, pa.int64()))
    samples = dataset_samples(index.dataset)
    pos = pc.index_in(img.column("sample_token"), value_set=samples.column("sample_token"))
    scene = samples.column("scene_token").combine_chunks().take(pos)
    sdt = img.column("sample_data_token").combine_chunks()
    return pa.table(
        {
            "sample_token": img.column("sample_token"),
            "scene_token": scene,
            "sample_data_token": sdt,
            "channel": img.column("channel"),
            "detection_index": positions_within(sdt),
            "class_name": pa.array(classes, pa.string()),
            "score": score,
            "x1_px": box[:, 0],
            "y1_px": box[:, 1],
            "x2_px": box[:, 2],
            "y2_px": box[:, 3],
            "logit": pa.nulls(len(rows), pa.float64()),
        }
    )


def _check_split_2d(table: pa.Table, dataset: Dataset, split: str) -> int | None:
    """First row whose sample is not in the split (None if all are)."""
    samples = dataset_samples(dataset, split)
    pos = pc.index_in(table.column("sample_token"), value_set=samples.column("sample_token"))
    in_split = samples.column("in_split").combine_chunks().take(pos)
    return _first(~np.asarray(in_split.fill_null(False).to_numpy(zero_copy_only=False)))


# -- COCO results JSON ---------------------------------------------------------------------------
def read_coco(
    path: str | Path,
    dataset: Dataset,
    split: str,
    taxonomy: str = "nuscenes-lt3d",
    *,
    image_list: str | Path | None = None,
    categories: Mapping[int, str] | None = None,
) -> Detections2D:
    """Import a COCO results JSON of 2D detections (see the module docstring).

    Args:
        path: the results file, a list of ``{image_id, category_id, bbox, score}``.
        dataset: the dataset whose camera images the detections are on.
        split: the split every image's sample must be in.
        taxonomy: the taxonomy the categories must map to.
        image_list: an image list (:func:`load_image_list`); without it ``image_id`` must be a
            file name.
        categories: category id -> class name; default :func:`default_categories` (from 1).

    Raises:
        InputError: bad input, naming the file, the record (``[<i>] (image_id ...)``) and field.
    """
    path = Path(path)
    origin = str(path)
    check_taxonomy(dataset, taxonomy)
    cats = dict(categories) if categories is not None else default_categories(taxonomy)
    doc = _load_json(path, "COCO results list")
    if not isinstance(doc, list):
        raise InputError(f"expected a list of detections, got {type(doc).__name__}", file=origin)
    index = _ImageIndex(dataset)
    ids = _load_image_list(Path(image_list), index) if image_list is not None else None
    n = len(doc)
    rows = np.empty(n, dtype=np.int64)
    box = np.empty((n, 4))
    score = np.empty(n)
    classes: list[str] = []
    image_ids: list[Any] = []
    resolved: dict[Any, int | None] = {}
    for i, d in enumerate(doc):
        where = f"[{i}]"
        if not isinstance(d, dict):
            raise InputError(
                f"expected a detection object, got {d!r:.60}", file=origin, record=where
            )
        iid = d.get("image_id")
        where = f"[{i}] (image_id {iid!r})"
        if not (isinstance(iid, str) or _is_number(iid)):
            raise InputError(
                f"expected an image id, got {iid!r:.60}",
                file=origin,
                record=where,
                field="image_id",
            )
        key = (type(iid), iid)
        if key not in resolved:
            if ids is not None:
                resolved[key] = ids.get(str(iid))
            elif isinstance(iid, str):
                resolved[key] = index.by_file_name(iid)
            else:
                raise InputError(
                    f"expected a file name as image_id (or an image list), got {iid!r}",
                    file=origin,
                    record=where,
                    field="image_id",
                )
        row = resolved[key]
        if row is None:
            raise InputError(
                f"expected an image of dataset {dataset.name!r}, got one that matches no camera "
                "record",
                file=origin,
                record=where,
                field="image_id",
            )
        cid = d.get("category_id")
        if not isinstance(cid, int) or isinstance(cid, bool) or cid not in cats:
            raise InputError(
                f"expected a category id of {sorted(cats)}, got {cid!r:.40}",
                file=origin,
                record=where,
                field="category_id",
            )
        b = d.get("bbox")
        if not isinstance(b, list) or len(b) != 4 or not all(_is_number(x) for x in b):
            raise InputError(
                f"expected 4 numbers [x, y, w, h], got {b!r:.60}",
                file=origin,
                record=where,
                field="bbox",
            )
        s = d.get("score")
        if not _is_number(s):
            raise InputError(
                f"expected a number, got {s!r:.40}", file=origin, record=where, field="score"
            )
        rows[i] = row
        box[i] = b
        score[i] = s
        classes.append(cats[cid])
        image_ids.append(iid)
    xyxy = np.column_stack([box[:, 0], box[:, 1], box[:, 0] + box[:, 2], box[:, 1] + box[:, 3]])
    table = _build_2d(rows, index, classes, xyxy, score)
    bad = _check_split_2d(table, dataset, split)
    if bad is not None:
        raise InputError(
            f"expected an image of a sample of split {split!r}, got another split",
            file=origin,
            record=f"[{bad}] (image_id {image_ids[bad]!r})",
            field="image_id",
        )
    try:
        return Detections2D.from_arrow(table, taxonomy, origin=origin)
    except DetectionValueError as exc:
        raise _remap(
            exc, origin, _COCO_FIELDS, f"[{exc.row}] (image_id {image_ids[exc.row]!r})"
        ) from None


def coco_bytes(
    dets: Detections2D, file_paths: Mapping[str, str], categories: Mapping[int, str]
) -> bytes:
    """COCO results of ``dets``, rows in the given order.

    Args:
        dets: the detections.
        file_paths: sample_data token -> the image's ``file_path`` (the ``image_id`` written).
        categories: category id -> class name; a class with several ids gets the smallest.

    Raises:
        InputError: an image with no file path, or a class with no category id.
    """
    ids: dict[str, int] = {}
    for cid in sorted(categories):
        ids.setdefault(categories[cid], cid)
    names = dets.class_name
    cls_ids = pa.array([ids.get(c) for c in dets.classes], pa.int64()).take(
        pa.array(dets.class_index)
    )
    bad = _first(~np.asarray(cls_ids.is_valid().to_numpy(zero_copy_only=False)))
    if bad is not None:
        raise InputError(
            f"expected a category id for class {names[bad].as_py()!r}, got none",
            record=dets.records([bad])[0],
            field="class_name",
        )
    sdt = dets.sample_data_token
    keys = pa.array(list(file_paths), pa.string())
    pos = pc.index_in(sdt, value_set=keys)
    bad = _first(~np.asarray(pos.is_valid().to_numpy(zero_copy_only=False)))
    if bad is not None:
        raise InputError(
            "expected an image of the dataset, got an unknown sample_data token",
            record=dets.records([bad])[0],
            field="sample_data_token",
        )
    paths = pa.array(list(file_paths.values()), pa.string()).take(pos)
    if not len(dets):
        return b"[]\n"
    obj = _concat_text(
        '{"image_id":',
        _json_strings(paths),
        ',"category_id":',
        pc.cast(cls_ids, pa.large_string()),
        ',"bbox":[',
        _json_numbers(dets.x1_px),
        ",",
        _json_numbers(dets.y1_px),
        ",",
        _json_numbers(dets.x2_px - dets.x1_px),
        ",",
        _json_numbers(dets.y2_px - dets.y1_px),
        '],"score":',
        _json_numbers(dets.score),
        "}",
    )
    return ("[" + ",\n".join(obj.to_pylist()) + "]\n").encode()


def write_coco(
    dets: Detections2D,
    path: str | Path,
    dataset: Dataset,
    *,
    categories: Mapping[int, str] | None = None,
) -> Path:
    """Export to a COCO results JSON (``image_id`` = file path; see the module docstring).

    Rows are written in the given order (a cache entry's is canonical: by sample, channel and
    ``detection_index``).

    Args:
        dets: the detections.
        path: the output file (written atomically).
        dataset: the dataset of the detections (for the images' file paths).
        categories: category id -> class name; default :func:`default_categories` (from 1).

    Raises:
        InputError: an image not in the dataset, or a class with no category id.
    """
    path = check_output_file(path)
    images = camera_images(dataset)
    file_paths = dict(
        zip(
            images.column("sample_data_token").to_pylist(),
            images.column("file_path").to_pylist(),
            strict=True,
        )
    )
    cats = dict(categories) if categories is not None else default_categories(dets.taxonomy)
    return write_bytes_atomic(path, coco_bytes(dets, file_paths, cats))


def canonical_order(dets: Detections3D | Detections2D, samples: pa.Table) -> NDArrayI64:
    """Row order by sample (``samples`` order), then channel (2D), then ``detection_index``.

    Samples not in ``samples`` come last.
    """
    pos = pc.index_in(dets.sample_token, value_set=samples.column("sample_token"))
    pos_np = np.asarray(pos.fill_null(len(samples)).to_numpy(zero_copy_only=False), dtype=np.int64)
    keys: list[Any] = [dets.detection_index]
    if isinstance(dets, Detections2D):
        chan = dets.channel
        keys.append(
            np.asarray(
                pc.rank(chan, sort_keys="ascending", tiebreaker="dense").to_numpy(
                    zero_copy_only=False
                ),
                dtype=np.int64,
            )
        )
    keys.append(pos_np)
    return np.lexsort(tuple(keys)).astype(np.int64)


# -- reference per-image text files --------------------------------------------------------------
def read_txt(
    folder: str | Path,
    dataset: Dataset,
    split: str,
    taxonomy: str = "nuscenes-lt3d",
    *,
    categories: Mapping[int, str] | None = None,
) -> Detections2D:
    """Import the reference code's per-image text files (see the module docstring).

    Args:
        folder: the camera results folder holding ``<sample_token>@<CAM>.txt`` files.
        dataset: the dataset whose camera images the files name.
        split: the split every image's sample must be in.
        taxonomy: the taxonomy of the class ids.
        categories: class id -> class name; default the taxonomy's classes from 0.

    Raises:
        InputError: bad input, naming the file, the line (``line <n>``) and field.
    """
    folder = Path(folder)
    check_taxonomy(dataset, taxonomy)
    cats = dict(categories) if categories is not None else default_categories(taxonomy, 0)
    if not folder.is_dir():
        raise InputError(
            "expected a folder of <sample_token>@<CAM>.txt files, got no folder", file=str(folder)
        )
    files = sorted(p for p in folder.iterdir() if p.suffix == ".txt" and p.is_file())
    if not files:
        raise InputError("expected <sample_token>@<CAM>.txt files, got none", file=str(folder))
    index = _ImageIndex(dataset)
    rows: list[int] = []
    values: list[list[float]] = []
    classes: list[str] = []
    where: list[tuple[str, int]] = []
    for p in files:
        row = index.by_key.get(p.stem)
        if row is None:
            raise InputError(
                f"expected <sample_token>@<CAM>.txt naming a camera image of dataset "
                f"{dataset.name!r}, got a name that matches no camera record",
                file=str(p),
                record=p.stem,
                field="file name",
            )
        try:
            text = p.read_text()
        except (OSError, UnicodeDecodeError) as exc:
            raise InputError(f"cannot read detections: {exc}", file=str(p)) from None
        for lineno, line in enumerate(text.splitlines(), start=1):
            parts = line.split()
            if not parts:
                continue
            rec = f"line {lineno}"
            if len(parts) != 6:
                raise InputError(
                    f"expected 6 fields 'cls_id x1 y1 x2 y2 score', got {len(parts)}",
                    file=str(p),
                    record=rec,
                )
            cid = _int_or_none(parts[0])
            if cid is None or cid not in cats:
                raise InputError(
                    f"expected a class id of {sorted(cats)}, got {parts[0]!r}",
                    file=str(p),
                    record=rec,
                    field="cls_id",
                )
            nums: list[float] = []
            for name, text_value in zip(("x1", "y1", "x2", "y2", "score"), parts[1:], strict=True):
                try:
                    nums.append(float(text_value))
                except ValueError:
                    raise InputError(
                        f"expected a number, got {text_value!r:.40}",
                        file=str(p),
                        record=rec,
                        field=name,
                    ) from None
            rows.append(row)
            values.append(nums)
            classes.append(cats[cid])
            where.append((str(p), lineno))
    arr = np.asarray(values, dtype=np.float64).reshape(len(values), 5)
    table = _build_2d(np.asarray(rows, dtype=np.int64), index, classes, arr[:, :4], arr[:, 4])
    bad = _check_split_2d(table, dataset, split)
    if bad is not None:
        raise InputError(
            f"expected an image of a sample of split {split!r}, got another split",
            file=where[bad][0],
            record=Path(where[bad][0]).stem,
            field="file name",
        )
    try:
        return Detections2D.from_arrow(table, taxonomy, origin=str(folder))
    except DetectionValueError as exc:
        file, lineno = where[exc.row]
        raise _remap(exc, file, _TXT_FIELDS, f"line {lineno}") from None


def _int_or_none(text: str) -> int | None:
    try:
        return int(text)
    except ValueError:
        pass
    try:
        v = float(text)
    except ValueError:
        return None
    return int(v) if v.is_integer() else None

"""COCO results JSON (2D): ``[{image_id, category_id, bbox: [x, y, w, h], score}]``.

Import (:func:`read_coco`): images are identified by file name (``image_id`` a string matched
against the dataset's ``sensors.file_path``, exactly or by base name when that is unique) or
through an image list (:func:`~lt3d.detections.formats.images.load_image_list`). Category ids
map through a category list (:func:`~lt3d.detections.formats.images.load_categories`), by
default the taxonomy's classes numbered from 1 in ``classes`` order (COCO ids start at 1).
``x2 = x + w``, ``y2 = y + h``.

Export (:func:`write_coco`): one object per box, ``image_id`` the image's ``file_path`` (so that
:func:`read_coco` matches it back), ``bbox = [x1, y1, x2 - x1, y2 - y1]``. The round trip rests
on ``x1 + (x2 - x1) == x2`` in floating point, which holds whenever ``0 <= x1 <= x2`` (every box
inside the image); a box that starts left of (above) the image, ``x1 < 0 < x2``, may come back
with ``x2`` one ulp off: ``[x, y, w, h]`` cannot represent every such box exactly.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from lt3d.detections.formats.common import (
    check_output_file,
    concat_text,
    first,
    is_number,
    json_numbers,
    json_strings,
    load_json,
    remap,
)
from lt3d.detections.formats.images import (
    ImageIndex,
    build_2d,
    check_split_2d,
    default_categories,
    image_list_rows,
)
from lt3d.detections.lookup import camera_images, check_taxonomy
from lt3d.detections.tables import Detections2D, DetectionValueError
from lt3d.errors import InputError
from lt3d.io.store import Dataset, write_bytes_atomic

# Container field -> COCO field.
_FIELDS = {
    "score": "score",
    "class_name": "category_id",
    "x1_px": "bbox",
    "y1_px": "bbox",
    "x2_px": "bbox",
    "y2_px": "bbox",
}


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
        image_list: an image list (:func:`~lt3d.detections.formats.images.load_image_list`);
            without it ``image_id`` must be a file name.
        categories: category id -> class name; default
            :func:`~lt3d.detections.formats.images.default_categories` (from 1).

    Raises:
        InputError: bad input, naming the file, the record (``[<i>] (image_id ...)``) and field.
    """
    path = Path(path)
    origin = str(path)
    check_taxonomy(dataset, taxonomy)
    cats = dict(categories) if categories is not None else default_categories(taxonomy)
    doc = load_json(path, "COCO results list")
    if not isinstance(doc, list):
        raise InputError(f"expected a list of detections, got {type(doc).__name__}", file=origin)
    index = ImageIndex(dataset)
    ids = image_list_rows(Path(image_list), index) if image_list is not None else None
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
        if not (isinstance(iid, str) or is_number(iid)):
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
        if not isinstance(b, list) or len(b) != 4 or not all(is_number(x) for x in b):
            raise InputError(
                f"expected 4 numbers [x, y, w, h], got {b!r:.60}",
                file=origin,
                record=where,
                field="bbox",
            )
        s = d.get("score")
        if not is_number(s):
            raise InputError(
                f"expected a number, got {s!r:.40}", file=origin, record=where, field="score"
            )
        rows[i] = row
        box[i] = b
        score[i] = s
        classes.append(cats[cid])
        image_ids.append(iid)
    xyxy = np.column_stack([box[:, 0], box[:, 1], box[:, 0] + box[:, 2], box[:, 1] + box[:, 3]])
    table = build_2d(rows, index, classes, xyxy, score)
    refused = check_split_2d(table, dataset, split)
    if refused is not None:
        bad, message = refused
        raise InputError(
            message,
            file=origin,
            record=f"[{bad}] (image_id {image_ids[bad]!r})",
            field="image_id",
        )
    try:
        return Detections2D.from_arrow(table, taxonomy, origin=origin)
    except DetectionValueError as exc:
        raise remap(
            exc, origin, _FIELDS, f"[{exc.row}] (image_id {image_ids[exc.row]!r})"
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
    bad = first(~np.asarray(cls_ids.is_valid().to_numpy(zero_copy_only=False)))
    if bad is not None:
        raise InputError(
            f"expected a category id for class {names[bad].as_py()!r}, got none",
            record=dets.records([bad])[0],
            field="class_name",
        )
    sdt = dets.sample_data_token
    keys = pa.array(list(file_paths), pa.string())
    pos = pc.index_in(sdt, value_set=keys)
    bad = first(~np.asarray(pos.is_valid().to_numpy(zero_copy_only=False)))
    if bad is not None:
        raise InputError(
            "expected an image of the dataset, got an unknown sample_data token",
            record=dets.records([bad])[0],
            field="sample_data_token",
        )
    paths = pa.array(list(file_paths.values()), pa.string()).take(pos)
    if not len(dets):
        return b"[]\n"
    obj = concat_text(
        '{"image_id":',
        json_strings(paths),
        ',"category_id":',
        pc.cast(cls_ids, pa.large_string()),
        ',"bbox":[',
        json_numbers(dets.x1_px),
        ",",
        json_numbers(dets.y1_px),
        ",",
        json_numbers(dets.x2_px - dets.x1_px),
        ",",
        json_numbers(dets.y2_px - dets.y1_px),
        '],"score":',
        json_numbers(dets.score),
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
        categories: category id -> class name; default
            :func:`~lt3d.detections.formats.images.default_categories` (from 1).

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

"""What the 2D formats (COCO, reference txt) share: camera images, image and category lists."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from lt3d.detections.formats.common import first, is_number, load_json, not_in_split
from lt3d.detections.lookup import camera_images, dataset_samples, image_key
from lt3d.detections.tables import positions_within
from lt3d.errors import InputError
from lt3d.io.store import Dataset
from lt3d.taxonomy import load_taxonomy
from lt3d.typing import NDArrayF64, NDArrayI64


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
    doc = load_json(path, "category list")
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


class ImageIndex:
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
        """The row of the image with this file path, or with this (unique) base name."""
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
    return image_list_rows(Path(path), ImageIndex(dataset))


def image_list_rows(path: Path, index: ImageIndex) -> dict[str, int]:
    """:func:`load_image_list` against an existing index."""
    origin = str(path)
    doc = load_json(path, "image list")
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
        if not isinstance(entry, dict) or not (isinstance(iid, str) or is_number(iid)):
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


def build_2d(
    rows: NDArrayI64,
    index: ImageIndex,
    classes: list[str],
    box: NDArrayF64,
    score: NDArrayF64,
) -> pa.Table:
    """A ``detections_2d`` table: one row per box on image ``rows[i]`` of ``index``."""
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


def check_split_2d(table: pa.Table, dataset: Dataset, split: str) -> tuple[int, str] | None:
    """The first row whose sample is not in the split and what it is (None if all are)."""
    samples = dataset_samples(dataset, split)
    pos = pc.index_in(table.column("sample_token"), value_set=samples.column("sample_token"))
    in_split = samples.column("in_split").combine_chunks().take(pos)
    bad = first(~np.asarray(in_split.fill_null(False).to_numpy(zero_copy_only=False)))
    if bad is None:
        return None
    got = not_in_split(dataset, table.column("sample_token")[bad].as_py())
    return bad, f"expected an image of a sample of split {split!r}, {got}"

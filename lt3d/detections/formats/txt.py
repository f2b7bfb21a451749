"""The reference code's per-image text files (2D).

``<dir>/<sample_token>@<CAM>.txt`` with lines ``cls_id x1 y1 x2 y2 score``; ``cls_id`` is 0-based
in the taxonomy's ``classes`` order (for ``nuscenes-lt3d``, the 18-class LT3D order). Lines are
split on whitespace, so the last line parses the same with or without a final newline. (The
reference parser drops the last character of ``score``, assuming a newline: on a last line
without one it loses a digit. We do not reproduce that.) Blank lines are skipped; files not
ending in ``.txt`` are ignored. Import only (:func:`read_txt`).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np

from lt3d.detections.formats.common import remap
from lt3d.detections.formats.images import ImageIndex, build_2d, check_split_2d, default_categories
from lt3d.detections.lookup import check_taxonomy
from lt3d.detections.tables import Detections2D, DetectionValueError
from lt3d.errors import InputError
from lt3d.io.store import Dataset

# Container field -> txt field.
_FIELDS = {
    "score": "score",
    "class_name": "cls_id",
    "x1_px": "x1",
    "y1_px": "y1",
    "x2_px": "x2",
    "y2_px": "y2",
}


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
    index = ImageIndex(dataset)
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
    table = build_2d(np.asarray(rows, dtype=np.int64), index, classes, arr[:, :4], arr[:, 4])
    refused = check_split_2d(table, dataset, split)
    if refused is not None:
        bad, message = refused
        raise InputError(
            message,
            file=where[bad][0],
            record=Path(where[bad][0]).stem,
            field="file name",
        )
    try:
        return Detections2D.from_arrow(table, taxonomy, origin=str(folder))
    except DetectionValueError as exc:
        file, lineno = where[exc.row]
        raise remap(exc, file, _FIELDS, f"line {lineno}") from None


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

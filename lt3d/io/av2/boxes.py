"""AV2 box tables (detections and annotations in the ego frame of a sweep): read, validate, write.

The format is the one av2's detection evaluation takes (``av2.evaluation.detection.eval.evaluate``):
one row per box, columns ``tx_m, ty_m, tz_m, length_m, width_m, height_m, qw, qx, qy, qz``
(scalar-first quaternion), ``log_id``, ``timestamp_ns``, ``category``, plus ``score`` for
detections (``kind="dts"``) or ``num_interior_pts`` for ground truth (``kind="gts"``). Other
columns (``track_uuid`` ...) are kept as they are.

:func:`read_av2_boxes` reads a feather file (or a ``.parquet`` one), validates it and returns the
table in the file's row order with canonical types (float64 geometry and score, int64
``timestamp_ns`` and ``num_interior_pts``, string ``log_id`` and ``category``). Refused, with an
:class:`~lt3d.errors.InputError` naming the file, the row (``row <i>``, 0-based) and the field:
a missing column, a column of the wrong kind, a null, a NaN or infinite geometry value or score,
a quaternion of norm 0 (av2 normalises every other one; on a zero one scipy raises), a category
that is not one of AV2's 30 annotation categories, a negative ``num_interior_pts``.
:func:`write_av2_boxes` writes a table as feather, deterministically (same table, same bytes)
and atomically (a temporary file renamed over the target).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Literal

import numpy as np
import pyarrow as pa

from lt3d.errors import InputError
from lt3d.io.av2.feather import first, first_where, validate

#: Column kinds: ``int`` (int64), ``float`` (float64), ``str`` (string).
Spec = Sequence[tuple[str, str]]

#: The box geometry columns, in av2's order (``ORDERED_CUBOID_COL_NAMES``).
GEOMETRY = ("tx_m", "ty_m", "tz_m", "length_m", "width_m", "height_m", "qw", "qx", "qy", "qz")

_KEYS: Spec = (("log_id", "str"), ("timestamp_ns", "int"), ("category", "str"))
#: The columns of a detections table and their kinds.
DTS_SPEC: Spec = (*((c, "float") for c in GEOMETRY), ("score", "float"), *_KEYS)
#: The columns of a ground-truth table and their kinds.
GTS_SPEC: Spec = (*((c, "float") for c in GEOMETRY), ("num_interior_pts", "int"), *_KEYS)


def av2_categories() -> tuple[str, ...]:
    """AV2's annotation categories (the ``raw_categories`` of the ``av2-lt3d`` taxonomy)."""
    from lt3d.taxonomy import load_taxonomy

    return load_taxonomy("av2-lt3d").raw_categories


def _read(path: Path) -> pa.Table:
    if path.suffix == ".parquet":
        import pyarrow.parquet as pq

        reader = pq.read_table
        what = "a Parquet file"
    else:
        import pyarrow.feather as feather

        def reader(p: Path) -> pa.Table:
            return feather.read_table(p, memory_map=True)

        what = "an Arrow feather file"
    try:
        return reader(path)
    except FileNotFoundError:
        raise InputError("expected an AV2 box file, found none", file=str(path)) from None
    except IsADirectoryError:
        raise InputError("expected an AV2 box file, got a folder", file=str(path)) from None
    except (OSError, pa.ArrowInvalid) as exc:
        detail = " ".join(str(exc).split()) or type(exc).__name__
        raise InputError(f"expected {what} of AV2 boxes, got an unreadable one ({detail})",
                         file=str(path)) from None




def validate_av2_boxes(table: pa.Table, kind: Literal["dts", "gts"], origin: str) -> pa.Table:
    """``table`` validated as an AV2 box table of ``kind`` (module docstring), canonical types.

    :func:`lt3d.io.av2.feather.validate` (every column present and of its kind, no null,
    finite floats; chunk by chunk, a memory-mapped file is not copied), then the box rules of
    the module docstring.

    Raises:
        InputError: naming ``origin``, the row and the field.
    """
    if kind not in ("dts", "gts"):
        raise ValueError(f"kind must be 'dts' or 'gts', got {kind!r}")
    spec = DTS_SPEC if kind == "dts" else GTS_SPEC
    table = validate(table, spec, origin, combine=False)
    zero = first_where(table.column("qw"), lambda v: v == 0.0)
    if zero is not None:  # only then the four columns are compared
        q = [table.column(c).to_numpy() for c in ("qw", "qx", "qy", "qz")]
        row = first((q[0] == 0.0) & (q[1] == 0.0) & (q[2] == 0.0) & (q[3] == 0.0))
        if row is not None:
            raise InputError("expected a quaternion (qw, qx, qy, qz) of non-zero norm, got "
                             "all 0", file=origin, record=f"row {row}", field="qw")
    _check_categories(table.column("category"), origin)
    if kind == "gts":
        pts = table.column("num_interior_pts")
        row = first_where(pts, lambda v: v < 0)
        if row is not None:
            raise InputError(f"expected a count >= 0, got {pts[row].as_py()}", file=origin,
                             record=f"row {row}", field="num_interior_pts")
    return table


def _check_categories(col: pa.Array | pa.ChunkedArray, origin: str) -> None:
    """Refuse a category that is not one of AV2's (checked on the distinct values)."""
    import pyarrow.compute as pc

    enc = pc.dictionary_encode(col)
    if isinstance(enc, pa.ChunkedArray):
        enc = enc.combine_chunks()
    known = set(av2_categories())
    bad = [i for i, v in enumerate(enc.dictionary.to_pylist()) if v not in known]
    if bad:
        codes = enc.indices.to_numpy(zero_copy_only=False)
        row = first(np.isin(codes, bad))
        raise InputError(f"expected one of AV2's annotation categories, got "
                         f"{col[row].as_py()!r}", file=origin, record=f"row {row}",
                         field="category")


def read_av2_boxes(path: Path | str, kind: Literal["dts", "gts"]) -> pa.Table:
    """Read and validate an AV2 box file (feather, or ``.parquet``); module docstring.

    Raises:
        InputError: the file cannot be read or is not a valid AV2 box table of ``kind``.
    """
    path = Path(path)
    return validate_av2_boxes(_read(path), kind, str(path))


def write_av2_boxes(table: pa.Table, path: Path | str) -> Path:
    """Write ``table`` as an (uncompressed) feather file at ``path``, atomically; returns it.

    The schema's metadata is dropped, so the bytes depend on the columns and values only.
    """
    import pyarrow.feather as feather

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        feather.write_feather(table.replace_schema_metadata(None), tmp,
                              compression="uncompressed")
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path

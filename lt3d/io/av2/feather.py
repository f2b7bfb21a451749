"""Reading and validating AV2's feather tables (annotations, poses, calibration, detections).

:func:`read_feather` reads a file whole (columnar, no Python object per row) and checks it
against a column spec (:data:`ANNOTATIONS`, :data:`POSES`, :data:`EXTRINSICS`,
:data:`INTRINSICS`): every column present, of its kind (an integer column takes any integer
type, a float column any float or integer type, a string column string, large string or a
dictionary of strings), no nulls, and finite floats. The table comes back in the file's row
order with canonical types (``int64``, ``float64``, ``string``); other columns are kept as
they are. Each failure is an :class:`~lt3d.errors.InputError` naming the file, the row
(``row <i>``, 0-based) and the field.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pyarrow as pa
import pyarrow.compute as pc

from lt3d.errors import InputError

#: Column kinds: ``int`` (int64), ``float`` (float64), ``str`` (string).
Spec = Sequence[tuple[str, str]]

_BOX: Spec = (
    ("tx_m", "float"), ("ty_m", "float"), ("tz_m", "float"),
    ("length_m", "float"), ("width_m", "float"), ("height_m", "float"),
    ("qw", "float"), ("qx", "float"), ("qy", "float"), ("qz", "float"),
)
#: ``<log>/annotations.feather``, in AV2's column order.
ANNOTATIONS: Spec = (
    ("timestamp_ns", "int"), ("track_uuid", "str"), ("category", "str"),
    ("length_m", "float"), ("width_m", "float"), ("height_m", "float"),
    ("qw", "float"), ("qx", "float"), ("qy", "float"), ("qz", "float"),
    ("tx_m", "float"), ("ty_m", "float"), ("tz_m", "float"), ("num_interior_pts", "int"),
)
#: ``<log>/city_SE3_egovehicle.feather``.
POSES: Spec = (
    ("timestamp_ns", "int"), ("qw", "float"), ("qx", "float"), ("qy", "float"), ("qz", "float"),
    ("tx_m", "float"), ("ty_m", "float"), ("tz_m", "float"),
)
#: ``<log>/calibration/egovehicle_SE3_sensor.feather``.
EXTRINSICS: Spec = (
    ("sensor_name", "str"), ("qw", "float"), ("qx", "float"), ("qy", "float"), ("qz", "float"),
    ("tx_m", "float"), ("ty_m", "float"), ("tz_m", "float"),
)
#: ``<log>/calibration/intrinsics.feather``.
INTRINSICS: Spec = (
    ("sensor_name", "str"), ("fx_px", "float"), ("fy_px", "float"), ("cx_px", "float"),
    ("cy_px", "float"), ("k1", "float"), ("k2", "float"), ("k3", "float"),
    ("height_px", "int"), ("width_px", "int"),
)
#: An AV2 detection file (``lt3d detections import av2``): boxes in the ego frame of a sweep.
DETECTIONS: Spec = (*_BOX, ("score", "float"), ("log_id", "str"), ("timestamp_ns", "int"),
                    ("category", "str"))

#: The canonical Arrow type of each column kind.
KIND_TYPES = {"int": pa.int64(), "float": pa.float64(), "str": pa.string()}


def kind_ok(kind: str, t: pa.DataType) -> bool:
    """Whether an Arrow type holds a column of this kind (``int``, ``float`` or ``str``)."""
    if pa.types.is_dictionary(t):
        return kind == "str" and bool(pa.types.is_string(t.value_type)
                                      or pa.types.is_large_string(t.value_type))
    if kind == "int":
        return bool(pa.types.is_integer(t))
    if kind == "float":
        return bool(pa.types.is_floating(t) or pa.types.is_integer(t))
    return bool(pa.types.is_string(t) or pa.types.is_large_string(t))


def first(mask: npt.NDArray[np.bool_]) -> int | None:
    """The first row where ``mask`` holds, None if none."""
    hits = np.flatnonzero(mask)
    return int(hits[0]) if len(hits) else None


def first_where(col: pa.Array | pa.ChunkedArray,
                bad: Callable[[npt.NDArray[Any]], npt.NDArray[np.bool_]]) -> int | None:
    """The first row where ``bad`` holds, chunk by chunk (no copy of the whole column)."""
    chunks = col.chunks if isinstance(col, pa.ChunkedArray) else [col]
    offset = 0
    for chunk in chunks:
        row = first(bad(chunk.to_numpy(zero_copy_only=False)))
        if row is not None:
            return offset + row
        offset += len(chunk)
    return None


def read_feather(path: Path, spec: Spec, what: str) -> pa.Table:
    """Read an AV2 feather file and validate it against ``spec`` (module docstring).

    Raises:
        InputError: the file cannot be read, or a column is missing, of the wrong kind, null or
            non-finite (naming the file, the row and the field).
    """
    import pyarrow.feather as feather

    try:
        table = feather.read_table(path, memory_map=False)
    except FileNotFoundError:
        raise InputError(f"expected the {what} file, found none", file=str(path)) from None
    except (OSError, pa.ArrowInvalid) as exc:
        detail = " ".join(str(exc).split()) or type(exc).__name__
        raise InputError(f"expected an Arrow feather file ({what}), got an unreadable one "
                         f"({detail})", file=str(path)) from None
    return validate(table, spec, str(path))


def validate(table: pa.Table, spec: Spec, origin: str, *, combine: bool = True) -> pa.Table:
    """``table`` checked against ``spec``, its spec columns cast to canonical types.

    Every column present and of its kind, no null, finite floats; one pass per column, chunk by
    chunk. ``combine``: each spec column is made one chunk (else a memory-mapped file's chunks
    are kept, not copied).

    Raises:
        InputError: as :func:`read_feather`.
    """
    missing = [c for c, _ in spec if c not in table.column_names]
    if missing:
        raise InputError(f"expected columns {[c for c, _ in spec]}, missing {missing} (the file "
                         f"has {table.column_names})", file=origin, field=missing[0])
    for name, kind in spec:
        col = table.column(name)
        if not kind_ok(kind, col.type):
            want = {"int": "an integer", "float": "a floating-point", "str": "a string"}[kind]
            raise InputError(f"expected {want} column, got {col.type}", file=origin, field=name)
        if col.null_count:
            row = first(~np.asarray(col.is_valid().to_numpy(zero_copy_only=False)))
            raise InputError("expected a value, got null", file=origin, record=f"row {row}",
                             field=name)
        target = KIND_TYPES[kind]
        if col.type != target:
            try:
                col = col.cast(target, safe=True)
            except (pa.ArrowInvalid, pa.ArrowNotImplementedError) as exc:
                raise InputError(f"expected values that fit {target}, got {exc}", file=origin,
                                 field=name) from None
            table = table.set_column(table.schema.get_field_index(name), name, col)
        if kind == "float":
            row = first_where(col, lambda v: ~np.isfinite(v))
            if row is not None:
                raise InputError(f"expected a finite number, got {col[row].as_py()!r}",
                                 file=origin, record=f"row {row}", field=name)
        if combine and isinstance(col, pa.ChunkedArray) and col.num_chunks != 1:
            table = table.set_column(table.schema.get_field_index(name), name,
                                     col.combine_chunks())
    return table


def check_unit_quaternions(table: pa.Table, origin: str, tol: float = 1e-3,
                           prefix: str = "") -> None:
    """Refuse a quaternion ``(qw, qx, qy, qz)`` whose norm is not 1 within ``tol``.

    Raises:
        InputError: naming the file, the row and the field (``qw``).
    """
    q = np.column_stack([table.column(prefix + c).to_numpy() for c in ("qw", "qx", "qy", "qz")])
    norm = np.sqrt(np.sum(q * q, axis=1)) if len(q) else np.zeros(0)
    row = first(np.abs(norm - 1.0) > tol)
    if row is not None:
        raise InputError(f"expected a unit quaternion (norm 1 within {tol}), got norm "
                         f"{norm[row]!r}", file=origin, record=f"row {row}", field=prefix + "qw")


def check_known(values: pa.Array | pa.ChunkedArray, known: Sequence[str], origin: str,
                field: str, what: str) -> None:
    """Refuse a value of a string column that is not one of ``known``.

    Raises:
        InputError: naming the file, the first such row and the field.
    """
    ok = pc.is_in(values, value_set=pa.array(list(known), pa.string()))
    row = first(~np.asarray(ok.to_numpy(zero_copy_only=False)))
    if row is not None:
        raise InputError(f"expected {what}, got {values[row].as_py()!r}", file=origin,
                         record=f"row {row}", field=field)

"""Detection tables: frozen struct-of-arrays containers bound to the detection schemas.

:class:`Detections3D` holds one row per 3D box (global frame, av2 box fields, velocity, optional
attribute and logit); :class:`Detections2D` one row per 2D box in image pixels. Both are
columnar: numeric columns are 1-D numpy arrays named as the schema's fields, token and name
columns are Arrow string arrays, and the class is an index into the taxonomy's ``classes``
(``class_index``), so a class that is not a class of the taxonomy cannot be represented.

Conventions:

* ``logit`` is NaN where the detector has none (a null in the table); velocities are NaN where
  not predicted; ``attribute_name`` is null where there is none.
* ``detection_index`` is the position of the box in its sample's list (3D) or image's list (2D);
  it is unique per sample (3D) or per image (2D).
* Every construction validates: a wrong shape or type is a :class:`ValueError`; a bad value is a
  :class:`DetectionValueError` (an :class:`~lt3d.errors.InputError`) naming the record
  (``<sample_token>[<detection_index>]``, or ``<sample_token>@<channel>[<detection_index>]`` in
  2D), the field, the value and the row. Refused values: a non-finite score, box centre, size or
  rotation; a non-positive size; a zero-norm quaternion; an infinite velocity or logit; a 2D box
  with ``x2 < x1`` or ``y2 < y1`` (zero-width and zero-height boxes are accepted); a negative or
  duplicate ``detection_index``.
* The empty case is a container of length 0 with correctly typed columns (:meth:`empty`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, Self

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from lt3d.errors import InputError
from lt3d.io.parquet import conform
from lt3d.io.schemas import schema_of
from lt3d.taxonomy import load_taxonomy
from lt3d.typing import NDArrayBool, NDArrayF64, NDArrayI64

_INT32_MAX = 2**31 - 1


class DetectionValueError(InputError):
    """A bad value in a detection container.

    Attributes:
        row: the offending row of the container (0-based), so that an importer can name the
            record and field of its own file format.
    """

    def __init__(
        self,
        message: str,
        *,
        row: int,
        record: str | None = None,
        field: str | None = None,
        file: str | None = None,
    ) -> None:
        self.row = row
        super().__init__(message, file=file, record=record, field=field)


def positions_within(keys: Any) -> NDArrayI64:
    """Position of each row among the rows with the same key, in row order.

    Args:
        keys: (N,) Arrow array or chunked array of group keys (e.g. sample tokens).

    Returns:
        (N,) int64: 0 for the first row of each key, 1 for the second, ...
    """
    codes = _codes(keys)
    n = len(codes)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    order = np.argsort(codes, kind="stable")
    sorted_codes = codes[order]
    starts = np.r_[0, np.nonzero(sorted_codes[1:] != sorted_codes[:-1])[0] + 1]
    first = np.repeat(starts, np.diff(np.r_[starts, n]))
    pos = np.empty(n, dtype=np.int64)
    pos[order] = np.arange(n, dtype=np.int64) - first
    return pos


def _codes(keys: Any) -> NDArrayI64:
    """Dictionary codes of a string column (first-appearance order)."""
    arr = keys.combine_chunks() if isinstance(keys, pa.ChunkedArray) else keys
    enc = arr.dictionary_encode()
    return np.asarray(enc.indices.to_numpy(zero_copy_only=False), dtype=np.int64)


def _f64(owner: str, name: str, value: Any, n: int | None) -> NDArrayF64:
    if isinstance(value, pa.Array | pa.ChunkedArray):
        value = value.to_numpy(zero_copy_only=False)
    arr = np.asarray(value)
    if arr.dtype.kind not in "fiu":
        raise ValueError(f"{owner}.{name}: expected a numeric array, got dtype {arr.dtype}")
    arr = np.ascontiguousarray(arr, dtype=np.float64)
    _check_shape(owner, name, arr.shape, n)
    return arr


def _i64(owner: str, name: str, value: Any, n: int | None) -> NDArrayI64:
    if isinstance(value, pa.Array | pa.ChunkedArray):
        value = value.to_numpy(zero_copy_only=False)
    arr = np.asarray(value)
    if arr.size == 0 and arr.dtype.kind == "f":
        arr = arr.astype(np.int64)
    if arr.dtype.kind not in "iu":
        raise ValueError(f"{owner}.{name}: expected an integer array, got dtype {arr.dtype}")
    arr = np.ascontiguousarray(arr, dtype=np.int64)
    _check_shape(owner, name, arr.shape, n)
    return arr


def _check_shape(owner: str, name: str, shape: tuple[int, ...], n: int | None) -> None:
    if len(shape) != 1 or (n is not None and shape[0] != n):
        want = "(N,)" if n is None else f"(N,)=({n},)"
        raise ValueError(f"{owner}.{name}: expected shape {want}, got {shape}")


def _str(owner: str, name: str, value: Any, n: int | None, *, nullable: bool) -> Any:
    if isinstance(value, pa.ChunkedArray):
        value = value.combine_chunks()
    if not isinstance(value, pa.Array):
        try:
            value = pa.array(value, pa.string())
        except (pa.ArrowInvalid, pa.ArrowTypeError, TypeError) as exc:
            raise ValueError(f"{owner}.{name}: expected strings ({exc})") from None
    if pa.types.is_dictionary(value.type):
        value = value.cast(value.type.value_type)
    if pa.types.is_large_string(value.type):
        value = value.cast(pa.string())
    if not pa.types.is_string(value.type):
        raise ValueError(f"{owner}.{name}: expected a string array, got {value.type}")
    _check_shape(owner, name, (len(value),), n)
    if not nullable and value.null_count:
        raise ValueError(f"{owner}.{name}: expected no nulls, got {value.null_count}")
    return value


@dataclass(frozen=True, eq=False)
class _Detections:
    """Columns shared by the 3D and 2D containers (see the subclasses)."""

    _TABLE: ClassVar[str]
    _STRINGS: ClassVar[tuple[str, ...]]
    _NULLABLE_STRINGS: ClassVar[tuple[str, ...]] = ()
    _GROUP: ClassVar[tuple[str, ...]]

    taxonomy: str
    sample_token: Any
    scene_token: Any
    detection_index: NDArrayI64
    class_index: NDArrayI64
    score: NDArrayF64
    logit: NDArrayF64

    # -- construction ----------------------------------------------------------------------
    def __post_init__(self) -> None:
        owner = type(self).__name__
        tax = load_taxonomy(self.taxonomy)
        n = len(_f64(owner, "score", self.score, None))
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name == "taxonomy":
                continue
            if f.name in self._STRINGS:
                value = _str(owner, f.name, value, n, nullable=f.name in self._NULLABLE_STRINGS)
            elif f.name in ("detection_index", "class_index"):
                value = _i64(owner, f.name, value, n)
            else:
                value = _f64(owner, f.name, value, n)
            object.__setattr__(self, f.name, value)
        bad = (self.class_index < 0) | (self.class_index >= len(tax.classes))
        if bad.any():
            raise ValueError(
                f"{owner}.class_index: expected indices into the {len(tax.classes)} classes of "
                f"{tax.name}, got {int(self.class_index[np.argmax(bad)])}"
            )
        self._check_values()

    @classmethod
    def empty(cls, taxonomy: str) -> Self:
        """A container with no rows."""
        return cls.from_arrow(schema_of(cls._TABLE).empty_table(), taxonomy)

    @classmethod
    def from_arrow(cls, table: pa.Table, taxonomy: str, *, origin: str | None = None) -> Self:
        """Build from a table of the container's schema (columns matched by name).

        Args:
            table: the detections, with every column of the schema.
            taxonomy: the taxonomy whose classes ``class_name`` must be.
            origin: the file the table comes from, named in errors.

        Raises:
            SchemaError: a missing or extra column, a null in a required column, a bad type.
            DetectionValueError: a class that is not a class of the taxonomy, or a bad value.
        """
        t = conform(table, cls._TABLE, origin=origin or cls._TABLE)
        tax = load_taxonomy(taxonomy)
        cols: dict[str, Any] = {}
        names = t.column("class_name").combine_chunks()
        idx = pc.index_in(names, value_set=pa.array(list(tax.classes), pa.string()))
        missing = np.nonzero(~np.asarray(idx.is_valid().to_numpy(zero_copy_only=False)))[0]
        if len(missing):
            row = int(missing[0])
            raise DetectionValueError(
                f"expected a class of taxonomy {tax.name} {list(tax.classes)}, "
                f"got {names[row].as_py()!r}",
                row=row,
                record=_record_of(cls._GROUP, t, row),
                field="class_name",
                file=origin,
            )
        cols["class_index"] = np.asarray(idx.to_numpy(zero_copy_only=False), dtype=np.int64)
        for f in dataclasses.fields(cls):
            if f.name in ("taxonomy", "class_index"):
                continue
            col = t.column(f.name)
            if f.name in cls._STRINGS:
                cols[f.name] = col.combine_chunks()
            elif f.name == "detection_index":
                cols[f.name] = col.to_numpy()
            else:
                cols[f.name] = col.fill_null(np.nan).to_numpy()
        try:
            return cls(taxonomy=taxonomy, **cols)
        except DetectionValueError as exc:
            raise DetectionValueError(
                exc.reason, row=exc.row, record=exc.record, field=exc.field, file=origin
            ) from None

    @classmethod
    def from_columns(cls, taxonomy: str, **columns: Any) -> Self:
        """Build from columns by schema name, with ``class_name`` given as names.

        Optional columns get their defaults when absent: ``detection_index`` the position of
        the row in its sample's (3D) or image's (2D) list, ``logit`` null, and in 3D the
        velocities NaN and ``attribute_name`` null.

        Raises:
            SchemaError: a required column missing or of the wrong type.
            DetectionValueError: a bad value (see the module docstring).
        """
        schema = schema_of(cls._TABLE)
        n = len(columns["class_name"]) if "class_name" in columns else 0
        cols = dict(columns)
        if "detection_index" not in cols and all(g in cols for g in cls._GROUP):
            cols["detection_index"] = positions_within(_group_key(cls._GROUP, cols))
        for name, default in cls._defaults(n).items():
            cols.setdefault(name, default)
        arrays = []
        for field in schema:
            if field.name not in cols:
                arrays.append(pa.nulls(n, field.type))  # conform names the missing column
                continue
            arrays.append(
                pa.array(cols[field.name])
                if not isinstance(cols[field.name], pa.Array | pa.ChunkedArray)
                else cols[field.name]
            )
        table = pa.table(dict(zip(schema.names, arrays, strict=True)))
        return cls.from_arrow(table, taxonomy)

    @classmethod
    def _defaults(cls, n: int) -> dict[str, Any]:
        return {"logit": pa.nulls(n, pa.float64())}

    @classmethod
    def concat(cls, parts: Sequence[Self], taxonomy: str) -> Self:
        """Rows of ``parts`` one after the other (all of taxonomy ``taxonomy``)."""
        for p in parts:
            if p.taxonomy != taxonomy:
                raise ValueError(
                    f"{cls.__name__}.concat: expected taxonomy {taxonomy!r}, got {p.taxonomy!r}"
                )
        if not parts:
            return cls.empty(taxonomy)
        cols: dict[str, Any] = {}
        for f in dataclasses.fields(cls):
            if f.name == "taxonomy":
                continue
            values = [getattr(p, f.name) for p in parts]
            if f.name in cls._STRINGS:
                cols[f.name] = pa.concat_arrays(values)
            else:
                cols[f.name] = np.concatenate(values)
        return cls(taxonomy=taxonomy, **cols)

    # -- access ----------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.score)

    @property
    def classes(self) -> tuple[str, ...]:
        """The taxonomy's classes; ``class_index`` indexes this tuple."""
        return load_taxonomy(self.taxonomy).classes

    @property
    def class_name(self) -> Any:
        """(N,) Arrow string array of class names."""
        return pa.array(list(self.classes), pa.string()).take(pa.array(self.class_index))

    def subset(self, mask: NDArrayBool) -> Self:
        """The rows where ``mask`` is true.

        Args:
            mask: (N,) boolean.

        Raises:
            ValueError: ``mask`` is not a boolean array of shape (N,).
        """
        mask = np.asarray(mask)
        if mask.dtype != np.bool_ or mask.shape != (len(self),):
            raise ValueError(
                f"{type(self).__name__}.subset: expected a boolean mask of shape "
                f"({len(self)},), got {mask.dtype} {mask.shape}"
            )
        return self.take(np.nonzero(mask)[0])

    def take(self, indices: NDArrayI64) -> Self:
        """The rows at ``indices`` (a (K,) integer array), in that order."""
        idx = np.asarray(indices, dtype=np.int64)
        cols: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            if f.name == "taxonomy":
                continue
            value = getattr(self, f.name)
            if f.name in self._STRINGS:
                cols[f.name] = value.take(pa.array(idx, pa.int64()))
            else:
                cols[f.name] = value[idx]
        return type(self)(taxonomy=self.taxonomy, **cols)

    def to_arrow(self) -> pa.Table:
        """The rows as a table of the container's schema (``logit`` NaN becomes null)."""
        schema = schema_of(self._TABLE)
        arrays = []
        for field in schema:
            if field.name == "class_name":
                arrays.append(self.class_name)
                continue
            value = getattr(self, field.name)
            if field.name in self._STRINGS:
                arrays.append(value)
            elif field.name == "logit":
                arrays.append(pa.array(value, pa.float64(), from_pandas=True))
            else:
                arrays.append(pa.array(value, field.type))
        return pa.Table.from_arrays(arrays, schema=schema)

    def equals(self, other: object) -> bool:
        """Same type, taxonomy and rows (NaNs compare equal)."""
        if not isinstance(other, _Detections) or type(other) is not type(self):
            return False
        if other.taxonomy != self.taxonomy or len(other) != len(self):
            return False
        for f in dataclasses.fields(self):
            a, b = getattr(self, f.name), getattr(other, f.name)
            if f.name == "taxonomy":
                continue
            if f.name in self._STRINGS:
                if not a.equals(b):
                    return False
            elif not np.array_equal(a, b, equal_nan=a.dtype.kind == "f"):
                return False
        return True

    def records(self, rows: NDArrayI64 | Sequence[int]) -> list[str]:
        """Record names of some rows (as named in errors)."""
        t = pa.table({g: getattr(self, g) for g in self._GROUP}).append_column(
            "detection_index", pa.array(self.detection_index)
        )
        return [_record_of(self._GROUP, t, int(r)) for r in rows]

    # -- validation ------------------------------------------------------------------------
    def _fail(self, mask: Any, field: str, message: str, value: Any) -> None:
        if np.any(mask):
            row = int(np.argmax(mask))
            v = value[row]
            got = repr(float(v)) if np.ndim(v) == 0 else repr([float(x) for x in v])
            raise DetectionValueError(
                f"{message}, got {got}", row=row, record=self.records([row])[0], field=field
            )

    def _check_common(self) -> None:
        s = self.score
        self._fail(~np.isfinite(s), "score", "expected a finite score", s)
        self._fail(np.isinf(self.logit), "logit", "expected a finite logit or none", self.logit)
        di = self.detection_index
        self._fail(di < 0, "detection_index", "expected a non-negative index", di)
        self._fail(di > _INT32_MAX, "detection_index", "expected an int32 index", di)
        if len(self) > 1:
            key = _codes(_group_key(self._GROUP, {g: getattr(self, g) for g in self._GROUP}))
            order = np.lexsort((di, key))
            dup = (key[order][1:] == key[order][:-1]) & (di[order][1:] == di[order][:-1])
            if dup.any():
                row = int(order[1:][np.argmax(dup)])
                raise DetectionValueError(
                    f"expected a detection_index unique per {'/'.join(self._GROUP)}, "
                    f"got {int(di[row])} twice",
                    row=row,
                    record=self.records([row])[0],
                    field="detection_index",
                )

    def _check_values(self) -> None:  # pragma: no cover - overridden
        raise NotImplementedError


def _group_key(group: tuple[str, ...], cols: Mapping[str, Any]) -> Any:
    arrays = [_str("detections", g, cols[g], None, nullable=False) for g in group]
    if len(arrays) == 1:
        return arrays[0]
    return pc.binary_join_element_wise(*arrays, "@")


def _record_of(group: tuple[str, ...], t: pa.Table, row: int) -> str:
    head = "@".join(str(t.column(g)[row].as_py()) for g in group)
    return f"{head}[{t.column('detection_index')[row].as_py()}]"


@dataclass(frozen=True, eq=False)
class Detections3D(_Detections):
    """3D detections in the global frame, one row per box (schema ``detections_3d``).

    Attributes:
        taxonomy: name of the taxonomy ``class_index`` refers to.
        sample_token: (N,) Arrow strings, the sample of each box.
        scene_token: (N,) Arrow strings, the scene of the sample.
        detection_index: (N,) int64, position of the box in its sample's list.
        class_index: (N,) int64, index into the taxonomy's ``classes``.
        score: (N,) float64 confidence.
        logit: (N,) float64 raw logit, NaN where none.
        tx_m, ty_m, tz_m: (N,) box centre, global frame, metres.
        length_m, width_m, height_m: (N,) box extents along its x, y, z axes, metres.
        qw, qx, qy, qz: (N,) box rotation, global frame, scalar-first quaternion.
        vx_m_per_s, vy_m_per_s: (N,) velocity, global frame; NaN where not predicted.
        attribute_name: (N,) Arrow strings, null where none.
    """

    _TABLE: ClassVar[str] = "detections_3d"
    _STRINGS: ClassVar[tuple[str, ...]] = ("sample_token", "scene_token", "attribute_name")
    _NULLABLE_STRINGS: ClassVar[tuple[str, ...]] = ("attribute_name",)
    _GROUP: ClassVar[tuple[str, ...]] = ("sample_token",)

    tx_m: NDArrayF64
    ty_m: NDArrayF64
    tz_m: NDArrayF64
    length_m: NDArrayF64
    width_m: NDArrayF64
    height_m: NDArrayF64
    qw: NDArrayF64
    qx: NDArrayF64
    qy: NDArrayF64
    qz: NDArrayF64
    vx_m_per_s: NDArrayF64
    vy_m_per_s: NDArrayF64
    attribute_name: Any

    @classmethod
    def _defaults(cls, n: int) -> dict[str, Any]:
        return {
            "logit": pa.nulls(n, pa.float64()),
            "vx_m_per_s": np.full(n, np.nan),
            "vy_m_per_s": np.full(n, np.nan),
            "attribute_name": pa.nulls(n, pa.string()),
        }

    def _check_values(self) -> None:
        self._check_common()
        xyz = np.column_stack([self.tx_m, self.ty_m, self.tz_m])
        q = np.column_stack([self.qw, self.qx, self.qy, self.qz])
        vel = np.column_stack([self.vx_m_per_s, self.vy_m_per_s])
        self._fail(~np.isfinite(xyz).all(axis=1), "tx_m/ty_m/tz_m", "expected finite numbers", xyz)
        for name, col in (
            ("length_m", self.length_m),
            ("width_m", self.width_m),
            ("height_m", self.height_m),
        ):
            self._fail(~np.isfinite(col), name, "expected a finite size", col)
            self._fail(col <= 0, name, "expected a positive size", col)
        self._fail(~np.isfinite(q).all(axis=1), "qw/qx/qy/qz", "expected finite numbers", q)
        self._fail((q == 0).all(axis=1), "qw/qx/qy/qz", "expected a non-zero quaternion", q)
        self._fail(
            np.isinf(vel).any(axis=1),
            "vx_m_per_s/vy_m_per_s",
            "expected finite numbers or NaN",
            vel,
        )


@dataclass(frozen=True, eq=False)
class Detections2D(_Detections):
    """2D detections in image pixels, one row per box (schema ``detections_2d``).

    Attributes:
        taxonomy: name of the taxonomy ``class_index`` refers to.
        sample_token: (N,) Arrow strings, the sample of each box.
        scene_token: (N,) Arrow strings, the scene of the sample.
        sample_data_token: (N,) Arrow strings, the image (key-frame camera sample_data).
        channel: (N,) Arrow strings, the camera channel, e.g. ``CAM_FRONT``.
        detection_index: (N,) int64, position of the box in its image's list.
        class_index: (N,) int64, index into the taxonomy's ``classes``.
        score: (N,) float64 confidence.
        logit: (N,) float64 raw logit, NaN where none.
        x1_px, y1_px, x2_px, y2_px: (N,) box corners (top-left, bottom-right), pixels.
    """

    _TABLE: ClassVar[str] = "detections_2d"
    _STRINGS: ClassVar[tuple[str, ...]] = (
        "sample_token",
        "scene_token",
        "sample_data_token",
        "channel",
    )
    _GROUP: ClassVar[tuple[str, ...]] = ("sample_token", "channel")

    sample_data_token: Any
    channel: Any
    x1_px: NDArrayF64
    y1_px: NDArrayF64
    x2_px: NDArrayF64
    y2_px: NDArrayF64

    def _check_values(self) -> None:
        self._check_common()
        for name in ("x1_px", "y1_px", "x2_px", "y2_px"):
            col = getattr(self, name)
            self._fail(~np.isfinite(col), name, "expected a finite coordinate", col)
        self._fail(
            self.x2_px < self.x1_px,
            "x2_px",
            "expected x2_px >= x1_px",
            np.column_stack([self.x1_px, self.x2_px]),
        )
        self._fail(
            self.y2_px < self.y1_px,
            "y2_px",
            "expected y2_px >= y1_px",
            np.column_stack([self.y1_px, self.y2_px]),
        )


Detections = Detections3D | Detections2D

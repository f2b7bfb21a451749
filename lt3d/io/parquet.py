"""Validated, atomic Parquet reads and writes bound to the schemas of :mod:`lt3d.io.schemas`."""

from __future__ import annotations

import os
import uuid
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from lt3d.errors import SchemaError
from lt3d.io import faults
from lt3d.io.schemas import SCHEMA_VERSION, schema_of

# Fixed writer options: the same table gives the same bytes.
_WRITE_OPTS = {"compression": "zstd", "compression_level": 1}
_ROW_GROUP = 256 * 1024
_HIGH_CARDINALITY = ("token", "prev", "next", "file_path")


def _dictionary_columns(schema: pa.Schema) -> list[str]:
    """String columns worth dictionary-encoding (not tokens, pointers or paths)."""
    return [
        f.name
        for f in schema
        if (pa.types.is_string(f.type) or pa.types.is_list(f.type))
        and not f.name.endswith(_HIGH_CARDINALITY)
    ]


def conform(table: pa.Table | pa.RecordBatch, name: str, *, origin: str = "table") -> pa.Table:
    """Cast ``table`` to the declared schema of ``name``, or raise :class:`SchemaError`.

    Columns are matched by name and put in schema order; a missing or extra column, an unsafe
    cast, or a null in a non-nullable field is an error naming the column.
    """
    schema = schema_of(name)
    if isinstance(table, pa.RecordBatch):
        table = pa.Table.from_batches([table])
    have = set(table.column_names)
    want = [f.name for f in schema]
    missing = [c for c in want if c not in have]
    extra = [c for c in table.column_names if c not in set(want)]
    if missing or extra:
        raise SchemaError(
            f"{origin}: table {name!r} expected columns {want}, missing {missing}, extra {extra}"
        )
    columns = []
    for field in schema:
        col = table.column(field.name)
        if not field.nullable and col.null_count:
            raise SchemaError(
                f"{origin}: table {name!r} column {field.name!r} expected no nulls, "
                f"got {col.null_count}"
            )
        if col.type != field.type:
            try:
                col = col.cast(field.type, safe=True)
            except (pa.ArrowInvalid, pa.ArrowNotImplementedError) as exc:
                raise SchemaError(
                    f"{origin}: table {name!r} column {field.name!r} expected {field.type}, "
                    f"got {col.type} ({exc})"
                ) from None
        columns.append(col)
    return pa.Table.from_arrays(columns, schema=schema)


def _tmp_path(path: Path) -> Path:
    return path.with_name(f".{path.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}")


def write_table(table: pa.Table, path: str | Path, name: str) -> Path:
    """Validate ``table`` against schema ``name`` and write it atomically to ``path``.

    The file appears complete or not at all (written to a temporary name, then renamed).
    """
    path = Path(path)
    data = conform(table, name, origin=str(path))
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_path(path)
    try:
        pq.write_table(
            data,
            tmp,
            row_group_size=_ROW_GROUP,
            use_dictionary=_dictionary_columns(data.schema),
            **_WRITE_OPTS,
        )
        faults.point("write", path)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


@contextmanager
def table_writer(path: str | Path, name: str) -> Iterator[_BatchWriter]:
    """Stream record batches into one Parquet file of schema ``name``, atomically.

    Usage: ``with table_writer(p, "sweeps") as w: w.write(batch)``. Nothing is visible at ``path``
    unless the block completes.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_path(path)
    writer = _BatchWriter(tmp, name, str(path))
    try:
        yield writer
        writer.close()
        faults.point("write", path)
        os.replace(tmp, path)
    finally:
        writer.close()
        tmp.unlink(missing_ok=True)


class _BatchWriter:
    def __init__(self, tmp: Path, name: str, origin: str) -> None:
        self._name = name
        self._origin = origin
        schema = schema_of(name)
        self._writer: pq.ParquetWriter | None = pq.ParquetWriter(
            tmp, schema, use_dictionary=_dictionary_columns(schema), **_WRITE_OPTS
        )
        self.rows = 0

    def write(self, batches: pa.Table | pa.RecordBatch | Iterable[pa.RecordBatch]) -> None:
        if self._writer is None:
            raise SchemaError(f"{self._origin}: writer already closed")
        if isinstance(batches, pa.Table | pa.RecordBatch):
            batches = [batches]
        for batch in batches:
            data = conform(batch, self._name, origin=self._origin)
            self._writer.write_table(data, row_group_size=_ROW_GROUP)
            self.rows += data.num_rows

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None


def _unreadable(path: Path, exc: BaseException) -> SchemaError:
    """The error of a Parquet file that cannot be read, naming it (not pyarrow's bare text)."""
    if isinstance(exc, OSError) and exc.errno is not None and exc.strerror:
        return SchemaError(f"{path}: cannot read the Parquet file: {exc.strerror}")
    detail = " ".join(str(exc).split()) or type(exc).__name__
    if "FieldRef" in detail:  # a column the file lacks: not damage
        return SchemaError(f"{path}: expected the columns asked for, got {detail}")
    return SchemaError(
        f"{path}: cannot read the Parquet file (truncated or damaged: {detail}); "
        "run `lt3d check --deep` or re-run the stage that wrote it"
    )


# What pyarrow raises on a damaged file (ArrowIOError is OSError).
_READ_ERRORS = (pa.ArrowInvalid, pa.ArrowIOError, OSError)


def _check_file(path: Path, name: str) -> None:
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such table file")
    try:
        meta = pq.read_schema(path).metadata or {}
    except _READ_ERRORS as exc:
        raise _unreadable(path, exc) from None
    table_name = meta.get(b"lt3d.table", b"").decode()
    version = meta.get(b"lt3d.schema_version", b"").decode()
    if table_name != name:
        raise SchemaError(f"{path}: expected table {name!r}, got {table_name or 'no lt3d table'!r}")
    if version != str(SCHEMA_VERSION):
        raise SchemaError(
            f"{path}: table {name!r} expected schema version {SCHEMA_VERSION}, got {version!r}; "
            "re-ingest or re-run the stage that wrote it"
        )


def iter_table(
    path: str | Path, name: str, *, columns: list[str], batch_size: int = 256 * 1024
) -> Iterator[pa.RecordBatch]:
    """Stream a table written by :func:`write_table` in record batches of ``columns``.

    Raises:
        SchemaError: the file is not a table ``name`` of the current schema version, or it
            cannot be read (truncated or damaged; the error names the file).
    """
    path = Path(path)
    _check_file(path, name)
    try:
        yield from pq.ParquetFile(path).iter_batches(batch_size=batch_size, columns=columns)
    except _READ_ERRORS as exc:
        raise _unreadable(path, exc) from None


def read_columns(
    path: str | Path, name: str, columns: list[str], *, dictionary: list[str] | None = None
) -> pa.Table:
    """Read some columns of a table, checking its schema version first.

    ``dictionary`` names string columns to read dictionary-encoded (much faster for columns with
    few distinct values, such as tokens repeated over many rows or class names).

    Raises:
        SchemaError: as :func:`read_table`.
    """
    path = Path(path)
    _check_file(path, name)
    try:
        return pq.read_table(path, columns=columns, read_dictionary=dictionary or None)
    except _READ_ERRORS as exc:
        raise _unreadable(path, exc) from None


def read_table(
    path: str | Path, name: str, *, columns: list[str] | None = None, filters: object = None
) -> pa.Table:
    """Read a Parquet file written by :func:`write_table`, checking its schema and version.

    Raises:
        SchemaError: the file is not a table ``name`` of the current schema version, or it
            cannot be read (truncated, damaged or unreadable; the error names the file).
        FileNotFoundError: no such file.
    """
    path = Path(path)
    _check_file(path, name)
    try:
        table = pq.read_table(path, columns=columns, filters=filters)
    except _READ_ERRORS as exc:
        raise _unreadable(path, exc) from None
    if columns is None:
        return conform(table, name, origin=str(path))
    return table

"""Load the JSON tables of one nuScenes-format dataset version into Arrow, and validate them.

:class:`Tables` reads each table file into an Arrow table (a ``rowid`` column first: the record's
position among the records loaded), two files at a time:

- the compiled reader (:func:`lt3d.io.ingest.jsontables.read_table`) takes every file it can
  vouch for, which is every well-formed table of the shapes nuScenes writes;
- any other file (and ``calibrated_sensor``, whose intrinsics are nested arrays) is read by
  DuckDB's ``read_json``, the exact reader, which also gives the error of a file it refuses
  (turned into a precise :class:`~lt3d.errors.InputError` by ``_diagnose``).

Every table's tokens go into a :class:`~lt3d.io.ingest.tokens.TokenIndex` (the uniqueness
check), and each reference column is looked up once in its target's index: the reference and
pointer checks and the output joins (:mod:`lt3d.io.ingest.nuscenes`) share these row arrays.

Each check first asks the arrays (null counts, the index, numpy over the numbers); only when that
finds a suspect does the check run its SQL over the tables (DuckDB on the Arrow tables), which
decides and names the first offending record in table order, field and value. So the errors are
the SQL's, on every path, and a valid dataset runs no SQL check at all.
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Mapping
from concurrent.futures import Executor, Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import duckdb
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from lt3d.errors import InputError
from lt3d.io.ingest.jsontables import KINDS, FastPathRefused, read_table
from lt3d.io.ingest.scans import paths_suspect, vectors_suspect
from lt3d.io.ingest.tokens import TokenIndex
from lt3d.typing import NDArrayBool, NDArrayI32

log = logging.getLogger(__name__)

#: Tolerance on ``| ||q|| - 1 |`` for rotation quaternions.
UNIT_QUATERNION_TOL = 1e-3

_V = "VARCHAR"
_D = "DOUBLE"
_B = "BIGINT"
# Columns read from each table, with their DuckDB types. Other fields are ignored.
TABLE_COLUMNS: dict[str, dict[str, str]] = {
    "log": {"token": _V, "logfile": _V, "vehicle": _V, "date_captured": _V, "location": _V},
    "scene": {
        "token": _V,
        "name": _V,
        "description": _V,
        "log_token": _V,
        "nbr_samples": _B,
        "first_sample_token": _V,
        "last_sample_token": _V,
    },
    "sample": {"token": _V, "timestamp": _D, "scene_token": _V, "prev": _V, "next": _V},
    "sample_data": {
        "token": _V,
        "sample_token": _V,
        "ego_pose_token": _V,
        "calibrated_sensor_token": _V,
        "timestamp": _D,
        "fileformat": _V,
        "is_key_frame": "BOOLEAN",
        "height": _B,
        "width": _B,
        "filename": _V,
        "prev": _V,
        "next": _V,
    },
    "ego_pose": {"token": _V, "translation": "DOUBLE[]", "rotation": "DOUBLE[]", "timestamp": _D},
    "calibrated_sensor": {
        "token": _V,
        "sensor_token": _V,
        "translation": "DOUBLE[]",
        "rotation": "DOUBLE[]",
        "camera_intrinsic": "DOUBLE[][]",
    },
    "sensor": {"token": _V, "channel": _V, "modality": _V},
    "sample_annotation": {
        "token": _V,
        "sample_token": _V,
        "instance_token": _V,
        "visibility_token": _V,
        "attribute_tokens": "VARCHAR[]",
        "translation": "DOUBLE[]",
        "size": "DOUBLE[]",
        "rotation": "DOUBLE[]",
        "prev": _V,
        "next": _V,
        "num_lidar_pts": _B,
        "num_radar_pts": _B,
    },
    "instance": {
        "token": _V,
        "category_token": _V,
        "nbr_annotations": _B,
        "first_annotation_token": _V,
        "last_annotation_token": _V,
    },
    "category": {"token": _V, "name": _V, "description": _V},
    "attribute": {"token": _V, "name": _V, "description": _V},
    "visibility": {"token": _V, "level": _V, "description": _V},
}

REQUIRED: dict[str, tuple[str, ...]] = {
    "log": ("token",),
    "scene": ("token", "name", "log_token"),
    "sample": ("token", "timestamp", "scene_token"),
    "sample_data": (
        "token",
        "sample_token",
        "ego_pose_token",
        "calibrated_sensor_token",
        "timestamp",
        "is_key_frame",
        "filename",
    ),
    "ego_pose": ("token", "translation", "rotation"),
    "calibrated_sensor": ("token", "sensor_token", "translation", "rotation"),
    "sensor": ("token", "channel"),
    "sample_annotation": (
        "token",
        "sample_token",
        "instance_token",
        "translation",
        "size",
        "rotation",
        "num_lidar_pts",
        "num_radar_pts",
    ),
    "instance": ("token", "category_token"),
    "category": ("token", "name"),
    "attribute": ("token", "name"),
    "visibility": ("token", "level"),
}

# (child table, field, parent table): references a record cannot do without.
REFERENCES = (
    ("scene", "log_token", "log"),
    ("sample", "scene_token", "scene"),
    ("sample_data", "sample_token", "sample"),
    ("sample_data", "ego_pose_token", "ego_pose"),
    ("sample_data", "calibrated_sensor_token", "calibrated_sensor"),
    ("calibrated_sensor", "sensor_token", "sensor"),
    ("sample_annotation", "sample_token", "sample"),
    ("sample_annotation", "instance_token", "instance"),
    ("sample_annotation", "visibility_token", "visibility"),
    ("instance", "category_token", "category"),
)

# (table, field, target table): chain pointers that may dangle in truncated exports.
POINTERS = (
    ("scene", "first_sample_token", "sample"),
    ("scene", "last_sample_token", "sample"),
    ("sample", "prev", "sample"),
    ("sample", "next", "sample"),
    ("sample_data", "prev", "sample_data"),
    ("sample_data", "next", "sample_data"),
    ("sample_annotation", "prev", "sample_annotation"),
    ("sample_annotation", "next", "sample_annotation"),
    ("instance", "first_annotation_token", "sample_annotation"),
    ("instance", "last_annotation_token", "sample_annotation"),
)

# (table, field, length, kind): numeric vectors to validate.
VECTORS = (
    ("ego_pose", "translation", 3, "finite"),
    ("ego_pose", "rotation", 4, "unit"),
    ("calibrated_sensor", "translation", 3, "finite"),
    ("calibrated_sensor", "rotation", 4, "unit"),
    ("sample_annotation", "translation", 3, "finite"),
    ("sample_annotation", "size", 3, "positive"),
    ("sample_annotation", "rotation", 4, "unit"),
)

# Load order: the biggest tables first, so that two loaders stay busy.
_SIZE_RANK = {"sample_data": 3, "sample_annotation": 2, "ego_pose": 1}
# A quaternion whose norm the scan puts this close to the tolerance is left to the SQL check.
_NORM_MARGIN = 1e-9


def _blank_to_null(col: str) -> str:
    return f"nullif({col}, '')"


def _array(col: pa.ChunkedArray | pa.Array) -> pa.Array:
    """``col`` as one array (no copy when it is one chunk, as ``combine_chunks`` would make)."""
    if isinstance(col, pa.ChunkedArray):
        return col.combine_chunks() if col.num_chunks != 1 else col.chunk(0)
    return col


def _mask(arr: pa.Array | pa.ChunkedArray) -> NDArrayBool:
    """A boolean Arrow array as numpy, null as False."""
    out = pc.fill_null(arr, False).to_numpy(zero_copy_only=False)
    return np.asarray(out, dtype=np.bool_)


def blank(col: pa.Array | pa.ChunkedArray) -> NDArrayBool:
    """Per row of a string column: whether it is ``''`` (null: False)."""
    return _mask(pc.equal(col, ""))


class Tables:
    """The tables of one dataset version: loaded, indexed and validated (see the module doc)."""

    def __init__(self, con: duckdb.DuckDBPyConnection, table_dir: Path) -> None:
        self.con = con
        self.dir = table_dir
        self.tables: dict[str, pa.Table] = {}
        self.indexes: dict[str, TokenIndex] = {}
        #: Which reader read each table: ``compiled`` or ``duckdb``.
        self.reader: dict[str, str] = {}
        self._rows: dict[tuple[str, str, str], NDArrayI32] = {}

    def file(self, table: str) -> str:
        """The path of a table's JSON file (as errors name it)."""
        return str(self.dir / f"{table}.json")

    def __getitem__(self, table: str) -> pa.Table:
        return self.tables[table]

    # -- SQL over the loaded tables -------------------------------------------------------
    def cursor(self) -> duckdb.DuckDBPyConnection:
        """A new cursor of the connection with every loaded table registered under its name."""
        cur = self.con.cursor()
        for name, tab in list(self.tables.items()):
            cur.register(name, tab)
        return cur

    def register(self) -> None:
        """Register every loaded table on the connection itself (for the output queries)."""
        for name, tab in self.tables.items():
            self.con.register(name, tab)

    def drop(self, *tables: str) -> None:
        """Forget tables (their memory and indexes) once nothing needs them any more."""
        for t in tables:
            self.tables.pop(t, None)
            self.indexes.pop(t, None)
            try:
                self.con.unregister(t)
            except duckdb.Error:
                pass

    def _first(self, sql: str, params: Mapping[str, Any] | None = None) -> tuple[Any, ...] | None:
        cur = self.cursor()  # one cursor per query: checks run on several threads
        try:
            rows = cur.execute(sql, params or {}).fetchall()
        finally:
            cur.close()
        return tuple(rows[0]) if rows else None

    # -- loading --------------------------------------------------------------------------
    def load(self, table: str, keyframes_only: bool = False) -> None:
        """Read the table ``table`` from its JSON file (see the module docstring).

        ``keyframes_only``: drop the ``sample_data`` records whose ``is_key_frame`` is false.
        """
        path = self.dir / f"{table}.json"
        if not path.is_file():
            raise InputError(f"missing table {table}.json", file=str(path))
        columns = TABLE_COLUMNS[table]
        keep = "is_key_frame" if keyframes_only else None
        tab: pa.Table | None = None
        if all(t in KINDS for t in columns.values()):
            try:
                tab = read_table(path, columns, keep_unless_false=keep)
                self.reader[table] = "compiled"
            except FastPathRefused as exc:
                log.debug("read by DuckDB: %s", exc)
            except OSError as exc:
                raise InputError(f"cannot read table: {exc.strerror}", file=str(path)) from None
        if tab is None:
            tab = self._read_duckdb(path, table, keep)
            self.reader[table] = "duckdb"
        check_array_end(path)
        rowid = pa.array(np.arange(tab.num_rows, dtype=np.int64))
        self.tables[table] = tab.add_column(0, "rowid", rowid)

    def _read_duckdb(self, path: Path, table: str, keep: str | None) -> pa.Table:
        cols = ", ".join(f"{k!r}: '{v}'" for k, v in TABLE_COLUMNS[table].items())
        cur = self.con.cursor()
        try:
            return cur.sql(
                f"select * from read_json($path, format='array', records='true', "
                f"columns={{{cols}}}, maximum_object_size=268435456)"
                + (f" where {keep} is distinct from false" if keep else ""),
                params={"path": str(path)},
            ).to_arrow_table()
        except duckdb.Error as exc:
            raise self._diagnose(path, exc) from None
        finally:
            cur.close()

    def load_and_check(self, table: str, keyframes_only: bool) -> None:
        """:meth:`load` then :meth:`check_table`.

        Then the table's pointers to its own records (prev/next) are looked up, on this thread
        while the others load: the pointer counts and the output joins use them.
        """
        self.load(table, keyframes_only)
        self.check_table(table)
        if not keyframes_only:  # key frames point to sweeps, which are not loaded
            for t, col, target in POINTERS:
                if t == table == target:
                    self.rows(t, col, target)

    def submit_load(self, pool: Executor, table: str, sweeps: bool) -> Future[None]:
        """Submit the load and check of ``table`` to ``pool`` (key frames only unless sweeps)."""
        return pool.submit(self.load_and_check, table, table == "sample_data" and not sweeps)

    def submit_loads(self, pool: Executor, sweeps: bool) -> dict[str, Future[None]]:
        """Submit the load and check of every table to ``pool``, biggest first."""
        order = sorted(TABLE_COLUMNS, key=lambda t: -_SIZE_RANK.get(t, 0))
        return {t: self.submit_load(pool, t, sweeps) for t in order}

    def wait_loads(self, futures: Mapping[str, Future[None]]) -> None:
        """Wait for every load; raise the first error in table order."""
        errors = {t: f.exception() for t, f in futures.items()}
        for table in TABLE_COLUMNS:
            exc = errors[table]
            if exc is not None:
                raise exc

    def load_all(self, sweeps: bool) -> None:
        """Load and check every table, two at a time; raise the first error in table order."""
        with ThreadPoolExecutor(max_workers=max(1, min(2, os.cpu_count() or 1))) as pool:
            futures = self.submit_loads(pool, sweeps)
            self.wait_loads(futures)

    @staticmethod
    def _diagnose(path: Path, exc: Exception) -> InputError:
        """Turn a DuckDB read failure into a precise error (slow path, errors only)."""
        try:
            text = path.read_text(errors="replace")
        except OSError as oexc:
            return InputError(f"cannot read table: {oexc.strerror}", file=str(path))
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as jexc:
            return InputError(
                f"malformed JSON at line {jexc.lineno} column {jexc.colno} (character "
                f"{jexc.pos}): {jexc.msg}",
                file=str(path),
            )
        if not isinstance(doc, list):
            return InputError(
                f"expected a JSON array of records, got {type(doc).__name__}", file=str(path)
            )
        for i, rec in enumerate(doc):
            if not isinstance(rec, dict):
                return InputError(
                    f"expected a JSON object, got {type(rec).__name__}",
                    file=str(path),
                    record=f"#{i}",
                )
        table = path.stem
        for i, rec in enumerate(doc):
            for key, typ in TABLE_COLUMNS.get(table, {}).items():
                val = rec.get(key)
                if val is None:
                    continue
                ok = {
                    _V: isinstance(val, str),
                    _D: isinstance(val, int | float) and not isinstance(val, bool),
                    _B: isinstance(val, int | float) and not isinstance(val, bool),
                    "BOOLEAN": isinstance(val, bool),
                }.get(typ, isinstance(val, list))
                if not ok:
                    return InputError(
                        f"expected {typ.lower()}, got {type(val).__name__} {val!r:.60}",
                        file=str(path),
                        record=str(rec.get("token", f"#{i}")),
                        field=key,
                    )
        return InputError(f"cannot read table: {exc}", file=str(path))

    # -- lookups --------------------------------------------------------------------------
    def rows(self, child: str, col: str, parent: str) -> NDArrayI32:
        """Per row of ``child``, the row of ``parent`` whose token is its ``col`` (-1: none).

        An exact equality join (``''`` finds a ``''`` token); computed once and shared.
        """
        key = (child, col, parent)
        if key not in self._rows:
            self._rows[key] = self.indexes[parent].lookup(self.tables[child].column(col))
        return self._rows[key]

    def missing(self, child: str, col: str, parent: str) -> NDArrayBool:
        """Per row of ``child``: ``col`` is set (not null, not ``''``) and no parent has it."""
        c = self.tables[child].column(col)
        miss = self.rows(child, col, parent) < 0
        if not miss.any():
            return miss
        return miss & _mask(c.is_valid()) & ~blank(c)

    # -- validation -----------------------------------------------------------------------
    def check_table(self, table: str) -> None:
        """The checks that need only this table: required fields, unique tokens, vectors."""
        self.check_required(table)
        self.check_unique(table)
        for t, col, n, kind in VECTORS:
            if t == table:
                self.check_vector(t, col, n, kind)
        if table == "calibrated_sensor":
            self.check_intrinsics()
        if table == "sample_data":
            self.check_paths()

    def _record(self, table: str, rowid: int) -> str:
        row = self._first(f"select token from {table} where rowid = $r", {"r": rowid})
        token = row[0] if row else None
        return str(token) if token is not None else f"#{rowid}"

    def check_required(self, table: str) -> None:
        """Refuse a record without a required field (or with it null)."""
        cols = REQUIRED[table]
        tab = self.tables[table]
        if not any(tab.column(c).null_count for c in cols):
            return
        aggs = ", ".join(f"min(rowid) filter (where {c} is null)" for c in cols)
        row = self._first(f"select {aggs} from {table}")
        for col, rowid in zip(cols, row or (), strict=False):
            if rowid is not None:
                raise InputError(
                    "required field is missing or null",
                    file=self.file(table),
                    record=self._record(table, rowid),
                    field=col,
                )

    def check_unique(self, table: str) -> None:
        """Index the table's tokens; refuse a token that two records share."""
        index = TokenIndex(self.tables[table].column("token"))
        self.indexes[table] = index
        if index.first_duplicate < 0:
            return
        row = self._first(
            f"select token, count(*) from {table} group by token having count(*) > 1 "
            "order by min(rowid) limit 1"
        )
        if row is not None:
            raise InputError(
                f"duplicate token: {row[1]} records share it",
                file=self.file(table),
                record=str(row[0]),
                field="token",
            )

    def check_reference(self, child: str, col: str, parent: str) -> None:
        """Refuse a record whose ``col`` (set, not ``''``) names no ``parent`` record."""
        if not self.missing(child, col, parent).any():
            return
        row = self._first(
            f"select c.token, c.{col} from {child} c anti join {parent} p on c.{col} = p.token "
            f"where {_blank_to_null('c.' + col)} is not null order by c.rowid limit 1"
        )
        if row is not None:
            raise InputError(
                f"dangling reference: no {parent} record with token {row[1]!r}",
                file=self.file(child),
                record=str(row[0]),
                field=col,
            )

    def check_attribute_refs(self) -> None:
        """Refuse an annotation whose attribute tokens name no attribute record."""
        lists = self.tables["sample_annotation"].column("attribute_tokens")
        tokens = pc.list_flatten(_array(lists))
        if len(tokens) == 0 or (self.indexes["attribute"].lookup(tokens) >= 0).all():
            return
        row = self._first(
            "with a as (select rowid r, token, unnest(attribute_tokens) t from sample_annotation) "
            "select a.token, a.t from a anti join attribute p on a.t = p.token "
            "order by a.r limit 1"
        )
        if row is not None:
            raise InputError(
                f"dangling reference: no attribute record with token {row[1]!r}",
                file=self.file("sample_annotation"),
                record=str(row[0]),
                field="attribute_tokens",
            )

    def check_vector(self, table: str, col: str, n: int, kind: str) -> None:
        """Refuse a vector of the wrong length or with a NaN or infinity, naming the record.

        Kind ``unit`` also refuses a non-unit quaternion, kind ``positive`` a size not above 0.
        """
        arr = _array(self.tables[table].column(col))
        if not vectors_suspect(arr, n, kind, UNIT_QUATERNION_TOL - _NORM_MARGIN):
            return
        bad = (
            f"len({col}) <> {n} or list_bool_or(list_transform({col}, "
            "lambda x: x is null or isnan(x) or isinf(x)))"
        )
        row = self._first(f"select token, {col} from {table} where {bad} order by rowid limit 1")
        if row is not None:
            raise InputError(
                f"expected {n} finite numbers, got {row[1]}",
                file=self.file(table),
                record=str(row[0]),
                field=col,
            )
        if kind == "unit":
            row = self._first(
                f"select token, {col}, sqrt(list_sum(list_transform({col}, lambda x: x * x))) n "
                f"from {table} where abs(n - 1.0) > {UNIT_QUATERNION_TOL} order by rowid limit 1"
            )
            if row is not None:
                raise InputError(
                    f"expected a unit quaternion (w, x, y, z), got {row[1]} with norm {row[2]:.6g}",
                    file=self.file(table),
                    record=str(row[0]),
                    field=col,
                )
        if kind == "positive":
            row = self._first(
                f"select token, {col} from {table} where list_min({col}) <= 0 "
                "order by rowid limit 1"
            )
            if row is not None:
                raise InputError(
                    f"expected positive sizes, got {row[1]}",
                    file=self.file(table),
                    record=str(row[0]),
                    field=col,
                )

    def check_intrinsics(self) -> None:
        """Refuse a camera intrinsic that is neither ``[]`` nor a 3x3 matrix of finite numbers."""
        row = self._first(
            "select token, camera_intrinsic from calibrated_sensor where len(camera_intrinsic) > 0 "
            "and (len(camera_intrinsic) <> 3 or list_bool_or(list_transform(camera_intrinsic, "
            "lambda r: len(r) <> 3 or list_bool_or(list_transform(r, "
            "lambda x: x is null or isnan(x) or isinf(x)))))) order by rowid limit 1"
        )
        if row is not None:
            raise InputError(
                f"expected a 3x3 matrix of finite numbers or [], got {row[1]}",
                file=self.file("calibrated_sensor"),
                record=str(row[0]),
                field="camera_intrinsic",
            )

    def check_paths(self) -> None:
        """Refuse a sample_data file path that is empty, absolute or leaves the dataset root."""
        if not paths_suspect(_array(self.tables["sample_data"].column("filename"))):
            return  # none of the patterns below can match
        row = self._first(
            "select token, filename from sample_data where filename = '' "
            "or starts_with(filename, '/') or contains(filename, '\\') "
            r"or regexp_matches(filename, '^[A-Za-z]:') "
            r"or regexp_matches(filename, '(^|/)\.\.(/|$)') order by rowid limit 1"
        )
        if row is not None:
            raise InputError(
                f"file path must be relative and stay inside the dataset root, got {row[1]!r}",
                file=self.file("sample_data"),
                record=str(row[0]),
                field="filename",
            )

    def dangling_pointers(self, sweeps: bool) -> dict[str, int]:
        """Per ``table.field`` of :data:`POINTERS`: how many pointers name no record (tolerated)."""
        counts: dict[str, int] = {}
        for table, col, target in POINTERS:
            if table == "sample_data" and not sweeps:
                continue  # key frames point to sweeps, which are not loaded
            n = int(np.count_nonzero(self.missing(table, col, target)))
            if n:
                counts[f"{table}.{col}"] = n
        return counts


def validate_across(r: Tables) -> None:
    """The refusing checks across tables (once every table is loaded and checked)."""
    for child, col, parent in REFERENCES:
        r.check_reference(child, col, parent)
    r.check_attribute_refs()


def load_and_validate(con: duckdb.DuckDBPyConnection, table_dir: Path, sweeps: bool) -> Tables:
    """Load every table and run every refusing check (per table, then across tables)."""
    r = Tables(con, table_dir)
    r.load_all(sweeps)  # also runs the per-table checks, table by table as they load
    validate_across(r)
    return r


_JSON_WS = b" \t\n\r"


def check_array_end(path: Path, chunk: int = 4096) -> None:
    """Check that a JSON table file ends with the ``]`` closing its array (then only whitespace).

    DuckDB's ``read_json(format='array')`` refuses malformed records and anything after the
    closing bracket, but it reads a file cut after a record's comma (``[{...},{...},``), or an
    empty file, as a shorter table. This check closes that hole by reading only the file's last
    bytes, so it costs nothing on large tables. (The compiled reader refuses such files itself,
    and they go to DuckDB.)

    Raises:
        InputError: the file is empty (or only whitespace), or its last non-whitespace byte is
            not ``]``; the error gives the byte offset where the document breaks off.
    """
    try:
        with path.open("rb") as f:
            end = f.seek(0, os.SEEK_END)
            pos = end
            while pos > 0:
                start = max(0, pos - chunk)
                f.seek(start)
                tail = f.read(pos - start).rstrip(_JSON_WS)
                if tail:
                    last = tail[-1:]
                    offset = start + len(tail) - 1
                    break
                pos = start
            else:
                raise InputError(
                    "expected one JSON array of records, got an empty file", file=str(path)
                )
    except OSError as exc:
        raise InputError(f"cannot read table: {exc.strerror}", file=str(path)) from None
    if last != b"]":
        shown = last.decode("latin-1")
        raise InputError(
            f"expected one JSON array of records closed by ']', got a document that breaks "
            f"off at byte {offset} (of {end}) with {shown!r}: the file is truncated"
            + ("" if last in b",{[" else " or has something after its array"),
            file=str(path),
        )

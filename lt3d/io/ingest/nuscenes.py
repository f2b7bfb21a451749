"""Ingest nuScenes v1.0 JSON tables (or tables in the same schema, such as Lyft's) into the store.

Ingestion is columnar: DuckDB reads each JSON table (an array of records) straight into columns,
validation runs as SQL over those columns, and the output tables are produced by SQL and streamed
in record batches into validated Parquet writers. No Python object per record is created, and
DuckDB runs under a memory limit with spilling to the staging folder.

Validation (each failure names the file, the record token and the field; nothing is committed):
malformed JSON (a table file must be exactly one JSON array of objects: a file cut short, even at
a record boundary, or with anything but whitespace after the array is refused, with the byte
offset), a missing table, a required field missing, a duplicate token, a dangling
reference that a record needs (sample -> scene, sample_data -> sample / ego_pose /
calibrated_sensor, calibrated_sensor -> sensor, sample_annotation -> sample / instance /
visibility / attribute, instance -> category, scene -> log), NaN or infinite numbers, vectors of
the wrong length, a non-unit quaternion, a non-positive box size, a file path that is absolute or
escapes the dataset root.

Tolerated, with a warning count in the manifest: dangling prev/next and first/last pointers (as in
truncated exports; they end the chain), unknown raw categories (kept, with a null class),
fractional timestamps (rounded to whole microseconds; velocities use the exact values), scenes in
no split (always warned: such a scene cannot be evaluated).

Raw categories map to the class columns (``class_nuscenes_lt3d``, ``class_nuscenes_detection``)
through a raw taxonomy (:func:`lt3d.taxonomy.raw_taxonomies`): ``nuscenes`` (the taxonomies' own
mapping) or a category map such as ``lyft``, chosen by the version's table folder
(:func:`lt3d.taxonomy.category_map_for_version`: ``v1.01-train`` -> ``lyft``) unless named.

Velocities follow nuscenes-devkit 1.2.0 ``NuScenes.box_velocity`` (shared spec metrics.md 1.1): a
centred difference over the prev/next annotations of the instance (one-sided at the ends), times
as ``1e-6 * timestamp`` of each annotation's sample, NaN when the annotation has neither neighbour
or the time gap exceeds 1.5 s (3.0 s for the centred difference). A dangling prev/next counts as
absent here, where the devkit would raise.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
from collections.abc import Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import duckdb
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

import lt3d
from lt3d.data import SplitLists, load_splits
from lt3d.errors import InputError
from lt3d.io.parquet import read_table, table_writer, write_table
from lt3d.io.schemas import SCHEMA_VERSION
from lt3d.io.store import DATASET_TABLES, Store, check_name, file_digest, write_manifest
from lt3d.taxonomy import category_map_for_version, load_taxonomy
from lt3d.typing import NDArrayF64, NDArrayI64

log = logging.getLogger(__name__)

#: Tolerance on ``| ||q|| - 1 |`` for rotation quaternions.
UNIT_QUATERNION_TOL = 1e-3
#: Versions lt3d knows the split conventions of (any other version is ingested without splits).
KNOWN_VERSIONS = ("v1.0-mini", "v1.0-trainval", "v1.0-test")
#: The taxonomies whose class is stored per annotation (column ``class_<name with _>``).
TAXONOMIES = ("nuscenes-lt3d", "nuscenes-detection")
#: The raw taxonomy of a version no category map claims: the nuScenes categories, mapped by the
#: taxonomies themselves.
DEFAULT_RAW_TAXONOMY = "nuscenes"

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

_BATCH_ROWS = 128 * 1024
# Load order: the biggest tables first, so that two loaders stay busy.
_SIZE_RANK = {"sample_data": 3, "sample_annotation": 2, "ego_pose": 1}


@dataclass
class IngestResult:
    """What an ingestion wrote."""

    name: str
    path: Path
    counts: dict[str, int]
    warnings: dict[str, Any] = field(default_factory=dict)
    fingerprint: str = ""
    raw_taxonomy: str = DEFAULT_RAW_TAXONOMY


def _blank_to_null(col: str) -> str:
    return f"nullif({col}, '')"


class _Reader:
    """Loads and validates the JSON tables of one dataset version in a DuckDB database."""

    def __init__(self, con: duckdb.DuckDBPyConnection, table_dir: Path) -> None:
        self.con = con
        self.dir = table_dir

    def file(self, table: str) -> str:
        return str(self.dir / f"{table}.json")

    def _first(self, sql: str, params: Mapping[str, Any] | None = None) -> tuple[Any, ...] | None:
        cur = self.con.cursor()  # one cursor per query: checks run on several threads
        try:
            rows = cur.execute(sql, params or {}).fetchall()
        finally:
            cur.close()
        return tuple(rows[0]) if rows else None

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

    def load_and_check(self, table: str, where: str | None) -> None:
        self.load(table, where)
        self.check_table(table)

    # -- loading --------------------------------------------------------------------------
    def load(self, table: str, where: str | None = None) -> None:
        """Create the DuckDB table ``table`` from its JSON file (on its own cursor)."""
        path = self.dir / f"{table}.json"
        if not path.is_file():
            raise InputError(f"missing table {table}.json", file=str(path))
        cols = ", ".join(f"{k!r}: '{v}'" for k, v in TABLE_COLUMNS[table].items())
        cur = self.con.cursor()
        try:
            cur.execute(
                f"create table {table} as select * from read_json($path, format='array', "
                f"records='true', columns={{{cols}}}, maximum_object_size=268435456)"
                + (f" where {where}" if where else ""),
                {"path": str(path)},
            )
        except duckdb.Error as exc:
            raise self._diagnose(path, exc) from None
        finally:
            cur.close()
        check_array_end(path)

    def load_all(self, sweeps: bool) -> None:
        """Load and check every table, two at a time; raise the first error in table order."""
        where = {"sample_data": None if sweeps else "is_key_frame is distinct from false"}
        order = sorted(TABLE_COLUMNS, key=lambda t: -_SIZE_RANK.get(t, 0))
        with ThreadPoolExecutor(max_workers=max(1, min(2, os.cpu_count() or 1))) as pool:
            futures = {t: pool.submit(self.load_and_check, t, where.get(t)) for t in order}
            errors = {t: f.exception() for t, f in futures.items()}
        for table in TABLE_COLUMNS:
            exc = errors[table]
            if exc is not None:
                raise exc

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

    # -- validation -----------------------------------------------------------------------
    def _record(self, table: str, rowid: int) -> str:
        row = self._first(f"select token from {table} where rowid = $r", {"r": rowid})
        token = row[0] if row else None
        return str(token) if token is not None else f"#{rowid}"

    def check_required(self, table: str) -> None:
        cols = REQUIRED[table]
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
        counts: dict[str, int] = {}
        for table, col, target in POINTERS:
            if table == "sample_data" and not sweeps:
                continue  # key frames point to sweeps, which are not loaded
            row = self._first(
                f"select count(*) from {table} c anti join {target} p on c.{col} = p.token "
                f"where {_blank_to_null('c.' + col)} is not null"
            )
            n = int(row[0]) if row else 0
            if n:
                counts[f"{table}.{col}"] = n
        return counts


_JSON_WS = b" \t\n\r"


def check_array_end(path: Path, chunk: int = 4096) -> None:
    """Check that a JSON table file ends with the ``]`` closing its array (then only whitespace).

    DuckDB's ``read_json(format='array')`` refuses malformed records and anything after the
    closing bracket, but it reads a file cut after a record's comma (``[{...},{...},``), or an
    empty file, as a shorter table. This check closes that hole by reading only the file's last
    bytes, so it costs nothing on large tables.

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


def _ingest_sql_link(table: str, col: str, target: str, alias: str) -> str:
    """SQL for a pointer column: its token if it resolves, else NULL."""
    return f"(select t.token from {target} t where t.token = {_blank_to_null(alias + '.' + col)})"


def ingest_nuscenes(
    dataroot: str | Path,
    version: str,
    store: Store | str | Path | None = None,
    *,
    name: str | None = None,
    splits: SplitLists | None = None,
    memory_limit: str = "2GB",
    check_files: bool = False,
    sweeps: bool = False,
    taxonomy: str | None = None,
) -> IngestResult:
    """Ingest a nuScenes-format dataset version into the store as ``nuscenes-<version>``.

    Args:
        dataroot: the dataset root (holding ``<version>/*.json`` and the sensor files).
        version: table folder name, e.g. ``v1.0-mini``, ``v1.0-trainval``, ``v1.0-test``.
        store: the store (or its root); default ``$LT3D_STORE`` or ``./data``.
        name: dataset name in the store; default ``nuscenes-<version>``.
        splits: scene-name split lists; default the official nuScenes lists.
        memory_limit: DuckDB memory limit; beyond it DuckDB spills to the staging folder.
        sweeps: also ingest the non-key-frame sample_data records into ``sweeps`` (for
            multi-sweep LiDAR); by default only key frames are kept and ``sweeps`` is empty.
        check_files: also check that every sensor file exists inside the dataset root
            (metadata-only downloads leave this off; stages that read files check them).
        taxonomy: the raw taxonomy of the tables' categories (``nuscenes``, ``lyft``; see
            :func:`lt3d.taxonomy.raw_taxonomies`): how they map to the class columns. Default:
            the category map of ``version`` (``v1.01-train`` -> ``lyft``), else ``nuscenes``.

    Returns:
        The ingestion result (dataset path, row counts, warnings, fingerprint, raw taxonomy).

    Raises:
        InputError: bad input, naming the file, the record and the field. Nothing is written.
        UnknownName: ``taxonomy`` maps no category to one of :data:`TAXONOMIES`.
    """
    dataroot = Path(dataroot)
    if not isinstance(store, Store):
        store = Store(store)
    name = check_name(name or f"nuscenes-{version}")
    table_dir = dataroot / version
    if not table_dir.is_dir():
        raise InputError(f"no table folder {version!r} under the dataset root", file=str(table_dir))
    raw_taxonomy = resolve_raw_taxonomy(version, taxonomy)
    split_lists = splits if splits is not None else load_splits("nuscenes")
    primary = split_lists.versions.get(version, tuple(split_lists.splits) if splits else ())
    warnings: dict[str, Any] = {}

    with store.stage_dataset(name) as staging:
        con = duckdb.connect(
            config={"memory_limit": memory_limit, "temp_directory": str(staging / ".duckdb_tmp")}
        )
        con.execute(f"set threads = {max(1, os.cpu_count() or 1)}")
        try:
            counts, warnings = _build(
                con, table_dir, staging, split_lists, primary, sweeps, raw_taxonomy
            )
        finally:
            con.close()
        shutil.rmtree(staging / ".duckdb_tmp", ignore_errors=True)
        if check_files:
            check_sensor_files(
                dataroot, [(staging / f"{t}.parquet", t) for t in ("sensors", "sweeps")]
            )
        digests = {t: file_digest(staging / f"{t}.parquet") for t in DATASET_TABLES}
        fingerprint = _fingerprint(digests)
        manifest = {
            "name": name,
            "kind": "nuscenes",
            "version": version,
            "dataroot": str(dataroot.resolve()),
            "schema_version": SCHEMA_VERSION,
            "lt3d_version": lt3d.__version__,
            "taxonomies": list(TAXONOMIES),
            "raw_taxonomy": raw_taxonomy,
            "splits_provenance": split_lists.provenance,
            "counts": counts,
            "sweeps_ingested": sweeps,
            "warnings": warnings,
            "table_sha256": digests,
            "fingerprint": fingerprint,
        }
        write_manifest(staging / "_manifest.json", manifest)
    for key, val in warnings.items():
        log.warning("%s: %s: %s", name, key, val)
    if warnings.get("scenes_without_split"):
        log.warning("%s", _no_split_hint(name, version, counts, warnings, splits is not None))
    return IngestResult(
        name, store.dataset_path(name), counts, warnings, fingerprint, raw_taxonomy
    )


def resolve_raw_taxonomy(version: str, taxonomy: str | None = None) -> str:
    """The raw taxonomy an ingestion of ``version`` uses (see :func:`ingest_nuscenes`).

    Raises:
        UnknownName: ``taxonomy`` maps no category to one of :data:`TAXONOMIES`.
    """
    name = taxonomy or category_map_for_version(version) or DEFAULT_RAW_TAXONOMY
    for tax_name in TAXONOMIES:
        load_taxonomy(tax_name, name)  # raises for a raw taxonomy that does not map to it
    return name


def _no_split_hint(
    name: str, version: str, counts: Mapping[str, int], warnings: Mapping[str, Any], custom: bool
) -> str:
    n, total = int(warnings["scenes_without_split"]), counts.get("scenes", 0)
    if custom:
        why = "the --splits lists do not name them"
    elif version in KNOWN_VERSIONS:
        why = f"the official {version} split lists do not name them"
    else:
        why = f"lt3d has no split lists for version {version!r}"
    return (
        f"{name}: {n} of {total} scene(s) in no split ({why}); they cannot be evaluated: give "
        'their split with --splits FILE.json ({"splits": {"val": [scene names]}})'
    )


def check_sensor_files(dataroot: Path, tables: list[tuple[Path, str]]) -> int:
    """Check that every ``file_path`` of sensors/sweeps tables is a file inside ``dataroot``.

    Symbolic links are resolved: a path that resolves outside the root is refused.

    Returns:
        The number of files checked.

    Raises:
        InputError: a file is missing or escapes the root (naming the first and the count).
    """
    root = dataroot.resolve()
    tokens: list[str] = []
    paths: list[str] = []
    for table_path, table in tables:
        tab = read_table(table_path, table, columns=["sample_data_token", "file_path"])
        tokens += tab.column("sample_data_token").to_pylist()
        paths += tab.column("file_path").to_pylist()
    missing: list[tuple[str, str]] = []
    for token, rel in zip(tokens, paths, strict=True):
        full = (root / rel).resolve()
        if not full.is_relative_to(root):
            raise InputError(
                f"file path resolves outside the dataset root {root}: {rel!r}",
                file=str(root / "sample_data.json"),
                record=token,
                field="filename",
            )
        if not full.is_file():
            missing.append((token, rel))
    if missing:
        token, rel = missing[0]
        raise InputError(
            f"{len(missing)} sensor file(s) missing under {root}, first {rel!r}",
            file="sample_data.json",
            record=token,
            field="filename",
        )
    return len(tokens)


def _fingerprint(digests: Mapping[str, str]) -> str:
    h = hashlib.sha256()
    for table in sorted(digests):
        h.update(f"{table}:{digests[table]}\n".encode())
    return h.hexdigest()


def _split_table(split_lists: SplitLists) -> pa.Table:
    names: list[str] = []
    split_names: list[str] = []
    for split, scenes in split_lists.splits.items():
        names.extend(scenes)
        split_names.extend([split] * len(scenes))
    return pa.table({"scene_name": names, "split_name": split_names})


def _build(
    con: duckdb.DuckDBPyConnection,
    table_dir: Path,
    out: Path,
    split_lists: SplitLists,
    primary: tuple[str, ...],
    sweeps: bool,
    raw_taxonomy: str = DEFAULT_RAW_TAXONOMY,
) -> tuple[dict[str, int], dict[str, Any]]:
    """Load and validate the tables, then write the dataset's tables into ``out``.

    Returns:
        The row count of each written table and the tolerated problems (manifest warnings).
    """
    r = _load_and_validate(con, table_dir, sweeps)
    warnings: dict[str, Any] = {}
    dangling = r.dangling_pointers(sweeps)
    if dangling:
        warnings["dangling_pointers"] = dangling
    frac = _fractional_timestamps(r)
    if frac:
        warnings["fractional_timestamps_rounded"] = frac
    unsplit = _assign_splits(con, r, split_lists, primary)
    if unsplit:
        warnings["scenes_without_split"] = unsplit

    counts: dict[str, int] = {}
    counts["samples"], no_lidar = _write_samples(con, out)
    if no_lidar:
        warnings["samples_without_lidar_top_keyframe"] = no_lidar
    counts["scenes"] = _write_scenes(con, out)
    # With sweeps, a dangling sample_data pointer is resolved to NULL by a join.
    counts.update(_write_sensor_tables(
        con, out, resolve_links=sweeps and any(k.startswith("sample_data.") for k in dangling)
    ))
    # The poses are in sensors/sweeps now; free their memory before the annotations.
    con.execute("drop table keyframe_lidar; drop table sample_data; drop table ego_pose")
    _write_annotations(con, out, counts, warnings, raw_taxonomy)
    return counts, warnings


def _load_and_validate(con: duckdb.DuckDBPyConnection, table_dir: Path, sweeps: bool) -> _Reader:
    """Load every table and run every refusing check (per table, then across tables)."""
    r = _Reader(con, table_dir)
    r.load_all(sweeps)  # also runs the per-table checks, table by table as they load
    for child, col, parent in REFERENCES:
        r.check_reference(child, col, parent)
    r.check_attribute_refs()
    return r


def _fractional_timestamps(r: _Reader) -> dict[str, int]:
    """Per table, the number of records whose timestamp is not a whole number of µs."""
    frac = {}
    for table in ("sample", "sample_data"):
        row = r._first(f"select count(*) from {table} where timestamp <> round(timestamp)")
        if row and row[0]:
            frac[table] = int(row[0])
    return frac


def _assign_splits(
    con: duckdb.DuckDBPyConnection,
    r: _Reader,
    split_lists: SplitLists,
    primary: tuple[str, ...],
) -> int:
    """Create the table ``scene_split`` (scene -> its primary split and every split it is in).

    Membership is by scene name. ``split`` is the scene's first split in ``primary`` order
    (NULL when it is in none), ``splits`` every split it is in, in ``split_lists`` order.

    Returns:
        The number of scenes whose ``split`` is NULL.
    """
    con.register("split_rows", _split_table(split_lists))
    prim = pa.table({"split_name": list(primary), "prio": list(range(len(primary)))})
    con.register("primary_splits", prim)
    order = pa.table(
        {"split_name": list(split_lists.splits), "ord": list(range(len(split_lists.splits)))}
    )
    con.register("split_order", order)
    con.execute(
        """
        create table scene_split as
        select s.token scene_token,
               coalesce(list(r.split_name order by o.ord) filter (where r.split_name is not null),
                        []::varchar[]) splits,
               min_by(r.split_name, p.prio) filter (where p.prio is not null) split
        from scene s
        left join split_rows r on r.scene_name = s.name
        left join split_order o on o.split_name = r.split_name
        left join primary_splits p on p.split_name = r.split_name
        group by s.token
        """
    )
    row = r._first("select count(*) from scene_split where split is null")
    return int(row[0]) if row and row[0] else 0


def _write_samples(con: duckdb.DuckDBPyConnection, out: Path) -> tuple[int, int]:
    """Write ``samples.parquet``, each sample with the ego pose of its LIDAR_TOP key frame.

    Leaves the table ``keyframe_lidar`` (sample -> its first LIDAR_TOP key frame) in ``con``.

    Returns:
        The number of samples, and the number of them without a LIDAR_TOP key frame.
    """
    con.execute(
        """
        create table keyframe_lidar as
        select sd.sample_token, arg_min(sd.token, sd.rowid) token,
               arg_min(e.translation, sd.rowid) translation, arg_min(e.rotation, sd.rowid) rotation
        from sample_data sd
        join calibrated_sensor cs on cs.token = sd.calibrated_sensor_token
        join sensor se on se.token = cs.sensor_token
        join ego_pose e on e.token = sd.ego_pose_token
        where se.channel = 'LIDAR_TOP' and sd.is_key_frame
        group by sd.sample_token
        """
    )
    samples = con.sql(
        f"""
        select s.token sample_token, s.scene_token, sc.name scene_name,
               (row_number() over (partition by s.scene_token order by s.timestamp, s.rowid) - 1)
                   ::integer sample_index,
               round(s.timestamp)::bigint timestamp_us, ss.split, ss.splits,
               {_ingest_sql_link("sample", "prev", "sample", "s")} prev,
               {_ingest_sql_link("sample", "next", "sample", "s")} next,
               k.token lidar_token,
               k.translation[1] ego_tx_m, k.translation[2] ego_ty_m, k.translation[3] ego_tz_m,
               k.rotation[1] ego_qw, k.rotation[2] ego_qx, k.rotation[3] ego_qy,
               k.rotation[4] ego_qz
        from sample s
        join scene sc on sc.token = s.scene_token
        join scene_split ss on ss.scene_token = s.scene_token
        left join keyframe_lidar k on k.sample_token = s.token
        order by s.rowid
        """
    ).to_arrow_table()
    write_table(samples, out / "samples.parquet", "samples")
    return int(samples.num_rows), int(samples.column("lidar_token").null_count)


def _write_scenes(con: duckdb.DuckDBPyConnection, out: Path) -> int:
    """Write ``scenes.parquet`` (log facts and splits per scene); returns its row count."""
    scenes = con.sql(
        f"""
        select s.token scene_token, s.name scene_name, s.description, s.log_token, l.location,
               l.vehicle, l.date_captured,
               (select count(*) from sample x where x.scene_token = s.token)::integer nbr_samples,
               {_ingest_sql_link("scene", "first_sample_token", "sample", "s")} first_sample_token,
               {_ingest_sql_link("scene", "last_sample_token", "sample", "s")} last_sample_token,
               ss.split, ss.splits
        from scene s join log l on l.token = s.log_token
        join scene_split ss on ss.scene_token = s.token
        order by s.rowid
        """
    ).to_arrow_table()
    write_table(scenes, out / "scenes.parquet", "scenes")
    return int(scenes.num_rows)


def _write_sensor_tables(
    con: duckdb.DuckDBPyConnection, out: Path, resolve_links: bool
) -> dict[str, int]:
    """Stream ``sensors.parquet`` (key frames) and ``sweeps.parquet`` (the other sample_data).

    Args:
        con: the DuckDB connection holding the loaded tables.
        out: the staging folder.
        resolve_links: resolve prev/next by joins (a dangling pointer becomes NULL); otherwise
            they are resolved already (no dangling pointer) or point to sweeps not ingested.

    Returns:
        The row count of each table.
    """
    if resolve_links:
        links = "p.token prev, n.token next"
        joins = (
            "left join sample_data p on p.token = nullif(sd.prev, '') "
            "left join sample_data n on n.token = nullif(sd.next, '')"
        )
    else:
        links = "nullif(sd.prev, '') prev, nullif(sd.next, '') next"
        joins = ""
    cur = con.cursor()
    rows: dict[str, int] = {}
    try:
        for table, key in (("sensors", "true"), ("sweeps", "false")):
            reader = cur.sql(
                f"""
                select sd.token sample_data_token, sd.sample_token, se.channel,
                       se.modality, sd.is_key_frame,
                       round(sd.timestamp)::bigint timestamp_us,
                       sd.filename file_path, sd.fileformat,
                       nullif(sd.width, 0)::integer width_px,
                       nullif(sd.height, 0)::integer height_px,
                       e.translation[1] ego_tx_m, e.translation[2] ego_ty_m,
                       e.translation[3] ego_tz_m,
                       e.rotation[1] ego_qw, e.rotation[2] ego_qx, e.rotation[3] ego_qy,
                       e.rotation[4] ego_qz,
                       cs.translation[1] sensor_tx_m, cs.translation[2] sensor_ty_m,
                       cs.translation[3] sensor_tz_m,
                       cs.rotation[1] sensor_qw, cs.rotation[2] sensor_qx,
                       cs.rotation[3] sensor_qy, cs.rotation[4] sensor_qz,
                       case when len(cs.camera_intrinsic) = 3
                            then flatten(cs.camera_intrinsic) else null end camera_intrinsic,
                       {links},
                       sd.ego_pose_token, sd.calibrated_sensor_token
                from sample_data sd
                join ego_pose e on e.token = sd.ego_pose_token
                join calibrated_sensor cs on cs.token = sd.calibrated_sensor_token
                join sensor se on se.token = cs.sensor_token
                {joins}
                where sd.is_key_frame = {key}
                order by sd.rowid
                """
            ).to_arrow_reader(batch_size=_BATCH_ROWS)
            with table_writer(out / f"{table}.parquet", table) as w:
                for batch in reader:
                    w.write(batch)
            rows[table] = w.rows
    finally:
        cur.close()
    return rows


def _write_annotations(
    con: duckdb.DuckDBPyConnection,
    out: Path,
    counts: dict[str, int],
    warnings: dict[str, Any],
    raw_taxonomy: str = DEFAULT_RAW_TAXONOMY,
) -> None:
    """Write ``annotations.parquet`` (boxes, classes, velocities, attributes, visibility)."""
    cur = con.cursor()
    ann = cur.sql(
        """
        select a.token annotation_token, a.sample_token, s.scene_token, a.instance_token,
               a.rowid table_index, c.name raw_category,
               a.translation[1] tx_m, a.translation[2] ty_m, a.translation[3] tz_m,
               a.size[2] length_m, a.size[1] width_m, a.size[3] height_m,
               a.rotation[1] qw, a.rotation[2] qx, a.rotation[3] qy, a.rotation[4] qz,
               a.num_lidar_pts::integer num_lidar_pts, a.num_radar_pts::integer num_radar_pts,
               v.token visibility_token, v.level visibility_level,
               coalesce(a.attribute_tokens, []::varchar[]) attribute_tokens,
               p.token prev, n.token next,
               coalesce(p.rowid, -1) prev_row, coalesce(n.rowid, -1) next_row,
               s.timestamp sample_timestamp
        from sample_annotation a
        join sample s on s.token = a.sample_token
        join instance i on i.token = a.instance_token
        join category c on c.token = i.category_token
        left join visibility v on v.token = nullif(a.visibility_token, '')
        left join sample_annotation p on p.token = nullif(a.prev, '')
        left join sample_annotation n on n.token = nullif(a.next, '')
        order by a.rowid
        """
    ).to_arrow_table()
    attributes = cur.sql("select token, name from attribute order by rowid").to_arrow_table()
    cur.close()
    ann, ann_warn = _finish_annotations(ann, attributes, raw_taxonomy)
    warnings.update(ann_warn)
    write_table(ann, out / "annotations.parquet", "annotations")
    counts["annotations"] = ann.num_rows


def box_velocity(
    translation_m: NDArrayF64,
    sample_timestamp_us: NDArrayF64,
    prev_row: NDArrayI64,
    next_row: NDArrayI64,
) -> NDArrayF64:
    """Annotation velocities as nuscenes-devkit 1.2.0 ``box_velocity`` computes them.

    Args:
        translation_m: (N, 3) box centres, global frame, in table order.
        sample_timestamp_us: (N,) timestamp of each annotation's sample, µs, exactly as stored.
        prev_row: (N,) row of the previous annotation of the instance, -1 if none.
        next_row: (N,) row of the next annotation of the instance, -1 if none.

    Returns:
        (N, 2) velocity (vx, vy) in m/s, NaN where undefined.
    """
    n = translation_m.shape[0]
    idx = np.arange(n)
    has_prev = prev_row >= 0
    has_next = next_row >= 0
    first = np.where(has_prev, prev_row, idx)
    last = np.where(has_next, next_row, idx)
    pos_diff = translation_m[last] - translation_m[first]
    t_s = 1e-6 * sample_timestamp_us  # each converted to seconds before the subtraction
    time_diff = t_s[last] - t_s[first]
    max_time_diff = np.where(has_prev & has_next, 3.0, 1.5)
    with np.errstate(divide="ignore", invalid="ignore"):
        vel = pos_diff[:, :2] / time_diff[:, None]
    undefined = (~has_prev & ~has_next) | (time_diff > max_time_diff)
    vel[undefined] = np.nan
    return np.asarray(vel, dtype=np.float64)


def _finish_annotations(
    ann: pa.Table, attributes: pa.Table, raw_taxonomy: str = DEFAULT_RAW_TAXONOMY
) -> tuple[pa.Table, dict[str, Any]]:
    warnings: dict[str, Any] = {}
    translation = np.column_stack(
        [ann.column(c).to_numpy() for c in ("tx_m", "ty_m", "tz_m")]
    ).astype(np.float64)
    vel = box_velocity(
        translation,
        ann.column("sample_timestamp").to_numpy().astype(np.float64),
        ann.column("prev_row").to_numpy().astype(np.int64),
        ann.column("next_row").to_numpy().astype(np.int64),
    )
    # Attribute names, vectorised over the flattened token lists.
    attr_tokens = ann.column("attribute_tokens").combine_chunks()
    flat_tokens = pc.list_flatten(attr_tokens)
    flat_names = pc.take(
        attributes.column("name").combine_chunks(),
        pc.index_in(flat_tokens, value_set=attributes.column("token").combine_chunks()),
    )
    offsets = pc.list_value_length(attr_tokens).to_numpy(zero_copy_only=False).astype(np.int64)
    offs = np.concatenate([[0], np.cumsum(offsets)]).astype(np.int32)
    attr_names = pa.ListArray.from_arrays(pa.array(offs), flat_names)
    single_idx = pa.array(np.where(offsets == 1, offs[:-1], -1)).cast(pa.int64())
    single_idx = pc.if_else(pc.equal(single_idx, -1), pa.scalar(None, pa.int64()), single_idx)
    single = pc.take(flat_names, single_idx)
    multi = int(np.count_nonzero(offsets > 1))
    if multi:
        warnings["annotations_with_several_attributes"] = multi
    # Classes under each taxonomy (raw categories read through the raw taxonomy); unknown raw
    # categories keep a null class.
    raw = ann.column("raw_category")
    cols: dict[str, pa.Array | pa.ChunkedArray] = {}
    unknown: dict[str, int] = {}
    for tax_name in TAXONOMIES:
        tax = load_taxonomy(tax_name, raw_taxonomy)
        keys = pa.array(list(tax.mapping))
        vals = pa.array(list(tax.mapping.values()))
        cols[f"class_{tax_name.replace('-', '_')}"] = pc.take(
            vals, pc.index_in(raw, value_set=keys)
        )
        if not unknown:
            known = pa.array(list(tax.raw_categories))
            mask = pc.invert(pc.is_in(raw, value_set=known))
            if pc.any(mask).as_py():
                vc = pc.value_counts(pc.filter(raw, mask)).to_pylist()
                unknown = {str(d["values"]): int(d["counts"]) for d in vc}
    if unknown:
        warnings["unknown_categories"] = dict(sorted(unknown.items()))
    keep = [
        "annotation_token",
        "sample_token",
        "scene_token",
        "instance_token",
        "table_index",
        "raw_category",
    ]
    out = {c: ann.column(c) for c in keep}
    out.update(cols)
    for c in ("tx_m", "ty_m", "tz_m", "length_m", "width_m", "height_m", "qw", "qx", "qy", "qz"):
        out[c] = ann.column(c)
    out["vx_m_per_s"] = pa.array(vel[:, 0])
    out["vy_m_per_s"] = pa.array(vel[:, 1])
    for c in ("num_lidar_pts", "num_radar_pts", "visibility_token", "visibility_level"):
        out[c] = ann.column(c)
    out["attribute_name"] = single
    out["attribute_names"] = attr_names
    out["prev"] = ann.column("prev")
    out["next"] = ann.column("next")
    return pa.table(out), warnings

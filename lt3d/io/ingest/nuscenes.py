"""Ingest nuScenes v1.0 JSON tables (or tables in the same schema, such as Lyft's) into the store.

Ingestion is columnar and creates no Python object per record. :mod:`lt3d.io.ingest.load` reads
each JSON table (an array of records) into Arrow columns with a compiled one-pass reader, two
tables at a time (DuckDB's ``read_json`` reads what that reader does not vouch for, and gives the
errors), indexes every table's tokens once, and validates: each check asks the arrays first and
runs its SQL over the tables (DuckDB on Arrow) only to decide and name a suspect. The big output
tables (``sensors``, ``sweeps``, ``annotations``) are joined by row arrays from those indexes
(``take``), the small ones (``samples``, ``scenes``) by SQL, and each is written by a validated
Parquet writer; ``sensors``/``sweeps`` in row groups of 122,880 rows, as DuckDB's batches were.

Validation (each failure names the file, the record token and the field; nothing is committed):
malformed JSON (a table file must be exactly one JSON array of objects: a file cut short, even at
a record boundary, or with anything but whitespace after the array is refused, with the byte
offset), a missing table, a required field missing, a duplicate token, a dangling
reference that a record needs (sample -> scene, sample_data -> sample / ego_pose /
calibrated_sensor, calibrated_sensor -> sensor, sample_annotation -> sample / instance /
visibility / attribute, instance -> category, scene -> log), NaN or infinite numbers, vectors of
the wrong length, a non-unit quaternion, a non-positive box size, a file path that is absolute or
escapes the dataset root; when the tables are written, a point count or image size outside 32
bits and a sample_data timestamp outside 64 bits (which DuckDB's casts used to raise unnamed).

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
import logging
import os
import shutil
from collections.abc import Callable, Mapping
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import duckdb
import pyarrow as pa

import lt3d
from lt3d.data import SplitLists, load_splits
from lt3d.errors import InputError
from lt3d.io.ingest import outputs
from lt3d.io.ingest.load import POINTERS as POINTERS
from lt3d.io.ingest.load import REFERENCES as REFERENCES
from lt3d.io.ingest.load import REQUIRED as REQUIRED
from lt3d.io.ingest.load import TABLE_COLUMNS as TABLE_COLUMNS
from lt3d.io.ingest.load import UNIT_QUATERNION_TOL as UNIT_QUATERNION_TOL
from lt3d.io.ingest.load import VECTORS as VECTORS
from lt3d.io.ingest.load import (
    Tables,
    validate_across,
)
from lt3d.io.ingest.load import check_array_end as check_array_end
from lt3d.io.ingest.outputs import DEFAULT_RAW_TAXONOMY as DEFAULT_RAW_TAXONOMY
from lt3d.io.ingest.outputs import TAXONOMIES as TAXONOMIES
from lt3d.io.ingest.outputs import box_velocity as box_velocity
from lt3d.io.integrity import record_files
from lt3d.io.parquet import read_table, write_table
from lt3d.io.schemas import SCHEMA_VERSION
from lt3d.io.store import (
    DATASET_TABLES,
    Store,
    check_name,
    file_digest,
    staged_dir,
    write_manifest,
)
from lt3d.taxonomy import category_map_for_version, load_taxonomy

log = logging.getLogger(__name__)

#: Versions lt3d knows the split conventions of (any other version is ingested without splits).
KNOWN_VERSIONS = ("v1.0-mini", "v1.0-trainval", "v1.0-test")
_T = TypeVar("_T")

#: The annotations of joined rows (:func:`lt3d.io.ingest.outputs.finish_annotations`), under the
#: name :mod:`lt3d.mcap.ingest` imports.
_finish_annotations = outputs.finish_annotations


@dataclass
class IngestResult:
    """What an ingestion wrote."""

    name: str
    path: Path
    counts: dict[str, int]
    warnings: dict[str, Any] = field(default_factory=dict)
    fingerprint: str = ""
    raw_taxonomy: str = DEFAULT_RAW_TAXONOMY


def _ingest_sql_link(table: str, col: str, target: str, alias: str) -> str:
    """SQL for a pointer column: its token if it resolves, else NULL."""
    return f"(select t.token from {target} t where t.token = nullif({alias}.{col}, ''))"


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
        memory_limit: DuckDB's memory limit (for the tables DuckDB reads, the compiled reader's
            refusals, and its SQL); beyond it DuckDB spills to the staging folder.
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

    # Store.stage_dataset, with the file record written here from the digests already made.
    with store.lock("dataset", name), staged_dir(store.dataset_path(name),
                                                 record=False) as staging:
        con = duckdb.connect(
            config={"memory_limit": memory_limit, "temp_directory": str(staging / ".duckdb_tmp")}
        )
        con.execute(f"set threads = {max(1, os.cpu_count() or 1)}")
        try:
            counts, warnings, hashed = _build(
                con, table_dir, staging, split_lists, primary, sweeps, raw_taxonomy
            )
        finally:
            con.close()
        shutil.rmtree(staging / ".duckdb_tmp", ignore_errors=True)
        if check_files:
            check_sensor_files(
                dataroot, [(staging / f"{t}.parquet", t) for t in ("sensors", "sweeps")]
            )
        digests = {t: hashed[t][2] for t in DATASET_TABLES}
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
        record_files(staging, known={f"{t}.parquet": hashed[t] for t in DATASET_TABLES})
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


#: The tables each output job joins (it starts as soon as they are loaded and checked).
_ANNOTATION_TABLES = ("sample_annotation", "sample", "instance", "category", "visibility",
                      "attribute")
_SENSOR_TABLES = ("sample_data", "ego_pose", "calibrated_sensor", "sensor", "sample")
_SMALL_TABLES = tuple(t for t in TABLE_COLUMNS
                      if t not in ("sample_annotation", "sample_data", "ego_pose"))


def _when_loaded(loads: Mapping[str, Future[None]], tables: tuple[str, ...],
                 job: Callable[..., _T], *args: Any) -> _T | None:
    """``job(*args)`` once ``tables`` are loaded; None (nothing done) if one of them failed."""
    for t in tables:
        if loads[t].exception() is not None:
            return None
    return job(*args)


def _hashed(path: Path) -> tuple[int, int, str]:
    """A written file's size, modification time (ns) and SHA-256 (as its file record has them)."""
    st = path.stat()
    return st.st_size, st.st_mtime_ns, file_digest(path)


def _sensor_job(r: Tables, out: Path, sweeps: bool
                ) -> tuple[dict[str, int], dict[str, tuple[int, int, str]]]:
    """Write sensors/sweeps: their row counts and :func:`_hashed`."""
    ego = outputs.ego_of_sample_data(r)
    # With sweeps, a dangling sample_data pointer is resolved to NULL by a join.
    resolve = sweeps and any(
        r.missing("sample_data", col, "sample_data").any() for col in ("prev", "next")
    )
    counts = outputs.write_sensor_tables(r, ego, out, resolve)
    return counts, {t: _hashed(out / f"{t}.parquet") for t in counts}


def _annotation_job(r: Tables, out: Path, raw_taxonomy: str
                    ) -> tuple[int, dict[str, Any], tuple[int, int, str]]:
    """Write annotations: its row count, warnings and :func:`_hashed`."""
    rows, warnings = outputs.write_annotations(r, out, raw_taxonomy)
    return rows, warnings, _hashed(out / "annotations.parquet")


def _build(
    con: duckdb.DuckDBPyConnection,
    table_dir: Path,
    out: Path,
    split_lists: SplitLists,
    primary: tuple[str, ...],
    sweeps: bool,
    raw_taxonomy: str = DEFAULT_RAW_TAXONOMY,
) -> tuple[dict[str, int], dict[str, Any], dict[str, tuple[int, int, str]]]:
    """Load and validate the tables, then write the dataset's tables into ``out``.

    Two worker threads load the tables and write annotations as soon as its tables are in
    (while ego_pose is still parsing), and sensors/sweeps; this thread waits for the loads,
    runs the checks across tables and writes samples and scenes. A job's output
    counts only once every check has passed: the first error in table order is the one raised,
    as in a load-then-write run (and the staging folder goes).

    Returns:
        The row count of each written table, the tolerated problems (manifest warnings) and,
        per table file, its size, modification time and SHA-256 (:func:`_hashed`).
    """
    r = Tables(con, table_dir)
    with ThreadPoolExecutor(max_workers=max(1, min(2, os.cpu_count() or 1))) as pool:
        # The pool runs tasks in this order: one worker parses sample_annotation then ego_pose
        # and writes sensors/sweeps, the other parses sample_data and the small tables and
        # writes annotations (the longest task; it needs no ego pose). A job is queued after
        # every load it needs, so it never waits on a task still queued.
        loads = {t: r.submit_load(pool, t, sweeps)
                 for t in ("sample_annotation", "sample_data", "ego_pose", *_SMALL_TABLES)}
        ann_job = pool.submit(_when_loaded, loads, _ANNOTATION_TABLES, _annotation_job, r, out,
                              raw_taxonomy)
        sensor_job = pool.submit(_when_loaded, loads, _SENSOR_TABLES, _sensor_job, r, out, sweeps)
        try:
            r.wait_loads(loads)
            validate_across(r)
            warnings: dict[str, Any] = {}
            dangling = r.dangling_pointers(sweeps)
            if dangling:
                warnings["dangling_pointers"] = dangling
            r.register()
            frac = _fractional_timestamps(r)
            if frac:
                warnings["fractional_timestamps_rounded"] = frac
            unsplit = _assign_splits(con, r, split_lists, primary)
            if unsplit:
                warnings["scenes_without_split"] = unsplit
            # samples and scenes here, while the workers write the big tables
            counts: dict[str, int] = {}
            counts["samples"], no_lidar = _write_samples(r, out, outputs.keyframe_lidar(r))
            if no_lidar:
                warnings["samples_without_lidar_top_keyframe"] = no_lidar
            counts["scenes"] = _write_scenes(con, out)
            digests = {t: _hashed(out / f"{t}.parquet") for t in ("samples", "scenes")}
            sensors = sensor_job.result()
            annotations = ann_job.result()
        except BaseException:
            for job in (ann_job, sensor_job):
                job.cancel()
            raise
    assert sensors is not None and annotations is not None  # every load succeeded
    r.drop("ego_pose", "sample_data")
    sensor_counts, sensor_digests = sensors
    digests.update(sensor_digests)
    counts.update(sensor_counts)
    counts["annotations"], ann_warnings, digests["annotations"] = annotations
    warnings.update(ann_warnings)
    return counts, warnings, digests


def _fractional_timestamps(r: Tables) -> dict[str, int]:
    """Per table, the number of records whose timestamp is not a whole number of µs."""
    frac = {}
    for table in ("sample", "sample_data"):
        row = r._first(f"select count(*) from {table} where timestamp <> round(timestamp)")
        if row and row[0]:
            frac[table] = int(row[0])
    return frac


def _assign_splits(
    con: duckdb.DuckDBPyConnection,
    r: Tables,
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


def _write_samples(r: Tables, out: Path, keyframe_lidar: pa.Table) -> tuple[int, int]:
    """Write ``samples.parquet``, each sample with the ego pose of its LIDAR_TOP key frame.

    Args:
        r: the loaded tables.
        out: the staging folder.
        keyframe_lidar: :func:`lt3d.io.ingest.outputs.keyframe_lidar`.

    Returns:
        The number of samples, and the number of them without a LIDAR_TOP key frame.
    """
    con = r.con
    con.register("keyframe_lidar", keyframe_lidar)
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
    con.unregister("keyframe_lidar")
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

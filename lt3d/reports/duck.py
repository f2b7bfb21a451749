"""DuckDB over the store: logical views of every table, and running ``sql/`` files on them.

:func:`connect` opens an in-memory DuckDB connection and registers one view per logical table
(shared spec style.md convention 10). The views read the store's Parquet files where they lie;
nothing is copied except the small bookkeeping tables (which file belongs to which cache entry,
dataset or evaluation) and the run registry, which is read once, read-only, and detached at once
so that an open report connection never blocks the pipeline's registry writes.

Views (``VIEWS`` lists them; each exists, with its columns, even when the store has no file for
it yet):

* ``samples``, ``sensors``, ``annotations``: the dataset tables, ``dataset`` first, union over
  every dataset of the store;
* ``detection_entries``: one row per committed detection cache entry (``.partial`` staging
  folders are ignored), with its ``score_domain`` (the manifest's, ``[0, 1]`` where it declares
  none) and, for an import, its ``import_format``;
* ``detections``: every 3D detection of every entry, fused ones included, with
  ``detector_key``, ``detector`` (the manifest's detector name), ``dataset``, ``split``;
* ``detections_2d``: the 2D detections, with the same entry columns;
* ``fused``: the ``detections`` rows of entries whose detector name starts with ``fused-``, with
  ``method`` (the fusion method of the entry's config, else the name without ``fused-``);
* ``fusion_provenance``: one row per LiDAR detection of each fused entry (the per-scene
  ``provenance.parquet`` side tables, :mod:`lt3d.fusion.provenance`): ``detector_key``,
  ``method``, ``dataset``, ``split``, ``scene_token``, then the provenance columns (``outcome``:
  fused / relabelled / unmatched / passthrough / suppressed; the matched camera, 2D detection,
  IoU or distance); joins ``fused`` on ``(detector_key, sample_token, detection_index)``
  (suppressed rows have no fused row). Fused entries made before provenance was stored have no
  rows here;
* ``evaluations``: one row per ``<store>/evaluations/<key>/`` (from ``metrics_summary.json``;
  an AV2 preset's: ``mean_ap`` and ``cds`` are av2's averages, ``nd_score`` is null; its
  per-box tables, in av2's layout, are the ``av2_eval_*`` views below);
* ``evaluation_class_ranges``: per evaluation and class, the preset's evaluation range (``cfg.
  class_range``: the GT and predictions beyond it were filtered out);
* ``av2_eval_detections``, ``av2_eval_gt``: the per-box tables of the AV2 presets' evaluations
  (``evaluation_key`` first; the input rows' keys, ``is_evaluated``, the matched row, the TP
  errors; the per-threshold columns are left out);
* ``eval_detections``, ``eval_gt``, ``eval_details`` and ``breakdown_confusion``,
  ``breakdown_distance``, ``breakdown_visibility``, ``breakdown_superclass``: the evaluation
  tables, ``evaluation_key`` first, union over every evaluation;
* ``runs``, ``run_stages``, ``run_methods``, ``metrics`` (the registry's ``run_metrics``);
* ``calibration_params``: one row per calibration artifact x parameter x class;
* ``taxonomy``: the classes of every taxonomy (``taxonomy``, ``class_name``, ``superclass``,
  ``group_name``, ``range_m``, ``class_order``).

Scope: ``connect(store, scope=Scope(datasets, keys))`` shows only the datasets and the detection
entries and evaluations named (the benchmark checks the artifacts of its own run); the views are
the same, over fewer files.

Values never enter SQL text: queries take ``$name`` parameters. The only text interpolated into
the view definitions is the list of file paths found in the store, each quoted as a SQL string
literal (single quotes doubled).

Read-only (issue 11): once the views exist, :func:`connect` locks the connection down
(``LOCKDOWN``): DuckDB may then read only the Parquet files the views read (``allowed_paths``,
with ``enable_external_access`` off: no other file, inside the store or out, can be read,
written, attached or globbed), no extension is installed or loaded, no secret persisted, and
``lock_configuration`` forbids any later ``SET``/``RESET``/``PRAGMA`` of a setting. On top of
that, :func:`query` (which :func:`run_sql`, :func:`run_checks` and ``lt3d sql`` use) runs only
one statement, and only a read: a ``SELECT`` (``WITH``, ``FROM``, ``VALUES``, ``DESCRIBE``,
``SHOW``, ``SUMMARIZE`` and ``PIVOT ... IN (...)`` are selects too) or an ``EXPLAIN`` of one;
``COPY``, ``ATTACH``, ``CREATE``, ``INSERT``, ``INSTALL``, ``LOAD``, ``SET``, ``PRAGMA``, ``CALL``
and every other statement type are refused with a :class:`QueryError` naming it.
"""

from __future__ import annotations

import json
import logging
import math
import re
import time
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import duckdb
import pyarrow as pa

from lt3d.errors import LT3DError
from lt3d.io.integrity import verify
from lt3d.io.schemas import schema_of
from lt3d.io.store import DATASET_TABLES, Store
from lt3d.pipeline.summary import is_av2_summary, preset_info
from lt3d.taxonomy import available_taxonomies, load_taxonomy

log = logging.getLogger(__name__)

#: Folder of the SQL files (``reports/``, ``checks/``), beside the package in the checkout.
SQL_DIR = Path(__file__).resolve().parents[2] / "sql"
REGISTRY_FILE = "registry.duckdb"
REGISTRY_TABLES = {"runs": "runs", "run_stages": "run_stages", "run_methods": "run_methods",
                   "metrics": "run_metrics"}
EVAL_TABLES = {
    "eval_detections": "eval_detections",
    "eval_gt": "eval_gt",
    "eval_details": "metrics_details",
    "breakdown_confusion": "breakdown_confusion",
    "breakdown_distance": "breakdown_distance",
    "breakdown_visibility": "breakdown_visibility",
    "breakdown_superclass": "breakdown_superclass",
}
#: The per-box tables of the AV2 presets' evaluations (lt3d.metrics.av2.run), by view: their
#: columns that do not depend on the preset's thresholds (the ``tp_<t>`` / ``picked_<t>``
#: columns are left out).
_AV2_KEYS = [("sample_token", pa.string()), ("log_id", pa.string()),
             ("timestamp_ns", pa.int64()), ("category", pa.string())]
AV2_EVAL_TABLES = {
    "av2_eval_detections": ("eval_detections", pa.schema([
        *_AV2_KEYS, ("score", pa.float64()), ("row", pa.int64()), ("is_evaluated", pa.bool_()),
        ("ATE", pa.float64()), ("ASE", pa.float64()), ("AOE", pa.float64()),
        ("gt_row", pa.int64()), ("dist_m", pa.float64())])),
    "av2_eval_gt": ("eval_gt", pa.schema([
        *_AV2_KEYS, ("num_interior_pts", pa.int64()), ("row", pa.int64()),
        ("is_evaluated", pa.bool_()), ("dt_row", pa.int64())])),
}
VIEWS = (
    "samples", "sensors", "annotations", "detection_entries", "detections", "detections_2d",
    "fused", "fusion_provenance", "evaluations", "evaluation_class_ranges", *EVAL_TABLES,
    *AV2_EVAL_TABLES, "runs", "run_stages",
    "run_methods", "metrics", "calibration_params", "taxonomy",
)
#: The score domains an entry may declare, and the one of a manifest that declares none (those
#: of :mod:`lt3d.detections.cache`, not imported here to keep ``lt3d sql`` light; a test checks
#: they agree).
SCORE_DOMAINS = ("[0, 1]", "[0, inf)", "real")
DEFAULT_SCORE_DOMAIN = "[0, 1]"
_VIEW_DATASET_TABLES = tuple(t for t in DATASET_TABLES if t in ("samples", "sensors",
                                                                 "annotations"))
#: DuckDB settings :func:`connect` applies once the views exist (``allowed_paths`` first, then
#: these, then ``lock_configuration``), checked against ``duckdb_settings()`` of DuckDB 2.0.
LOCKDOWN: tuple[tuple[str, bool | str], ...] = (
    ("autoinstall_known_extensions", False),
    ("autoload_known_extensions", False),
    ("allow_community_extensions", False),
    ("allow_extension_repositories", "forbidden"),
    ("allow_persistent_secrets", False),
    ("enable_external_access", False),
)
#: Parameters whose value is a run reference (``latest``, ``latest~N``, an id or unique prefix):
#: ``lt3d sql --param`` resolves them with the registry (:func:`resolve_run_params`).
RUN_PARAMS = frozenset({"run", "run_id", "run_a", "run_b"})
#: Leading keywords named in a refusal instead of DuckDB's statement type (``INSTALL`` is a
#: ``LOAD`` statement to DuckDB, ``PRAGMA threads = 1`` a ``SET``, ...).
_KEYWORD_LABELS = {w: w for w in ("COPY", "INSTALL", "LOAD", "PRAGMA", "RESET", "USE", "IMPORT",
                                  "CHECKPOINT", "PIVOT", "UNPIVOT")} | {"FORCE": "INSTALL"}
_LEAD_RE = re.compile(r"(?:\s+|--[^\n]*(?:\n|$)|/\*.*?\*/)*", flags=re.DOTALL)
_NUMERIC_RE = re.compile(r"^[+-]?(\d+(\.\d*)?|\.\d+)([eE][+-]?\d+)?$")
_INT_RE = re.compile(r"^[+-]?\d+$")

_ENTRY_SCHEMA = pa.schema([
    ("detector_key", pa.string()),
    ("table_name", pa.string()),
    ("detector", pa.string()),
    ("method", pa.string()),
    ("kind", pa.string()),
    ("modality", pa.string()),
    ("taxonomy", pa.string()),
    ("dataset", pa.string()),
    ("split", pa.string()),
    ("num_rows", pa.int64()),
    ("created_at", pa.string()),
    ("score_domain", pa.string()),
    ("import_format", pa.string()),
])
_CLASS_RANGE_SCHEMA = pa.schema([
    ("evaluation_key", pa.string()),
    ("class_name", pa.string()),
    ("range_m", pa.float64()),
])
_EVALUATION_SCHEMA = pa.schema([
    ("evaluation_key", pa.string()),
    ("preset", pa.string()),
    ("preset_version", pa.int64()),
    ("preset_config_hash", pa.string()),
    ("dataset", pa.string()),
    ("split", pa.string()),
    ("source", pa.string()),
    ("min_recall", pa.float64()),
    ("min_precision", pa.float64()),
    ("dist_th_tp", pa.float64()),
    ("mean_ap", pa.float64()),
    ("nd_score", pa.float64()),
    ("cds", pa.float64()),
])
_CALIBRATION_SCHEMA = pa.schema([
    ("calibration_key", pa.string()),
    ("method", pa.string()),
    ("accepted", pa.bool_()),
    ("param", pa.string()),
    ("class_name", pa.string()),
    ("value", pa.float64()),
])
_TAXONOMY_SCHEMA = pa.schema([
    ("taxonomy", pa.string()),
    ("class_name", pa.string()),
    ("superclass", pa.string()),
    ("group_name", pa.string()),
    ("range_m", pa.float64()),
    ("class_order", pa.int32()),
])


class QueryError(LT3DError):
    """A query that cannot run: bad SQL, a missing or unknown parameter, a missing file."""


@dataclass(frozen=True)
class Scope:
    """What a connection shows (:func:`connect`): the datasets and artifacts named, only.

    Attributes:
        datasets: dataset names (``samples``, ``sensors``, ``annotations``).
        keys: artifact keys: detection cache entries (``detection_entries``, ``detections``,
            ``detections_2d``, ``fused``, ``fusion_provenance``) and evaluations (the
            ``evaluations``, ``eval_*`` and ``breakdown_*`` views); other keys are ignored.
    """

    datasets: frozenset[str] = frozenset()
    keys: frozenset[str] = frozenset()


@dataclass(frozen=True)
class CheckResult:
    """The outcome of one ``sql/checks/*.sql`` query.

    Attributes:
        name: the check's file stem, e.g. ``scores_in_domain``.
        path: the SQL file.
        rows: the offending rows (empty means the check passed).
    """

    name: str
    path: Path
    rows: pa.Table

    @property
    def num_rows(self) -> int:
        """Number of offending rows."""
        return int(self.rows.num_rows)

    @property
    def passed(self) -> bool:
        """Whether the check found nothing."""
        return self.num_rows == 0


def sql_literal(text: str) -> str:
    """``text`` as a SQL string literal (single quotes doubled): for file paths only."""
    return "'" + text.replace("'", "''") + "'"


def _path_list(paths: list[Path]) -> str:
    return "[" + ", ".join(sql_literal(p.as_posix()) for p in paths) + "]"


def _ident(name: str) -> str:
    return '"' + name.replace('"', '""') + '"'


def _load_table(con: duckdb.DuckDBPyConnection, name: str, table: pa.Table) -> None:
    """Materialise an Arrow table as a DuckDB table ``name`` (in memory)."""
    tmp = f"_arrow_{name}"
    con.register(tmp, table)
    try:
        con.execute(f"create table {_ident(name)} as select * from {_ident(tmp)}")
    finally:
        con.unregister(tmp)


def _files_view(con: duckdb.DuckDBPyConnection, view: str, files: list[tuple[Path, dict[str, Any]]],
                extra: pa.Schema, schema: pa.Schema, reads: set[str]) -> None:
    """A view over Parquet files of one schema, each file's ``extra`` columns in front.

    The ``extra`` values go into a small in-memory table joined on the file name (so they are
    data, not SQL text); without files the view selects from an empty table of the same columns.
    The files' resolved paths are added to ``reads`` (what the locked connection may read).
    """
    cols = ", ".join(f"d.{_ident(f.name)}" for f in schema)
    extra_cols = ", ".join(f"f.{_ident(f.name)}" for f in extra)
    if not files:
        empty = pa.schema([*extra, *[pa.field(f.name, f.type) for f in schema]]).empty_table()
        _load_table(con, f"_empty_{view}", empty)
        con.execute(f"create view {_ident(view)} as select * from {_ident('_empty_' + view)}")
        return
    paths = [p.resolve() for p, _ in files]
    reads.update(p.as_posix() for p in paths)
    index = pa.table(
        {"filename": [p.as_posix() for p in paths],
         **{f.name: pa.array([v[f.name] for _, v in files], f.type) for f in extra}}
    )
    _load_table(con, f"_files_{view}", index)
    con.execute(
        f"create view {_ident(view)} as select {extra_cols}, {cols} from read_parquet("
        f"{_path_list(paths)}, filename = true, union_by_name = true, hive_partitioning = false)"
        f" d join {_ident('_files_' + view)} f on d.filename = f.filename"
    )


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return doc if isinstance(doc, dict) else None


def _opt_str(value: Any) -> str | None:
    return None if value is None else str(value)


def _intact(folder: Path) -> bool:
    """Whether a committed folder matches its file record; a damaged one is left out, logged."""
    problems = verify(folder)
    if problems:
        log.warning("%s is damaged and left out of the views (%s); `lt3d check --deep` lists "
                    "what is damaged, a re-run recomputes it", folder, "; ".join(problems[:2]))
    return not problems


def _visible(folder: Path, scope: Scope | None = None) -> list[Path]:
    """Sub-folders of ``folder`` that are committed and intact, in ``scope`` if given.

    Committed: no dot prefix, no ``.partial`` suffix.
    """
    if not folder.is_dir():
        return []
    return sorted(p for p in folder.iterdir() if p.is_dir() and not p.name.startswith(".")
                  and not p.name.endswith(".partial")
                  and (scope is None or p.name in scope.keys) and _intact(p))


def _detection_entries(store: Store, scope: Scope | None = None
                       ) -> list[tuple[Path, dict[str, Any]]]:
    out = []
    for folder in _visible(store.root / "detections", scope):
        man = _read_json(folder / "_manifest.json")
        if man is None:
            continue
        det = (man.get("inputs") or {}).get("detector") or {}
        name = str(det.get("name") or folder.name)
        config: dict[str, Any] = det["config"] if isinstance(det.get("config"), dict) else {}
        method = None
        if name.startswith("fused-"):
            method = str(config.get("method") or name.removeprefix("fused-"))
        kind = det.get("kind")
        table = man.get("table") or ("detections_2d" if kind == "2d" else "detections_3d")
        rows = man.get("rows")
        domain = man.get("score_domain")
        sides = man.get("side_tables")
        out.append((folder, {
            "detector_key": folder.name,
            "table_name": str(table),
            "detector": name,
            "method": method,
            "kind": _opt_str(kind),
            "modality": _opt_str(det.get("modality")),
            "taxonomy": _opt_str(det.get("taxonomy")),
            "dataset": _opt_str((man.get("dataset") or {}).get("name")),
            "split": _opt_str(man.get("split") or (man.get("inputs") or {}).get("split")),
            "num_rows": rows if isinstance(rows, int) and not isinstance(rows, bool) else None,
            "created_at": _opt_str(man.get("created_at")),
            "score_domain": domain if domain in SCORE_DOMAINS else DEFAULT_SCORE_DOMAIN,
            "import_format": _opt_str(config.get("format")) if "source_sha256" in config
            else None,
            "_provenance": isinstance(sides, dict) and "provenance" in sides,
        }))
    return out


def _register_detections(con: duckdb.DuckDBPyConnection, store: Store,
                         reads: set[str], scope: Scope | None = None) -> None:
    from lt3d.fusion.provenance import PROVENANCE

    entries = _detection_entries(store, scope)
    _load_table(con, "detection_entries", pa.Table.from_pylist(
        [{k: v for k, v in e.items() if not k.startswith("_")} for _, e in entries],
        schema=_ENTRY_SCHEMA))
    keep = ("detector_key", "detector", "dataset", "split")
    extra = pa.schema([_ENTRY_SCHEMA.field(k) for k in keep])
    for view, table in (("detections", "detections_3d"), ("detections_2d", "detections_2d")):
        files = [
            (part, {k: e[k] for k in keep})
            for folder, e in entries if e["table_name"] == table
            for part in sorted(folder.glob("scene=*/part.parquet"))
        ]
        _files_view(con, view, files, extra, schema_of(table), reads)
    prov_keep = ("detector_key", "method", "dataset", "split")
    prov_extra = pa.schema([*(_ENTRY_SCHEMA.field(k) for k in prov_keep),
                            pa.field("scene_token", pa.string())])
    prov_files = [
        (path, {**{k: e[k] for k in prov_keep},
                "scene_token": path.parent.name.removeprefix("scene=")})
        for folder, e in entries if e["_provenance"]
        for path in sorted(folder.glob("scene=*/provenance.parquet"))
    ]
    _files_view(con, "fusion_provenance", prov_files, prov_extra, PROVENANCE, reads)
    cols = ", ".join(f"d.{_ident(f.name)}" for f in schema_of("detections_3d"))
    keys = ", ".join(f"d.{_ident(k)}" for k in keep)
    con.execute(
        f"create view fused as select {keys}, e.method, {cols} from detections d"
        " join detection_entries e on d.detector_key = e.detector_key"
        " where starts_with(e.detector, 'fused-')"
    )


def _register_datasets(con: duckdb.DuckDBPyConnection, store: Store,
                       reads: set[str], scope: Scope | None = None) -> None:
    names = [n for n in store.list_datasets() if (scope is None or n in scope.datasets)
             and _intact(store.datasets_dir / n)]
    extra = pa.schema([("dataset", pa.string())])
    for table in _VIEW_DATASET_TABLES:
        files = [
            (store.datasets_dir / n / f"{table}.parquet", {"dataset": n})
            for n in names if (store.datasets_dir / n / f"{table}.parquet").is_file()
        ]
        _files_view(con, table, files, extra, schema_of(table), reads)


def _float(v: Any) -> float | None:
    return float(v) if isinstance(v, int | float) and not isinstance(v, bool) else None


def _register_evaluations(con: duckdb.DuckDBPyConnection, store: Store,
                          reads: set[str], scope: Scope | None = None) -> None:
    rows = []
    ranges = []
    folders = []
    av2_folders = []
    for folder in _visible(store.root / "evaluations", scope):
        summary = _read_json(folder / "metrics_summary.json")
        if summary is None:
            continue
        if is_av2_summary(summary):  # per-box tables in av2's layout: the av2_eval_* views
            av2_folders.append(folder)
        else:
            folders.append(folder)
        cfg = summary.get("cfg") or {}
        class_range = cfg.get("class_range")
        if not isinstance(class_range, dict):
            class_range = {}
        ranges += [{"evaluation_key": folder.name, "class_name": str(c), "range_m": _float(r)}
                   for c, r in sorted(class_range.items())]
        preset = preset_info(summary)
        ds = summary.get("dataset") or {}
        version = preset.get("version")
        # an AV2 preset's summary: av2's mean AP and CDS under "average"
        got = summary.get("average")
        average: dict[str, Any] = got if isinstance(got, dict) else {}
        rows.append({
            "evaluation_key": folder.name,
            "preset": _opt_str(preset.get("name")),
            "preset_version": version if isinstance(version, int) else None,
            "preset_config_hash": _opt_str(preset.get("config_hash")),
            "dataset": _opt_str(ds.get("name")),
            "split": _opt_str(ds.get("split")),
            "source": _opt_str((summary.get("meta") or {}).get("source")),
            "min_recall": _float(cfg.get("min_recall")),
            "min_precision": _float(cfg.get("min_precision")),
            "dist_th_tp": _float(cfg.get("dist_th_tp")),
            "mean_ap": _float(summary.get("mean_ap", average.get("AP"))),
            "nd_score": _float(summary.get("nd_score")),
            "cds": _float(average.get("CDS")),
        })
    _load_table(con, "evaluations", pa.Table.from_pylist(rows, schema=_EVALUATION_SCHEMA))
    _load_table(con, "evaluation_class_ranges",
                pa.Table.from_pylist(ranges, schema=_CLASS_RANGE_SCHEMA))
    extra = pa.schema([("evaluation_key", pa.string())])
    for view, table in EVAL_TABLES.items():
        files = [
            (f / f"{table}.parquet", {"evaluation_key": f.name})
            for f in folders if (f / f"{table}.parquet").is_file()
        ]
        _files_view(con, view, files, extra, schema_of(table), reads)
    for view, (name, schema) in AV2_EVAL_TABLES.items():
        files = [(f / f"{name}.parquet", {"evaluation_key": f.name})
                 for f in av2_folders if (f / f"{name}.parquet").is_file()]
        _files_view(con, view, files, extra, schema, reads)


def _calibration_rows(store: Store) -> list[dict[str, Any]]:
    folder = store.root / "calibration"
    rows: list[dict[str, Any]] = []
    if not folder.is_dir():
        return rows
    for path in sorted(folder.glob("*.json")):
        if path.name.startswith("."):
            continue
        doc = _read_json(path)
        if doc is None or not isinstance(doc.get("params"), dict):
            continue
        key = str(doc.get("key") or path.stem)
        accepted = doc.get("accepted") if isinstance(doc.get("accepted"), bool) else None
        base = {"calibration_key": key, "method": _opt_str(doc.get("method")),
                "accepted": accepted}
        for param, value in sorted(doc["params"].items()):
            if isinstance(value, dict):
                for cls, v in sorted(value.items()):
                    if _float(v) is not None:
                        rows.append({**base, "param": param, "class_name": cls,
                                     "value": _float(v)})
            elif _float(value) is not None:
                rows.append({**base, "param": param, "class_name": None, "value": _float(value)})
    return rows


def _taxonomy_rows() -> list[dict[str, Any]]:
    rows = []
    for name in available_taxonomies():
        tax = load_taxonomy(name)
        for i, c in enumerate(tax.classes):
            rng = tax.info[c].range_m
            rows.append({
                "taxonomy": name,
                "class_name": c,
                "superclass": tax.parent(c),
                "group_name": tax.groups.get(c),
                "range_m": rng if math.isfinite(rng) else None,
                "class_order": i,
            })
    return rows


def _registry_ddl() -> str:
    return resources.files("lt3d.pipeline").joinpath("registry.sql").read_text()


def _register_registry(con: duckdb.DuckDBPyConnection, store: Store, retries: int = 20) -> None:
    """Copy the registry tables into memory (read-only attach, detached at once)."""
    path = store.root / REGISTRY_FILE
    attached = False
    if path.is_file():
        for attempt in range(retries):
            try:
                con.execute(f"attach {sql_literal(path.resolve().as_posix())} as _registry"
                            " (read_only)")
                attached = True
                break
            except duckdb.IOException:  # a registry write holds the lock for a moment
                if attempt == retries - 1:
                    raise
                time.sleep(0.1)
    if not attached:
        con.execute("attach ':memory:' as _registry")
        con.execute("use _registry")
        con.execute(_registry_ddl())
        con.execute("use memory")
    try:
        for view, table in REGISTRY_TABLES.items():
            con.execute(f"create table {_ident(view)} as select * from _registry.{_ident(table)}")
    finally:
        con.execute("detach _registry")


def connect(store: Store | str | Path | None = None, *,
            threads: int | None = None, scope: Scope | None = None
            ) -> duckdb.DuckDBPyConnection:
    """An in-memory DuckDB connection with every view of the store registered (module doc).

    Args:
        store: the store (or its root; default ``$LT3D_STORE``, else ``./data``).
        threads: DuckDB worker threads (default: DuckDB's, one per core).
        scope: show only these datasets, detection entries and evaluations (default: all).

    Returns:
        The connection, locked down (:func:`lock_down`): it reads the views' files and nothing
        else, and its settings cannot change. Close it when done (it holds no lock on the
        store's files).
    """
    st = store if isinstance(store, Store) else Store(store)
    con = duckdb.connect()
    reads: set[str] = set()
    try:
        if threads is not None:
            con.execute(f"set threads = {int(threads)}")
        _register_datasets(con, st, reads, scope)
        _register_detections(con, st, reads, scope)
        _register_evaluations(con, st, reads, scope)
        _register_registry(con, st)
        _load_table(con, "calibration_params",
                    pa.Table.from_pylist(_calibration_rows(st), schema=_CALIBRATION_SCHEMA))
        _load_table(con, "taxonomy",
                    pa.Table.from_pylist(_taxonomy_rows(), schema=_TAXONOMY_SCHEMA))
        lock_down(con, sorted(reads))
    except BaseException:
        con.close()
        raise
    return con


def lock_down(con: duckdb.DuckDBPyConnection, reads: list[str]) -> None:
    """Make ``con`` read-only for good: it may read the files ``reads`` and nothing else.

    Sets ``allowed_paths`` to ``reads`` (exact resolved paths: the views' Parquet files), then
    the :data:`LOCKDOWN` settings (``enable_external_access`` off: no other file can be read,
    written, attached or globbed; no extension installed or loaded), then
    ``lock_configuration``, after which no ``SET``, ``RESET`` or ``PRAGMA`` can undo them.
    """
    con.execute("set allowed_paths = $paths", {"paths": reads})
    for name, value in LOCKDOWN:
        con.execute(f"set {name} = $value", {"value": value})
    con.execute("set lock_configuration = true")


def _skip_lead(text: str) -> str:
    """``text`` without its leading white space and comments."""
    m = _LEAD_RE.match(text)
    return text[m.end():] if m else text


def _leading_word(text: str) -> str:
    """The first keyword of a statement (after comments), uppercased; '' when none."""
    m = re.match(r"[A-Za-z_]+", _skip_lead(text))
    return m.group(0).upper() if m else ""


def _explains_a_select(con: duckdb.DuckDBPyConnection, text: str) -> bool:
    """Whether an EXPLAIN statement explains one SELECT (``EXPLAIN [ANALYZE] [(opts)] select``)."""
    rest = _skip_lead(text)
    m = re.match(r"explain\b", rest, flags=re.IGNORECASE)
    if m is None:
        return False
    rest = _skip_lead(rest[m.end():])
    m = re.match(r"analy[sz]e\b", rest, flags=re.IGNORECASE)
    if m is not None:
        rest = _skip_lead(rest[m.end():])
    candidates = [rest]
    m = re.match(r"\((?:[^()'\"]|'(?:[^']|'')*')*\)", rest)
    if m is not None:
        candidates.append(rest[m.end():])
    for candidate in candidates:
        try:
            inner = con.extract_statements(candidate)
        except duckdb.Error:
            continue
        if len(inner) == 1 and inner[0].type == duckdb.StatementType.SELECT:
            return True
    return False


def check_read_only(con: duckdb.DuckDBPyConnection, sql: str) -> None:
    """Refuse ``sql`` unless it is exactly one read: a SELECT, or an EXPLAIN of one.

    Raises:
        QueryError: a syntax error; a statement of another type (named in the message: COPY,
            ATTACH, CREATE, INSERT, DELETE, INSTALL, LOAD, SET, PRAGMA, CALL, ...), checked for
            every statement first; then more than one statement, or none.
    """
    try:
        statements = con.extract_statements(sql)
    except duckdb.Error as exc:
        raise QueryError(str(exc).strip()) from None
    for st in statements:
        if st.type == duckdb.StatementType.SELECT:
            continue
        if st.type == duckdb.StatementType.EXPLAIN:
            if _explains_a_select(con, st.query):
                continue
            raise QueryError("lt3d sql is read-only: EXPLAIN is allowed of a SELECT query only")
        label = _KEYWORD_LABELS.get(_leading_word(st.query), st.type.name.replace("_", " "))
        if label in ("COPY", "COPY DATABASE", "EXPORT"):
            hint = "use --out FILE.csv|.parquet to save a result"
        elif label in ("PIVOT", "UNPIVOT", "MULTI"):
            hint = "list the pivoted values: PIVOT ... ON col IN (...)"
        else:
            hint = "only SELECT queries, and EXPLAIN of one, run"
        raise QueryError(f"lt3d sql is read-only: {label} statements are not allowed ({hint})")
    if len(statements) != 1:
        raise QueryError(f"expected one SQL statement, got {len(statements)}"
                         + (" (lt3d sql runs one query at a time)" if statements else ""))


def resolve_run_params(store: Store | str | Path | None, params: dict[str, Any],
                       names: set[str] | None = None) -> dict[str, Any]:
    """``params`` with each run reference resolved to its run id, as ``lt3d runs show`` does.

    A parameter named in :data:`RUN_PARAMS` (``run``, ``run_id``, ``run_a``, ``run_b``) with a
    string value (``latest``, ``latest~N``, a run id or a unique prefix of one) becomes the run
    id the registry resolves it to; others are returned as they are.

    Args:
        store: the store (or its root) whose registry resolves the runs.
        params: parameter values (``parse_param`` results).
        names: resolve only these parameters (the ones the query uses); default all.

    Raises:
        QueryError: no run, or more than one, matches; a malformed ``latest~N``.
    """
    todo = {k for k, v in params.items() if k in RUN_PARAMS and isinstance(v, str)
            and (names is None or k in names)}
    if not todo:
        return dict(params)
    from lt3d.pipeline.registry import Registry

    reg = Registry(store)
    out = dict(params)
    for name in sorted(todo):
        ref = str(params[name])
        if ref.startswith("latest~") and not ref[7:].isdigit():
            raise QueryError(f"--param {name}={ref}: expected latest, latest~N (N >= 0), a run"
                             " id or a unique prefix of one")
        try:
            out[name] = reg.resolve(ref)
        except (LT3DError, duckdb.Error) as exc:
            raise QueryError(f"--param {name}={ref}: {exc}") from None
    return out


def read_query(query_or_path: str | Path) -> str:
    """The SQL text of a query: ``query_or_path`` itself, or the file it names.

    A :class:`~pathlib.Path`, or a string ending in ``.sql`` without whitespace, is a file.

    Raises:
        QueryError: the file does not exist or cannot be read.
    """
    is_file = isinstance(query_or_path, Path) or (
        query_or_path.strip().endswith(".sql") and not re.search(r"\s", query_or_path.strip()))
    if not is_file:
        return str(query_or_path)
    path = Path(str(query_or_path).strip())
    try:
        return path.read_text()
    except OSError as exc:
        raise QueryError(f"{path}: cannot read the query ({exc.strerror or exc})") from None


def parse_param(text: str) -> tuple[str, int | float | str]:
    """``name=value`` -> (name, value): an int or float where the value looks numeric.

    Raises:
        QueryError: no ``=`` or an empty name.
    """
    name, sep, value = text.partition("=")
    name = name.strip().lstrip("$")
    if not sep or not name:
        raise QueryError(f"--param: expected NAME=VALUE, got {text!r}")
    if _INT_RE.match(value.strip()):
        return name, int(value)
    if _NUMERIC_RE.match(value.strip()):
        return name, float(value)
    return name, value


def query_params(sql: str) -> set[str]:
    """The ``$name`` parameters a query uses (outside comments and string literals)."""
    tokens = re.finditer(r"'(?:[^']|'')*'|\"(?:[^\"]|\"\")*\"|--[^\n]*|/\*.*?\*/"
                         r"|\$([A-Za-z_][A-Za-z0-9_]*)", sql, flags=re.DOTALL)
    return {m.group(1) for m in tokens if m.group(1)}


def query(con: duckdb.DuckDBPyConnection, sql: str,
          params: dict[str, Any] | None = None) -> pa.Table:
    """Run ``sql`` (one read statement) with ``$name`` parameters bound on an open connection.

    Raises:
        QueryError: not one read statement (:func:`check_read_only`), an unknown or missing
            parameter, or DuckDB refused the query (syntax, unknown view or column, a file
            outside the views).
    """
    check_read_only(con, sql)
    given = set(params or {})
    wanted = query_params(sql)
    if given - wanted:
        raise QueryError(f"unknown parameter(s) {', '.join(sorted(given - wanted))}; the query"
                         f" takes {', '.join('$' + p for p in sorted(wanted)) or 'none'}")
    if wanted - given:
        raise QueryError(f"missing parameter(s) {', '.join(sorted(wanted - given))}"
                         " (give them as --param NAME=VALUE)")
    try:
        rel = con.sql(sql, params=dict(params) if params else None)
        if rel is None:
            return pa.table({})
        return rel.to_arrow_table()
    except duckdb.PermissionException as exc:
        raise QueryError(f"lt3d sql reads the store's views only: {str(exc).strip()}") from None
    except duckdb.Error as exc:
        raise QueryError(str(exc).strip()) from None


def run_sql(store: Store | str | Path | None, query_or_path: str | Path,
            params: dict[str, Any] | None = None, *, threads: int | None = None) -> pa.Table:
    """Run one query (text or ``.sql`` file) over the store's views.

    Args:
        store: the store (or its root).
        query_or_path: the SQL text, or the file holding it (see :func:`read_query`).
        params: values of the query's ``$name`` parameters (bound, never formatted into SQL).
        threads: DuckDB worker threads.

    Returns:
        The result as an Arrow table.

    Raises:
        QueryError: a missing file, bad SQL, a missing or unknown parameter.
    """
    sql = read_query(query_or_path)
    con = connect(store, threads=threads)
    try:
        return query(con, sql, params)
    finally:
        con.close()


def check_files(folder: Path | None = None) -> list[Path]:
    """The check queries, ``sql/checks/*.sql``, sorted by name."""
    return sorted((folder or SQL_DIR / "checks").glob("*.sql"))


def run_checks(store: Store | str | Path | None = None,
               folder: Path | None = None, *, scope: Scope | None = None) -> list[CheckResult]:
    """Run every check query on one connection; each result lists its offending rows.

    Args:
        store: the store (or its root).
        folder: the folder of check queries (default ``sql/checks``).
        scope: check only these datasets and artifacts (:class:`Scope`; a benchmark run checks
            its own); default the whole store.

    Raises:
        QueryError: a check query does not run.
    """
    con = connect(store, scope=scope)
    try:
        return [
            CheckResult(p.stem, p, query(con, read_query(p)))
            for p in check_files(folder)
        ]
    finally:
        con.close()

"""``lt3d sql`` is read-only (issue 11): queries read the store's views and modify nothing.

Two layers are tested: the statement check of ``query`` (only one SELECT, or an EXPLAIN of one,
runs; every other statement is refused with its type named) and the DuckDB lock-down of
``connect`` (only the views' Parquet files can be touched, no extension, no setting change),
the latter on a connection used directly, without the statement check.
"""

from __future__ import annotations

import hashlib
import subprocess
import sys
from pathlib import Path
from typing import Any

import duckdb
import pyarrow.csv as pacsv
import pyarrow.parquet as pq
import pytest

from lt3d.pipeline.registry import Registry
from lt3d.reports.duck import (
    LOCKDOWN,
    QueryError,
    connect,
    resolve_run_params,
    run_checks,
    run_sql,
    sql_literal,
)

REPORTS = Path(__file__).resolve().parents[2] / "sql" / "reports"
READ_ONLY = "lt3d sql is read-only: "
COPY_REFUSED = READ_ONLY + "COPY statements are not allowed (use --out FILE.csv|.parquet"
VIEWS_ONLY = "lt3d sql reads the store's views only: "


def _store(report_store: dict[str, Any]) -> Path:
    return Path(report_store["store"]).resolve()


def _samples_file(store: Path) -> str:
    return sql_literal((store / "datasets" / "synth" / "samples.parquet").as_posix())


def _registry_file(store: Path) -> str:
    return sql_literal((store / "registry.duckdb").as_posix())


def _attacks(store: Path, outside: Path) -> list[tuple[str, str]]:
    """(query, expected message) for every statement ``lt3d sql`` must refuse."""
    samples, registry = _samples_file(store), _registry_file(store)
    out = sql_literal((outside / "stolen.csv").as_posix())
    return [
        (f"copy (select 1 as a) to {samples}", COPY_REFUSED),
        (f"copy (select 1 as a) to {samples} (format parquet, use_tmp_file false)",
         COPY_REFUSED),
        (f"copy (select * from runs) to {out}", COPY_REFUSED),
        (f"copy samples to {out} (header)", COPY_REFUSED),
        (f"export database {sql_literal(outside.as_posix())}",
         READ_ONLY + "EXPORT statements are not allowed"),
        (f"attach {registry} as reg; delete from reg.runs",
         READ_ONLY + "ATTACH statements are not allowed"),
        (f"attach {sql_literal((outside / 'new.duckdb').as_posix())} as x;"
         " create table x.t as select 1 as a", READ_ONLY + "ATTACH statements are not allowed"),
        ("create table reg.runs_copy as select * from runs",
         READ_ONLY + "CREATE statements are not allowed"),
        ("create table t as select 1 as a", READ_ONLY + "CREATE statements are not allowed"),
        ("delete from runs", READ_ONLY + "DELETE statements are not allowed"),
        ("insert into runs select * from runs", READ_ONLY + "INSERT statements are not allowed"),
        ("drop table runs", READ_ONLY + "DROP statements are not allowed"),
        ("install httpfs", READ_ONLY + "INSTALL statements are not allowed"),
        ("force install httpfs", READ_ONLY + "INSTALL statements are not allowed"),
        ("load httpfs", READ_ONLY + "LOAD statements are not allowed"),
        ("set enable_external_access = true", READ_ONLY + "SET statements are not allowed"),
        ("set threads = 1", READ_ONLY + "SET statements are not allowed"),
        ("reset lock_configuration", READ_ONLY + "RESET statements are not allowed"),
        ("pragma threads = 1", READ_ONLY + "PRAGMA statements are not allowed"),
        ("call pragma_version()", READ_ONLY + "CALL statements are not allowed"),
        (f"explain analyze copy (select 1 as a) to {out}",
         READ_ONLY + "EXPLAIN is allowed of a SELECT query only"),
        (f"select 1 as a; copy (select 1 as a) to {out}", COPY_REFUSED),
        ("select 1 as a; select 2 as b", "expected one SQL statement, got 2"),
        ("select * from read_csv('/etc/passwd')",
         VIEWS_ONLY + 'Permission Error: Cannot access file "/etc/passwd"'),
        (f"select * from glob({sql_literal((store / '*').as_posix())})", VIEWS_ONLY),
        (f"select * from read_blob({registry})", VIEWS_ONLY),
        (f"select * from read_json({sql_literal((store / '*' / '*' / '*.json').as_posix())})",
         VIEWS_ONLY),
    ]


def _hashes(root: Path) -> dict[str, str]:
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def _run_count(store: Path) -> int:
    with Registry(store).read() as con:
        return int(con.execute("select count(*) from runs").fetchall()[0][0])


def _cli(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "lt3d", *args], cwd=cwd, capture_output=True,
                          text=True, check=False)


# -- the statement check ------------------------------------------------------------------------
def test_every_write_is_refused_and_the_store_is_byte_identical(
    report_store: dict[str, Any], tmp_path: Path
) -> None:
    store = _store(report_store)
    before = _hashes(store)
    runs = _run_count(store)
    assert runs == 2 and len(before) > 20
    for sql, message in _attacks(store, tmp_path):
        with pytest.raises(QueryError) as info:
            run_sql(store, sql)
        assert message in str(info.value), (sql, str(info.value))
    assert _hashes(store) == before
    assert _run_count(store) == runs
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("sql", [
    "select count(*) as n from samples",
    "with s as (select * from samples) select count(*) as n from s",
    "from samples select count(*) as n",
    "explain select count(*) as n from samples",
    "explain analyze select count(*) as n from samples",
    "-- a comment\n/* and another */ EXPLAIN (format json) select count(*) as n from samples",
    "describe samples",
    "summarize taxonomy",
    "select 1 as a;",
])
def test_reads_still_run(report_store: dict[str, Any], sql: str) -> None:
    out = run_sql(report_store["store"], sql)
    assert out.num_rows >= 1
    if sql.startswith(("select count", "with", "from")):
        n = pq.read_metadata(_store(report_store) / "datasets" / "synth" / "samples.parquet")
        assert out.column("n").to_pylist() == [n.num_rows]


def test_views_and_report_queries_still_work(report_store: dict[str, Any]) -> None:
    store = _store(report_store)
    got = run_sql(store, "select detector_key, count(*) as n from detections group by all")
    assert set(got.column("detector_key").to_pylist()) >= {report_store["keys"]["lidar"]}
    assert min(got.column("n").to_pylist()) > 0
    ap = run_sql(store, REPORTS / "ap_per_class.sql",
                 {"run_id": report_store["run_id"], "method": "mmlf", "preset": "lt3d"})
    assert ap.num_rows > 0
    assert all(r.passed for r in run_checks(store))


def test_empty_query_is_refused(report_store: dict[str, Any]) -> None:
    with pytest.raises(QueryError, match="expected one SQL statement, got 0"):
        run_sql(report_store["store"], "-- nothing but a comment")


# -- the DuckDB lock-down, without the statement check --------------------------------------------
def test_connection_is_locked_down(report_store: dict[str, Any], tmp_path: Path) -> None:
    store = _store(report_store)
    before = _hashes(store)
    con = connect(store)
    try:
        settings = dict(con.execute(
            "select name, value from duckdb_settings() where list_contains($names, name)",
            {"names": [n for n, _ in LOCKDOWN] + ["lock_configuration", "allowed_paths"]},
        ).fetchall())
        assert settings["enable_external_access"] == "false"
        assert settings["autoinstall_known_extensions"] == "false"
        assert settings["autoload_known_extensions"] == "false"
        assert settings["lock_configuration"] == "true"
        allowed = con.execute("select current_setting('allowed_paths')").fetchall()[0][0]
        assert allowed and all(Path(p).is_relative_to(store) and p.endswith(".parquet")
                               for p in allowed)
        assert (store / "datasets" / "synth" / "samples.parquet").as_posix() in allowed
        assert (store / "registry.duckdb").as_posix() not in allowed
        out = sql_literal((tmp_path / "x.csv").as_posix())
        refused = [
            f"copy (select 1 as a) to {out}",
            f"copy (select 1 as a) to {_samples_file(store)}",  # via its tmp_ file: not allowed
            f"copy (select 1 as a) to {sql_literal((store / 'new.csv').as_posix())}",
            f"attach {_registry_file(store)} as reg",
            "select * from read_csv('/etc/passwd')",
            f"select * from glob({sql_literal((store / '*').as_posix())})",
            "install httpfs",
            "load httpfs",
            "set enable_external_access = true",
            "set lock_configuration = false",
            f"set allowed_directories = [{sql_literal('/')}]",
            "set autoload_known_extensions = true",
            "pragma enable_external_access = true",
        ]
        for sql in refused:
            with pytest.raises(duckdb.Error):
                con.execute(sql)
        assert con.execute("select count(*) from samples").fetchall()[0][0] > 0
    finally:
        con.close()
    assert _hashes(store) == before
    assert list(tmp_path.iterdir()) == []


# -- through the CLI, in a subprocess -------------------------------------------------------------
@pytest.mark.parametrize("case", ["copy_into_store", "copy_outside", "attach_delete",
                                  "create_on_attached", "install", "load", "read_passwd",
                                  "set", "pragma"])
def test_cli_refuses(report_store: dict[str, Any], tmp_path: Path, case: str) -> None:
    store = _store(report_store)
    outside = tmp_path / "outside"
    outside.mkdir()
    registry = _registry_file(store)
    sql, message = {
        "copy_into_store": (f"COPY (select 1) TO {_samples_file(store)}", COPY_REFUSED),
        "copy_outside": (f"COPY (select 1) TO {sql_literal((outside / 'f').as_posix())}",
                         COPY_REFUSED),
        "attach_delete": (f"ATTACH {registry} AS reg; DELETE FROM reg.runs",
                          READ_ONLY + "ATTACH statements are not allowed"),
        "create_on_attached": (f"ATTACH {sql_literal((outside / 'a.duckdb').as_posix())} AS a;"
                               " CREATE TABLE a.t AS SELECT 1",
                               READ_ONLY + "ATTACH statements are not allowed"),
        "install": ("INSTALL httpfs", READ_ONLY + "INSTALL statements are not allowed"),
        "load": ("LOAD httpfs", READ_ONLY + "LOAD statements are not allowed"),
        "read_passwd": ("select * from read_csv('/etc/passwd')",
                        VIEWS_ONLY + 'Permission Error: Cannot access file "/etc/passwd"'),
        "set": ("SET enable_external_access = true", READ_ONLY + "SET statements are not allowed"),
        "pragma": ("PRAGMA threads = 1", READ_ONLY + "PRAGMA statements are not allowed"),
    }[case]
    before = _hashes(store)
    runs = _run_count(store)
    res = _cli("sql", sql, "--store", str(store), cwd=tmp_path)
    assert res.returncode == 2, (res.stdout, res.stderr)
    assert "error: " + message in res.stderr
    assert "Traceback" not in res.stderr
    assert _hashes(store) == before
    assert _run_count(store) == runs == 2
    assert list(outside.iterdir()) == []


def test_cli_out_still_writes(report_store: dict[str, Any], tmp_path: Path) -> None:
    out = tmp_path / "n.csv"
    res = _cli("sql", "select count(*) as n from runs", "--store", str(_store(report_store)),
               "--out", str(out), cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert pacsv.read_csv(out).column("n").to_pylist() == [2]


# -- run references in --param --------------------------------------------------------------------
def test_resolve_run_params(report_store: dict[str, Any]) -> None:
    store = report_store["store"]
    run_a, run_b = report_store["run_id"], report_store["run_b"]
    assert resolve_run_params(store, {"run_id": "latest"}) == {"run_id": run_b}
    assert resolve_run_params(store, {"run": "latest~1", "method": "latest"}) == {
        "run": run_a, "method": "latest"}
    assert resolve_run_params(store, {"run_a": run_a[:12], "run_b": "latest"}) == {
        "run_a": run_a, "run_b": run_b}
    assert resolve_run_params(store, {"run_id": run_a}) == {"run_id": run_a}
    # only the parameters the query uses
    assert resolve_run_params(store, {"run_id": "latest"}, set()) == {"run_id": "latest"}
    with pytest.raises(QueryError, match=r"--param run_id=latest~5: no run matching"):
        resolve_run_params(store, {"run_id": "latest~5"})
    with pytest.raises(QueryError, match=r"--param run_id=latest~x: expected latest, latest~N"):
        resolve_run_params(store, {"run_id": "latest~x"})
    with pytest.raises(QueryError, match="2 runs matching 'r2026'"):
        resolve_run_params(store, {"run_id": "r2026"})


def test_cli_param_run_id_latest(report_store: dict[str, Any], tmp_path: Path) -> None:
    store = str(_store(report_store))
    run_a, run_b = report_store["run_id"], report_store["run_b"]
    for ref, expected in (("latest", run_b), ("latest~1", run_a), (run_a[:14], run_a)):
        out = tmp_path / "r.csv"
        res = _cli("sql", "select run_id from runs where run_id = $run_id", "--param",
                   f"run_id={ref}", "--store", store, "--out", str(out), cwd=tmp_path)
        assert res.returncode == 0, res.stderr
        assert pacsv.read_csv(out).column("run_id").to_pylist() == [expected], ref
    res = _cli("sql", "--file", str(REPORTS / "ap_per_class.sql"), "--param", "run_id=latest~9",
               "--param", "method=mmlf", "--param", "preset=lt3d", "--store", store, cwd=tmp_path)
    assert res.returncode == 2
    assert "error: --param run_id=latest~9: no run matching 'latest~9'" in res.stderr
    assert "Traceback" not in res.stderr

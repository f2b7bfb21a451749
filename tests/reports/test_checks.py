"""The data checks in sql/checks and ``lt3d check`` (issue 7 item 3; issue 16 item 2).

Each check runs on the clean store (it must pass) and on a copy with planted offending rows (it
must report exactly those). The scores check tests each entry's declared score domain, and a
check scoped to some artifacts (what a benchmark run checks) reads only those.
"""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from lt3d.cli import app as main_app
from lt3d.config import load_config
from lt3d.io.integrity import record_files
from lt3d.io.store import Store
from lt3d.pipeline.benchmark import BenchmarkRun, CheckFailed
from lt3d.pipeline.registry import Registry
from lt3d.pipeline.stages import StageResult
from lt3d.reports.duck import CheckResult, Scope, check_files, connect, run_checks, run_sql

runner = CliRunner()
CHECKS = {"classes_in_taxonomy", "scores_in_domain", "unique_detection_keys",
          "detection_samples_in_dataset", "annotations_have_samples"}


def _first_part(entry: Path) -> Path:
    return sorted(entry.glob("scene=*/part.parquet"))[0]


def _plant(entry: Path, rows: pa.Table) -> None:
    """Write ``rows`` as an extra scene file of a cache entry (bypassing the schema checks).

    The entry's file record is written again, as by a (buggy) writer that committed the rows:
    the data checks are about what committed artifacts hold (damage is `lt3d check`'s other
    half, tested in tests/lt3d/pipeline/test_concurrency.py).
    """
    folder = entry / "scene=planted"
    folder.mkdir()
    pq.write_table(rows, folder / "part.parquet")
    record_files(entry)


def _set(table: pa.Table, column: str, values: list[Any]) -> pa.Table:
    i = table.schema.get_field_index(column)
    return table.set_column(i, table.schema.field(i),
                            pa.array(values, table.schema.field(i).type))


@pytest.fixture(scope="module")
def bad_store(report_store: dict[str, Any], tmp_path_factory: pytest.TempPathFactory
              ) -> dict[str, Any]:
    """A copy of the report store with offending rows planted, and what was planted."""
    store = tmp_path_factory.mktemp("bad_store") / "store"
    shutil.copytree(report_store["store"], store)
    keys = report_store["keys"]
    lidar = store / "detections" / keys["lidar"]
    base = pq.read_table(_first_part(lidar)).slice(0, 5)
    tokens = base.column("sample_token").to_pylist()
    planted = base
    planted = _set(planted, "detection_index", [10_000, 10_001, 10_002,
                                                base.column("detection_index")[3].as_py(), 0])
    planted = _set(planted, "class_name", ["unicorn", *base.column("class_name").to_pylist()[1:]])
    planted = _set(planted, "score", [0.5, 1.5, float("nan"),
                                      *base.column("score").to_pylist()[3:]])
    planted = _set(planted, "sample_token", [*tokens[:4], "no-such-sample"])
    _plant(lidar, planted)
    # a .partial staging folder with the same bad rows is not part of the store's detections
    partial = store / "detections" / f"{keys['lidar']}.partial"
    shutil.copytree(lidar, partial)
    camera = store / "detections" / keys["camera_2d"]
    cam = pq.read_table(_first_part(camera)).slice(0, 2)
    cam = _set(cam, "sample_data_token", [cam.column("sample_data_token")[0].as_py(),
                                          "not-an-image"])
    cam = _set(cam, "score", [cam.column("score")[0].as_py(), -0.25])
    _plant(camera, cam)
    ann_path = store / "datasets" / "synth" / "annotations.parquet"
    ann = pq.read_table(ann_path)
    ghost = _set(ann.slice(0, 1), "sample_token", ["ghost-sample"])
    ghost = _set(ghost, "annotation_token", ["ghost-annotation"])
    pq.write_table(pa.concat_tables([ann, ghost]), ann_path)
    record_files(ann_path.parent)
    return {
        "store": store,
        "lidar": keys["lidar"],
        "camera": keys["camera_2d"],
        "dup_3d": (tokens[3], base.column("detection_index")[3].as_py()),
        "dup_2d": (cam.column("sample_data_token")[0].as_py(),
                   cam.column("detection_index")[0].as_py()),
    }


def _by_name(results: list[CheckResult]) -> dict[str, CheckResult]:
    return {r.name: r for r in results}


def test_the_checks_exist() -> None:
    assert {p.stem for p in check_files()} == CHECKS


def test_a_clean_store_passes(report_store: dict[str, Any]) -> None:
    results = run_checks(report_store["store"])
    assert {r.name for r in results} == CHECKS
    for r in results:
        assert r.passed and r.num_rows == 0, (r.name, r.rows.to_pylist()[:3])


def test_an_empty_store_passes(tmp_path: Path) -> None:
    assert all(r.passed for r in run_checks(tmp_path / "empty"))


def test_classes_in_taxonomy(bad_store: dict[str, Any]) -> None:
    r = _by_name(run_checks(bad_store["store"]))["classes_in_taxonomy"]
    assert [(x["table_name"], x["detector_key"], x["class_name"], x["num_rows"])
            for x in r.rows.to_pylist()] == [("detections", bad_store["lidar"], "unicorn", 1)]


def test_scores_in_domain(bad_store: dict[str, Any]) -> None:
    r = _by_name(run_checks(bad_store["store"]))["scores_in_domain"]
    got = sorted((x["table_name"], x["detection_index"], x["score"]) for x in r.rows.to_pylist())
    assert len(got) == 3
    assert got[0][:2] == ("detections", 10_001) and got[0][2] == 1.5
    assert got[1][:2] == ("detections", 10_002) and math.isnan(got[1][2])
    assert got[2][0] == "detections_2d" and got[2][2] == -0.25
    # each row names its entry's domain and the command that repairs the entry
    for x in r.rows.to_pylist():
        assert x["score_domain"] == "[0, 1]"
        assert x["fix"].startswith(f"lt3d detections rm {x['detector_key']}")


def _set_domain(entry: Path, domain: str | None) -> None:
    """Declare (or, with None, remove) an entry's score domain in its manifest."""
    path = entry / "_manifest.json"
    doc = json.loads(path.read_text())
    doc.pop("score_domain", None)
    if domain is not None:
        doc["score_domain"] = domain
    path.write_text(json.dumps(doc))
    record_files(entry)


@pytest.fixture
def domain_store(bad_store: dict[str, Any], tmp_path: Path) -> Path:
    """A copy of the bad store (LiDAR scores 1.5 and NaN, a 2D score -0.25 planted)."""
    store = tmp_path / "store"
    shutil.copytree(bad_store["store"], store)
    return store


def _bad_scores(store: Path) -> list[tuple[str, float]]:
    rows = _by_name(run_checks(store))["scores_in_domain"].rows.to_pylist()
    return sorted((x["table_name"], x["score"]) for x in rows)


def test_scores_follow_each_entry_domain(domain_store: Path,
                                         bad_store: dict[str, Any]) -> None:
    lidar = domain_store / "detections" / bad_store["lidar"]
    camera = domain_store / "detections" / bad_store["camera"]
    assert json.loads((lidar / "_manifest.json").read_text())["score_domain"] == "[0, 1]"
    # [0, inf): 1.5 is in it; NaN never is
    _set_domain(lidar, "[0, inf)")
    got = _bad_scores(domain_store)
    assert [g[0] for g in got] == ["detections", "detections_2d"] and math.isnan(got[0][1])
    # real: -0.25 is in it
    _set_domain(camera, "real")
    got = _bad_scores(domain_store)
    assert len(got) == 1 and math.isnan(got[0][1])
    row = _by_name(run_checks(domain_store))["scores_in_domain"].rows.to_pylist()[0]
    assert row["detector_key"] == bad_store["lidar"] and row["score_domain"] == "[0, inf)"
    # a manifest without the field (an entry made before it) is [0, 1]
    _set_domain(lidar, None)
    _set_domain(camera, None)
    assert len(_bad_scores(domain_store)) == 3
    # an unknown domain is not trusted: [0, 1] too
    _set_domain(lidar, "anything goes")
    assert len(_bad_scores(domain_store)) == 3


def test_infinite_scores_are_outside_every_domain(domain_store: Path,
                                                  bad_store: dict[str, Any]) -> None:
    lidar = domain_store / "detections" / bad_store["lidar"]
    part = lidar / "scene=planted" / "part.parquet"
    t = pq.read_table(part)
    t = _set(t, "score", [float("inf"), -float("inf"), -3.0, *t.column("score").to_pylist()[3:]])
    pq.write_table(t, part)
    _set_domain(lidar, "real")
    rows = _by_name(run_checks(domain_store))["scores_in_domain"].rows.to_pylist()
    got = sorted(x["score"] for x in rows if x["table_name"] == "detections")
    assert got == [-float("inf"), float("inf")]  # -3.0 is a real score


def test_the_duck_domains_are_the_cache_domains() -> None:
    from lt3d.detections import cache
    from lt3d.reports import duck

    assert duck.SCORE_DOMAINS == cache.SCORE_DOMAINS
    assert duck.DEFAULT_SCORE_DOMAIN == cache.DEFAULT_SCORE_DOMAIN


# -- scope: a run checks its own artifacts ---------------------------------------------------
@pytest.fixture
def two_runs(report_store: dict[str, Any], tmp_path: Path) -> dict[str, Any]:
    """A copy of the clean store plus a LiDAR entry of 'another run' with scores above 1."""
    store = tmp_path / "store"
    shutil.copytree(report_store["store"], store)
    keys = report_store["keys"]
    other = "sim-lidar-0000000000000000"
    entry = store / "detections" / other
    shutil.copytree(store / "detections" / keys["lidar"], entry)
    for part in entry.glob("scene=*/part.parquet"):
        t = pq.read_table(part)
        pq.write_table(_set(t, "score", [s + 1.0 for s in t.column("score").to_pylist()]), part)
    doc = json.loads((entry / "_manifest.json").read_text())
    doc["key"] = other
    (entry / "_manifest.json").write_text(json.dumps(doc))
    record_files(entry)
    return {"store": store, "other": other, "keys": keys}


def test_a_scope_reads_only_its_artifacts(two_runs: dict[str, Any]) -> None:
    store, keys, other = two_runs["store"], two_runs["keys"], two_runs["other"]
    whole = _by_name(run_checks(store))["scores_in_domain"]
    assert not whole.passed
    assert set(whole.rows.column("detector_key").to_pylist()) == {other}
    mine = Scope(datasets=frozenset({"synth"}), keys=frozenset(keys.values()))
    assert all(r.passed for r in run_checks(store, scope=mine))
    # the scoped views hold this run's rows, all of them
    con = connect(store, scope=mine)
    try:
        got = {k for (k,) in con.sql("select detector_key from detection_entries").fetchall()}
        n = con.sql("select count(*) from detections where detector_key = $k",
                    params={"k": keys["lidar"]}).fetchall()[0][0]
        n_samples = con.sql("select count(*) from samples").fetchall()[0][0]
    finally:
        con.close()
    assert got == set(keys.values())
    assert n == run_sql(store, "select count(*) as n from detections where detector_key = $k",
                        {"k": keys["lidar"]}).column("n")[0].as_py() > 0
    assert n_samples > 0
    # the other run's entry in the scope: it fails
    theirs = Scope(datasets=frozenset({"synth"}), keys=frozenset({other}))
    failed = [r.name for r in run_checks(store, scope=theirs) if not r.passed]
    assert failed == ["scores_in_domain"]
    # an empty scope shows nothing (and passes)
    assert all(r.passed for r in run_checks(store, scope=Scope()))


def _run(store: Path, results: dict[str, StageResult], run_id: str) -> BenchmarkRun:
    cfg = load_config("synth")
    Registry(store).start_run(run_id, cfg.name, cfg.config_hash(), cfg.canonical_json())
    return BenchmarkRun(cfg, Store(store), run_id, results=results)


def _result(stage: str, slot: str, key: str, **ref: Any) -> StageResult:
    return StageResult(stage, slot, key, "computed", "new", 0.0, {}, ref)


def test_a_run_is_not_failed_by_another_runs_entry(two_runs: dict[str, Any]) -> None:
    store, keys, other = two_runs["store"], two_runs["keys"], two_runs["other"]
    results = {
        "ingest": _result("ingest", "ingest", "synth-0123456789abcdef", dataset="synth",
                          fingerprint="x"),
        "detect:lidar:mini_val": _result("detect", "detect:lidar:mini_val", keys["lidar"]),
        "fuse:mmlf": _result("fuse", "fuse:mmlf", keys["mmlf"]),
    }
    run = _run(store, results, "r20261213T140000-cccccc")
    assert run.check_scope().keys >= {keys["lidar"], keys["mmlf"]}
    run.check("fuse")  # passes: the bad entry is not this run's
    with Registry(store).read() as reg:
        rows = reg.execute("select status, reason from run_stages where run_id = $r",
                           {"r": run.run_id}).fetchall()
    assert rows == [("passed", "5 checks")]
    # the run that made the bad entry fails, naming the entry, its domain and the fix
    theirs = _run(store, {**results, "detect:lidar:mini_val": _result(
        "detect", "detect:lidar:mini_val", other)}, "r20261213T150000-dddddd")
    with pytest.raises(CheckFailed) as info:
        theirs.check("detect")
    msg = str(info.value)
    assert msg.startswith("data checks failed after detect: scores_in_domain: ")
    assert f"entry {other} (score_domain [0, 1])" in msg
    assert f"fix: lt3d detections rm {other}" in msg
    assert keys["lidar"] not in msg


def test_unique_detection_keys(bad_store: dict[str, Any]) -> None:
    r = _by_name(run_checks(bad_store["store"]))["unique_detection_keys"]
    got = {(x["table_name"], x["detector_key"], x["token"], x["detection_index"], x["num_rows"])
           for x in r.rows.to_pylist()}
    assert got == {
        ("detections", bad_store["lidar"], *bad_store["dup_3d"], 2),
        ("detections_2d", bad_store["camera"], *bad_store["dup_2d"], 2),
    }


def test_detection_samples_in_dataset(bad_store: dict[str, Any]) -> None:
    r = _by_name(run_checks(bad_store["store"]))["detection_samples_in_dataset"]
    got = {(x["table_name"], x["sample_token"], x["sample_data_token"], x["problem"])
           for x in r.rows.to_pylist()}
    assert len(got) == r.num_rows == 2
    assert ("detections", "no-such-sample", None, "sample not in dataset") in got
    (image,) = [x for x in got if x[0] == "detections_2d"]
    assert image[2] == "not-an-image" and image[3].startswith("image not")


def test_annotations_have_samples(bad_store: dict[str, Any]) -> None:
    r = _by_name(run_checks(bad_store["store"]))["annotations_have_samples"]
    assert [(x["annotation_token"], x["sample_token"]) for x in r.rows.to_pylist()] == [
        ("ghost-annotation", "ghost-sample")]


def test_planted_partial_folder_is_ignored(bad_store: dict[str, Any]) -> None:
    partial = Path(bad_store["store"]) / "detections" / f"{bad_store['lidar']}.partial"
    assert (partial / "scene=planted" / "part.parquet").is_file()
    rows = _by_name(run_checks(bad_store["store"]))["classes_in_taxonomy"].rows
    assert pc.sum(rows.column("num_rows")).as_py() == 1  # not 2: the staging copy is not read


def test_cli_check(report_store: dict[str, Any], bad_store: dict[str, Any]) -> None:
    res = runner.invoke(main_app, ["check", "--store", str(report_store["store"])])
    assert res.exit_code == 0, res.output
    assert all(f"pass {name}: 0 rows" in res.output for name in CHECKS)
    res = runner.invoke(main_app, ["check", "--store", str(bad_store["store"])])
    assert res.exit_code == 1, res.output
    assert "FAIL classes_in_taxonomy: 1 rows" in res.output and "unicorn" in res.output
    assert "FAIL unique_detection_keys: 2 rows" in res.output
    assert "FAIL scores_in_domain: 3 rows" in res.output
    assert "5 of 5 checks failed" in res.output

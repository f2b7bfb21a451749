"""The data checks in sql/checks and ``lt3d check`` (issue 7 item 3).

Each check runs on the clean store (it must pass) and on a copy with planted offending rows (it
must report exactly those).
"""

from __future__ import annotations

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
from lt3d.io.integrity import record_files
from lt3d.reports.duck import CheckResult, check_files, run_checks

runner = CliRunner()
CHECKS = {"classes_in_taxonomy", "scores_in_unit_interval", "unique_detection_keys",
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


def test_scores_in_unit_interval(bad_store: dict[str, Any]) -> None:
    r = _by_name(run_checks(bad_store["store"]))["scores_in_unit_interval"]
    got = sorted((x["table_name"], x["detection_index"], x["score"]) for x in r.rows.to_pylist())
    assert len(got) == 3
    assert got[0][:2] == ("detections", 10_001) and got[0][2] == 1.5
    assert got[1][:2] == ("detections", 10_002) and math.isnan(got[1][2])
    assert got[2][0] == "detections_2d" and got[2][2] == -0.25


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
    assert "5 of 5 checks failed" in res.output

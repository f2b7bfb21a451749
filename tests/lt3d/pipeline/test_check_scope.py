"""A benchmark's data checks cover its own artifacts, with each entry's score domain (issue 16).

``mmlf-reference`` gives fused scores above 1 (its linear factors), which its manifest declares
(``[0, inf)``): the run passes. An offending entry another run left in the store does not fail
a later run (``lt3d check`` still reports it); an offending entry of the run itself does, and the
error names it and the fix.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from lt3d.cli import app as main_app
from lt3d.config import BenchmarkConfig, parse_config
from lt3d.detections.cache import DetectionCache
from lt3d.io.integrity import record_files
from lt3d.pipeline.benchmark import CheckFailed, run_benchmark
from lt3d.pipeline.registry import Registry

TOML = """
name = "scoped"
[dataset]
name = "scoped"
source = { kind = "synth", scenes = 10, samples_per_scene = 2, seed = 3 }
[splits]
calibrate = "mini_val"
evaluate = "mini_val"
[detectors]
lidar = { name = "sim-lidar" }
camera_2d = { name = "sim-camera-2d" }
[fusion]
methods = ["lidar-only", "mmlf-reference"]
calibrate = []
params = { mmlf-reference = { factor = { car = 4.0, adult = 4.0, barrier = 4.0 } } }
[evaluation]
presets = ["lt3d"]
breakdowns = []
[report]
enabled = false
"""

runner = CliRunner()


def _cfg() -> BenchmarkConfig:
    return parse_config(TOML, "tests/lt3d/pipeline/test_check_scope.py")


@pytest.fixture(scope="module")
def first(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    store = tmp_path_factory.mktemp("scoped") / "store"
    run = run_benchmark(_cfg(), store)
    return {"store": store, "run": run}


def _checks(store: Path, run_id: str) -> list[tuple[str, str]]:
    info = Registry(store).run(run_id)
    return [(s["slot"], s["status"]) for s in info["stages"] if s["slot"].startswith("check:")]


def test_reference_scores_above_one_pass(first: dict[str, Any]) -> None:
    store, run = first["store"], first["run"]
    key = run.results["fuse:mmlf-reference"].key
    entry = DetectionCache(store).get(key)
    assert entry.score_domain == "[0, inf)"
    scores = DetectionCache(store).open(key).column("score")
    assert pc.max(scores).as_py() > 1  # outside [0, 1]: the old check failed every run here
    assert Registry(store).run(run.run_id)["status"] == "completed"
    assert {status for _, status in _checks(store, run.run_id)} == {"passed"}


def _plant_other_runs_entry(store: Path, lidar_key: str) -> str:
    other = "sim-lidar-00000000deadbeef"
    entry = store / "detections" / other
    shutil.copytree(store / "detections" / lidar_key, entry)
    for part in entry.glob("scene=*/part.parquet"):
        t = pq.read_table(part)
        i = t.schema.get_field_index("score")
        t = t.set_column(i, t.schema.field(i), pc.add(t.column("score"), 2.0))
        pq.write_table(t, part)
    doc = json.loads((entry / "_manifest.json").read_text())
    doc["key"] = other
    (entry / "_manifest.json").write_text(json.dumps(doc))
    record_files(entry)
    return other


def test_another_runs_bad_entry_does_not_fail_this_run(first: dict[str, Any],
                                                       tmp_path: Path) -> None:
    store = tmp_path / "store"
    shutil.copytree(first["store"], store, symlinks=True)
    other = _plant_other_runs_entry(store, first["run"].results["detect:lidar:mini_val"].key)
    run = run_benchmark(_cfg(), store)  # cached stages, checked again
    assert all(r.status == "cached" for r in run.results.values())
    assert {status for _, status in _checks(store, run.run_id)} == {"passed"}
    # the whole store is still checked by `lt3d check`
    res = runner.invoke(main_app, ["check", "--store", str(store)])
    assert res.exit_code == 1
    assert "FAIL scores_in_domain" in res.output and other in res.output


def test_this_runs_bad_entry_fails_naming_it_and_the_fix(first: dict[str, Any],
                                                         tmp_path: Path) -> None:
    store = tmp_path / "store"
    shutil.copytree(first["store"], store, symlinks=True)
    key = first["run"].results["fuse:mmlf-reference"].key
    folder = store / "detections" / key
    doc = json.loads((folder / "_manifest.json").read_text())
    doc.pop("score_domain")  # as if made before score domains were recorded: [0, 1]
    (folder / "_manifest.json").write_text(json.dumps(doc))
    record_files(folder)
    with pytest.raises(CheckFailed) as info:
        run_benchmark(_cfg(), store)
    msg = str(info.value)
    assert msg.startswith("data checks failed after fuse: scores_in_domain: ")
    assert f"in entry {key} (score_domain [0, 1])" in msg
    assert f"fix: lt3d detections rm {key}" in msg and "lt3d fuse mmlf-reference" in msg
    # the fix: remove the entry, and the next run fuses it again with its domain
    res = runner.invoke(main_app, ["detections", "rm", key, "--store", str(store)])
    assert res.exit_code == 0, res.output
    run = run_benchmark(_cfg(), store)
    assert run.results["fuse:mmlf-reference"].status == "computed"
    assert DetectionCache(store).get(key).score_domain == "[0, inf)"
    assert {status for _, status in _checks(store, run.run_id)} == {"passed"}

"""Incremental re-runs (issue 6 item 3): each change recomputes exactly what depends on it."""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from lt3d.io.store import Store
from lt3d.pipeline import stages
from lt3d.pipeline.benchmark import BenchmarkRun, plan, run_benchmark
from lt3d.pipeline.registry import Registry

from .world import artifact_digests, small_config

ALL_SLOTS = [
    "ingest", "detect:lidar:mini_train", "detect:camera_2d:mini_train", "detect:lidar:mini_val",
    "detect:camera_2d:mini_val", "detect:camera_3d:mini_val", "calibrate:mmlf", "fuse:mmf",
    "fuse:mmlf", "evaluate:lidar-only:lt3d", "evaluate:mmf:lt3d", "evaluate:mmlf:lt3d",
    "report",
]


class Writer:
    """A report writer that records its calls (the report's content is tested in reports/)."""

    def __init__(self) -> None:
        self.calls: list[str] = []

    def __call__(self, store: Store, run_id: str, out_dir: Path) -> None:
        self.calls.append(run_id)
        out_dir.mkdir(parents=True)
        (out_dir / "report.html").write_text(f"<html><body>{run_id}</body></html>\n")
        (out_dir / "report.md").write_text(f"# {run_id}\n")


@pytest.fixture
def writer(monkeypatch: pytest.MonkeyPatch) -> Writer:
    w = Writer()
    monkeypatch.setitem(stages.REPORT_WRITER, "write", w)
    return w


@pytest.fixture(scope="module")
def cold(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Path, dict[str, Any]]]:
    """A store after one cold run of the small config."""
    root = tmp_path_factory.mktemp("incremental") / "cold"
    w = Writer()
    old = stages.REPORT_WRITER["write"]
    stages.REPORT_WRITER["write"] = w
    try:
        run = run_benchmark(small_config(), root)
    finally:
        stages.REPORT_WRITER["write"] = old
    yield root, {"run": run, "writer": w}


def _copy(cold: tuple[Path, dict[str, Any]], tmp_path: Path) -> Path:
    dst = tmp_path / "store"
    shutil.copytree(cold[0], dst, symlinks=True)
    return dst


def _status(run: BenchmarkRun) -> dict[str, str]:
    return {slot: r.status for slot, r in run.results.items()}


def _computed(run: BenchmarkRun) -> set[str]:
    return {slot for slot, r in run.results.items() if r.status != "cached"}


def test_cold_run_computes_every_stage(cold: tuple[Path, dict[str, Any]]) -> None:
    run = cold[1]["run"]
    assert list(run.results) == ALL_SLOTS
    assert _computed(run) == set(ALL_SLOTS)
    assert all(r.reason == "new (no earlier run)" for r in run.results.values())
    assert cold[1]["writer"].calls == [run.run_id]
    info = Registry(cold[0]).run(run.run_id)
    assert info["status"] == "completed"
    recorded = {s["slot"]: s["status"] for s in info["stages"]}
    assert {k: v for k, v in recorded.items() if not k.startswith("check:")} == _status(run)
    assert {k for k in recorded if k.startswith("check:")} == {
        f"check:{s}" for s in ("ingest", "detect", "calibrate", "fuse", "evaluate", "report")}
    assert all(v == "passed" for k, v in recorded.items() if k.startswith("check:"))
    rows = run.table()
    assert [r["method"] for r in rows] == ["lidar-only", "mmf", "mmlf"]
    assert all(0 <= r["All"] <= 1 for r in rows)


def test_unchanged_rerun_recomputes_nothing(cold: tuple[Path, dict[str, Any]], tmp_path: Path,
                                            writer: Writer) -> None:
    store = _copy(cold, tmp_path)
    before = artifact_digests(store)
    run = run_benchmark(small_config(), store)
    assert _computed(run) == set()
    assert all(r.reason == "unchanged" for r in run.results.values())
    assert writer.calls == []
    assert artifact_digests(store) == before
    assert run.table() == cold[1]["run"].table()


def test_swapped_camera_2d_detector(cold: tuple[Path, dict[str, Any]], tmp_path: Path,
                                    writer: Writer) -> None:
    store = _copy(cold, tmp_path)
    run = run_benchmark(small_config(**{"detectors.camera_2d": {
        "name": "sim-camera-2d", "seed": 7, "params": {"quality": 0.4}}}), store)
    assert _computed(run) == {
        "detect:camera_2d:mini_train", "detect:camera_2d:mini_val", "calibrate:mmlf",
        "fuse:mmlf", "evaluate:mmlf:lt3d", "report"}
    # nothing of ingestion or LiDAR detection, nor what does not use the 2D detections
    for slot in ("ingest", "detect:lidar:mini_val", "detect:lidar:mini_train", "fuse:mmf",
                 "evaluate:mmf:lt3d", "evaluate:lidar-only:lt3d"):
        assert run.results[slot].status == "cached"
    cam = run.results["detect:camera_2d:mini_val"]
    assert cam.reason.startswith("changed config: ")
    old_cam = cold[1]["run"].results["detect:camera_2d:mini_val"].key
    assert cam.key != old_cam
    assert f"camera: {old_cam} -> {cam.key}" in run.results["fuse:mmlf"].reason
    assert writer.calls == [run.run_id]


def test_changed_fusion_parameter(cold: tuple[Path, dict[str, Any]], tmp_path: Path,
                                  writer: Writer) -> None:
    store = _copy(cold, tmp_path)
    run = run_benchmark(small_config(**{"fusion.params": {"mmlf": {"w": 0.25}}}), store)
    assert _computed(run) == {"calibrate:mmlf", "fuse:mmlf", "evaluate:mmlf:lt3d", "report"}
    assert run.results["calibrate:mmlf"].reason.startswith("changed params: ")
    assert writer.calls == [run.run_id]


def test_changed_evaluation_preset(cold: tuple[Path, dict[str, Any]], tmp_path: Path,
                                   writer: Writer) -> None:
    store = _copy(cold, tmp_path)
    run = run_benchmark(small_config(**{"evaluation.presets": ["nuscenes"]}), store)
    assert _computed(run) == {"evaluate:lidar-only:nuscenes", "evaluate:mmf:nuscenes",
                              "evaluate:mmlf:nuscenes", "report"}
    assert all(run.results[s].status == "cached" for s in ALL_SLOTS[:9])
    assert writer.calls == [run.run_id]


def test_changing_back_finds_the_old_artifacts(cold: tuple[Path, dict[str, Any]],
                                               tmp_path: Path, writer: Writer) -> None:
    store = _copy(cold, tmp_path)
    run_benchmark(small_config(**{"fusion.params": {"mmlf": {"w": 0.25}}}), store)
    back = run_benchmark(small_config(), store)
    assert _computed(back) == set()
    assert back.results["fuse:mmlf"].reason.startswith("changed back to cached inputs")


def test_plan_is_data() -> None:
    steps = plan(small_config(), "r1")
    assert [s.slot for s in steps] == ALL_SLOTS
    fuse = next(s for s in steps if s.slot == "fuse:mmlf")
    assert dict(fuse.needs) == {"dataset": "ingest", "lidar": "detect:lidar:mini_val",
                                "camera": "detect:camera_2d:mini_val",
                                "calibration": "calibrate:mmlf"}
    no_cal = plan(small_config(**{"fusion.calibrate": []}))
    assert "detect:lidar:mini_train" not in [s.slot for s in no_cal]

"""Per-scene fan-out: batches of scenes per task, and the local process pool of --no-prefect."""

from __future__ import annotations

from pathlib import Path

import pytest

from lt3d.config import parse_config
from lt3d.io.store import Store
from lt3d.pipeline.benchmark import ProcessSceneMap, run_benchmark, scene_batches, scenes_per_task
from lt3d.pipeline.registry import Registry

from .world import TINY_TOML, artifact_digests


@pytest.mark.parametrize(("n", "workers", "given", "want"), [
    (150, 2, 0, 19),   # about 4 tasks per worker: ceil(150 / 8)
    (10, 2, 0, 2),
    (3, 2, 0, 1),      # fewer scenes than tasks: one scene each
    (150, 16, 0, 3),
    (150, 2, 7, 7),    # --scenes-per-task wins
    (0, 2, 0, 1),
])
def test_scenes_per_task(n: int, workers: int, given: int, want: int) -> None:
    assert scenes_per_task(n, workers, given) == want


def test_scene_batches_keep_every_scene_once_in_order() -> None:
    scenes = [f"s{i}" for i in range(11)]
    batches = scene_batches(scenes, 4)
    assert [len(b) for b in batches] == [4, 4, 3]
    assert [s for b in batches for s in b] == scenes
    assert scene_batches([], 3) == []


def test_process_pool_gives_the_sequential_bytes(tmp_path: Path) -> None:
    cfg = parse_config(TINY_TOML, "tiny")
    serial, pooled = tmp_path / "serial", tmp_path / "pooled"
    run_benchmark(cfg, Store(serial))
    run = run_benchmark(cfg, Store(pooled), scene_map=ProcessSceneMap(2, per_task=1))
    assert artifact_digests(pooled) == artifact_digests(serial)
    stages = Registry(pooled).run(run.run_id)["stages"]
    assert {s["status"] for s in stages if s["stage"] != "check"} == {"computed"}
    assert all(s["ended_at"] is not None for s in stages)

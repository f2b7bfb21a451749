"""Data checks that passed on the same artifacts are not run again (an unchanged re-run)."""

from __future__ import annotations

from pathlib import Path

from lt3d.config import parse_config
from lt3d.io.store import Store
from lt3d.pipeline.benchmark import run_benchmark
from lt3d.pipeline.registry import Registry
from lt3d.reports.duck import check_files

from .world import TINY_TOML


def _checks(store: Path, run_id: str) -> dict[str, str]:
    return {s["slot"]: s["reason"] for s in Registry(store).run(run_id)["stages"]
            if s["stage"] == "check"}


def test_unchanged_rerun_reuses_passed_checks(tmp_path: Path) -> None:
    store = tmp_path / "store"
    cfg = parse_config(TINY_TOML.replace("checks = false", "checks = true"), "tiny")
    first = _checks(store, run_benchmark(cfg, Store(store)).run_id)
    # a fresh store: the checks run (after calibration the checked artifacts are those after
    # detection, calibrations are no view: that one may already count as passed before)
    fresh = f"{len(check_files())} checks"
    assert first["check:ingest"] == first["check:detect"] == first["check:fuse"] == fresh
    again = _checks(store, run_benchmark(cfg, Store(store)).run_id)
    assert again.keys() == first.keys()
    assert all("passed before on the same artifacts" in r for r in again.values()), again
    # another camera-2D detector: the checks from the detect stage on see new artifacts
    swapped = cfg.with_changes({"detectors.camera_2d": {"name": "sim-camera-2d", "seed": 5}})
    third = _checks(store, run_benchmark(swapped, Store(store)).run_id)
    assert "passed before" in third["check:ingest"]
    assert third["check:detect"].endswith(" checks") and "before" not in third["check:detect"]
    assert "before" not in third["check:fuse"]

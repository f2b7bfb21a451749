"""A small store with two recorded runs, for the SQL view, report and check tests.

``report_store`` (module-scoped) synthesises a 10-scene world (mini_val: 2 scenes), ingests it as
``synth``, runs the simulated LiDAR (seeds 0 and 1) and camera-2D detectors on mini_val, fuses
with MMLF, calibrates MMLF on a small grid, and evaluates under the ``lt3d`` preset (and the
LiDAR entry under ``nuscenes`` too) with the breakdowns. The registry holds run A (lidar-only and
mmlf under lt3d, lidar-only under nuscenes) and run B (lidar-only under lt3d, LiDAR seed 1).
"""

from __future__ import annotations

import json
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import pytest

from lt3d.detectors.run import run_detector
from lt3d.fusion.calibrate import calibrate
from lt3d.fusion.run import run_fuse
from lt3d.io.ingest.nuscenes import ingest_nuscenes
from lt3d.metrics.run import run_evaluate
from lt3d.pipeline.registry import Registry, StageRecord
from lt3d.synth import generate

DATASET = "synth"
SPLIT = "mini_val"
RUN_A = "r20261213T120000-aaaaaa"
RUN_B = "r20261213T130000-bbbbbb"
BREAKDOWNS = ("confusion", "distance", "visibility", "superclass")
GRID = {"tau_2d": [0.5, 1.0], "prior": [0.1, 0.2], "w": [0.4]}


def _evaluate(det_key: str, preset: str, store: Path) -> tuple[str, dict[str, Any]]:
    """Evaluate into ``evaluations/<det_key>-<preset>``; returns the key and the summary."""
    key = f"{det_key}-{preset}"
    out = store / "evaluations" / key
    run_evaluate(det_key, DATASET, SPLIT, preset, out, store, breakdowns=BREAKDOWNS)
    return key, json.loads((out / "metrics_summary.json").read_text())


def build_store(tmp: Path) -> dict[str, Any]:
    """Build the store described in the module docstring under ``tmp``."""
    summary = generate(tmp / "world", scenes=10, samples_per_scene=4, seed=3)
    store = tmp / "store"
    ingest_nuscenes(tmp / "world", summary["version"], store, name=DATASET)
    keys = {
        "lidar": run_detector("sim-lidar", DATASET, SPLIT, store).key,
        "lidar_b": run_detector("sim-lidar", DATASET, SPLIT, store, seed=1).key,
        "camera_2d": run_detector("sim-camera-2d", DATASET, SPLIT, store).key,
    }
    keys["mmlf"] = run_fuse("mmlf", DATASET, SPLIT, keys["lidar"], keys["camera_2d"], store).key
    cal = calibrate("mmlf", DATASET, SPLIT, keys["lidar"], keys["camera_2d"], store, grid=GRID)
    evaluations: dict[str, str] = {}
    summaries: dict[str, dict[str, Any]] = {}
    for name, det_key, preset in (("lidar", keys["lidar"], "lt3d"),
                                  ("mmlf", keys["mmlf"], "lt3d"),
                                  ("lidar_nuscenes", keys["lidar"], "nuscenes"),
                                  ("lidar_b", keys["lidar_b"], "lt3d")):
        ev_key, summaries[ev_key] = _evaluate(det_key, preset, store)
        evaluations[name] = ev_key
    reg = Registry(store)
    for run_id, hour in ((RUN_A, 12), (RUN_B, 13)):
        reg.start_run(run_id, "report-test", "0123456789abcdef", json.dumps({"split": SPLIT}),
                      started_at=datetime(2026, 12, 13, hour, 0, 0, tzinfo=UTC))
    recorded = ((RUN_A, "lidar-only", "lt3d", "lidar", None),
                (RUN_A, "mmlf", "lt3d", "mmlf", cal.key),
                (RUN_A, "lidar-only", "nuscenes", "lidar_nuscenes", None),
                (RUN_B, "lidar-only", "lt3d", "lidar_b", None))
    for run_id, method, preset, name, cal_key in recorded:
        ev_key = evaluations[name]
        det_key = keys["lidar_b" if name == "lidar_b" else "mmlf" if name == "mmlf" else "lidar"]
        reg.add_evaluation(run_id, method, preset, det_key, ev_key, summaries[ev_key],
                           calibration_key=cal_key)
        reg.add_stage(run_id, StageRecord("evaluate", f"evaluate:{method}:{preset}", ev_key,
                                          "computed", "new key", 0.1, {"detections": det_key}))
    for run_id in (RUN_A, RUN_B):
        reg.finish_run(run_id, "completed", dataset=DATASET, evaluate_split=SPLIT)
    return {
        "store": store,
        "run_id": RUN_A,
        "run_b": RUN_B,
        "keys": keys,
        "methods": {"lidar-only": evaluations["lidar"], "mmlf": evaluations["mmlf"]},
        "evaluations": evaluations,
        "summaries": summaries,
        "calibration_key": cal.key,
        "calibration_path": cal.path,
    }


@pytest.fixture(scope="module")
def report_store(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """The store of :func:`build_store`: ``store`` (path), ``run_id`` (run A), ``run_b``,
    ``keys`` (role -> cache key), ``methods`` (method -> lt3d evaluation key of run A),
    ``evaluations`` (name -> evaluation key), ``summaries`` (evaluation key -> summary),
    ``calibration_key`` and ``calibration_path``."""
    return build_store(tmp_path_factory.mktemp("report_store"))

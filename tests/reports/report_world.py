"""A small store with one recorded benchmark run, for the report tests.

The world is the synthetic one (real JPEG camera images); the run has three evaluated methods
(lidar-only, mmlf, mmf) under the ``lt3d`` preset, with every breakdown, and one stage record
per step, as the benchmark pipeline records them.
"""

from __future__ import annotations

import json
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from lt3d.detectors.run import run_detector
from lt3d.fusion.run import run_fuse
from lt3d.io.ingest.nuscenes import ingest_nuscenes
from lt3d.metrics.run import run_evaluate
from lt3d.pipeline.registry import Registry, StageRecord
from lt3d.synth import generate

DATASET = "synth"
SPLIT = "mini_val"
PRESET = "lt3d"
RUN_ID = "r20261213T120000-abc123"
BREAKDOWNS = ("confusion", "distance", "visibility", "superclass")


def build_report_store(tmp: Path, *, scenes: int = 6) -> dict[str, Any]:
    """Synthesise, ingest, detect, fuse, evaluate and record one run in ``tmp/store``.

    Returns:
        ``store`` (path), ``run_id``, ``keys`` (role -> cache key), ``methods`` (method ->
        evaluation key) and ``detections`` (method -> detections cache key).
    """
    summary = generate(tmp / "world", scenes=scenes, samples_per_scene=4, seed=3)
    store = tmp / "store"
    stages: list[StageRecord] = []

    def timed(stage: str, slot: str, fn: Any, *args: Any, **kw: Any) -> Any:
        t0 = time.perf_counter()
        out = fn(*args, **kw)
        key = getattr(out, "key", None)
        stages.append(StageRecord(stage, slot, key, getattr(out, "status", "computed"),
                                  "new key", time.perf_counter() - t0, {"split": SPLIT}))
        return out

    timed("ingest", "ingest:synth", ingest_nuscenes, tmp / "world", summary["version"], store,
          name=DATASET)
    keys = {
        role: timed("detect", f"detect:{role}:{SPLIT}", run_detector, f"sim-{name}", DATASET,
                    SPLIT, store).key
        for role, name in (("lidar", "lidar"), ("camera_2d", "camera-2d"),
                           ("camera_3d", "camera-3d"))
    }
    fused = {
        "lidar-only": keys["lidar"],
        "mmlf": timed("fuse", "fuse:mmlf", run_fuse, "mmlf", DATASET, SPLIT, keys["lidar"],
                      keys["camera_2d"], store).key,
        "mmf": timed("fuse", "fuse:mmf", run_fuse, "mmf", DATASET, SPLIT, keys["lidar"],
                     keys["camera_3d"], store).key,
    }
    reg = Registry(store)
    config = {"dataset": DATASET, "split": SPLIT, "methods": sorted(fused)}
    reg.start_run(RUN_ID, "report-test", "0123456789abcdef", json.dumps(config),
                  started_at=datetime(2026, 12, 13, 12, 0, 0, tzinfo=UTC))
    methods: dict[str, str] = {}
    for method, det_key in fused.items():
        ev_key = f"{det_key}-{PRESET}"
        t0 = time.perf_counter()
        res = run_evaluate(det_key, DATASET, SPLIT, PRESET, store / "evaluations" / ev_key,
                           store, breakdowns=BREAKDOWNS)
        stages.append(StageRecord("evaluate", f"evaluate:{method}:{PRESET}", ev_key, "computed",
                                  "new key", time.perf_counter() - t0, {"detections": det_key}))
        reg.add_evaluation(RUN_ID, method, PRESET, det_key, ev_key, res.summary)
        methods[method] = ev_key
    for rec in stages:
        reg.add_stage(RUN_ID, rec)
    reg.finish_run(RUN_ID, "completed", dataset=DATASET, evaluate_split=SPLIT,
                   calibrate_split="mini_train", detector_keys=keys)
    return {"store": store, "run_id": RUN_ID, "keys": keys, "methods": methods,
            "detections": fused}

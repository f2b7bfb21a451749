"""A small benchmark config for the pipeline tests (10 mini scenes x 3 samples)."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

from lt3d.config import BenchmarkConfig, parse_config

SMALL_TOML = """
name = "small"
[dataset]
name = "small"
source = { kind = "synth", scenes = 10, samples_per_scene = 3, seed = 1 }
[splits]
calibrate = "mini_train"
evaluate = "mini_val"
[detectors]
lidar = { name = "sim-lidar" }
camera_2d = { name = "sim-camera-2d" }
camera_3d = { name = "sim-camera-3d" }
[fusion]
methods = ["lidar-only", "mmf", "mmlf"]
calibrate = ["mmlf"]
[evaluation]
presets = ["lt3d"]
"""

#: A tiny world with every stage (the ablation too) and no data checks: fault and bad-input tests.
TINY_TOML = SMALL_TOML.replace('"small"', '"tiny"').replace(
    "scenes = 10, samples_per_scene = 3, seed = 1", "scenes = 4, samples_per_scene = 2, seed = 3"
) + 'breakdowns = ["distance"]\n[report]\nablation = true\nchecks = false\n'

#: Fields whose values are times, machine paths or how a run executed (a cache manifest's
#: ``run``: computed here, or resumed from scenes staged by workers), not results.
VOLATILE = {"created_at", "eval_time", "runtime_s", "dataroot", "ingested_at", "seconds",
            "started_at", "ended_at", "elapsed_s", "ingest_time_s", "run"}


def small_config(**changes: Any) -> BenchmarkConfig:
    """The small config, with dotted-path changes."""
    cfg = parse_config(SMALL_TOML, "tests/lt3d/pipeline/world.py")
    return cfg.with_changes(changes) if changes else cfg


def _scrub(doc: Any) -> Any:
    if isinstance(doc, dict):
        return {k: _scrub(v) for k, v in doc.items() if k not in VOLATILE}
    if isinstance(doc, list):
        return [_scrub(v) for v in doc]
    return doc


def artifact_digests(store: Path) -> dict[str, str]:
    """SHA-256 of every artifact file: Parquet as bytes; JSON without time and path fields."""
    out = {}
    for folder in ("datasets", "detections", "calibration", "evaluations"):
        for p in sorted((store / folder).rglob("*")):
            if not p.is_file() or ".partial" in str(p) or p.name.startswith("."):
                continue
            if p.suffix == ".json":
                data = json.dumps(_scrub(json.loads(p.read_text())), sort_keys=True).encode()
            else:
                data = p.read_bytes()
            out[str(p.relative_to(store))] = hashlib.sha256(data).hexdigest()
    return out

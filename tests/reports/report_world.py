"""A small store with two recorded benchmark runs, for the report tests.

The world is the synthetic one (real JPEG camera images) with every GT box of the ``Few`` group
removed from its tables, so that one frequency group has no GT. It is benchmarked twice with
:func:`lt3d.pipeline.benchmark.run_benchmark` (the real report writer): three methods
(lidar-only, mmf, mmlf) under the ``lt3d`` and ``nuscenes`` presets, every breakdown. The first
run computes every stage, the second finds every stage in the cache; each run has its own page
(``<store>/runs/<run_id>/``), rendered from the report stage's shared folder when it ended.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from lt3d.config import parse_config
from lt3d.pipeline.benchmark import run_benchmark
from lt3d.reports.html import ReportPaths, run_page_dir
from lt3d.synth import generate
from lt3d.taxonomy import load_taxonomy

DATASET = "synth"
SPLIT = "mini_val"
PRESET = "lt3d"
PRESETS = ("lt3d", "nuscenes")
METHODS = ("lidar-only", "mmf", "mmlf")
EMPTY_GROUP = "Few"

CONFIG = """
name = "report-test"
[dataset]
name = "{dataset}"
source = {{ kind = "nuscenes", dataroot = "{dataroot}", version = "{version}" }}
[splits]
calibrate = "mini_train"
evaluate = "{split}"
[detectors]
lidar = {{ name = "sim-lidar" }}
camera_2d = {{ name = "sim-camera-2d" }}
camera_3d = {{ name = "sim-camera-3d" }}
[fusion]
methods = ["lidar-only", "mmf", "mmlf"]
calibrate = []
[evaluation]
presets = ["lt3d", "nuscenes"]
breakdowns = ["confusion", "distance", "visibility", "superclass"]
[report]
checks = false
"""


def drop_group(tables: Path, group: str) -> int:
    """Remove every annotation (and its instance) of the LT3D classes of ``group``.

    Returns the number of annotations removed.
    """
    tax = load_taxonomy("nuscenes-lt3d")
    classes = set(tax.classes_in_group(group))
    categories = json.loads((tables / "category.json").read_text())
    gone = {c["token"] for c in categories if tax.class_of(c["name"]) in classes}
    instances = json.loads((tables / "instance.json").read_text())
    dropped = {i["token"] for i in instances if i["category_token"] in gone}
    annotations = json.loads((tables / "sample_annotation.json").read_text())
    kept = [a for a in annotations if a["instance_token"] not in dropped]
    (tables / "instance.json").write_text(json.dumps(
        [i for i in instances if i["token"] not in dropped]))
    (tables / "sample_annotation.json").write_text(json.dumps(kept))
    return len(annotations) - len(kept)


def build_report_store(tmp: Path, *, scenes: int = 6) -> dict[str, Any]:
    """Synthesise the world, drop its ``Few`` GT and benchmark it twice into ``tmp/store``.

    Returns:
        ``store`` (path), ``run_id`` (the first run), ``run_b`` (the cached re-run), ``runs``
        (both), ``config`` (the config), ``methods`` (method -> ``lt3d`` evaluation key),
        ``evaluations`` ((method, preset) -> evaluation key), ``detections`` (method ->
        detections cache key), ``keys`` (role -> cache key of the evaluated split),
        ``shared`` (the report stage's folder), ``pages`` (run id -> its page's paths),
        ``dropped`` (annotations removed).
    """
    summary = generate(tmp / "world", scenes=scenes, samples_per_scene=4, seed=3)
    dropped = drop_group(tmp / "world" / summary["version"], EMPTY_GROUP)
    cfg = parse_config(CONFIG.format(dataset=DATASET, dataroot=tmp / "world",
                                     version=summary["version"], split=SPLIT), "report_world")
    store = tmp / "store"
    runs = [run_benchmark(cfg, store), run_benchmark(cfg, store)]
    first = runs[0]
    evaluations = {(r.ref["method"], r.ref["preset"]): r.key for r in first.results.values()
                   if r.stage == "evaluate"}
    pages = {}
    for run in runs:
        d = run_page_dir(first.store, run.run_id)
        pages[run.run_id] = ReportPaths(d / "report.html", d / "report.md", d / "figures")
    return {
        "store": store,
        "run_id": first.run_id,
        "run_b": runs[1].run_id,
        "runs": runs,
        "config": cfg,
        "methods": {m: k for (m, p), k in evaluations.items() if p == PRESET},
        "evaluations": evaluations,
        "detections": {r.ref["method"]: r.ref["detections"] for r in first.results.values()
                       if r.stage == "evaluate" and r.ref["preset"] == PRESET},
        "keys": {s.split(":")[1]: r.key for s, r in first.results.items()
                 if r.stage == "detect" and s.endswith(f":{SPLIT}")},
        "shared": Path(first.results["report"].ref["dir"]),
        "pages": pages,
        "dropped": dropped,
    }

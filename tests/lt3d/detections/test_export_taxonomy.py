"""Exports in the official classes: accepted by ``lt3d evaluate --preset nuscenes``, same scores.

An LT3D entry exported with ``--taxonomy nuscenes-detection`` must score, as a file, exactly as
the entry itself evaluated under the nuscenes preset (which translates its classes the same
way), and re-importing that file must give an entry that scores the same again. The ``meta``
flags of an export say what the detections came from.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

from lt3d.cli import app
from lt3d.detections.cache import DetectionCache, DetectorSpec
from lt3d.detections.stage import export_entry, import_detections, submission_meta
from lt3d.detections.tables import Detections3D
from lt3d.errors import InputError
from lt3d.io.store import Store
from lt3d.metrics.run import run_evaluate
from lt3d.taxonomy import class_translation

runner = CliRunner()
NO_OFFICIAL_CLASS = ("stroller", "debris", "emergency_vehicle")


def _from_gt(world: Any, seed: int = 1) -> Detections3D:
    """LT3D detections near the GT of split ``all`` (noisy, with attributes), plus boxes of
    classes that have no official nuScenes class."""
    ann = world.dataset.read("annotations").to_pylist()
    ann = [a for a in ann if a["class_nuscenes_lt3d"] is not None]
    rng = np.random.default_rng(seed)
    rows: list[dict[str, Any]] = []
    for i, a in enumerate(ann):
        cls = a["class_nuscenes_lt3d"]
        if i % 7 == 3:
            cls = NO_OFFICIAL_CLASS[i % 3]
        rows.append({"sample_token": a["sample_token"],
                     "tx_m": a["tx_m"] + rng.normal(0, 0.5), "ty_m": a["ty_m"] + rng.normal(0, 0.5),
                     "tz_m": a["tz_m"], "length_m": a["length_m"], "width_m": a["width_m"],
                     "height_m": a["height_m"], "qw": a["qw"], "qx": a["qx"], "qy": a["qy"],
                     "qz": a["qz"], "vx_m_per_s": float(rng.normal(0, 1)),
                     "vy_m_per_s": float("nan") if i % 5 == 0 else float(rng.normal(0, 1)),
                     "class_name": cls, "score": float(rng.uniform(0.05, 1.0)),
                     "attribute_name": a["attribute_name"] or None})
    cols = {k: [r[k] for r in rows] for k in rows[0]}
    return Detections3D.from_columns(
        "nuscenes-lt3d", scene_token=[world.sample_scene[t] for t in cols["sample_token"]],
        **{k: np.asarray(v) if k not in ("sample_token", "class_name", "attribute_name") else v
           for k, v in cols.items()})


def _entry(cache: DetectionCache, world: Any, dets: Detections3D, name: str = "sim",
           **spec: Any) -> str:
    ds = cache.store.open_dataset("synth")
    by_scene = np.asarray(dets.scene_token.to_pylist())
    entry = cache.run(DetectorSpec(name, "1", **spec), ds, "all",
                      lambda scene: dets.subset(by_scene == scene))
    return entry.key


def _scores(summary: dict[str, Any]) -> str:
    """The metrics of a summary (NaN kept as text), without timing and provenance."""
    kept = {k: v for k, v in summary.items() if k not in ("eval_time", "meta", "dataset")}
    return json.dumps(kept, sort_keys=True)


@pytest.fixture
def store(tmp_path: Path, world: Any) -> Store:
    return world.copy_into(tmp_path / "store")


def test_export_in_official_classes_scores_as_the_entry(tmp_path: Path, world: Any,
                                                        store: Store) -> None:
    cache = DetectionCache(store)
    dets = _from_gt(world)
    key = _entry(cache, world, dets)
    by_key = run_evaluate(key, "synth", "all", "nuscenes", None, store)
    assert by_key.summary["mean_ap"] > 0.1  # a meaningful score, not an empty one

    res = export_entry(cache, key, "nusc", tmp_path / "official.json",
                       taxonomy="nuscenes-detection")
    doc = json.loads(res.path.read_text())
    names = {b["detection_name"] for boxes in doc["results"].values() for b in boxes}
    assert names <= {"car", "truck", "bus", "trailer", "construction_vehicle", "pedestrian",
                     "motorcycle", "bicycle", "traffic_cone", "barrier"}
    assert "adult" not in names and "pedestrian" in names
    classes, counts = np.unique(dets.class_name.to_pylist(), return_counts=True)
    official = class_translation("nuscenes-lt3d", "nuscenes-detection")
    assert res.dropped == {str(c): int(n) for c, n in zip(classes, counts, strict=True)
                           if official[c] is None}
    assert set(NO_OFFICIAL_CLASS) <= set(res.dropped)
    assert res.rows + sum(res.dropped.values()) == len(dets) == sum(
        len(v) for v in doc["results"].values()) + sum(res.dropped.values())
    assert res.written["pedestrian"] == sum(
        int(n) for c, n in zip(classes, counts, strict=True) if official[c] == "pedestrian")

    by_file = run_evaluate(res.path, "synth", "all", "nuscenes", None, store)
    assert _scores(by_file.summary) == _scores(by_key.summary)

    again = import_detections(cache, "nusc", res.path, store.open_dataset("synth"), "all",
                              "official", taxonomy="nuscenes-detection")
    assert again.taxonomy == "nuscenes-detection" and again.rows == res.rows
    by_import = run_evaluate(again.key, "synth", "all", "nuscenes", None, store)
    assert _scores(by_import.summary) == _scores(by_key.summary)
    # ... and its export in its own taxonomy is the same file.
    same = export_entry(cache, again.key, "nusc", tmp_path / "same.json")
    assert same.dropped == {} and same.path.read_bytes() == res.path.read_bytes()


def test_default_export_keeps_the_taxonomy_and_the_official_preset_refuses_it(
        tmp_path: Path, world: Any, store: Store) -> None:
    cache = DetectionCache(store)
    key = _entry(cache, world, _from_gt(world))
    res = export_entry(cache, key, "nusc", tmp_path / "lt3d.json")
    assert res.taxonomy == res.source_taxonomy == "nuscenes-lt3d" and res.dropped == {}
    with pytest.raises(InputError, match="unknown detection_name") as exc:
        run_evaluate(res.path, "synth", "all", "nuscenes", None, store)
    assert exc.value.field == "detection_name"
    with pytest.raises(Exception, match="taxonom"):
        export_entry(cache, key, "nusc", tmp_path / "x.json", taxonomy="no-such-taxonomy")


def test_cli_export_prints_what_was_dropped_and_evaluate_accepts_it(
        tmp_path: Path, world: Any, store: Store) -> None:
    cache = DetectionCache(store)
    dets = _from_gt(world)
    key = _entry(cache, world, dets)
    out = tmp_path / "official.json"
    res = runner.invoke(app, ["detections", "export", key, "--format", "nusc", "--taxonomy",
                              "nuscenes-detection", "--out", str(out), "--store",
                              str(store.root)])
    assert res.exit_code == 0, res.output
    official = class_translation("nuscenes-lt3d", "nuscenes-detection")
    n_dropped = sum(official[c] is None for c in dets.class_name.to_pylist())
    assert f"dropped {n_dropped} of {len(dets)} detections (no nuscenes-detection class)" in \
        res.stdout
    assert "nuscenes-detection classes from nuscenes-lt3d" in res.stdout
    assert "meta: use_camera false, use_external false, use_lidar true" in res.stdout
    res = runner.invoke(app, ["evaluate", str(out), "--dataset", "synth", "--split", "all",
                              "--preset", "nuscenes", "--out", str(tmp_path / "ev"),
                              "--store", str(store.root)])
    assert res.exit_code == 0, res.output
    assert (tmp_path / "ev" / "metrics_summary.json").is_file()


def test_meta_flags_from_modality_imports_and_fusion_inputs(
        tmp_path: Path, world: Any, store: Store, make_3d: Any, make_2d: Any) -> None:
    cache = DetectionCache(store)
    lidar = _entry(cache, world, make_3d(), "lidar")
    camera = _entry(cache, world, make_2d(), "cam", kind="2d", modality="camera")
    camera3d = _entry(cache, world, make_3d(seed=2), "cam3d", modality="camera")
    fused = _entry(cache, world, make_3d(seed=3), "fused-mmlf",
                   config={"method": "mmlf", "lidar": lidar, "camera": camera})
    flags = {k: False for k in ("use_camera", "use_external", "use_lidar", "use_map",
                                "use_radar")}
    assert submission_meta(cache, cache.get(lidar)) == {**flags, "use_lidar": True}
    assert submission_meta(cache, cache.get(camera3d)) == {**flags, "use_camera": True}
    both = {**flags, "use_lidar": True, "use_camera": True}
    assert submission_meta(cache, cache.get(fused)) == both
    doc = json.loads(export_entry(cache, fused, "nusc", tmp_path / "f.json").path.read_text())
    assert doc["meta"] == both  # not the LiDAR-only default of earlier versions
    # An imported submission keeps what it declared; a fusion of it inherits that.
    sub = export_entry(cache, lidar, "nusc", tmp_path / "l.json").path
    text = sub.read_text().replace('"use_radar":false', '"use_radar":true')
    (tmp_path / "radar.json").write_text(text)
    imported = import_detections(cache, "nusc", tmp_path / "radar.json",
                                 store.open_dataset("synth"), "all", "radar-net")
    assert imported.manifest["notes"]["submission_meta"]["use_radar"] is True
    fused2 = _entry(cache, world, make_3d(seed=4), "fused-mmf",
                    config={"method": "mmf", "lidar": imported.key, "camera": camera3d})
    assert submission_meta(cache, cache.get(fused2)) == {**both, "use_radar": True}
    # An input no longer in the cache still counts as its sensor.
    cache.remove(camera)
    assert submission_meta(cache, cache.get(fused)) == both

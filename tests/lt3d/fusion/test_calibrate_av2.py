"""MMLF-AV2 calibration scored with av2's own per-category AP, on a small AV2 synthetic world."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.compute as pc
import pytest

from lt3d.detectors.run import run_detector
from lt3d.errors import InputError
from lt3d.fusion import api
from lt3d.fusion.calibrate import calibrate, default_eval_preset
from lt3d.fusion.calibration_av2 import Av2Scorer, load_av2_inputs
from lt3d.fusion.params import resolve_params
from lt3d.io.av2.ingest import ingest_av2
from lt3d.metrics.av2.official import AVERAGE
from lt3d.metrics.av2.run import run_evaluate_av2, train_split_counts
from lt3d.synth.av2 import generate_av2

METHOD = "mmlf-av2"


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    """Two train logs and one val log, ingested as one dataset, with the simulated detectors."""
    tmp = tmp_path_factory.mktemp("calibrate_av2")
    generate_av2(tmp / "world", logs=3, sweeps_per_log=4, seed=1, val_logs=1)
    store = tmp / "store"
    ingest_av2(tmp / "world", ["train", "val"], store, name="av2")
    keys = {f"{name}:{split}": run_detector(f"sim-{name}", "av2", split, store).key
            for name in ("lidar", "camera-2d") for split in ("train", "val")}
    return {"store": str(store), **keys}


def _prepared(inputs: Any) -> tuple[Any, Any]:
    """What calibrate prepares: the conformed LiDAR table and its matches."""
    base = resolve_params(METHOD)
    lidar = api._conform(inputs.lidar, "detections_3d", "lidar")
    camera = api._conform(inputs.camera, "detections_2d", "camera_2d")
    return lidar, api.prepare_late(lidar, camera, inputs.sensors, base)


def test_class_ap_shortcut_equals_evaluate_av2_on_the_whole_fused_table(
        world: dict[str, str]) -> None:
    inputs = load_av2_inputs("av2", "train", world["lidar:train"], world["camera-2d:train"],
                             world["store"])
    assert inputs.preset.name == "av2-lt3d" and inputs.preset.max_range_m == 50.0
    assert inputs.roi is not None  # the logs' maps: av2-lt3d filters by the ROI
    scorer = Av2Scorer(METHOD, inputs, None, _prepared(inputs))
    assert scorer.matched is not None  # the re-scoring shortcut is the path under test
    classes = [c for c in inputs.preset.categories if scorer.npos[c] > 0]
    assert len(classes) >= 10
    candidates: list[dict[str, Any]] = [
        {},
        {"tau_2d": {c: 0.25 for c in classes}, "prior": {c: 0.5 for c in classes}},
        {"tau_2d": {c: 3.0 for c in classes[::2]}, "prior": {c: 0.02 for c in classes[1::2]},
         "w": 0.8},
    ]
    aps = []
    for params in candidates:
        full = inputs.evaluate(inputs.fuse(METHOD, params or None))
        mine = {c: scorer.class_ap(params, c) for c in classes}
        assert mine == pytest.approx({c: full.metrics[c]["AP"] for c in classes},
                                     abs=1e-12, rel=0)
        assert scorer.mean_ap(params) == pytest.approx(full.metrics[AVERAGE]["AP"], abs=1e-12,
                                                       rel=0)
        aps.append(mine)
    # the check has teeth: APs strictly between 0 and 1, and candidates that move them
    assert any(0.0 < v < 1.0 for v in aps[0].values())
    assert aps[1] != aps[0] and aps[2] != aps[0]
    # a candidate that changes the matching goes through the full fusion, same numbers
    other = {"iou_threshold": 0.3}
    full = inputs.evaluate(inputs.fuse(METHOD, other))
    for c in classes[:4]:
        assert scorer.class_ap(other, c) == pytest.approx(full.metrics[c]["AP"], abs=1e-12,
                                                          rel=0)


def test_calibration_on_train_logs_scores_with_av2_ap(world: dict[str, str]) -> None:
    store = world["store"]
    lidar, cam = world["lidar:train"], world["camera-2d:train"]
    assert default_eval_preset("av2-lt3d") == "av2-lt3d" and default_eval_preset(
        "nuscenes-lt3d") == "lt3d"
    res = calibrate(METHOD, "av2", "train", lidar, cam, store, train_split="train")
    doc = res.artifact
    assert res.status == "computed" and doc["eval_preset"]["name"] == "av2-lt3d"
    assert doc["eval_preset"]["kind"] == "av2" and "evaluate_av2" in doc["metric"]
    # classes by decreasing train-log box count (the av2-lt3d groups' counts)
    counts = train_split_counts(store_dataset(store))
    assert counts is not None and doc["counted_split"] == "train"
    assert [doc["counts"][c] for c in doc["order"]] == [counts.get(c, 0) for c in doc["order"]]
    assert list(doc["counts"].values()) == sorted(doc["counts"].values(), reverse=True)
    assert set(doc["groups"].values()) <= {"Many", "Medium", "Few"} and len(doc["groups"]) == 26
    # before / after: av2's average AP of the whole fused split, as lt3d evaluate gives it
    inputs = load_av2_inputs("av2", "train", lidar, cam, store)
    for side, params in (("before", None), ("after", doc["tuned_params"])):
        got = inputs.evaluate(inputs.fuse(METHOD, params))
        assert doc[side]["All"] == pytest.approx(got.metrics[AVERAGE]["AP"], abs=1e-12, rel=0)
    assert res.after["All"] >= res.before["All"] and doc["accepted"]
    steps = [s for s in doc["steps"] if "ap" in s]
    assert steps and {s["param"] for s in steps} == {"tau_2d", "prior"}
    # every per-class step's AP is what evaluate_av2 gives that class with the params so far
    # (the last step of a class carries all of that class's tuned values)
    last = {s["class"]: s for s in steps}
    cls, step = next((c, s) for c, s in last.items() if 0 < s["ap"] < 1)
    sofar = {k: {c: v for c, v in t.items() if doc["order"].index(c) <= doc["order"].index(cls)}
             for k, t in doc["tuned_params"].items() if isinstance(t, dict)}
    got = inputs.evaluate(inputs.fuse(METHOD, sofar))
    assert step["ap"] == pytest.approx(got.metrics[cls]["AP"], abs=1e-12, rel=0)
    again = calibrate(METHOD, "av2", "train", lidar, cam, store, train_split="train")
    assert again.status == "cached" and again.key == res.key


def store_dataset(store: str) -> Any:
    from lt3d.io.store import Store

    return Store(store).open_dataset("av2")


def test_the_key_names_the_evaluation_preset(world: dict[str, str]) -> None:
    store = world["store"]
    lidar, cam = world["lidar:val"], world["camera-2d:val"]
    lt3d50 = calibrate(METHOD, "av2", "val", lidar, cam, store, train_split="train",
                       grid={"tau_2d": [0.5], "prior": [0.2]})
    official = calibrate(METHOD, "av2", "val", lidar, cam, store, train_split="train",
                         grid={"tau_2d": [0.5], "prior": [0.2]}, eval_preset="av2")
    assert lt3d50.key != official.key
    assert official.artifact["eval_preset"]["name"] == "av2"
    # the two presets differ in range (50 m, 150 m): so may the scores, never the artifacts
    assert Path(lt3d50.path).is_file() and Path(official.path).is_file()
    with pytest.raises(InputError, match="taxonomy"):
        calibrate(METHOD, "av2", "val", lidar, cam, store, eval_preset="lt3d")
    with pytest.raises(InputError, match="taxonomy"):
        calibrate("mmlf", "av2", "val", lidar, cam, store, eval_preset="av2-lt3d")


def test_calibrated_fusion_evaluates_as_its_artifact_says(world: dict[str, str],
                                                          tmp_path: Path) -> None:
    """Fused on val with the artifact: only the tuned scores and classes differ from default."""
    from lt3d.fusion.run import run_fuse

    store = world["store"]
    lidar, cam = world["lidar:val"], world["camera-2d:val"]
    cal = calibrate(METHOD, "av2", "train", world["lidar:train"], world["camera-2d:train"],
                    store, train_split="train")
    tuned = run_fuse(METHOD, "av2", "val", lidar, cam, store, calibration=cal.key)
    plain = run_fuse(METHOD, "av2", "val", lidar, cam, store)
    from lt3d.detections.cache import DetectionCache

    cache = DetectionCache(store)
    a, b = cache.open(tuned.key), cache.open(plain.key)
    inputs = load_av2_inputs("av2", "val", lidar, cam, store)
    direct = inputs.fuse(METHOD, cal.params)
    for col in ("score", "class_name"):
        assert np.array_equal(sorted_col(a, col), sorted_col(direct, col))
    geometry = ("sample_token", "detection_index", "tx_m", "ty_m", "tz_m", "length_m",
                "width_m", "height_m", "qw", "qx", "qy", "qz")
    for col in geometry:
        assert np.array_equal(sorted_col(a, col), sorted_col(b, col)), col
    base = resolve_params(METHOD)
    moved = {(t, c) for t in ("tau_2d", "prior") for c, v in cal.params[t].items()
             if v != base.class_value(t, c)}
    assert moved  # this world's calibration tunes a value away from the preset's default
    assert not np.array_equal(sorted_col(a, "score"), sorted_col(b, "score"))
    _, summary = run_evaluate_av2(tuned.key, "av2-lt3d", tmp_path / "eval", dataset="av2",
                                  split="val", store=store)
    assert summary["groups_source"].startswith("train-split GT box counts of dataset av2")
    assert summary["average"]["AP"] == pytest.approx(
        inputs.evaluate(direct).metrics[AVERAGE]["AP"], abs=1e-12, rel=0)


def sorted_col(table: Any, col: str) -> Any:
    """A column in (sample_token, detection_index) order."""
    idx = pc.sort_indices(table, sort_keys=[("sample_token", "ascending"),
                                            ("detection_index", "ascending")])
    return np.asarray(table.column(col).take(idx).to_pylist(), dtype=object)


def test_key_facts_name_the_preset_and_keep_the_nuscenes_layout() -> None:
    """The nuScenes facts are as before this change (so are their keys); AV2 adds its kind."""
    from types import SimpleNamespace

    from lt3d.fusion.calibration_artifact import calibration_key, default_grid
    from lt3d.metrics.av2.config import load_av2_preset
    from lt3d.metrics.presets import load_preset

    ds = SimpleNamespace(name="d", fingerprint="f" * 64)
    lidar, cam = SimpleNamespace(key="sim-lidar-0"), SimpleNamespace(key="sim-camera-2d-0")
    grid = default_grid("temperature")
    nus_key, nus = calibration_key("mmlf", ds, "val", lidar, cam,  # type: ignore[arg-type]
                                   load_preset("lt3d"), "train", grid)
    assert set(nus) == {"calibration_version", "method", "fusion_preset", "dataset", "split",
                        "train_split", "lidar", "camera", "grid", "eval_preset"}
    assert set(nus["eval_preset"]) == {"name", "version", "config_hash"}
    av2_key, av2 = calibration_key("mmlf-av2", ds, "val", lidar, cam,  # type: ignore[arg-type]
                                   load_av2_preset("av2-lt3d"), "train", grid)
    assert av2["eval_preset"]["kind"] == "av2" and av2["eval_preset"]["name"] == "av2-lt3d"
    official_key, _ = calibration_key("mmlf-av2", ds, "val", lidar, cam,  # type: ignore[arg-type]
                                      load_av2_preset("av2"), "train", grid)
    assert len({nus_key, av2_key, official_key}) == 3

"""Calibration of the late fusion (issue 5 item 2) on a small synthetic world."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

from lt3d.detectors.run import run_detector
from lt3d.errors import InputError, UnknownName
from lt3d.fusion import cli as fusion_cli
from lt3d.fusion.calibrate import (
    CALIBRATION_VERSION,
    _Scorer,
    calibrate,
    default_grid,
    load_calibration,
    load_inputs,
)
from lt3d.fusion.params import resolve_params
from lt3d.fusion.run import run_fuse
from lt3d.io.ingest.nuscenes import ingest_nuscenes
from lt3d.metrics.run import run_evaluate
from lt3d.synth import generate

SPLIT = "mini_val"


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    tmp = tmp_path_factory.mktemp("calibrate_world")
    summary = generate(tmp / "world", scenes=10, samples_per_scene=4, seed=3)
    store = tmp / "store"
    ingest_nuscenes(tmp / "world", summary["version"], store, name="synth")
    keys = {
        name: run_detector(f"sim-{name}", "synth", SPLIT, store).key
        for name in ("lidar", "camera-2d", "camera-3d")
    }
    return {"store": str(store), **keys}


def _digest(store: str) -> dict[str, str]:
    """SHA-256 of every file of the detection cache (the inputs)."""
    root = Path(store) / "detections"
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def _all_map(key: str, store: str) -> float:
    return float(run_evaluate(key, "synth", SPLIT, "lt3d", None, store).summary["groups"]["All"]
                 ["LCA0"])


def test_mmlf_calibration_does_not_lower_map_and_is_cached(world: dict[str, str]) -> None:
    store = world["store"]
    before_inputs = _digest(store)
    res = calibrate("mmlf", "synth", SPLIT, world["lidar"], world["camera-2d"], store)
    assert res.status == "computed"
    assert _digest(store) == before_inputs  # no input touched (nothing written to the cache)
    doc = res.artifact
    assert doc["schema"] == "lt3d.calibration" and doc["version"] == CALIBRATION_VERSION
    assert res.path == Path(store) / "calibration" / f"{res.key}.json"
    assert json.loads(res.path.read_text())["key"] == res.key
    assert res.after["All"] >= res.before["All"]
    # Classes are tuned by decreasing train-split count.
    assert doc["counted_split"] == "mini_train"
    counts = [doc["counts"][c] for c in doc["order"]]
    assert counts == sorted(counts, reverse=True)
    grid = default_grid("temperature")
    for k in ("tau_2d", "prior"):
        assert set(res.params[k].values()) <= set(grid[k]) | {1.0, 0.1}
    assert res.params["w"] in grid["w"]

    # Through the cache stage: the calibrated fusion scores at least the uncalibrated one.
    plain = run_fuse("mmlf", "synth", SPLIT, world["lidar"], world["camera-2d"], store)
    tuned = run_fuse("mmlf", "synth", SPLIT, world["lidar"], world["camera-2d"], store,
                     calibration=res.key)
    assert tuned.key != plain.key
    assert tuned.manifest["notes"]["calibration"] == res.key
    assert tuned.manifest["inputs"]["detector"]["config"]["params"] == resolve_params(
        "mmlf", res.params).as_dict()
    assert _all_map(tuned.key, store) >= _all_map(plain.key, store)
    assert _all_map(plain.key, store) == pytest.approx(res.before["All"], abs=1e-12)
    assert _all_map(tuned.key, store) == pytest.approx(res.after["All"], abs=1e-12)

    inputs_now = {k: v for k, v in _digest(store).items()
                  if k.split("/")[0] in {world["lidar"], world["camera-2d"]}}
    assert inputs_now == {k: v for k, v in before_inputs.items()
                          if k.split("/")[0] in {world["lidar"], world["camera-2d"]}}

    again = calibrate("mmlf", "synth", SPLIT, world["lidar"], world["camera-2d"], store)
    assert again.status == "cached" and again.key == res.key
    assert again.params == res.params
    assert load_calibration(res.key, store).artifact == again.artifact


def test_reference_hill_climb_steps_of_a_tenth(world: dict[str, str]) -> None:
    store = world["store"]
    res = calibrate("mmlf-reference", "synth", SPLIT, world["lidar"], world["camera-2d"], store)
    assert res.after["All"] >= res.before["All"]
    preset = resolve_params("mmlf-reference")
    for step in res.artifact["steps"]:
        if "skipped" in step:
            continue
        start = preset.class_value("factor", step["class"])
        assert step["start"] == start
        # Every value tried is the preset's value plus a whole number of steps of 0.1.
        for value, _ in step["tried"]:
            k = (value - start) / 0.1
            assert abs(k - round(k)) < 1e-6
        aps = dict((v, a) for v, a in step["tried"])
        assert step["ap"] == max(aps.values())
        assert res.params["factor"][step["class"]] == step["value"]


@pytest.mark.parametrize(
    ("method", "params"),
    [
        ("mmlf", {"tau_2d": {"car": 0.5, "adult": 2.0}, "prior": {"car": 0.3}, "w": 0.3}),
        ("mmlf", {"tau_3d": {"barrier": 0.5}, "prior": {"adult": 0.02}}),
        ("mmlf-reference", {"factor": {"car": 1.7, "adult": 0.1, "barrier": 3.0}, "w": 0.5}),
    ],
)
def test_scoring_shortcuts_equal_full_fusion_and_evaluation(
    world: dict[str, str], method: str, params: dict[str, object]
) -> None:
    """A step re-scores stored matches of the class's samples and scores only that class."""
    inputs = load_inputs("synth", SPLIT, world["lidar"], world["camera-2d"], world["store"])
    scorer = _Scorer(method, inputs)
    assert scorer.matched is not None  # the re-scoring path is taken
    full = inputs.evaluate(inputs.fuse(method, params)).summary["mean_dist_aps"]
    for cls in ("car", "adult", "barrier", "truck", "traffic_cone", "bicycle"):
        assert scorer.class_ap(params, cls) == pytest.approx(full[cls], abs=1e-12), cls
        # A parameter outside the score rules takes the fusing path; same number.
        slow = {**params, "iou_threshold": 0.5}
        assert scorer.class_ap(slow, cls) == pytest.approx(full[cls], abs=1e-12), cls
    mean = sum(full.values()) / len(full)
    assert scorer.mean_ap(params) == pytest.approx(mean, abs=1e-12)
    assert scorer.mean_ap({**params, "iou_threshold": 0.5}) == pytest.approx(mean, abs=1e-12)


def test_key_covers_the_grid_and_bad_requests_fail(world: dict[str, str]) -> None:
    store = world["store"]
    small = {"tau_2d": [0.5, 1.0], "prior": [0.1], "w": [0.4]}
    a = calibrate("mmlf", "synth", SPLIT, world["lidar"], world["camera-2d"], store, grid=small)
    b = calibrate("mmlf", "synth", SPLIT, world["lidar"], world["camera-2d"], store, grid=small,
                  train_split="no-such-split")
    assert a.status == "computed" and b.key != a.key
    assert b.artifact["counted_split"] == SPLIT  # the fallback
    with pytest.raises(InputError):
        calibrate("mmf", "synth", SPLIT, world["lidar"], world["camera-3d"], store)
    with pytest.raises(InputError):
        calibrate("mmlf", "synth", SPLIT, world["lidar"], world["camera-2d"], store,
                  grid={"tau": [1.0]})
    with pytest.raises(InputError):  # a camera-3D entry is no 2D evidence
        calibrate("mmlf", "synth", SPLIT, world["lidar"], world["camera-3d"], store, grid=small)
    with pytest.raises(UnknownName):
        load_calibration("mmlf-0000000000000000", store)
    with pytest.raises(InputError):  # a calibration of another method
        run_fuse("mmlf-reference", "synth", SPLIT, world["lidar"], world["camera-2d"], store,
                 calibration=a.key)


def test_cli_calibrate(world: dict[str, str], tmp_path: Path) -> None:
    root = typer.Typer()
    root.command("calibrate")(fusion_cli.calibrate)
    root.command("ablate")(fusion_cli.ablate)
    grid = tmp_path / "grid.toml"
    grid.write_text("tau_2d = [0.5, 1.0]\nprior = [0.1, 0.2]\nw = [0.4]\n")
    args = ["calibrate", "mmlf", "--dataset", "synth", "--split", SPLIT, "--lidar",
            world["lidar"], "--camera", world["camera-2d"], "--store", world["store"],
            "--grid", str(grid), "--key-out", str(tmp_path / "key.txt")]
    r = CliRunner().invoke(root, args)
    assert r.exit_code == 0, r.output
    assert ": computed" in r.output and "All" in r.output
    key = (tmp_path / "key.txt").read_text().strip()
    assert load_calibration(key, world["store"]).key == key
    r = CliRunner().invoke(root, args)
    assert r.exit_code == 0 and ": cached" in r.output
    r = CliRunner().invoke(root, ["calibrate", "mmf", "--dataset", "synth", "--split", SPLIT,
                                  "--lidar", world["lidar"], "--camera", world["camera-3d"],
                                  "--store", world["store"]])
    assert r.exit_code == 2


def test_split_class_counts_are_the_gt_counts(world: dict[str, str]) -> None:
    """The class order reads two columns; the counts are those of the split's GT."""
    import numpy as np

    from lt3d.fusion.calibrate import _split_class_counts
    from lt3d.io.store import Store
    from lt3d.metrics.inputs import load_split_gt
    from lt3d.metrics.presets import load_preset

    ds = Store(world["store"]).open_dataset("synth")
    preset = load_preset("lt3d")
    for split in ("mini_train", SPLIT):
        gt = load_split_gt(ds, split, preset).gt
        counts, n_gt = _split_class_counts(ds, split, preset)
        assert n_gt == len(gt) > 0
        assert counts.tolist() == np.bincount(gt.cls[gt.cls >= 0],
                                              minlength=len(preset.class_names)).tolist()
    with pytest.raises(InputError):
        _split_class_counts(ds, "no-such-split", preset)

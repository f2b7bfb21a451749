from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from lt3d.cli import app
from lt3d.detectors import DETECTORS, get_detector
from lt3d.detectors.run import run_detector
from lt3d.detectors.scene import load_scene
from lt3d.errors import UnknownName
from lt3d.io.ingest.nuscenes import ingest_nuscenes
from lt3d.io.parquet import conform
from lt3d.io.store import Store
from lt3d.metrics.run import run_evaluate
from lt3d.synth import generate

FIXTURES = Path(__file__).parents[2] / "fixtures"


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("det")
    summary = generate(tmp / "world", scenes=10, samples_per_scene=4, seed=11)
    ingest_nuscenes(tmp / "world", summary["version"], tmp / "store", name="w")
    return tmp / "store"


@pytest.mark.parametrize("name", ["sim-lidar", "sim-camera-2d", "sim-camera-3d"])
def test_simulated_detectors_deterministic(world: Path, name: str) -> None:
    ds = Store(world).open_dataset("w")
    scene = ds.read("scenes").column("scene_token")[0].as_py()
    reg = get_detector(name)
    assert reg.simulated
    a = reg.run(load_scene(ds, scene), ds.dataroot, 0, reg.params())
    b = reg.run(load_scene(ds, scene), ds.dataroot, 0, reg.params())
    c = reg.run(load_scene(ds, scene), ds.dataroot, 1, reg.params())
    assert a.num_rows > 0 and a.equals(b) and not a.equals(c)
    conform(a, reg.table)  # the declared schema
    with pytest.raises(ValueError, match="unknown parameter"):
        reg.params({"no_such_knob": 1})


def test_error_profiles_on_the_synthetic_world(world: Path) -> None:
    """The profiles the simulation claims, checked with the LT3D evaluation (not fixed numbers)."""
    lidar = run_detector("sim-lidar", "w", "mini_val", world)
    mono = run_detector("sim-camera-3d", "w", "mini_val", world)
    sl = run_evaluate(lidar.key, "w", "mini_val", "lt3d", None, world).summary
    sm = run_evaluate(mono.key, "w", "mini_val", "lt3d", None, world).summary
    assert sl["mean_ap"] > sm["mean_ap"]  # LiDAR boxes beat monocular depth
    assert sl["groups"]["Few"]["LCA0"] < sl["groups"]["Many"]["LCA0"]  # the long tail
    # Confusions toward siblings: forgiven at LCA 1.
    assert sl["hierarchy"]["LCA1"]["mean_ap"] > sl["hierarchy"]["LCA0"]["mean_ap"]
    # Monocular depth errors: translation error well above the LiDAR's.
    assert sm["tp_errors"]["trans_err"] > 2 * sl["tp_errors"]["trans_err"]


def test_camera_2d_quality_knob(world: Path) -> None:
    ds = Store(world).open_dataset("w")
    scene = ds.read("scenes").column("scene_token")[0].as_py()
    reg = get_detector("sim-camera-2d")
    sc = load_scene(ds, scene)
    lo = reg.run(sc, ds.dataroot, 0, reg.params({"quality": 0.0, "background_fp_per_image": 0.0}))
    hi = reg.run(sc, ds.dataroot, 0, reg.params({"quality": 1.0, "background_fp_per_image": 0.0}))
    assert hi.num_rows > lo.num_rows  # more training data: higher recall


def test_cache_and_cli(world: Path) -> None:
    runner = CliRunner()
    args = ["detect", "sim-camera-3d", "--dataset", "w", "--split", "mini_train", "--store",
            str(world)]
    first = runner.invoke(app, args)
    assert first.exit_code == 0, first.output
    assert "SIMULATED" in first.output and "computed" in first.output
    second = runner.invoke(app, args)
    assert "cached" in second.output
    third = runner.invoke(app, [*args, "--set", "recall=0.5"])
    assert "computed" in third.output  # a changed parameter is a new key
    bad = runner.invoke(app, ["detect", "nope", "--dataset", "w", "--split", "mini_val",
                              "--store", str(world)])
    assert bad.exit_code == 2 and "unknown detector" in bad.output
    with pytest.raises(UnknownName):
        get_detector("nope")
    assert set(DETECTORS) == {"sim-lidar", "sim-camera-2d", "sim-camera-3d", "hog-people",
                              "centerpoint-lt3d", "centernet-2d", "onnx-2d", "torchscript-2d",
                              "torchvision-2d"}


def test_hog_reproduces_real_opencv_output(tmp_path: Path) -> None:
    """HOG on two real nuScenes images gives the boxes and margins recorded in the fixture."""
    ingest_nuscenes(FIXTURES / "nuscenes_sample", "v1.0-mini", tmp_path, name="real")
    ds = Store(tmp_path).open_dataset("real")
    scene = ds.read("scenes").column("scene_token")[0].as_py()
    reg = get_detector("hog-people")
    assert not reg.simulated
    t = reg.run(load_scene(ds, scene), ds.dataroot, 0,
                reg.params({"channels": ["CAM_FRONT", "CAM_BACK"]}))
    ref = json.loads((FIXTURES / "nuscenes_sample" / "opencv_hog_pedestrian.coco_results.json")
                     .read_text())
    by_image = {1: "CAM_FRONT", 4: "CAM_BACK"}
    expected = sorted((by_image[r["image_id"]], *r["bbox"], r["score"]) for r in ref
                      if r["image_id"] in by_image)
    got = sorted((r["channel"], r["x1_px"], r["y1_px"], r["x2_px"] - r["x1_px"],
                  r["y2_px"] - r["y1_px"], r["logit"]) for r in t.to_pylist())
    assert len(got) == len(expected) == 2
    for g, e in zip(got, expected, strict=True):
        assert g[0] == e[0] and g[1:5] == pytest.approx(e[1:5], abs=1e-9)
        assert g[5] == pytest.approx(e[5], abs=1e-6)
    assert set(t.column("class_name").to_pylist()) == {"adult"}


def test_evaluate_2d_perfect_and_simulated(world: Path) -> None:
    import pyarrow as pa

    from lt3d.detections.cache import DetectionCache
    from lt3d.metrics.eval2d import evaluate_2d
    from lt3d.metrics.gt2d import split_gt_2d

    ds = Store(world).open_dataset("w")
    gt = split_gt_2d(ds, "mini_val")
    perfect = pa.table({
        "sample_data_token": gt.column("sample_data_token"),
        "class_name": gt.column("class_name"),
        "score": pa.array(np.linspace(0.9, 0.1, gt.num_rows)),
        **{c: gt.column(c) for c in ("x1_px", "y1_px", "x2_px", "y2_px")},
    })
    res = evaluate_2d(ds, "mini_val", perfect)
    assert res.map == pytest.approx(1.0) and res.map50 == pytest.approx(1.0)
    entry = run_detector("sim-camera-2d", "w", "mini_val", world)
    sim = evaluate_2d(ds, "mini_val", DetectionCache(world).open(entry.key))
    assert 0.0 < sim.map < sim.map50 < 1.0  # boxes are jittered: AP drops at high IoU
    runner = CliRunner()
    out = world / "e2d.json"
    r = runner.invoke(app, ["evaluate-2d", entry.key, "--dataset", "w", "--split", "mini_val",
                            "--store", str(world), "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert json.loads(out.read_text())["map"] == pytest.approx(sim.map)


def test_load_scene_equals_filtering_each_table(world: Path) -> None:
    """The grouped read gives, per scene, the rows (and order) of filtering every table."""
    import pyarrow.compute as pc

    ds = Store(world).open_dataset("w")
    samples, ann, sensors = ds.read("samples"), ds.read("annotations"), ds.read("sensors")
    scenes = ds.read("scenes").column("scene_token").to_pylist()
    assert len(scenes) == 10
    for scene in scenes:
        got = load_scene(ds, scene)
        want_s = samples.filter(pc.field("scene_token") == scene).sort_by("sample_index")
        tokens = want_s.column("sample_token")
        want_a = ann.filter(pc.field("scene_token") == scene)
        want_c = sensors.filter((pc.field("modality") == "camera")
                                & pc.field("sample_token").isin(tokens))
        assert got.samples.equals(want_s)
        assert got.annotations.drop_columns(["_sample", "ego_dist_m"]).equals(want_a)
        assert got.cameras.drop_columns(["_sample"]).equals(want_c)
        assert got.cameras.num_rows == 6 * want_s.num_rows
        pos = got.annotations.column("_sample").to_numpy(zero_copy_only=False)
        assert (np.asarray(want_s.column("sample_token").to_pylist(), dtype=object)[pos]
                == np.asarray(want_a.column("sample_token").to_pylist(), dtype=object)).all()
    none = load_scene(ds, "no-such-scene")
    assert none.samples.num_rows == none.annotations.num_rows == none.cameras.num_rows == 0

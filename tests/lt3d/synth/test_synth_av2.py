"""The AV2-format synthetic world (``lt3d synth --format av2``, :mod:`lt3d.synth.av2`)."""

from __future__ import annotations

import hashlib
import importlib.util
import json
import re
from pathlib import Path

import numpy as np
import pyarrow.feather as feather
import pytest
from typer.testing import CliRunner

from lt3d.cli import app
from lt3d.synth.av2 import (
    RING_CAMERAS,
    generate_av2,
    load_av2_catalog,
    load_av2_rig,
)
from lt3d.taxonomy import load_taxonomy

ROOT = Path(__file__).resolve().parents[3]
RIG_JSON = ROOT / "lt3d" / "synth" / "data" / "av2_rig.json"
# The real calibration of the av2-api test log (copied for AV2-INGEST's tests; README there).
REAL_CALIBRATION = (ROOT / "tests" / "fixtures" / "av2" / "val"
                    / "7fab2350-7eaf-3b7e-a39d-6937a4c1bede" / "calibration")
TINY = {"logs": 2, "sweeps_per_log": 3, "seed": 0}


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, object]]:
    root = tmp_path_factory.mktemp("av2_world")
    return root, generate_av2(root, **TINY)  # type: ignore[arg-type]


def _logs(root: Path) -> list[Path]:
    return sorted(p for split in ("train", "val") for p in (root / split).glob("*") if p.is_dir())


def _digests(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def _quat_matrix(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def test_rig_file_is_the_real_calibration() -> None:
    """The committed rig is what scripts/extract_av2_rig.py extracts from the real log."""
    spec = importlib.util.spec_from_file_location("extract_av2_rig",
                                                  ROOT / "scripts" / "extract_av2_rig.py")
    assert spec is not None and spec.loader is not None
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    assert script.extract(REAL_CALIBRATION) == json.loads(RIG_JSON.read_text())
    rig = load_av2_rig()
    intr = {r["sensor_name"]: r for r in
            feather.read_table(REAL_CALIBRATION / "intrinsics.feather").to_pylist()}
    front = rig.cameras[0]
    assert front.channel == "ring_front_center"
    assert (front.width_px, front.height_px) == (1550, 2048)  # the portrait front camera
    assert front.intrinsic[0, 0] == intr["ring_front_center"]["fx_px"]
    assert rig.distortion["ring_front_center"][0] == intr["ring_front_center"]["k1"]
    assert [c.channel for c in rig.cameras] == list(RING_CAMERAS)


def test_layout_and_calibration(world: tuple[Path, dict[str, object]]) -> None:
    root, _ = world
    logs = _logs(root)
    assert [p.parent.name for p in logs] == ["train", "val"]
    assert json.loads((root / "lt3d_synth.json").read_text())["simulated"] is True
    rig = load_av2_rig()
    for log in logs:
        ann = feather.read_table(log / "annotations.feather")
        sweeps = np.unique(ann.column("timestamp_ns").to_numpy())
        assert len(sweeps) == TINY["sweeps_per_log"]
        lidar = sorted(int(p.stem) for p in (log / "sensors" / "lidar").glob("*.feather"))
        assert lidar == sweeps.tolist()  # every LiDAR sweep is annotated
        for channel in RING_CAMERAS:
            frames_ns = np.array(sorted(int(p.stem) for p in
                                        (log / "sensors" / "cameras" / channel).glob("*.jpg")))
            assert len(frames_ns) == len(sweeps)
            # av2's loader takes a ring frame as a sweep's only within 25 ms (half of 20 Hz)
            gap = np.abs(frames_ns[:, None] - sweeps[None, :]).min(axis=0)
            assert gap.max() <= 25_000_000, (channel, gap.max())
        # a pose at every sensor timestamp (AV2 looks poses up by exact time)
        poses = set(feather.read_table(log / "city_SE3_egovehicle.feather")
                    .column("timestamp_ns").to_pylist())
        frames = {int(p.stem) for p in (log / "sensors").rglob("*.*")}
        assert frames <= poses
        intr = feather.read_table(log / "calibration" / "intrinsics.feather")
        ext = {r["sensor_name"]: r for r in feather.read_table(
            log / "calibration" / "egovehicle_SE3_sensor.feather").to_pylist()}
        assert str(intr.schema.field("height_px").type) == "uint16"
        by = {r["sensor_name"]: r for r in intr.to_pylist()}
        for cam in rig.cameras:
            assert by[cam.channel]["fx_px"] == cam.intrinsic[0, 0]
            assert by[cam.channel]["cy_px"] == cam.intrinsic[1, 2]
            assert (by[cam.channel]["k1"], by[cam.channel]["k2"]) == (0.0, 0.0)  # pinhole
            assert ext[cam.channel]["qw"] == cam.rotation_wxyz[0]
        assert ext["down_lidar"]["tz_m"] == rig.lidars[1].translation_m[2]
        names = sorted(p.name for p in (log / "map").iterdir())
        assert len(names) == 3
        assert any(re.match(r"^log_map_archive_.*____[A-Z]+_city_[0-9]+\.json$", n)
                   for n in names)
        assert f"{log.name}___img_Sim2_city.json" in names


def test_num_interior_pts_counted_from_the_written_sweep(
        world: tuple[Path, dict[str, object]]) -> None:
    root, _ = world
    checked = 0
    for log in _logs(root):
        ann = feather.read_table(log / "annotations.feather").to_pylist()
        for ts in sorted({a["timestamp_ns"] for a in ann}):
            pts = feather.read_table(log / "sensors" / "lidar" / f"{ts}.feather")
            assert str(pts.schema.field("x").type) == "halffloat"
            xyz = np.column_stack([pts.column(c).to_numpy().astype(np.float64)
                                   for c in ("x", "y", "z")])
            lasers = pts.column("laser_number").to_numpy()
            assert lasers.min() == 0 and lasers.max() >= 32  # both LiDARs
            for a in (a for a in ann if a["timestamp_ns"] == ts):
                r = _quat_matrix(np.array([a["qw"], a["qx"], a["qy"], a["qz"]]))
                local = (xyz - [a["tx_m"], a["ty_m"], a["tz_m"]]) @ r
                half = np.array([a["length_m"], a["width_m"], a["height_m"]]) / 2
                inside = int(np.all(np.abs(local) <= half + 1e-9, axis=1).sum())
                assert inside == a["num_interior_pts"], (log.name, ts, a["category"])
                checked += int(inside > 0)
    assert checked > 20


def test_drivable_areas_cover_the_ego_and_sim2_frames_the_raster(
        world: tuple[Path, dict[str, object]]) -> None:
    root, _ = world
    for log in _logs(root):
        doc = json.loads(next((log / "map").glob("log_map_archive_*.json")).read_text())
        assert set(doc) == {"pedestrian_crossings", "lane_segments", "drivable_areas"}
        polys = [np.array([[v["x"], v["y"]] for v in da["area_boundary"]])
                 for da in doc["drivable_areas"].values()]
        poses = feather.read_table(log / "city_SE3_egovehicle.feather")
        xy = np.column_stack([poses.column("tx_m").to_numpy(), poses.column("ty_m").to_numpy()])
        for p in xy:  # even-odd ray casting against each polygon
            hits = []
            for poly in polys:
                a, b = poly, np.roll(poly, -1, axis=0)
                crosses = ((a[:, 1] > p[1]) != (b[:, 1] > p[1])) & (
                    p[0] < a[:, 0] + (p[1] - a[:, 1]) * (b[:, 0] - a[:, 0])
                    / np.where(b[:, 1] == a[:, 1], 1e-12, b[:, 1] - a[:, 1]))
                hits.append(int(crosses.sum()) % 2 == 1)
            assert any(hits)
        sim2 = json.loads((log / "map" / f"{log.name}___img_Sim2_city.json").read_text())
        ground = np.load(next((log / "map").glob("*_ground_height_surface____*.npy")))
        assert ground.dtype == np.float16 and not ground.any()  # the plane z = 0
        img = (np.concatenate(polys) + sim2["t"]) * sim2["s"]  # av2's Sim(2): s (R p + t)
        assert img.min() >= 0
        assert np.all(img.max(axis=0) < np.array(ground.shape[::-1]))


def test_categories_are_av2_and_long_tailed(tmp_path: Path) -> None:
    summary = generate_av2(tmp_path, logs=8, sweeps_per_log=2, seed=3, val_logs=2,
                           metadata_only=True)
    classes = load_taxonomy("av2-lt3d").classes
    tracks = summary["counts"]["tracks_per_category"]
    assert set(tracks) == set(classes)
    for split in ("train", "val"):  # every class has GT in every split (min_per_split)
        per = summary["splits"][split]["tracks_per_category"]
        assert all(per[c] >= 1 for c in classes), split
    ranked = sorted(tracks, key=lambda c: -tracks[c])
    assert ranked[0] == "REGULAR_VEHICLE"
    assert tracks["REGULAR_VEHICLE"] > 5 * tracks["WHEELCHAIR"]
    assert tracks["REGULAR_VEHICLE"] + tracks["PEDESTRIAN"] > 0.4 * sum(tracks.values())
    names = {f["category"] for log in _logs(tmp_path)
             for f in feather.read_table(log / "annotations.feather").to_pylist()}
    assert names <= set(classes)
    # the catalog's kinds are labelled with the 26 classes exactly
    assert sorted(set(load_av2_catalog().av2_category.values())) == sorted(classes)


def test_same_seed_same_bytes_and_metadata_only(tmp_path: Path) -> None:
    args = {"logs": 1, "sweeps_per_log": 2, "seed": 5}
    a, b, m = tmp_path / "a", tmp_path / "b", tmp_path / "m"
    generate_av2(a, **args)  # type: ignore[arg-type]
    generate_av2(b, **args)  # type: ignore[arg-type]
    generate_av2(m, **args, metadata_only=True)  # type: ignore[arg-type]
    full, meta = _digests(a), _digests(m)
    assert full == _digests(b)
    assert not any("/sensors/" in k for k in meta)
    assert any(k.endswith(".jpg") for k in full) and any("/lidar/" in k for k in full)
    shared = {k: v for k, v in full.items() if "/sensors/" not in k and k != "lt3d_synth.json"}
    assert {k: v for k, v in meta.items() if k != "lt3d_synth.json"} == shared
    other = tmp_path / "c"
    generate_av2(other, **{**args, "seed": 6})  # type: ignore[arg-type]
    assert _digests(other) != full


def test_refusals(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="val_logs"):
        generate_av2(tmp_path / "x", logs=2, sweeps_per_log=2, val_logs=3)
    with pytest.raises(ValueError, match="sweeps_per_log"):
        generate_av2(tmp_path / "x", logs=2, sweeps_per_log=1)
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError):
        generate_av2(busy, logs=1, sweeps_per_log=2)


def test_cli(tmp_path: Path) -> None:
    runner = CliRunner()
    out = tmp_path / "w"
    ok = runner.invoke(app, ["synth", str(out), "--format", "av2", "--scenes", "2",
                             "--samples-per-scene", "2", "--metadata-only"])
    assert ok.exit_code == 0, ok.output
    assert "Argoverse 2" in ok.output and "logs 2" in ok.output
    assert len(_logs(out)) == 2 and not list(out.rglob("*.jpg"))
    bad = runner.invoke(app, ["synth", str(tmp_path / "v"), "--format", "kitti"])
    assert bad.exit_code == 2 and "--format" in bad.output

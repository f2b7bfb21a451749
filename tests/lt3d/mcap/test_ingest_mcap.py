"""``lt3d ingest mcap`` and ``lt3d mcap inspect``: real fixtures, files written with the official
libraries (Foxglove SDK protobuf, Foxglove JSON, ROS 2 CDR), every refused input, a benchmark.

The truth of the written files is :class:`mcap_writers.World` (an ego at constant velocity and
yaw rate, so that the interpolated camera poses have exact values to check against).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

from lt3d.cli import app
from lt3d.data import SplitLists
from lt3d.errors import InputError
from lt3d.io.store import Dataset, Store
from lt3d.mcap.ingest import ingest_mcap

sys.path.insert(0, str(Path(__file__).parent))
import mcap_writers as mw

FIXTURES = Path(__file__).parents[2] / "fixtures" / "mcap"
OUSTER = FIXTURES / "pointcloudset" / "test.mcap"
TALKER = FIXTURES / "rosbag2" / "talker.mcap"
runner = CliRunner()
#: One xdist worker for the module (``--dist loadgroup``): its fixtures are built once.
pytestmark = pytest.mark.xdist_group("mcap-ingest")


@dataclass(frozen=True)
class Files:
    root: Path
    fox: Path  # the nuScenes converter's layout, Foxglove protobuf, scene-0103
    json: Path  # Foxglove JSON, generic layout, three-link LiDAR chain, cubes in base_link
    ros2: Path  # ROS 2, MarkerArray cubes in base_link
    ros2_det: Path  # ROS 2, Detection3DArray with class ids


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> Files:
    root = tmp_path_factory.mktemp("mcap_files")
    f = Files(root, root / "fox.mcap", root / "drive_json.mcap", root / "drive_ros2.mcap",
              root / "drive_det.mcap")
    mw.write_foxglove_protobuf(f.fox)
    mw.write_foxglove_json(f.json)
    mw.write_ros2(f.ros2)
    mw.write_ros2(f.ros2_det, boxes="detections")
    return f


def _ingest_cli(*args: str) -> Any:
    return runner.invoke(app, ["ingest", "mcap", *args])


def _rows(ds: Dataset, table: str) -> list[dict[str, Any]]:
    return ds.read(table).to_pylist()


def _q(r: dict[str, Any], prefix: str) -> np.ndarray:
    return np.array([r[f"{prefix}_q{a}"] for a in "wxyz"])


def _t(r: dict[str, Any], prefix: str) -> np.ndarray:
    return np.array([r[f"{prefix}_t{a}_m"] for a in "xyz"])


def _same_rotation(a: np.ndarray, b: np.ndarray, tol: float = 1e-9) -> bool:
    return bool(min(np.abs(a - b).max(), np.abs(a + b).max()) < tol)


# -- real fixtures -------------------------------------------------------------------------------
def test_ouster_fixture_is_a_lidar_only_dataset(tmp_path: Path) -> None:
    from mcap.reader import make_reader
    from mcap_ros1.decoder import DecoderFactory

    res = _ingest_cli(str(OUSTER), "--name", "ouster", "--store", str(tmp_path))
    assert res.exit_code == 0, res.output
    ds = Store(tmp_path).open_dataset("ouster")
    assert ds.manifest["kind"] == "mcap" and ds.manifest["counts"] == {
        "scenes": 1, "samples": 2, "sensors": 2, "sweeps": 0, "annotations": 0}
    assert [r["scene_name"] for r in _rows(ds, "scenes")] == ["test"]  # the file stem
    sensors = _rows(ds, "sensors")
    assert {r["channel"] for r in sensors} == {"LIDAR_TOP"}
    # Each cloud as the fixture holds it: every finite point, its x y z intensity ring.
    with OUSTER.open("rb") as f:
        clouds = [m for _, c, _, m in make_reader(f, decoder_factories=[DecoderFactory()])
                  .iter_decoded_messages(topics=["/os1_cloud_node/points"])]
    nan = 0
    for r, msg in zip(sensors, clouds, strict=True):
        assert r["timestamp_us"] == (msg.header.stamp.to_nsec() + 500) // 1000
        dt = np.dtype({"names": ["x", "y", "z", "intensity", "ring"],
                       "formats": ["<f4", "<f4", "<f4", "<f4", "u1"],  # ring: UINT8
                       "offsets": [0, 4, 8, 16, 26], "itemsize": 48})
        raw = np.frombuffer(msg.data, dtype=dt)
        finite = np.isfinite(raw["x"]) & np.isfinite(raw["y"]) & np.isfinite(raw["z"])
        nan += int((~finite).sum())
        pts = np.fromfile(ds.dataroot / r["file_path"], dtype="<f4").reshape(-1, 5)
        assert len(raw) == 131_072 and len(pts) == int(finite.sum())
        for i, name in enumerate(("x", "y", "z", "intensity")):
            assert np.array_equal(pts[:, i], raw[name][finite])
        assert np.array_equal(pts[:, 4], raw["ring"][finite].astype(np.float32))
        # The extrinsic is the static os1_sensor -> os1_lidar link (ego = global = os1_sensor).
        assert _t(r, "sensor").tolist() == [0.0, 0.0, 0.03618]
        assert _q(r, "sensor").tolist() == [0.0, 0.0, 0.0, 1.0]
        assert _t(r, "ego").tolist() == [0.0, 0.0, 0.0]
    warnings = ds.manifest["warnings"]
    assert warnings.get("nan_points_dropped", 0) == nan
    # The LiDAR range images have no calibration: not cameras, a known schema not used (listed,
    # no warning); the Ouster packets are of an unknown schema (skipped and counted).
    source = ds.manifest["sources"][0]
    assert source["unused_channels"]["/img_node/range_image"] == "sensor_msgs/Image"
    assert set(warnings["skipped_channels"]) == {"/os1_node/imu_packets",
                                                 "/os1_node/lidar_packets"}
    assert warnings["unknown_schema_messages"] == {"ouster_ros/PacketMsg": 223}
    # The source's identity (not hashed: the fingerprint covers the dataset's own files).
    assert source["bytes"] == OUSTER.stat().st_size and "sha256" not in source
    assert set(source) >= {"mtime_ns", "summary_crc", "data_section_crc"}
    files = ds.manifest["sensor_files"]
    assert files["count"] == 2
    record = json.loads((ds.path / ".files.json").read_text())["files"]
    for r in sensors:  # the record's digests (computed while writing) are the files'
        assert record[r["file_path"]]["sha256"] == hashlib.sha256(
            (ds.path / r["file_path"]).read_bytes()).hexdigest()
    info = runner.invoke(app, ["info", "ouster", "--store", str(tmp_path), "--json"])
    assert info.exit_code == 0, info.output


def test_talker_is_refused_naming_its_channels(tmp_path: Path) -> None:
    res = _ingest_cli(str(TALKER), "--name", "talker", "--store", str(tmp_path))
    assert res.exit_code == 2
    out = " ".join(res.output.split())
    assert "talker.mcap" in out and "no point cloud or image channel" in out
    assert "/topic (std_msgs/String)" in out and "/rosout (rcl_interfaces/Log)" in out
    assert "Traceback" not in res.output
    assert Store(tmp_path).list_datasets() == []


# -- the nuScenes converter's layout (Foxglove protobuf, written with the Foxglove SDK) ----------
def test_converter_layout(files: Files, tmp_path: Path) -> None:
    w = mw.World(lidar=mw.LIDAR_DIRECT)
    res = _ingest_cli(str(files.fox), "--name", "conv", "--store", str(tmp_path))
    assert res.exit_code == 0, res.output
    ds = Store(tmp_path).open_dataset("conv")
    (scene,) = _rows(ds, "scenes")
    # The scene-info name, so the official splits.
    assert scene["scene_name"] == "scene-0103" and scene["splits"] == ["val", "mini_val"]
    assert scene["location"] == "singapore-onenorth" and scene["nbr_samples"] == 4
    samples = _rows(ds, "samples")
    assert [s["timestamp_us"] for s in samples] == [w.key_ns(k) // 1000 for k in range(4)]
    sensors = _rows(ds, "sensors")
    assert [r["channel"] for r in sensors] == ["LIDAR_TOP", "CAM_FRONT"] * 4
    for k in range(4):
        lidar, cam = sensors[2 * k], sensors[2 * k + 1]
        assert samples[k]["lidar_token"] == lidar["sample_data_token"]
        assert lidar["sample_token"] == cam["sample_token"] == samples[k]["sample_token"]
        # LiDAR: the key-frame pose exactly; its points as written.
        ego = w.ego(w.key_ns(k))
        assert _t(lidar, "ego").tolist() == ego.t.tolist()
        assert _q(lidar, "ego").tolist() == ego.q.tolist()
        assert _t(samples[k], "ego").tolist() == ego.t.tolist()
        np.testing.assert_allclose(_t(lidar, "sensor"), mw.LIDAR_DIRECT.t, atol=1e-12)
        pts = np.fromfile(ds.dataroot / lidar["file_path"], dtype="<f4").reshape(-1, 5)
        assert np.array_equal(pts, w.points_lidar(k))
        assert lidar["file_path"].startswith("samples/LIDAR_TOP/scene-0103__LIDAR_TOP__")
        # Camera: its own capture time, the ego pose interpolated there (exact for this ego),
        # the first one extrapolated; its calibration; its JPEG bytes unchanged.
        assert cam["timestamp_us"] == w.cam_ns(k) // 1000
        truth = w.ego(w.cam_ns(k))
        np.testing.assert_allclose(_t(cam, "ego"), truth.t, atol=1e-9)
        assert _same_rotation(_q(cam, "ego"), truth.q)
        np.testing.assert_allclose(_t(cam, "sensor"), mw.CAMERA.t, atol=1e-12)
        assert _same_rotation(_q(cam, "sensor"), mw.CAMERA.q)
        assert cam["camera_intrinsic"] == list(mw.K)
        assert (cam["width_px"], cam["height_px"]) == (mw.W, mw.H)
        assert (ds.dataroot / cam["file_path"]).read_bytes() == w.image(k)
        assert cam["fileformat"] == "jpg" and cam["modality"] == "camera"
    anns = _rows(ds, "annotations")
    _check_boxes(anns, w, samples)
    warnings = ds.manifest["warnings"]
    assert warnings["unknown_categories"] == {"alien.thing": 1}
    assert warnings["pose_lookups_extrapolated"] == 1  # the first image, before the first pose
    assert ds.manifest["sources"][0]["key_frame_rule"] == "boxes"
    assert ds.manifest["sources"][0]["mapping"]["layout"] == "nuscenes-converter"
    info = runner.invoke(app, ["info", "conv", "--store", str(tmp_path), "--json"])
    assert info.exit_code == 0, info.output
    doc = json.loads(info.stdout)
    assert list(doc["splits"]) == ["val"]  # the primary split


def _check_boxes(anns: list[dict[str, Any]], w: mw.World, samples: list[dict[str, Any]],
                 tol: float = 1e-9) -> None:
    """Annotations against the world: global boxes, classes, tracks, velocities, points."""
    want = [(k, b) for k in range(w.keys) for b in w.boxes(k)]
    assert len(anns) == len(want)
    inst: dict[str, str] = {}
    for a, (k, b) in zip(anns, want, strict=True):
        assert a["sample_token"] == samples[k]["sample_token"]
        np.testing.assert_allclose([a["tx_m"], a["ty_m"], a["tz_m"]], b.centre, atol=tol)
        assert _same_rotation(np.array([a["qw"], a["qx"], a["qy"], a["qz"]]), b.q, tol)
        assert [a["length_m"], a["width_m"], a["height_m"]] == pytest.approx(b.lwh.tolist())
        assert a["num_lidar_pts"] == b.inside and a["num_radar_pts"] == 0
        assert a["visibility_level"] is None and a["attribute_names"] == []
        assert inst.setdefault(b.key, a["instance_token"]) == a["instance_token"]
        cls = {"vehicle.car": "car", "human.pedestrian.adult": "adult"}.get(b.category)
        assert a["class_nuscenes_lt3d"] == cls
        if b.category == "vehicle.car":
            assert (a["vx_m_per_s"], a["vy_m_per_s"]) == pytest.approx((5.0, 0.0), abs=1e-6)
        elif b.category == "human.pedestrian.adult":
            assert (a["vx_m_per_s"], a["vy_m_per_s"]) == pytest.approx((0.0, 0.0), abs=1e-6)
        else:
            assert math.isnan(a["vx_m_per_s"]) and math.isnan(a["vy_m_per_s"])
    assert len(set(inst.values())) == 3
    car = [a for a in anns if a["instance_token"] == inst["c0ff"]]
    assert [a["prev"] for a in car[1:]] == [a["annotation_token"] for a in car[:-1]]
    assert car[0]["prev"] is None and car[-1]["next"] is None


# -- Foxglove JSON: a generic layout, a mapping file, a TF chain, boxes in the ego frame -----------
def test_foxglove_json_chain_and_ego_frame_boxes(files: Files, tmp_path: Path) -> None:
    w = mw.World()
    mapping = tmp_path / "mapping.toml"
    mapping.write_text(
        '[[cameras]]\ntopic = "/sensors/cam_left/image"\n'
        'calibration = "/sensors/cam_left/calibration"\nchannel = "CAM_FRONT_LEFT"\n')
    splits = SplitLists("test", "test", {"val": ("json-drive",)}, {})
    res = ingest_mcap([files.json], tmp_path, name="json", mapping=mapping, splits=splits)
    assert res.scenes == ["json-drive"] and res.counts["annotations"] == 7
    ds = Store(tmp_path).open_dataset("json")
    sensors = _rows(ds, "sensors")
    assert [r["channel"] for r in sensors] == ["LIDAR_TOP", "CAM_FRONT_LEFT"] * 4
    for k in range(4):
        lidar, cam = sensors[2 * k], sensors[2 * k + 1]
        # base_link -> roof -> mount -> lidar: three static links composed.
        np.testing.assert_allclose(_t(lidar, "sensor"), mw.LIDAR_CHAIN.t, atol=1e-12)
        assert _same_rotation(_q(lidar, "sensor"), mw.LIDAR_CHAIN.q, 1e-12)
        truth = w.ego(w.cam_ns(k))
        np.testing.assert_allclose(_t(cam, "ego"), truth.t, atol=1e-9)
        assert _same_rotation(_q(cam, "ego"), truth.q)
        pts = np.fromfile(ds.dataroot / lidar["file_path"], dtype="<f4").reshape(-1, 5)
        assert np.array_equal(pts, w.points_lidar(k))  # the NaN point dropped
    # Cubes given in base_link, transformed to the global frame at their own time.
    _check_boxes(_rows(ds, "annotations"), w, _rows(ds, "samples"))
    assert [r["split"] for r in _rows(ds, "scenes")] == ["val"]
    warn = ds.manifest["warnings"]
    assert warn["out_of_order_messages"] == 3  # the calibrations, written last
    assert warn["nan_points_dropped"] == 4
    assert ds.manifest["sources"][0]["mapping"]["cameras"][0]["channel"] == "CAM_FRONT_LEFT"


def test_chunking_and_indexes_do_not_change_the_tables(tmp_path: Path) -> None:
    """Small lz4 chunks (log-time order across chunks), a file without chunks or indexes, and one
    with chunk but no message indexes (both scanned, read in file order): the same tables as the
    default file."""
    from mcap.writer import CompressionType, IndexType

    cases = {"default": {}, "small": {"chunk_size": 2048, "compression": CompressionType.LZ4},
             "flat": {"use_chunking": False, "index_types": IndexType.NONE,
                      "use_summary_offsets": False, "repeat_channels": False,
                      "repeat_schemas": False},
             # chunk indexes without message indexes: scanned, then read record by record
             "unindexed": {"chunk_size": 4096, "index_types": IndexType.CHUNK}}
    tables = {}
    for name, opts in cases.items():
        path = tmp_path / name / "drive.mcap"  # one file name: the same tokens
        path.parent.mkdir()
        mw.write_foxglove_json(path, **opts)
        res = ingest_mcap([path], tmp_path / "store", name=name)
        assert res.warnings["out_of_order_messages"] == 3, name
        ds = Store(tmp_path / "store").open_dataset(name)
        tables[name] = {t: ds.read(t) for t in ("samples", "sensors", "annotations")}
        assert ds.manifest["sources"][0]["mapping"]["lidar"]["topic"] == "/sensors/lidar/points"
    for name in ("small", "flat", "unindexed"):
        for t, table in tables[name].items():
            # (repr: NaN velocities compare equal)
            assert repr(table.to_pylist()) == repr(tables["default"][t].to_pylist()), (name, t)


# -- ROS 2 --------------------------------------------------------------------------------------
def test_ros2_organised_cloud_markers_and_detections(files: Files, tmp_path: Path) -> None:
    w = mw.World()
    res = ingest_mcap([files.ros2], tmp_path, name="ros2")
    ds = Store(tmp_path).open_dataset("ros2")
    sensors = _rows(ds, "sensors")
    assert [r["channel"] for r in sensors] == ["LIDAR_TOP", "CAM_FRONT"] * 4
    nan = 0
    for k in range(4):
        lidar, cam = sensors[2 * k], sensors[2 * k + 1]
        pts = np.fromfile(ds.dataroot / lidar["file_path"], dtype="<f4").reshape(-1, 5)
        assert np.array_equal(pts, w.points_lidar(k))  # float64 -> float32, padding skipped
        nan += 2 * ((len(pts) + 1) // 2 + 1) - len(pts)
        np.testing.assert_allclose(_t(lidar, "sensor"), mw.LIDAR_CHAIN.t, atol=1e-12)
        truth = w.ego(w.cam_ns(k))
        np.testing.assert_allclose(_t(cam, "ego"), truth.t, atol=1e-9)
        assert _same_rotation(_q(cam, "ego"), truth.q)
        assert cam["camera_intrinsic"] == list(mw.K)
    assert res.warnings["nan_points_dropped"] == nan
    _check_boxes(_rows(ds, "annotations"), w, _rows(ds, "samples"))
    # Detection3DArray: categories from class ids through the mapping's names.
    doc = {"boxes": {"topic": "/detections",
                     "categories": {"1": "vehicle.car", "2": "human.pedestrian.adult"}}}
    res = ingest_mcap([files.ros2_det], tmp_path, name="det", mapping=doc)
    anns = _rows(Store(tmp_path).open_dataset("det"), "annotations")
    assert [a["raw_category"] for a in anns].count("vehicle.car") == 4
    assert res.warnings["unknown_categories"] == {"99": 1}
    det = Store(tmp_path).open_dataset("det")
    _check_boxes(anns, w, _rows(det, "samples"))


def test_rate_rule_with_sweeps(files: Files, tmp_path: Path) -> None:
    doc = {"sweeps": True, "keyframes": {"rule": "rate", "rate_hz": 1.0}}
    res = ingest_mcap([files.ros2], tmp_path, name="rate", mapping=doc)
    # Key frames at 0 and 1 s (samples 0 and 2 of the world); the other messages are sweeps.
    assert res.counts == {"scenes": 1, "samples": 2, "sensors": 4, "sweeps": 4,
                          "annotations": 3}
    ds = Store(tmp_path).open_dataset("rate")
    sweeps = _rows(ds, "sweeps")
    assert all(r["file_path"].startswith("sweeps/") and not r["is_key_frame"] for r in sweeps)
    assert all((ds.dataroot / r["file_path"]).is_file() for r in sweeps)
    assert res.warnings["boxes_not_at_a_key_frame"] == 4  # the boxes of samples 1 and 3
    # Each LiDAR chain links key frames and sweeps in time order.
    lidar = sorted([r for r in _rows(ds, "sensors") + sweeps if r["channel"] == "LIDAR_TOP"],
                   key=lambda r: r["timestamp_us"])
    assert [r["next"] for r in lidar[:-1]] == [r["sample_data_token"] for r in lidar[1:]]


def test_folder_of_files_and_duplicate_scene(files: Files, tmp_path: Path) -> None:
    folder = tmp_path / "logs"
    folder.mkdir()
    shutil.copy(files.ros2, folder / "a.mcap")
    shutil.copy(files.json, folder / "b.mcap")
    res = ingest_mcap([folder], tmp_path / "store", name="two")
    assert res.scenes == ["a", "json-drive"] and res.counts["scenes"] == 2
    ds = Store(tmp_path / "store").open_dataset("two")
    assert len(ds.manifest["sources"]) == 2 and ds.manifest["dataroot"] == "."
    shutil.copy(files.json, folder / "c.mcap")
    with pytest.raises(InputError, match="scene 'json-drive' is also the scene of"):
        ingest_mcap([folder], tmp_path / "store", name="dup")


# -- refused inputs: named, exit 2, nothing committed ---------------------------------------------
def _bad_files(files: Files, root: Path) -> dict[str, tuple[list[str], list[str]]]:
    """Case -> (CLI arguments after the files, what the error must say)."""
    data = files.fox.read_bytes()
    (root / "truncated.mcap").write_bytes(data[: len(data) * 2 // 3])
    corrupt = bytearray(data)
    mid = len(data) // 2
    corrupt[mid:mid + 64] = bytes(64)
    (root / "corrupt.mcap").write_bytes(bytes(corrupt))
    (root / "garbage.mcap").write_bytes(b"not an mcap file at all" * 10)
    mw.write_foxglove_json(root / "orphan.mcap", lidar_parent="sensor_rig")
    mw.write_foxglove_json(root / "unlinked.mcap", link_lidar=False)
    mw.write_foxglove_json(root / "nocalib.mcap", write_calibration=False)
    mw.write_foxglove_json(root / "radar_boxes.mcap", box_frame="radar")
    (root / "absent.toml").write_text('[lidar]\ntopic = "/velodyne_points"\n')
    (root / "cam.toml").write_text('[[cameras]]\ntopic = "/sensors/cam_left/image"\n'
                                   'calibration = "/cam/info"\nchannel = "CAM_LEFT"\n')
    return {
        "truncated": ([str(root / "truncated.mcap")],
                      ["truncated.mcap", "truncated MCAP file", "does not end with the MCAP"]),
        "corrupt": ([str(root / "corrupt.mcap")],
                    ["corrupt.mcap", "cannot read the MCAP file (truncated or corrupt?)"]),
        "not mcap": ([str(root / "garbage.mcap")], ["garbage.mcap", "not an MCAP file"]),
        "lidar topic absent": ([str(files.fox), "--mapping", str(root / "absent.toml")],
                               ["fox.mcap", "'/velodyne_points'", "not in the file",
                                "/lidar_top"]),
        "no path to global": ([str(root / "orphan.mcap")],
                              ["orphan.mcap", "frame 'lidar'", "no path to the global frame "
                               "'map'", "root is 'sensor_rig'"]),
        "unknown sensor frame": ([str(root / "unlinked.mcap")],
                                 ["frame 'lidar'", "is unknown"]),
        "camera without calibration": ([str(root / "nocalib.mcap")],
                                       ["nocalib.mcap", "camera CAM_LEFT "
                                        "(/sensors/cam_left/image) has no calibration",
                                        "has no messages"]),
        "camera calibration topic absent": ([str(files.json), "--mapping",
                                             str(root / "cam.toml")],
                                            ["camera CAM_LEFT", "has no calibration",
                                             "'/cam/info' is not in the file"]),
        "box in an unknown frame": ([str(root / "radar_boxes.mcap")],
                                    ["radar_boxes.mcap", "frame 'radar'",
                                     "box frame, topic /perception/objects", "is unknown"]),
        "talker": ([str(TALKER)], ["talker.mcap", "no point cloud or image channel"]),
    }


def test_bad_inputs_are_refused(files: Files, tmp_path: Path) -> None:
    store = tmp_path / "store"
    for case, (args, say) in _bad_files(files, tmp_path).items():
        res = _ingest_cli(*args, "--name", "bad", "--store", str(store))
        out = " ".join(res.output.split())
        assert res.exit_code == 2, (case, res.output)
        assert "Traceback" not in res.output and out.startswith("error:"), (case, out)
        for s in say:
            assert s in out, (case, s, out)
        assert Store(store).list_datasets() == [], case
        assert not list((store / "datasets").glob(".*staging*")) if (
            store / "datasets").exists() else True


def test_check_reads_everything_and_commits_nothing(files: Files, tmp_path: Path) -> None:
    res = _ingest_cli(str(files.fox), "--name", "chk", "--check", "--store", str(tmp_path))
    assert res.exit_code == 0, res.output
    assert "nothing committed" in res.output and "annotations 7" in res.output
    assert Store(tmp_path).list_datasets() == []


# -- inspect -------------------------------------------------------------------------------------
def test_inspect_json(files: Files, tmp_path: Path) -> None:
    res = runner.invoke(app, ["mcap", "inspect", str(files.fox), "--json"])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert doc["profile"] == "" and doc["indexed"] and doc["scene_name"] == "scene-0103"
    chans = {c["topic"]: c for c in doc["channels"]}
    assert chans["/lidar_top"] == {**chans["/lidar_top"], "schema": "foxglove.PointCloud",
                                   "schema_encoding": "protobuf", "message_encoding": "protobuf",
                                   "messages": 4, "kind": "pointcloud", "role": "lidar LIDAR_TOP",
                                   "frame_id": "lidar_top"}
    assert chans["/cam_front/image_rect_compressed"]["role"] == "camera CAM_FRONT"
    assert chans["/cam_front/camera_info"]["role"] == "calibration CAM_FRONT"
    assert chans["/markers/annotations"]["role"] == "boxes"
    assert chans["/tf"]["role"] == "transforms" and chans["/tf"]["messages"] == 12
    assert doc["time"]["duration_s"] == pytest.approx(1.5)
    links = {(li["parent"], li["child"]): li for li in doc["tf"]["links"]}
    assert set(links) == {("map", "base_link"), ("base_link", "lidar_top"),
                          ("base_link", "cam_front")}
    assert links[("map", "base_link")]["count"] == 4 and doc["tf"]["roots"] == ["map"]
    m = doc["mapping"]
    assert m["layout"] == "nuscenes-converter"
    assert m["frames"] == {"global": "map", "ego": "base_link"}
    assert m["lidar"]["topic"] == "/lidar_top" and m["boxes"]["topic"] == "/markers/annotations"
    assert m["cameras"] == [{"topic": "/cam_front/image_rect_compressed",
                             "calibration": "/cam_front/camera_info", "channel": "CAM_FRONT"}]
    assert doc["key_frames"] == {"rule": "boxes", "count": 4} and doc["problems"] == []
    assert doc["metadata"]["scene-info"]["name"] == "scene-0103"
    # The printed mapping is a mapping file that ingest reads back to the same mapping.
    (tmp_path / "m.toml").write_text(doc["mapping_toml"])
    again = runner.invoke(app, ["mcap", "inspect", str(files.fox), "--json", "--mapping",
                                str(tmp_path / "m.toml")])
    assert json.loads(again.stdout)["mapping"] == m
    # The table view; a file that would be refused says why.
    table = runner.invoke(app, ["mcap", "inspect", str(files.json)])
    assert table.exit_code == 0 and "transform tree" in table.output
    assert "3 message(s) out of log-time order" in table.output
    talker = runner.invoke(app, ["mcap", "inspect", str(TALKER), "--json"])
    assert talker.exit_code == 0
    assert any("no point cloud or image channel" in p
               for p in json.loads(talker.stdout)["problems"])
    bad = runner.invoke(app, ["mcap", "inspect", str(tmp_path / "missing.mcap")])
    assert bad.exit_code == 2 and "cannot open the MCAP file" in bad.output


# -- a benchmark on MCAP files ---------------------------------------------------------------
def test_benchmark_runs_on_an_mcap_source(tmp_path: Path) -> None:
    logs = tmp_path / "logs"
    logs.mkdir()
    mw.write_foxglove_protobuf(logs / "a.mcap", scene="scene-0061")  # mini_train
    mw.write_foxglove_protobuf(logs / "b.mcap", scene="scene-0103")  # mini_val
    config = tmp_path / "mcap.toml"
    config.write_text(f"""
name = "mcap-tiny"
[dataset]
name = "mcap-tiny"
source = {{ kind = "mcap", paths = ["{logs}"] }}
[detectors]
lidar = {{ name = "sim-lidar" }}
[fusion]
methods = ["lidar-only"]
calibrate = []
[evaluation]
presets = ["lt3d"]
[report]
enabled = false
""")
    env = {**os.environ, "LT3D_LOG_LEVEL": "WARNING"}
    cmd = [sys.executable, "-m", "lt3d", "benchmark", str(config), "--store",
           str(tmp_path / "store"), "--no-prefect"]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600,
                          check=False)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "lidar-only" in proc.stdout and "mcap-tiny mini_val" in proc.stdout
    ds = Store(tmp_path / "store").open_dataset("mcap-tiny")
    assert [r["scene_name"] for r in _rows(ds, "scenes")] == ["scene-0061", "scene-0103"]
    # The files' content is part of the ingest key: a changed file is ingested again.
    from lt3d.pipeline.stages import _ingest_inputs

    params = {"dataset": "mcap-tiny", "source": {"kind": "mcap", "paths": [str(logs)]}}
    before = _ingest_inputs(params)
    mw.write_foxglove_protobuf(logs / "b.mcap", scene="scene-0916")
    after = _ingest_inputs(params)
    assert before["files"] != after["files"] and before["source"] == after["source"]

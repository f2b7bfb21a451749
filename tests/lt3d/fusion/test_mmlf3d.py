"""``mmlf-3d``: 2D detections inflated with LiDAR points, matched by BEV centre distance.

The rig: one camera, fx = fy = 100, principal point (50, 40), image 100 x 80, at the origin of
the ego frame (= the global frame) looking along +x (camera z = ego x, camera x = -ego y,
camera y = -ego z); the LiDAR at the ego origin, axes as the ego's. Points on the fronto-parallel
plane x = 10 m project with depth 10; the 2D box [40, 30, 60, 50] (centre pixel (50, 40), on the
optical axis) inflates to (10, 0, 0), the box [60, 30, 80, 50] (centre (70, 40)) to
(10, -2, 0). A 2 x 2 x 2 m LiDAR box at (10, 0, 0) projects to [38.9, 28.9, 61.1, 51.1].
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pytest

from lt3d.detectors.run import run_detector
from lt3d.errors import InputError
from lt3d.fusion import PROVENANCE, fuse, load_preset
from lt3d.fusion.camera3d import camera_3d_as_2d
from lt3d.fusion.inflate import inflate_boxes
from lt3d.fusion.points import read_pcd_bin, read_points
from lt3d.fusion.run import run_fuse
from lt3d.io.ingest.nuscenes import ingest_nuscenes
from lt3d.io.parquet import conform
from lt3d.metrics.run import run_evaluate
from lt3d.synth import generate

K = [100.0, 0.0, 50.0, 0.0, 100.0, 40.0, 0.0, 0.0, 1.0]
MOUNT = (0.5, -0.5, 0.5, -0.5)  # ego_SE3_cam rotation of a camera looking along +x
CAM_R_LIDAR = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
AXIS = [40.0, 30.0, 60.0, 50.0]  # centre pixel on the optical axis
RIGHT = [60.0, 30.0, 80.0, 50.0]  # centre pixel 20 px right: 2 m at 10 m


def plane(x: float = 10.0, y: tuple[float, float] = (-3.0, 1.0), step: float = 0.05
          ) -> np.ndarray:
    """Points on the plane ego x = ``x``, ego y in ``y``, ego z in [-1, 1]."""
    ys = np.arange(y[0], y[1] + 1e-9, step)
    zs = np.arange(-1.0, 1.0 + 1e-9, step)
    yy, zz = np.meshgrid(ys, zs, indexing="ij")
    return np.column_stack([np.full(yy.size, x), yy.ravel(), zz.ravel()])


def lidar(rows: list[dict[str, Any]]) -> pa.Table:
    out: dict[str, list[Any]] = {k: [] for k in (
        "sample_token", "scene_token", "detection_index", "class_name", "score", "tx_m", "ty_m",
        "tz_m", "length_m", "width_m", "height_m", "qw", "qx", "qy", "qz", "vx_m_per_s",
        "vy_m_per_s", "attribute_name", "logit")}
    counts: dict[str, int] = {}
    for r in rows:
        s = r.get("sample", "s0")
        out["sample_token"].append(s)
        out["scene_token"].append("scene")
        out["detection_index"].append(counts.get(s, 0))
        counts[s] = counts.get(s, 0) + 1
        out["class_name"].append(r["cls"])
        out["score"].append(r["score"])
        for k, v in (("tx_m", r.get("x", 10.0)), ("ty_m", r.get("y", 0.0)), ("tz_m", 0.0),
                     ("length_m", 2.0), ("width_m", 2.0), ("height_m", 2.0), ("qw", 1.0),
                     ("qx", 0.0), ("qy", 0.0), ("qz", 0.0), ("vx_m_per_s", 0.0),
                     ("vy_m_per_s", 0.0)):
            out[k].append(v)
        out["attribute_name"].append(None)
        out["logit"].append(None)
    return conform(pa.table(out), "detections_3d")


def dets2d(rows: list[dict[str, Any]]) -> pa.Table:
    out: dict[str, list[Any]] = {k: [] for k in (
        "sample_token", "scene_token", "sample_data_token", "channel", "detection_index",
        "class_name", "score", "x1_px", "y1_px", "x2_px", "y2_px", "logit")}
    for i, r in enumerate(rows):
        s = r.get("sample", "s0")
        out["sample_token"].append(s)
        out["scene_token"].append("scene")
        out["sample_data_token"].append(f"{s}/CAM_FRONT")
        out["channel"].append("CAM_FRONT")
        out["detection_index"].append(i)
        out["class_name"].append(r["cls"])
        out["score"].append(r["score"])
        for k, v in zip(("x1_px", "y1_px", "x2_px", "y2_px"), r["box"], strict=True):
            out[k].append(float(v))
        out["logit"].append(None)
    return conform(pa.table(out), "detections_2d")


def sensors(samples: list[str], with_lidar: bool = True, cam_ego_x: float = 0.0,
            lidar_z: float = 0.0) -> pa.Table:
    """A CAM_FRONT row (ego at global x = ``cam_ego_x``) and a LIDAR_TOP row (ego at the
    origin, the sensor ``lidar_z`` above it) per sample."""
    out: dict[str, list[Any]] = {k: [] for k in (
        "sample_token", "sample_data_token", "channel", "camera_intrinsic", "width_px",
        "height_px")}
    for p in ("ego", "sensor"):
        for a in ("tx_m", "ty_m", "tz_m", "qw", "qx", "qy", "qz"):
            out[f"{p}_{a}"] = []
    for s in samples:
        for ch in ("CAM_FRONT", "LIDAR_TOP") if with_lidar else ("CAM_FRONT",):
            cam = ch != "LIDAR_TOP"
            out["sample_token"].append(s)
            out["sample_data_token"].append(f"{s}/{ch}")
            out["channel"].append(ch)
            out["camera_intrinsic"].append(K if cam else None)
            out["width_px"].append(100 if cam else None)
            out["height_px"].append(80 if cam else None)
            for p, q in (("ego", (1.0, 0.0, 0.0, 0.0)),
                         ("sensor", MOUNT if cam else (1.0, 0.0, 0.0, 0.0))):
                shift = {("ego", True): (cam_ego_x, 0.0, 0.0),
                         ("sensor", False): (0.0, 0.0, lidar_z)}.get((p, cam), (0.0, 0.0, 0.0))
                for a, v in zip(("tx_m", "ty_m", "tz_m"), shift, strict=True):
                    out[f"{p}_{a}"].append(v)
                for a, v in zip(("qw", "qx", "qy", "qz"), q, strict=True):
                    out[f"{p}_{a}"].append(v)
    types = {"camera_intrinsic": pa.list_(pa.float64(), 9), "width_px": pa.int32(),
             "height_px": pa.int32()}
    return pa.table({k: pa.array(v, type=types.get(k)) for k, v in out.items()})


def run3d(lid: pa.Table, d2: pa.Table, points: Any = None, **kw: Any
          ) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    samples = sorted(set(lid.column("sample_token").to_pylist()) | {"s0"})
    pts = {"s0": plane()} if points is None else points
    res = fuse(kw.pop("method", "mmlf-3d"), lid, d2, None, kw.pop("sensors", sensors(samples)),
               kw.pop("params", None), points=pts, det_centers=kw.pop("det_centers", None))
    assert res.provenance.schema.equals(PROVENANCE, check_metadata=False)
    det, prov = res.detections.to_pylist(), res.provenance.to_pylist()
    for r in det:
        assert math.isfinite(r["score"])
    return det, prov


def test_preset() -> None:
    p = load_preset("mmlf-3d")
    assert p.match_mode == "center_3d" and p.needs_points
    assert (p.center_dist_m, p.depth_statistic, p.min_points, p.w) == (2.0, "median", 3, 0.4)
    assert not load_preset("mmlf").needs_points
    assert "match_mode" not in load_preset("mmlf").as_dict()  # old presets' hashes unchanged


def test_inflated_centre_is_exact() -> None:
    pts = plane()
    inf = inflate_boxes(pts, np.array([0, len(pts)]), np.array([0]), CAM_R_LIDAR[None],
                        np.zeros((1, 3)), np.array(K).reshape(1, 3, 3), np.array([0, 0, 0]),
                        np.array([AXIS, RIGHT, [0.0, 0.0, 1.0, 1.0]]), near_m=0.1,
                        min_points=3)
    assert inf.depth_m[:2] == pytest.approx([10.0, 10.0], abs=1e-12)
    assert inf.n_points[0] > 100 and inf.n_points[2] == 0
    # Camera frame: (0, 0, 10) and (2, 0, 10); the box without points is not inflated.
    assert inf.center_cam[:2] == pytest.approx(np.array([[0, 0, 10], [2, 0, 10]]), abs=1e-12)
    assert np.isnan(inf.center_cam[2]).all()


def test_inflate_mean_and_near_plane() -> None:
    off = np.array([[0.0, 0.1, 0.1], [0.0, -0.1, 0.0], [0.0, 0.0, -0.1]])
    # Depths 8, 8, 8, 20, 20.
    pts = np.vstack([off + np.array([8.0, 0, 0]), off[:2] + np.array([20.0, 0, 0])])
    for statistic, want in (("mean", 12.8), ("median", 8.0)):
        inf = inflate_boxes(pts, np.array([0, len(pts)]), np.array([0]), CAM_R_LIDAR[None],
                            np.zeros((1, 3)), np.array(K).reshape(1, 3, 3), np.array([0]),
                            np.array([AXIS]), near_m=0.1, statistic=statistic)
        assert inf.n_points[0] == 5
        assert inf.depth_m[0] == pytest.approx(want, abs=1e-12)
    behind = inflate_boxes(-pts, np.array([0, len(pts)]), np.array([0]), CAM_R_LIDAR[None],
                           np.zeros((1, 3)), np.array(K).reshape(1, 3, 3), np.array([0]),
                           np.array([AXIS]), near_m=0.1)
    assert behind.n_points[0] == 0 and np.isnan(behind.depth_m[0])
    with pytest.raises(ValueError, match="statistic"):
        inflate_boxes(pts, np.array([0, len(pts)]), np.array([0]), CAM_R_LIDAR[None],
                      np.zeros((1, 3)), np.array(K).reshape(1, 3, 3), np.array([0]),
                      np.array([AXIS]), near_m=0.1, statistic="mode")


def test_match_and_fusion_rules() -> None:
    lid = lidar([{"cls": "car", "score": 0.6}, {"cls": "truck", "score": 0.5, "y": -2.0}])
    d2 = dets2d([{"cls": "car", "score": 0.8, "box": AXIS},
                 {"cls": "bus", "score": 0.7, "box": RIGHT}])
    det, prov = run3d(lid, d2)
    lg = math.log
    fused = 1 / (1 + math.exp(-(lg(0.8 / 0.2) + lg(0.6 / 0.4) - lg(0.1 / 0.9))))
    assert det[0]["class_name"] == "car" and det[0]["score"] == pytest.approx(fused, abs=1e-12)
    assert prov[0]["source"] == "fused" and prov[0]["camera_detection_index"] == 0
    assert prov[0]["center_dist_m"] == pytest.approx(0.0, abs=1e-9) and prov[0]["iou"] is None
    assert prov[0]["channel"] == "CAM_FRONT"
    # Class mismatch: the 2D class and its (calibrated, tau = 1) score, the LiDAR box.
    assert det[1]["class_name"] == "bus" and det[1]["score"] == pytest.approx(0.7, abs=1e-12)
    assert prov[1]["source"] == "relabelled" and det[1]["ty_m"] == -2.0
    # The same pair under mmlf (image-plane IoU: the boxes overlap well) gives the same scores.
    d2_iou = dets2d([{"cls": "car", "score": 0.8, "box": [350 / 9, 260 / 9, 550 / 9, 460 / 9]}])
    det_2d, _ = run3d(lidar([{"cls": "car", "score": 0.6}]), d2_iou, method="mmlf")
    assert det_2d[0]["score"] == pytest.approx(det[0]["score"], abs=1e-12)


def test_pose_chain_per_sensor_timestamp() -> None:
    """The camera fired when the ego was 1 m further on; the LiDAR sits 1.8 m above the ego."""
    pts = plane() - np.array([0.0, 0.0, 1.8])  # the plane x = 10 (ego), in the LiDAR frame
    # In the camera (at global x = 1) the plane is at depth 9, the box centre ray hits (10, 0, 0)
    # global = (10, 0, 0) in the LiDAR key frame's ego frame: the LiDAR box there matches.
    _, prov = run3d(lidar([{"cls": "car", "score": 0.6}]),
                    dets2d([{"cls": "car", "score": 0.8, "box": [42.0, 33.0, 58.0, 47.0]}]),
                    points={"s0": pts}, sensors=sensors(["s0"], cam_ego_x=1.0, lidar_z=1.8))
    assert prov[0]["source"] == "fused"
    assert prov[0]["center_dist_m"] == pytest.approx(0.0, abs=1e-9)


def test_camera_3d_boxes_as_2d_and_centres() -> None:
    cam3 = lidar([{"cls": "car", "score": 0.7}, {"cls": "car", "score": 0.7, "x": -10.0}])
    as2d = camera_3d_as_2d(cam3, sensors(["s0"]))
    rows = as2d.detections.to_pylist()
    assert len(rows) == 1  # the box behind the camera projects nowhere
    assert [rows[0][k] for k in ("x1_px", "y1_px", "x2_px", "y2_px")] == pytest.approx(
        [350 / 9, 260 / 9, 550 / 9, 460 / 9], abs=1e-9)
    assert rows[0]["channel"] == "CAM_FRONT" and rows[0]["detection_index"] == 0
    assert as2d.centers == pytest.approx(np.array([[10.0, 0.0, 0.0]]))
    lid = lidar([{"cls": "car", "score": 0.6, "x": 11.0}])
    _, prov = run3d(lid, as2d.detections, points={}, det_centers=as2d.centers)
    assert prov[0]["source"] == "fused"
    assert prov[0]["center_dist_m"] == pytest.approx(1.0, abs=1e-9)
    with pytest.raises(InputError, match="det_centers"):
        run3d(lid, as2d.detections, points={}, det_centers=np.zeros((2, 3)))


@pytest.mark.parametrize(("dx", "matched"), [(1.99, True), (2.01, False)])
def test_distance_threshold(dx: float, matched: bool) -> None:
    det, prov = run3d(lidar([{"cls": "car", "score": 0.6, "x": 10.0 + dx}]),
                      dets2d([{"cls": "car", "score": 0.8, "box": AXIS}]))
    if matched:
        assert prov[0]["source"] == "fused"
        assert prov[0]["center_dist_m"] == pytest.approx(dx, abs=1e-9)
    else:
        assert prov[0]["source"] == "unmatched_lidar" and prov[0]["center_dist_m"] is None
        assert det[0]["score"] == pytest.approx(0.6 * 0.4, abs=1e-15)


def test_one_to_one() -> None:
    lid = lidar([{"cls": "car", "score": 0.6, "x": 11.2}, {"cls": "car", "score": 0.5, "x": 10.5}])
    _, prov = run3d(lid, dets2d([{"cls": "car", "score": 0.8, "box": AXIS}]))
    assert [p["source"] for p in prov] == ["unmatched_lidar", "fused"]  # the nearer one
    assert prov[1]["center_dist_m"] == pytest.approx(0.5, abs=1e-9)


def test_too_few_points_never_match() -> None:
    pts = np.array([[10.0, 0.0, 0.0], [10.0, 0.1, 0.1]])  # 2 points < min_points = 3
    _, prov = run3d(lidar([{"cls": "car", "score": 0.6}]),
                    dets2d([{"cls": "car", "score": 0.8, "box": AXIS}]), points={"s0": pts})
    assert prov[0]["source"] == "unmatched_lidar"
    _, prov = run3d(lidar([{"cls": "car", "score": 0.6}]),
                      dets2d([{"cls": "car", "score": 0.8, "box": AXIS}]), points={"s0": pts},
                      params={"min_points": 2})
    assert prov[0]["source"] == "fused"


def test_points_callable_and_empty_inputs() -> None:
    det, prov = run3d(lidar([{"cls": "car", "score": 0.6}]),
                      dets2d([{"cls": "car", "score": 0.8, "box": AXIS}]),
                      points=lambda token: plane())
    assert prov[0]["source"] == "fused"
    # No 2D detection: no point is needed; a box in view is unmatched.
    det, prov = run3d(lidar([{"cls": "car", "score": 0.6}]), dets2d([]), points={})
    assert prov[0]["source"] == "unmatched_lidar"
    det, prov = run3d(lidar([]), dets2d([{"cls": "car", "score": 0.8, "box": AXIS}]), points={})
    assert det == [] and prov == []
    det, prov = run3d(lidar([{"cls": "car", "score": 0.6}]),
                      dets2d([{"cls": "car", "score": 0.8, "box": AXIS}]),
                      points={"s0": np.zeros((0, 3))})
    assert prov[0]["source"] == "unmatched_lidar"


def test_bad_inputs() -> None:
    lid = lidar([{"cls": "car", "score": 0.6}])
    d2 = dets2d([{"cls": "car", "score": 0.8, "box": AXIS}])
    with pytest.raises(InputError, match="LIDAR_TOP") as e:
        run3d(lid, d2, sensors=sensors(["s0"], with_lidar=False))
    assert e.value.record == "s0" and e.value.file == "sensors"
    with pytest.raises(InputError, match="points") as e:
        run3d(lid, d2, points={"other": plane()})
    assert e.value.record == "s0"
    with pytest.raises(InputError, match="finite"):
        run3d(lid, d2, points={"s0": np.full((4, 3), np.nan)})
    with pytest.raises(InputError, match="needs"):
        fuse("mmlf-3d", lid, d2, None, sensors(["s0"]))


def test_read_pcd_bin(tmp_path: Path) -> None:
    good = tmp_path / "a.pcd.bin"
    table = np.arange(20, dtype=np.float32).reshape(4, 5)
    good.write_bytes(table.tobytes())
    assert read_pcd_bin(good) == pytest.approx(table[:, :3].astype(np.float64))
    bad = tmp_path / "b.pcd.bin"
    bad.write_bytes(np.zeros(7, dtype=np.float32).tobytes())
    with pytest.raises(InputError, match="5 float32") as e:
        read_pcd_bin(bad, record="s0")
    assert e.value.record == "s0" and e.value.file == str(bad)
    with pytest.raises(InputError, match="cannot read"):
        read_pcd_bin(tmp_path / "missing.pcd.bin")


def test_read_points_by_encoding(tmp_path: Path) -> None:
    """An AV2 sweep (``.feather``, float16 x, y, z in the ego frame) is read by its suffix."""
    import pyarrow.feather as feather

    xyz = np.array([[1.5, -2.25, 0.5], [10.0, 3.0, -1.0]], dtype=np.float16)
    feather.write_feather(pa.table({"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2],
                                    "intensity": np.array([3, 4], dtype=np.uint8)}),
                          tmp_path / "315.feather")
    assert read_points(tmp_path / "315.feather") == pytest.approx(xyz.astype(np.float64))
    nusc = tmp_path / "a.pcd.bin"
    nusc.write_bytes(np.arange(10, dtype=np.float32).tobytes())
    assert read_points(nusc) == pytest.approx(np.array([[0.0, 1.0, 2.0], [5.0, 6.0, 7.0]]))
    (tmp_path / "bad.feather").write_bytes(b"not arrow")
    with pytest.raises(InputError, match="AV2 sweep feather") as e:
        read_points(tmp_path / "bad.feather", record="s1")
    assert e.value.record == "s1"


SPLIT = "mini_val"


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    tmp = tmp_path_factory.mktemp("mmlf3d_world")
    summary = generate(tmp / "world", scenes=10, samples_per_scene=4, seed=3)
    store = tmp / "store"
    ingest_nuscenes(tmp / "world", summary["version"], store, name="synth")
    keys = {
        name: run_detector(f"sim-{name}", "synth", SPLIT, store).key
        for name in ("lidar", "camera-2d")
    }
    return {"store": str(store), **keys}


def _groups(key: str, store: str) -> dict[str, float]:
    s = run_evaluate(key, "synth", SPLIT, "lt3d", None, store).summary
    return {g: float(s["groups"][g]["LCA0"]) for g in ("All", "Many", "Medium", "Few")}


def test_synthetic_world_end_to_end(world: dict[str, str]) -> None:
    """mmlf-3d runs through ``run_fuse`` (cached on a rerun) and is finite."""
    store = world["store"]
    fused = run_fuse("mmlf-3d", "synth", SPLIT, world["lidar"], world["camera-2d"], store)
    assert fused.status == "computed"
    again = run_fuse("mmlf-3d", "synth", SPLIT, world["lidar"], world["camera-2d"], store)
    assert again.key == fused.key and again.status == "cached"
    got = _groups(fused.key, store)
    assert all(math.isfinite(v) and 0 <= v <= 1 for v in got.values())


@pytest.mark.xfail(strict=True, reason=(
    "fails deterministically (seeded world and detectors): mmlf-3d Few 46.8 < lidar-only 55.7; "
    "observed on this world (seed 3, mini_val), lt3d preset, All/Many/Medium/Few mAP: "
    "lidar-only 55.3/54.6/55.4/55.7, mmlf 60.3/57.1/55.6/68.3, mmlf-3d 50.2/52.4/51.7/46.8; "
    "the median surface depth puts inflated centres of large objects ~half their length in "
    "front (cars 1-2.4 m, buses ~5 m), and class-agnostic centre matching relabels boxes with "
    "a neighbour's 2D class"))
def test_synthetic_world_mmlf3d_beats_lidar_only_on_few(world: dict[str, str]) -> None:
    store = world["store"]
    fused = run_fuse("mmlf-3d", "synth", SPLIT, world["lidar"], world["camera-2d"], store)
    assert _groups(fused.key, store)["Few"] > _groups(world["lidar"], store)["Few"]

"""MCAP files for the ingest tests, written with the official libraries, and their exact truth.

One small world (:class:`World`): an ego driving at constant velocity and yaw rate, so that the
lerp + slerp of two of its poses is its exact pose in between (and extrapolation along a segment
exact too); a car moving at 5 m/s, a pedestrian standing in two key frames, an unknown thing seen
once; LiDAR points placed inside the boxes (7 per car, 3 per pedestrian), points far from every
box, and NaN points. Writers:

* :func:`write_foxglove_protobuf`: the nuScenes converter's layout (shared spec mcap.md §4) with
  the Foxglove SDK (``foxglove-sdk``): ``/tf`` FrameTransform ``map -> base_link`` at key frames
  only and ``base_link -> lidar_top / cam_front`` once per sample, ``/lidar_top`` PointCloud
  (x, y, z, intensity, ring float32, stride 20), ``/cam_front/image_rect_compressed``,
  ``/cam_front/camera_info``, ``/markers/annotations`` SceneUpdate in ``map`` (ids of 4
  characters, metadata ``category``), metadata ``scene-info``;
* :func:`write_foxglove_json`: Foxglove schemas in JSON encoding with the ``mcap`` writer, a
  generic layout, a LiDAR behind a chain of three static links (base_link -> roof -> mount ->
  lidar) in a packed layout of mixed types, cubes in the ego frame, calibrations written last
  (out of log-time order);
* :func:`write_ros2`: ROS 2 CDR with ``mcap-ros2-support``: ``/tf`` + ``/tf_static``
  TFMessage, an organised PointCloud2 (2 rows, padded, NaN points, float64 coordinates),
  CompressedImage + CameraInfo, MarkerArray cubes in the ego frame or Detection3DArray boxes.
"""

from __future__ import annotations

import base64
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

T0_NS = 1_532_402_927_647_951_000
DT_NS = 500_000_000
KEYS = 4
CAM_OFFSET_NS = -40_000_000  # each image is captured 40 ms before its LiDAR key frame
P0 = np.array([100.0, 200.0, 0.5])
V = np.array([8.0, 1.5, 0.0])
YAW0, YAW_RATE = 0.3, 0.2
CAR_V = np.array([5.0, 0.0, 0.0])
SCENE = "scene-0103"  # an official nuScenes scene (in val and mini_val)


def quat_yaw(yaw: float) -> np.ndarray:
    return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw])


def rotmat(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


@dataclass(frozen=True)
class Pose:
    q: np.ndarray  # w, x, y, z
    t: np.ndarray

    def __mul__(self, other: Pose) -> Pose:
        return Pose(quat_mul(self.q, other.q), self.t + rotmat(self.q) @ other.t)

    def inverse(self) -> Pose:
        qi = self.q * np.array([1.0, -1.0, -1.0, -1.0])
        return Pose(qi, -(rotmat(qi) @ self.t))

    def apply(self, p: np.ndarray) -> np.ndarray:
        return p @ rotmat(self.q).T + self.t


# Static links (child pose in parent): the LiDAR behind three links, the camera behind one.
ROOF = Pose(quat_yaw(0.0), np.array([0.5, 0.0, 1.5]))
MOUNT = Pose(np.array([math.cos(0.025), 0.0, math.sin(0.025), 0.0]), np.array([0.2, 0.0, 0.1]))
LIDAR_ON_MOUNT = Pose(quat_yaw(math.pi / 2), np.array([0.0, 0.0, 0.2]))
LIDAR_CHAIN = ROOF * MOUNT * LIDAR_ON_MOUNT  # base_link -> lidar (three links)
LIDAR_DIRECT = Pose(quat_yaw(math.pi / 2), np.array([0.94, 0.0, 1.84]))  # converter layout
CAMERA = Pose(np.array([0.5, -0.5, 0.5, -0.5]), np.array([1.70, 0.016, 1.51]))  # optical frame
K = (500.0, 0.0, 320.0, 0.0, 500.0, 240.0, 0.0, 0.0, 1.0)
W, H = 640, 480


@dataclass(frozen=True)
class Box:
    key: str
    category: str
    centre: np.ndarray
    q: np.ndarray
    lwh: np.ndarray
    inside: int  # LiDAR points placed inside


@dataclass
class World:
    """The truth of every file (module docstring)."""

    keys: int = KEYS
    lidar: Pose = field(default_factory=lambda: LIDAR_CHAIN)

    def key_ns(self, k: int) -> int:
        return T0_NS + k * DT_NS

    def cam_ns(self, k: int) -> int:
        return self.key_ns(k) + CAM_OFFSET_NS

    def ego(self, t_ns: int) -> Pose:
        s = (t_ns - T0_NS) * 1e-9
        return Pose(quat_yaw(YAW0 + YAW_RATE * s), P0 + V * s)

    def boxes(self, k: int) -> list[Box]:
        s = k * DT_NS * 1e-9
        out = [Box("c0ff", "vehicle.car", np.array([110.0, 205.0, 1.0]) + CAR_V * s,
                   quat_yaw(0.1), np.array([4.5, 1.9, 1.6]), 7)]
        if k in (1, 2):
            out.append(Box("ab12", "human.pedestrian.adult", np.array([104.0, 198.0, 0.9]),
                           quat_yaw(-0.4), np.array([0.7, 0.6, 1.7]), 3))
        if k == 3:
            out.append(Box("zz99", "alien.thing", np.array([90.0, 190.0, 1.0]), quat_yaw(0.0),
                           np.array([1.0, 1.0, 1.0]), 0))
        return out

    def points_global(self, k: int) -> np.ndarray:
        rng = np.random.default_rng(k)
        pts = []
        for b in self.boxes(k):
            local = rng.uniform(-0.3, 0.3, size=(b.inside, 3)) * b.lwh
            pts.append(local @ rotmat(b.q).T + b.centre)
        ego = self.ego(self.key_ns(k))
        far = rng.uniform(-1, 1, size=(20, 3)) * np.array([5.0, 5.0, 0.2]) + np.array(
            [0.0, 0.0, -3.0])
        pts.append(ego.apply(far))  # under the road, far from every box
        return np.concatenate(pts)

    def points_lidar(self, k: int) -> np.ndarray:
        """(N, 5) float32 points in the LiDAR frame, no NaN."""
        g = self.ego(self.key_ns(k)) * self.lidar
        xyz = g.inverse().apply(self.points_global(k))
        out = np.zeros((len(xyz), 5), dtype=np.float32)
        out[:, :3] = xyz
        out[:, 3] = np.arange(len(xyz)) % 255
        out[:, 4] = np.arange(len(xyz)) % 32
        return out

    def image(self, k: int) -> bytes:
        img = np.full((H, W, 3), 40 + 30 * k, dtype=np.uint8)
        cv2.rectangle(img, (100 + 10 * k, 100), (200 + 10 * k, 220), (0, 200, 255), -1)
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])
        assert ok
        return buf.tobytes()


def _xyzw(q: np.ndarray) -> dict[str, float]:
    return {"x": float(q[1]), "y": float(q[2]), "z": float(q[3]), "w": float(q[0])}


def _xyz(t: np.ndarray) -> dict[str, float]:
    return {"x": float(t[0]), "y": float(t[1]), "z": float(t[2])}


# -- Foxglove protobuf (the converter's layout), with the Foxglove SDK ---------------------------
def write_foxglove_protobuf(path: Path, world: World | None = None, *, scene: str = SCENE,
                            truncate_tf: bool = False) -> World:
    import foxglove
    from foxglove import Context
    from foxglove.channels import (
        CameraCalibrationChannel,
        CompressedImageChannel,
        FrameTransformChannel,
        PointCloudChannel,
        SceneUpdateChannel,
    )
    from foxglove.messages import (
        CameraCalibration,
        CompressedImage,
        CubePrimitive,
        FrameTransform,
        KeyValuePair,
        PackedElementField,
        PackedElementFieldNumericType,
        PointCloud,
        Quaternion,
        SceneEntity,
        SceneUpdate,
        Timestamp,
        Vector3,
    )
    from foxglove.messages import Pose as FPose

    w = world or World(lidar=LIDAR_DIRECT)

    def ts(ns: int) -> Timestamp:
        return Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)

    def tf(ns: int, parent: str, child: str, p: Pose) -> FrameTransform:
        return FrameTransform(timestamp=ts(ns), parent_frame_id=parent, child_frame_id=child,
                              translation=Vector3(**_xyz(p.t)),
                              rotation=Quaternion(**_xyzw(p.q)))

    ctx = Context()
    writer = foxglove.open_mcap(path, allow_overwrite=True, context=ctx)
    tf_ch = FrameTransformChannel("/tf", context=ctx)
    pc_ch = PointCloudChannel("/lidar_top", context=ctx)
    img_ch = CompressedImageChannel("/cam_front/image_rect_compressed", context=ctx)
    cal_ch = CameraCalibrationChannel("/cam_front/camera_info", context=ctx)
    box_ch = SceneUpdateChannel("/markers/annotations", context=ctx)
    fields = [PackedElementField(name=n, offset=4 * i, type=PackedElementFieldNumericType.Float32)
              for i, n in enumerate(("x", "y", "z", "intensity", "ring"))]
    for k in range(w.keys):
        t = w.key_ns(k)
        if not (truncate_tf and k == w.keys - 1):
            tf_ch.log(tf(t, "map", "base_link", w.ego(t)), log_time=t)
        tf_ch.log(tf(t, "base_link", "lidar_top", w.lidar), log_time=t)
        tf_ch.log(tf(t, "base_link", "cam_front", CAMERA), log_time=t)
        pc_ch.log(PointCloud(timestamp=ts(t), frame_id="lidar_top", point_stride=20,
                             fields=fields, data=w.points_lidar(k).tobytes()), log_time=t)
        img_ch.log(CompressedImage(timestamp=ts(w.cam_ns(k)), frame_id="cam_front",
                                   data=w.image(k), format="jpeg"), log_time=t)
        cal_ch.log(CameraCalibration(
            timestamp=ts(w.cam_ns(k)), frame_id="cam_front", width=W, height=H,
            distortion_model="", D=[], K=list(K), R=[1, 0, 0, 0, 1, 0, 0, 0, 1],
            P=[K[0], K[1], K[2], 0, K[3], K[4], K[5], 0, K[6], K[7], K[8], 0]), log_time=t)
        ents = []
        for b in w.boxes(k):
            ents.append(SceneEntity(
                timestamp=ts(t), frame_id="map", id=b.key,
                metadata=[KeyValuePair(key="category", value=b.category)],
                cubes=[CubePrimitive(pose=FPose(position=Vector3(**_xyz(b.centre)),
                                                orientation=Quaternion(**_xyzw(b.q))),
                                     size=Vector3(**_xyz(b.lwh)))]))
        box_ch.log(SceneUpdate(entities=ents), log_time=t)
    writer.write_metadata("scene-info", {"name": scene, "description": "ingest test scene",
                                         "location": "singapore-onenorth", "vehicle": "n015",
                                         "date_captured": "2018-07-24"})
    writer.close()
    return w


# -- Foxglove JSON, generic layout, with the mcap writer ----------------------------------------
_JSON_SCHEMA = b'{"type": "object"}'


def write_foxglove_json(path: Path, world: World | None = None, *, box_frame: str = "base_link",
                        lidar_frame: str = "lidar", write_calibration: bool = True,
                        link_lidar: bool = True, lidar_parent: str = "mount",
                        **writer_options: Any) -> World:
    from mcap.writer import Writer

    w = world or World()
    with path.open("wb") as f:
        writer = Writer(f, **writer_options)
        writer.start(profile="", library="lt3d-tests")
        chans: dict[str, int] = {}
        for topic, schema in (("/tf", "foxglove.FrameTransforms"),
                              ("/sensors/lidar/points", "foxglove.PointCloud"),
                              ("/sensors/cam_left/image", "foxglove.CompressedImage"),
                              ("/sensors/cam_left/calibration", "foxglove.CameraCalibration"),
                              ("/perception/objects", "foxglove.SceneUpdate")):
            sid = writer.register_schema(schema, "jsonschema", _JSON_SCHEMA)
            chans[topic] = writer.register_channel(topic, "json", sid)

        def put(topic: str, doc: dict[str, Any], t: int) -> None:
            writer.add_message(chans[topic], log_time=t, publish_time=t,
                               data=json.dumps(doc).encode())

        def stamp(ns: int) -> dict[str, int]:
            return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}

        def tf(ns: int, parent: str, child: str, p: Pose) -> dict[str, Any]:
            return {"timestamp": stamp(ns), "parent_frame_id": parent, "child_frame_id": child,
                    "translation": _xyz(p.t), "rotation": _xyzw(p.q)}

        statics = [tf(T0_NS, "base_link", "roof", ROOF), tf(T0_NS, "roof", "mount", MOUNT),
                   tf(T0_NS, "base_link", "cam_left", CAMERA)]
        if link_lidar:
            statics.append(tf(T0_NS, lidar_parent, lidar_frame, LIDAR_ON_MOUNT))
        put("/tf", {"transforms": statics}, T0_NS)
        # A packed layout of mixed types: x, y, z float32, intensity uint8, ring uint16,
        # stride 16.
        fields = [{"name": "x", "offset": 0, "type": 7}, {"name": "y", "offset": 4, "type": 7},
                  {"name": "z", "offset": 8, "type": 7},
                  {"name": "intensity", "offset": 12, "type": 1},
                  {"name": "ring", "offset": 14, "type": 3}]
        dt = np.dtype({"names": ["x", "y", "z", "intensity", "ring"],
                       "formats": ["<f4", "<f4", "<f4", "u1", "<u2"],
                       "offsets": [0, 4, 8, 12, 14], "itemsize": 16})
        for k in range(w.keys):
            t = w.key_ns(k)
            put("/tf", {"transforms": [tf(t, "map", "base_link", w.ego(t))]}, t)
            pts = w.points_lidar(k)
            rec = np.zeros(len(pts) + 1, dtype=dt)
            for i, n in enumerate(("x", "y", "z")):
                rec[n][:-1] = pts[:, i]
            rec["x"][-1] = np.nan  # one NaN point per cloud
            rec["intensity"][:-1] = pts[:, 3]
            rec["ring"][:-1] = pts[:, 4]
            put("/sensors/lidar/points", {
                "timestamp": stamp(t), "frame_id": lidar_frame, "point_stride": 16,
                "fields": fields, "data": base64.b64encode(rec.tobytes()).decode(),
                "pose": {"position": {"x": 0, "y": 0, "z": 0},
                         "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}}}, t)
            put("/sensors/cam_left/image", {
                "timestamp": stamp(w.cam_ns(k)), "frame_id": "cam_left", "format": "jpeg",
                "data": base64.b64encode(w.image(k)).decode()}, t)
            ego = w.ego(t)
            ents = []
            for b in w.boxes(k):
                local = ego.inverse() * Pose(b.q, b.centre) if box_frame == "base_link" \
                    else Pose(b.q, b.centre)
                ents.append({"timestamp": stamp(t), "frame_id": box_frame, "id": b.key,
                             "metadata": [{"key": "category", "value": b.category}],
                             "cubes": [{"pose": {"position": _xyz(local.t),
                                                 "orientation": _xyzw(local.q)},
                                        "size": _xyz(b.lwh)}]})
            put("/perception/objects", {"entities": ents, "deletions": []}, t)
        if write_calibration:  # last: out of log-time order
            for k in range(w.keys):
                put("/sensors/cam_left/calibration", {
                    "timestamp": stamp(w.cam_ns(k)), "frame_id": "cam_left", "width": W,
                    "height": H, "distortion_model": "", "D": [], "K": list(K),
                    "R": [1, 0, 0, 0, 1, 0, 0, 0, 1], "P": [0.0] * 12}, w.key_ns(k))
        writer.add_metadata("scene-info", {"name": "json-drive"})
        writer.finish()
    return w


# -- ROS 2 (CDR) with mcap-ros2-support -----------------------------------------------------------
_SEP = "\n" + "=" * 80 + "\n"
_HEADER = "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id"
_VEC = "MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z"
_POINT = "MSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z"
_QUAT = "MSG: geometry_msgs/Quaternion\nfloat64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1"
_POSE = ("MSG: geometry_msgs/Pose\ngeometry_msgs/Point position\n"
         "geometry_msgs/Quaternion orientation")
MSGDEFS = {
    "sensor_msgs/msg/PointCloud2": _SEP.join([
        "std_msgs/Header header\nuint32 height\nuint32 width\nsensor_msgs/PointField[] fields\n"
        "bool is_bigendian\nuint32 point_step\nuint32 row_step\nuint8[] data\nbool is_dense",
        _HEADER,
        "MSG: sensor_msgs/PointField\nuint8 INT8 = 1\nuint8 UINT8 = 2\nuint8 INT16 = 3\n"
        "uint8 UINT16 = 4\nuint8 INT32 = 5\nuint8 UINT32 = 6\nuint8 FLOAT32 = 7\n"
        "uint8 FLOAT64 = 8\nstring name\nuint32 offset\nuint8 datatype\nuint32 count"]),
    "sensor_msgs/msg/CompressedImage": _SEP.join([
        "std_msgs/Header header\nstring format\nuint8[] data", _HEADER]),
    "sensor_msgs/msg/CameraInfo": _SEP.join([
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\n"
        "float64[] d\nfloat64[9] k\nfloat64[9] r\nfloat64[12] p\nuint32 binning_x\n"
        "uint32 binning_y\nsensor_msgs/RegionOfInterest roi",
        _HEADER,
        "MSG: sensor_msgs/RegionOfInterest\nuint32 x_offset\nuint32 y_offset\nuint32 height\n"
        "uint32 width\nbool do_rectify"]),
    "tf2_msgs/msg/TFMessage": _SEP.join([
        "geometry_msgs/TransformStamped[] transforms",
        "MSG: geometry_msgs/TransformStamped\nstd_msgs/Header header\nstring child_frame_id\n"
        "geometry_msgs/Transform transform",
        _HEADER,
        "MSG: geometry_msgs/Transform\ngeometry_msgs/Vector3 translation\n"
        "geometry_msgs/Quaternion rotation",
        _VEC, _QUAT]),
    "visualization_msgs/msg/MarkerArray": _SEP.join([
        "visualization_msgs/Marker[] markers",
        "MSG: visualization_msgs/Marker\nint32 ARROW=0\nint32 CUBE=1\nint32 ADD=0\n"
        "int32 DELETE=2\nstd_msgs/Header header\nstring ns\nint32 id\nint32 type\n"
        "int32 action\ngeometry_msgs/Pose pose\ngeometry_msgs/Vector3 scale\n"
        "std_msgs/ColorRGBA color\nbuiltin_interfaces/Duration lifetime\nbool frame_locked\n"
        "geometry_msgs/Point[] points\nstd_msgs/ColorRGBA[] colors\nstring text\n"
        "string mesh_resource\nbool mesh_use_embedded_materials",
        _HEADER, _POSE, _POINT, _QUAT, _VEC,
        "MSG: std_msgs/ColorRGBA\nfloat32 r\nfloat32 g\nfloat32 b\nfloat32 a"]),
    "vision_msgs/msg/Detection3DArray": _SEP.join([
        "std_msgs/Header header\nvision_msgs/Detection3D[] detections",
        _HEADER,
        "MSG: vision_msgs/Detection3D\nstd_msgs/Header header\n"
        "vision_msgs/ObjectHypothesisWithPose[] results\nvision_msgs/BoundingBox3D bbox\n"
        "string id",
        "MSG: vision_msgs/ObjectHypothesisWithPose\nvision_msgs/ObjectHypothesis hypothesis\n"
        "geometry_msgs/PoseWithCovariance pose",
        "MSG: vision_msgs/ObjectHypothesis\nstring class_id\nfloat64 score",
        "MSG: geometry_msgs/PoseWithCovariance\ngeometry_msgs/Pose pose\n"
        "float64[36] covariance",
        "MSG: vision_msgs/BoundingBox3D\ngeometry_msgs/Pose center\ngeometry_msgs/Vector3 size",
        _POSE, _POINT, _QUAT, _VEC]),
}
#: Class ids of the Detection3DArray file (mapped by the test's mapping file).
CLASS_IDS = {"vehicle.car": "1", "human.pedestrian.adult": "2", "alien.thing": "99"}


def write_ros2(path: Path, world: World | None = None, *, boxes: str = "markers",
               lidar_frame: str = "lidar") -> World:
    from mcap_ros2.writer import Writer

    w = world or World()
    with path.open("wb") as f:
        writer = Writer(f)
        sch = {name: writer.register_msgdef(name, text) for name, text in MSGDEFS.items()}

        def stamp(ns: int) -> dict[str, int]:
            return {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}

        def hdr(ns: int, frame: str) -> dict[str, Any]:
            return {"stamp": stamp(ns), "frame_id": frame}

        def tf(ns: int, parent: str, child: str, p: Pose) -> dict[str, Any]:
            return {"header": hdr(ns, parent), "child_frame_id": child,
                    "transform": {"translation": _xyz(p.t), "rotation": _xyzw(p.q)}}

        def pose(p: Pose) -> dict[str, Any]:
            return {"position": _xyz(p.t), "orientation": _xyzw(p.q)}

        writer.write_message("/tf_static", sch["tf2_msgs/msg/TFMessage"], {"transforms": [
            tf(T0_NS, "base_link", "roof", ROOF), tf(T0_NS, "roof", "mount", MOUNT),
            tf(T0_NS, "mount", "lidar", LIDAR_ON_MOUNT),
            tf(T0_NS, "base_link", "cam_front_optical", CAMERA)]}, log_time=T0_NS)
        # Organised cloud: 2 rows, float64 x y z at 0/8/16, float32 intensity at 24,
        # uint16 ring at 28, point_step 32, rows padded by 16 bytes, NaN points in each row.
        dt = np.dtype({"names": ["x", "y", "z", "intensity", "ring"],
                       "formats": ["<f8", "<f8", "<f8", "<f4", "<u2"],
                       "offsets": [0, 8, 16, 24, 28], "itemsize": 32})
        ros_fields = [{"name": n, "offset": o, "datatype": d, "count": 1} for n, o, d in
                      (("x", 0, 8), ("y", 8, 8), ("z", 16, 8), ("intensity", 24, 7),
                       ("ring", 28, 4))]
        for k in range(w.keys):
            t = w.key_ns(k)
            writer.write_message("/tf", sch["tf2_msgs/msg/TFMessage"],
                                 {"transforms": [tf(t, "map", "base_link", w.ego(t))]},
                                 log_time=t)
            pts = w.points_lidar(k)
            n = len(pts)
            width = (n + 1) // 2 + 1  # each row ends with at least one NaN point
            rec = np.zeros(2 * width, dtype=dt)
            rec["x"][:] = np.nan
            rows = [pts[: (n + 1) // 2], pts[(n + 1) // 2:]]
            for r, part in enumerate(rows):
                sl = slice(r * width, r * width + len(part))
                for i, name in enumerate(("x", "y", "z")):
                    rec[name][sl] = part[:, i]
                rec["intensity"][sl] = part[:, 3]
                rec["ring"][sl] = part[:, 4]
            raw = rec.tobytes()
            row_step = width * 32 + 16
            data = b"".join(raw[r * width * 32:(r + 1) * width * 32] + b"\xee" * 16
                            for r in range(2))
            writer.write_message("/lidar/points", sch["sensor_msgs/msg/PointCloud2"], {
                "header": hdr(t, lidar_frame), "height": 2, "width": width,
                "fields": ros_fields, "is_bigendian": False, "point_step": 32,
                "row_step": row_step, "data": data, "is_dense": False}, log_time=t)
            writer.write_message("/camera/front/image_raw/compressed",
                                 sch["sensor_msgs/msg/CompressedImage"], {
                                     "header": hdr(w.cam_ns(k), "cam_front_optical"),
                                     "format": "jpeg", "data": w.image(k)}, log_time=t)
            writer.write_message("/camera/front/camera_info", sch["sensor_msgs/msg/CameraInfo"], {
                "header": hdr(w.cam_ns(k), "cam_front_optical"), "height": H, "width": W,
                "distortion_model": "plumb_bob", "d": [0.0] * 5, "k": list(K),
                "r": [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0],
                "p": [K[0], 0, K[2], 0, 0, K[4], K[5], 0, 0, 0, 1, 0], "binning_x": 0,
                "binning_y": 0, "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0,
                                        "do_rectify": False}}, log_time=t)
            ego = w.ego(t)
            if boxes == "markers":
                markers = []
                for i, b in enumerate(w.boxes(k)):
                    local = ego.inverse() * Pose(b.q, b.centre)
                    markers.append({
                        "header": hdr(t, "base_link"), "ns": "gt", "id": int(b.key, 36) % 10000,
                        "type": 1, "action": 0, "pose": pose(local), "scale": _xyz(b.lwh),
                        "color": {"r": 1.0, "g": 0.0, "b": 0.0, "a": 1.0},
                        "lifetime": {"sec": 0, "nanosec": 0}, "frame_locked": False,
                        "points": [], "colors": [], "text": b.category, "mesh_resource": "",
                        "mesh_use_embedded_materials": False})
                    del i
                # A text marker (not a box) is ignored.
                markers.append({
                    "header": hdr(t, "base_link"), "ns": "labels", "id": 0, "type": 9,
                    "action": 0, "pose": pose(Pose(quat_yaw(0), np.zeros(3))),
                    "scale": _xyz(np.ones(3)), "color": {"r": 1.0, "g": 1.0, "b": 1.0, "a": 1.0},
                    "lifetime": {"sec": 0, "nanosec": 0}, "frame_locked": False, "points": [],
                    "colors": [], "text": "hello", "mesh_resource": "",
                    "mesh_use_embedded_materials": False})
                writer.write_message("/markers", sch["visualization_msgs/msg/MarkerArray"],
                                     {"markers": markers}, log_time=t)
            else:
                dets = []
                for b in w.boxes(k):
                    local = ego.inverse() * Pose(b.q, b.centre)
                    dets.append({
                        "header": hdr(t, "base_link"),
                        "results": [{"hypothesis": {"class_id": CLASS_IDS[b.category],
                                                    "score": 0.9},
                                     "pose": {"pose": pose(local), "covariance": [0.0] * 36}}],
                        "bbox": {"center": pose(local), "size": _xyz(b.lwh)}, "id": b.key})
                writer.write_message("/detections", sch["vision_msgs/msg/Detection3DArray"],
                                     {"header": hdr(t, "base_link"), "detections": dets},
                                     log_time=t)
        writer.finish()
    return w

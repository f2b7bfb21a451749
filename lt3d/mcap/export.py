"""``lt3d export mcap``: a dataset split, its GT and cached detections as MCAP files for Foxglove.

One file per scene (the layout of Foxglove's public nuScenes converter, shared spec mcap.md §4,
so that ``lt3d ingest mcap`` reads both the same way), written with the Foxglove SDK's MCAP
writer and its protobuf message classes (``foxglove.*`` schemas, zstd chunks of
:data:`CHUNK_SIZE` at level :data:`ZSTD_LEVEL`, single-threaded). Nothing reads the clock: the
same tables, sensor files and detections give the same bytes (for one version of the SDK, whose
name is in the file header).

Topics (``<ch>`` is the lower-case channel name, e.g. ``cam_front``; frames: ``map`` = the
global frame, ``base_link`` = the ego, ``<ch>`` = each sensor):

==============================  =====================  ========================================
topic                           schema                 content
==============================  =====================  ========================================
``/tf``                         FrameTransform         ``map -> base_link`` at the LiDAR key
                                                       frame (the sample's ego pose) and at
                                                       every other sensor's capture time (its
                                                       own ego pose: not in the converter's
                                                       files); ``base_link -> <ch>`` (the
                                                       extrinsics) per key-frame record
``/lidar_top``                  PointCloud             the ``.pcd.bin`` bytes as they are
                                                       (x, y, z, intensity, ring float32,
                                                       stride 20), ``frame_id`` ``lidar_top``
``/<ch>/image_rect_compressed`` CompressedImage        the JPEG (PNG) bytes as they are
``/<ch>/camera_info``           CameraCalibration      K, R = I, P = [K | 0], no distortion
``/markers/annotations``        SceneUpdate            the GT boxes, one entity per box
``/<ch>/annotations``           ImageAnnotations       the GT boxes projected into the image
                                                       (``timestamp`` = the image's)
``/detections/<key>``           SceneUpdate            a cached 3D detection set
``/<ch>/detections/<key>``      ImageAnnotations       a 2D set's boxes, or a 3D set's boxes
                                                       projected into the image
==============================  =====================  ========================================

Time: every key-frame message has ``log_time`` = the sample's timestamp (the LiDAR key frame's)
in ns, and its own ``timestamp`` = its capture time (a camera's is up to ~50 ms earlier);
non-key frames (the ``sweeps`` table, when ingested) have their own log time. Messages are
written in log-time order.

Boxes (GT and 3D detections): ``frame_id`` ``map`` (global frame), cube pose = the box centre
and rotation (Foxglove quaternions are x, y, z, w), ``size.x`` = length, ``size.y`` = width,
``size.z`` = height. Each SceneUpdate first deletes every entity of its topic older than its
key frame (a ``SceneEntityDeletion`` of type ALL at that time), so Foxglove shows one key frame's
boxes at a time. GT entities: ``id`` = the instance token (the converter keeps its first 4
characters), entity order = annotation-table order, metadata ``category`` (the raw category, as
the converter writes it) plus what the converter leaves out: ``instance_token``,
``annotation_token``, ``sample_token``, ``class_nuscenes_lt3d`` / ``class_nuscenes_detection``
(when mapped), ``num_lidar_pts``, ``num_radar_pts``, ``visibility`` and ``visibility_token``
(when known), ``attributes`` (comma-separated, when any), ``vx_m_per_s`` / ``vy_m_per_s`` (when
finite). Detection entities: ``id`` = the detection index, a translucent cube with its outline
and a label ``<class> <score>`` in the class colour, metadata ``class``, ``score``,
``detection_index``, ``sample_token``, ``key``, ``detector``, ``attribute``, velocities and
``logit`` when present, and for fused sets the provenance (``outcome``, ``source``,
``lidar_class``, ``lidar_score``, ``camera``, ``camera_detection_index``, ``iou``,
``center_dist_m``). Numbers are written as Python's shortest round-trip ``repr``.

Metadata records: ``scene-info`` (the converter's ``name``, ``description``, ``location``,
``vehicle``, ``date_captured``, plus the scene record's ``token`` and ``log_token``),
``lt3d-export`` (dataset, fingerprint, nuScenes ``version`` when known, split, detection
keys, layout version) and
``lt3d-tokens`` (the record
tokens the topics cannot carry: ``sample.<i>`` = the token of the scene's i-th sample,
``sample_data.<i>.<CHANNEL>``, ``ego_pose.<i>.<CHANNEL>`` and
``calibrated_sensor.<i>.<CHANNEL>`` of its key-frame records, and ``sweep.<CHANNEL>.<timestamp
us>`` of a non-key frame).

Memory: the tables are read for :data:`SCENES_PER_BATCH` scenes at a time (only their rows),
sensor files and detections one scene at a time, messages written as they are made; the
writer holds one chunk.

Not carried: radar point clouds (nuScenes' radar files are PCD with a header; their transforms
are written), maps, CAN data. A dataset without its sensor files (metadata only) gets every
topic but the point clouds and images; the result says how many files were missing.
"""

from __future__ import annotations

import functools
import hashlib
import itertools
import json
import math
import os
import uuid
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import foxglove
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
from foxglove import channels as fch
from foxglove.mcap import MCAPCompression, MCAPWriteOptions
from foxglove.messages import (
    CameraCalibration,
    Color,
    CompressedImage,
    CubePrimitive,
    FrameTransform,
    ImageAnnotations,
    KeyValuePair,
    LinePrimitive,
    LinePrimitiveLineType,
    PackedElementField,
    PackedElementFieldNumericType,
    Point2,
    Point3,
    PointCloud,
    PointsAnnotation,
    PointsAnnotationType,
    Pose,
    Quaternion,
    SceneEntity,
    SceneEntityDeletion,
    SceneEntityDeletionType,
    SceneUpdate,
    TextAnnotation,
    TextPrimitive,
    Timestamp,
    Vector3,
)

import lt3d
from lt3d.errors import InputError, UnknownName
from lt3d.geometry.boxes import BOX_EDGES, CORNER_SIGNS, box_corners
from lt3d.geometry.camera import NEAR_M, PinholeCamera, project_corners_cam
from lt3d.io.parquet import read_table
from lt3d.io.store import Dataset, Store, in_split, staged_dir

MAP_FRAME = "map"
EGO_FRAME = "base_link"
TF_TOPIC = "/tf"
GT_TOPIC = "/markers/annotations"
DETECTIONS_PREFIX = "/detections/"
SCENE_INFO = "scene-info"
EXPORT_INFO = "lt3d-export"
TOKENS_INFO = "lt3d-tokens"
#: The layout of this module's files (``lt3d-export`` ``layout``); bumped when a topic changes.
LAYOUT_VERSION = "1"
#: Target uncompressed chunk size, bytes (fixed: part of what makes the bytes reproducible).
CHUNK_SIZE = 4 * 1024 * 1024
#: zstd level of the chunks (1: twice as fast as the default 3, 4 % larger on sensor data).
ZSTD_LEVEL = 1
#: Scenes whose table rows are read together (bounds memory on trainval-sized tables).
SCENES_PER_BATCH = 16
#: The fields of a nuScenes ``.pcd.bin`` LiDAR file, float32 each.
LIDAR_FIELDS = ("x", "y", "z", "intensity", "ring")
POINT_STRIDE = 4 * len(LIDAR_FIELDS)
#: The summary file of a folder export.
MANIFEST = "_export.json"

_GT_ALPHA = 0.5
_DET_ALPHA = 0.25
_GREY = (0.6, 0.6, 0.6)
# matplotlib's tab20, the strong colours first.
_PALETTE = (
    (0.122, 0.467, 0.706), (1.000, 0.498, 0.055), (0.173, 0.627, 0.173), (0.839, 0.153, 0.157),
    (0.580, 0.404, 0.741), (0.549, 0.337, 0.294), (0.890, 0.467, 0.761), (0.498, 0.498, 0.498),
    (0.737, 0.741, 0.133), (0.090, 0.745, 0.812), (0.682, 0.780, 0.910), (1.000, 0.733, 0.471),
    (0.596, 0.875, 0.541), (1.000, 0.596, 0.588), (0.773, 0.690, 0.835), (0.769, 0.612, 0.580),
    (0.969, 0.714, 0.824), (0.780, 0.780, 0.780), (0.859, 0.859, 0.553), (0.620, 0.855, 0.898),
)
_CLASS_ORDER: dict[str, int] = {}


# -- names -------------------------------------------------------------------------------------
def sensor_frame(channel: str) -> str:
    """The frame id of a sensor: its channel in lower case (``CAM_FRONT`` -> ``cam_front``)."""
    return channel.lower()


def lidar_topic(channel: str) -> str:
    """The point-cloud topic of a LiDAR channel (``/lidar_top``)."""
    return f"/{channel.lower()}"


def image_topic(channel: str) -> str:
    """The image topic of a camera channel (``/cam_front/image_rect_compressed``)."""
    return f"/{channel.lower()}/image_rect_compressed"


def calibration_topic(channel: str) -> str:
    """The calibration topic of a camera channel (``/cam_front/camera_info``)."""
    return f"/{channel.lower()}/camera_info"


def image_annotations_topic(channel: str) -> str:
    """The projected GT of a camera channel (``/cam_front/annotations``)."""
    return f"/{channel.lower()}/annotations"


def detections_topic(key: str) -> str:
    """The 3D boxes of a detection set (``/detections/<key>``)."""
    return f"{DETECTIONS_PREFIX}{key}"


def image_detections_topic(channel: str, key: str) -> str:
    """A detection set's boxes in a camera image (``/cam_front/detections/<key>``)."""
    return f"/{channel.lower()}/detections/{key}"


def class_colour(name: str | None) -> tuple[float, float, float]:
    """The colour of a class: the LT3D classes get distinct ones, others one by name hash."""
    if name is None:
        return _GREY
    if not _CLASS_ORDER:
        from lt3d.taxonomy import load_taxonomy

        _CLASS_ORDER.update({c: i for i, c in enumerate(load_taxonomy("nuscenes-lt3d").classes)})
    i = _CLASS_ORDER.get(name)
    if i is None:
        i = int(hashlib.sha256(name.encode()).hexdigest()[:8], 16)
    return _PALETTE[i % len(_PALETTE)]


# -- results -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class SceneFile:
    """One written file: its scene, path, size and message count."""

    scene_name: str
    path: Path
    bytes: int
    messages: int


@dataclass(frozen=True)
class ExportResult:
    """What an export wrote.

    Attributes:
        out: the file or folder written.
        dataset: the dataset's name.
        split: the split exported.
        files: one per scene, in scene-table order.
        topics: messages per topic, over all files.
        detections: per detection key, the detections written (boxes of its topic).
        sensor_files: sensor records whose file the export carries (LiDAR and cameras).
        missing_files: of those, the files not found (their messages are left out).
        skipped: records whose data is not carried, by reason (e.g. ``radar``).
        notes: what the caller should be told (detections outside the split, ...).
    """

    out: Path
    dataset: str
    split: str
    files: tuple[SceneFile, ...]
    topics: Mapping[str, int]
    detections: Mapping[str, int]
    sensor_files: int
    missing_files: int
    skipped: Mapping[str, int] = field(default_factory=dict)
    notes: tuple[str, ...] = ()

    @property
    def metadata_only(self) -> bool:
        """No sensor file was found (a metadata-only dataset)."""
        return self.sensor_files > 0 and self.missing_files == self.sensor_files

    @property
    def bytes(self) -> int:
        """Bytes written, all files."""
        return sum(f.bytes for f in self.files)

    @property
    def messages(self) -> int:
        """Messages written, all files."""
        return sum(f.messages for f in self.files)


@dataclass(frozen=True)
class RunSelection:
    """What ``--run`` selects: the run's dataset, its evaluated split and its detection keys."""

    run_id: str
    dataset: str | None
    split: str | None
    keys: tuple[str, ...]


def run_selection(store: Store, run: str) -> RunSelection:
    """The dataset, evaluated split and detection entries (detect and fuse stages) of a run.

    Raises:
        UnknownName: no such run in the store's registry.
    """
    from lt3d.pipeline.registry import Registry

    doc = Registry(store).run(run)
    keys: list[str] = []
    for stage in doc["stages"]:
        key = stage.get("key")
        if stage["stage"] in ("detect", "fuse") and key and key not in keys:
            keys.append(str(key))
    for method in doc["methods"]:
        key = method.get("detections_key")
        if key and key not in keys:
            keys.append(str(key))
    return RunSelection(str(doc["run_id"]), doc.get("dataset"), doc.get("evaluate_split"),
                        tuple(keys))


def run_keys(store: Store, selection: RunSelection, dataset: Dataset, split: str) -> list[str]:
    """The run's detection entries made on ``dataset``'s ``split`` (others are left out)."""
    from lt3d.detections.cache import DetectionCache

    cache = DetectionCache(store)
    keys = []
    for key in selection.keys:
        try:
            m = cache.get(key).manifest
        except UnknownName:
            continue  # removed since the run
        if m.get("split") == split and (m.get("dataset") or {}).get(
                "fingerprint") == dataset.fingerprint:
            keys.append(key)
    return keys


# -- detection sets ----------------------------------------------------------------------------
@dataclass(frozen=True)
class _DetectionSet:
    key: str
    table: str
    detector: str
    simulated: bool
    path: Path
    files: Mapping[str, str]  # scene token -> part file
    provenance: Mapping[str, str]  # scene token -> provenance file

    @property
    def is_3d(self) -> bool:
        return self.table == "detections_3d"

    def channel_metadata(self) -> dict[str, str]:
        return {"lt3d.key": self.key, "lt3d.detector": self.detector, "lt3d.table": self.table,
                "lt3d.simulated": str(self.simulated).lower()}


def _open_sets(store: Store, dataset: Dataset, keys: Sequence[str], split: str,
               notes: list[str]) -> list[_DetectionSet]:
    from lt3d.detections.cache import DetectionCache

    cache = DetectionCache(store)
    sets: list[_DetectionSet] = []
    seen: set[str] = set()
    for given in keys:
        entry = cache.get(given)
        if entry.key in seen:
            continue
        seen.add(entry.key)
        made_on = entry.manifest.get("dataset") or {}
        if made_on.get("fingerprint") != dataset.fingerprint:
            raise InputError(
                f"expected detections of dataset {dataset.name!r} (fingerprint "
                f"{dataset.fingerprint[:12]}), got detections of {made_on.get('name')!r} "
                f"(fingerprint {str(made_on.get('fingerprint'))[:12]})",
                file=str(entry.path / "_manifest.json"), record=entry.key, field="dataset")
        if entry.manifest.get("split") != split:
            notes.append(f"{entry.key} was made on split {entry.manifest.get('split')!r}: only "
                         f"its scenes in {split!r} are exported")
        files = {str(s["scene_token"]): str(s["file"]) for s in entry.scenes}
        prov = {str(s["scene_token"]): str(s["side"]["provenance"]["file"])
                for s in entry.scenes if "provenance" in (s.get("side") or {})}
        notes_doc = entry.manifest.get("notes") or {}
        sets.append(_DetectionSet(
            entry.key, entry.table, str(entry.manifest["inputs"]["detector"]["name"]),
            bool(notes_doc.get("simulated", False)) if isinstance(notes_doc, dict) else False,
            entry.path, files, prov))
    return sets


# -- tables ------------------------------------------------------------------------------------
@dataclass
class _Scene:
    row: dict[str, Any]
    samples: list[dict[str, Any]]
    sensors: list[dict[str, Any]]  # key frames, table order
    sweeps: list[dict[str, Any]]
    annotations: pa.Table


def _group(table: pa.Table, column: str, keys: Iterable[str]) -> dict[str, pa.Table]:
    """Rows of ``table`` per value of ``column`` (each keeps the table order)."""
    out: dict[str, pa.Table] = {}
    if table.num_rows == 0:
        return {k: table for k in keys}
    values = table.column(column)
    for k in keys:
        out[k] = table.filter(pc.equal(values, k))
    return out


def _scene_batch(dataset: Dataset, scenes: list[dict[str, Any]]) -> list[_Scene]:
    tokens = [s["scene_token"] for s in scenes]
    samples = read_table(dataset.table_path("samples"), "samples",
                         filters=[("scene_token", "in", tokens)])
    sample_tokens = samples.column("sample_token").to_pylist()
    sample_scene = dict(zip(sample_tokens, samples.column("scene_token").to_pylist(),
                            strict=True))

    def by_scene(table: pa.Table) -> dict[str, list[dict[str, Any]]]:
        rows: dict[str, list[dict[str, Any]]] = {t: [] for t in tokens}
        for r in table.to_pylist():
            rows[sample_scene[r["sample_token"]]].append(r)
        return rows

    filt = [("sample_token", "in", sample_tokens)] if sample_tokens else None
    sensors: dict[str, list[dict[str, Any]]] = {t: [] for t in tokens}
    sweeps: dict[str, list[dict[str, Any]]] = {t: [] for t in tokens}
    if filt is not None:
        sensors = by_scene(read_table(dataset.table_path("sensors"), "sensors", filters=filt))
        sweeps = by_scene(read_table(dataset.table_path("sweeps"), "sweeps", filters=filt))
    anns = read_table(dataset.table_path("annotations"), "annotations",
                      filters=[("scene_token", "in", tokens)])
    anns_of = _group(anns, "scene_token", tokens)
    samples_of: dict[str, list[dict[str, Any]]] = {t: [] for t in tokens}
    for r in samples.to_pylist():
        samples_of[r["scene_token"]].append(r)
    out = []
    for s in scenes:
        t = s["scene_token"]
        rows = sorted(samples_of[t], key=lambda r: (r["sample_index"], r["timestamp_us"]))
        a = anns_of[t]
        a = a.take(pc.sort_indices(a, [("table_index", "ascending")])) if a.num_rows else a
        out.append(_Scene(s, rows, sensors[t],
                          sorted(sweeps[t], key=lambda r: (r["timestamp_us"], r["channel"])), a))
    return out


# -- message helpers ---------------------------------------------------------------------------
def _stamp(us: int) -> Timestamp:
    sec, rem = divmod(int(us), 1_000_000)
    return Timestamp(sec=sec, nsec=rem * 1000)


def _num(v: float) -> str:
    return repr(float(v))


def _kv(pairs: Iterable[tuple[str, Any]]) -> list[KeyValuePair]:
    return [KeyValuePair(key=k, value=str(v)) for k, v in pairs if v is not None]


def _pose_of(row: Mapping[str, Any], prefix: str) -> tuple[Vector3, Quaternion]:
    return (Vector3(x=row[f"{prefix}_tx_m"], y=row[f"{prefix}_ty_m"], z=row[f"{prefix}_tz_m"]),
            Quaternion(x=row[f"{prefix}_qx"], y=row[f"{prefix}_qy"], z=row[f"{prefix}_qz"],
                       w=row[f"{prefix}_qw"]))


def _has_pose(row: Mapping[str, Any], prefix: str) -> bool:
    return all(row.get(f"{prefix}_{c}") is not None
               for c in ("tx_m", "ty_m", "tz_m", "qw", "qx", "qy", "qz"))


def _tf(parent: str, child: str, us: int, row: Mapping[str, Any], prefix: str) -> FrameTransform:
    t, q = _pose_of(row, prefix)
    return FrameTransform(timestamp=_stamp(us), parent_frame_id=parent, child_frame_id=child,
                          translation=t, rotation=q)


def _colour(rgb: tuple[float, float, float], a: float) -> Color:
    return Color(r=rgb[0], g=rgb[1], b=rgb[2], a=a)


def _box_pose(b: Mapping[str, Any]) -> Pose:
    return Pose(position=Vector3(x=b["tx_m"], y=b["ty_m"], z=b["tz_m"]),
                orientation=Quaternion(x=b["qx"], y=b["qy"], z=b["qz"], w=b["qw"]))


def _box_size(b: Mapping[str, Any]) -> Vector3:
    return Vector3(x=b["length_m"], y=b["width_m"], z=b["height_m"])


def _outline(b: Mapping[str, Any], colour: Color) -> LinePrimitive:
    half = np.array([b["length_m"], b["width_m"], b["height_m"]]) / 2.0
    local = CORNER_SIGNS * half
    pts = [Point3(x=float(p[0]), y=float(p[1]), z=float(p[2]))
           for p in local[BOX_EDGES.reshape(-1)]]
    return LinePrimitive(type=LinePrimitiveLineType.LineList, pose=_box_pose(b), thickness=2.0,
                         scale_invariant=True, points=pts, color=colour)


def _finite(v: Any) -> bool:
    return v is not None and math.isfinite(float(v))


def _box_columns(rows: pa.Table | list[dict[str, Any]]) -> tuple[np.ndarray, np.ndarray,
                                                                  np.ndarray]:
    if isinstance(rows, pa.Table):
        def col(n: str) -> np.ndarray:
            return np.asarray(rows.column(n).to_numpy(zero_copy_only=False), dtype=np.float64)
    else:
        def col(n: str) -> np.ndarray:
            return np.array([r[n] for r in rows], dtype=np.float64)
    centre = np.stack([col("tx_m"), col("ty_m"), col("tz_m")], axis=1).reshape(-1, 3)
    size = np.stack([col("length_m"), col("width_m"), col("height_m")], axis=1).reshape(-1, 3)
    quat = np.stack([col("qw"), col("qx"), col("qy"), col("qz")], axis=1).reshape(-1, 4)
    return centre, size, quat


def _wireframes(cam: PinholeCamera, corners: np.ndarray) -> list[np.ndarray | None]:
    """Per box, the pixel end points (2E, 2) of its edges clipped to the near plane.

    None for a box with no area in the image.
    """
    n = corners.shape[0]
    if n == 0:
        return []
    c = cam.cam_SE3_global.transform_points(corners.reshape(-1, 3)).reshape(n, 8, 3)
    valid = project_corners_cam(c, cam.intrinsics, cam.width_px, cam.height_px).valid
    a = c[:, BOX_EDGES[:, 0], :]
    b = c[:, BOX_EDGES[:, 1], :]
    za, zb = a[..., 2:3], b[..., 2:3]
    keep = (za[..., 0] >= NEAR_M) | (zb[..., 0] >= NEAR_M)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(za != zb, (NEAR_M - za) / (zb - za), 0.0)
    hit = a + t * (b - a)
    a = np.where(za < NEAR_M, hit, a)
    b = np.where(zb < NEAR_M, hit, b)
    k = cam.intrinsics

    def px(p: np.ndarray) -> np.ndarray:
        q = p @ k.T
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.asarray(q[..., :2] / q[..., 2:3], dtype=np.float64)

    ua, ub = px(a), px(b)
    out: list[np.ndarray | None] = []
    for i in range(n):
        if not valid[i]:
            out.append(None)
            continue
        m = keep[i]
        out.append(np.stack([ua[i][m], ub[i][m]], axis=1).reshape(-1, 2))
    return out


def _label_at(points: np.ndarray, w: int, h: int) -> Point2:
    x = float(np.clip(points[:, 0].min(), 0.0, w - 1.0))
    y = float(np.clip(points[:, 1].min(), 0.0, h - 1.0))
    return Point2(x=x, y=y)


# -- the writer --------------------------------------------------------------------------------
_CHANNEL_OF: dict[type, Any] = {
    FrameTransform: fch.FrameTransformChannel,
    PointCloud: fch.PointCloudChannel,
    CompressedImage: fch.CompressedImageChannel,
    CameraCalibration: fch.CameraCalibrationChannel,
    SceneUpdate: fch.SceneUpdateChannel,
    ImageAnnotations: fch.ImageAnnotationsChannel,
}


class _Sink:
    """One MCAP file being written: a Foxglove SDK context, its writer and channels."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.ctx = foxglove.Context()
        opts = MCAPWriteOptions(compression=MCAPCompression.Zstd, profile="",
                                chunk_size=CHUNK_SIZE, compression_level=ZSTD_LEVEL,
                                compression_threads=0)
        self.writer = foxglove.open_mcap(str(path), allow_overwrite=True, context=self.ctx,
                                         writer_options=opts)
        self.channels: dict[str, Any] = {}
        self.counts: dict[str, int] = {}
        self.meta: dict[str, dict[str, str]] = {}

    def set_channel_metadata(self, topic: str, metadata: dict[str, str]) -> None:
        self.meta[topic] = metadata

    def log(self, topic: str, msg: Any, log_time_ns: int) -> None:
        ch = self.channels.get(topic)
        if ch is None:
            ch = _CHANNEL_OF[type(msg)](topic, context=self.ctx, metadata=self.meta.get(topic))
            self.channels[topic] = ch
        ch.log(msg, log_time=int(log_time_ns))
        self.counts[topic] = self.counts.get(topic, 0) + 1

    def metadata(self, name: str, data: Mapping[str, str]) -> None:
        self.writer.write_metadata(name, dict(data))

    def close(self) -> None:
        self.writer.close()


@dataclass
class _Stats:
    sensor_files: int = 0
    missing: int = 0
    skipped: dict[str, int] = field(default_factory=dict)
    detections: dict[str, int] = field(default_factory=dict)


class _Grouped:
    """A table's rows per key (one or two columns), made into dicts only when asked for."""

    def __init__(self, table: pa.Table, columns: tuple[str, ...]) -> None:
        self.table = table
        self.index: dict[Any, list[int]] = {}
        self.channels_of: dict[str, list[str]] = {}
        cols = [table.column(c).to_pylist() for c in columns]
        for i, key in enumerate(zip(*cols, strict=True)):
            k = key[0] if len(key) == 1 else key
            if len(key) == 2 and k not in self.index:
                self.channels_of.setdefault(key[0], []).append(key[1])
            self.index.setdefault(k, []).append(i)

    def rows(self, key: Any) -> list[dict[str, Any]]:
        idx = self.index.get(key)
        if not idx:
            return []
        rows: list[dict[str, Any]] = self.table.take(idx).to_pylist()
        return rows

    def channels(self, first: str) -> list[str]:
        return self.channels_of.get(first, [])


class _SceneWriter:
    """Writes one scene's messages into a sink, in log-time order."""

    def __init__(self, sink: _Sink, scene: _Scene, dataset: Dataset,
                 sets: list[_DetectionSet], min_score: float, stats: _Stats) -> None:
        self.sink = sink
        self.scene = scene
        self.root = dataset.dataroot
        self.min_score = min_score
        self.stats = stats
        token = scene.row["scene_token"]
        self.sets = [s for s in sets if token in s.files]
        self.sensors_of: dict[str, list[dict[str, Any]]] = {}
        for r in scene.sensors:
            self.sensors_of.setdefault(r["sample_token"], []).append(r)
        self.anns = _Grouped(scene.annotations, ("sample_token",))
        self.dets = [self._load(s, token) for s in self.sets]

    # -- detections of the scene ---------------------------------------------------------------
    def _load(self, s: _DetectionSet, scene_token: str) -> tuple[_Grouped, _Grouped | None]:
        t = read_table(s.path / s.files[scene_token], s.table)
        if self.min_score > 0:
            t = t.filter(pc.greater_equal(t.column("score"), self.min_score))
        if t.num_rows:
            t = t.take(pc.sort_indices(t, [("detection_index", "ascending")]))  # stable
        prov = None
        if scene_token in s.provenance:
            from lt3d.fusion.provenance import TABLE

            prov = _Grouped(read_table(s.path / s.provenance[scene_token], TABLE),
                            ("sample_token",))
        self.stats.detections[s.key] = self.stats.detections.get(s.key, 0) + t.num_rows
        return _Grouped(t, ("sample_token",) if s.is_3d else ("sample_token", "channel")), prov

    def _detections_of(self, sample_token: str) -> list[Any]:
        """Per set: its 3D rows of the sample, or its 2D rows per channel."""
        out: list[Any] = []
        for s, (dets, prov) in zip(self.sets, self.dets, strict=True):
            by_index = {int(r["detection_index"]): r
                        for r in prov.rows(sample_token)} if prov is not None else {}
            if s.is_3d:
                rows = dets.rows(sample_token)
                for r in rows:
                    p = by_index.get(int(r["detection_index"]))
                    if p is not None:
                        r["_prov"] = p
                out.append(rows)
            else:
                out.append({ch: dets.rows((sample_token, ch))
                            for ch in dets.channels(sample_token)})
        return out

    # -- the timeline --------------------------------------------------------------------------
    def write(self) -> None:
        seq = itertools.count()
        events: list[tuple[int, int, Callable[[], None]]] = []
        for sample in self.scene.samples:
            events.append((int(sample["timestamp_us"]) * 1000, next(seq),
                           functools.partial(self._key_frame, sample)))
        for sweep in self.scene.sweeps:
            events.append((int(sweep["timestamp_us"]) * 1000, next(seq),
                           functools.partial(self._sweep, sweep)))
        events.sort(key=lambda e: (e[0], e[1]))
        for _, _, fn in events:
            fn()

    def _key_frame(self, sample: dict[str, Any]) -> None:
        log_ns = int(sample["timestamp_us"]) * 1000
        sensors = self.sensors_of.get(sample["sample_token"], [])
        lidar_us = next((int(r["timestamp_us"]) for r in sensors if r["channel"] == "LIDAR_TOP"),
                        int(sample["timestamp_us"]))
        sink = self.sink
        posed: set[tuple[int, tuple[float, ...]]] = set()
        if _has_pose(sample, "ego"):
            sink.log(TF_TOPIC, _tf(MAP_FRAME, EGO_FRAME, lidar_us, sample, "ego"), log_ns)
            posed.add((lidar_us, _pose_key(sample)))
        for r in sensors:
            sink.log(TF_TOPIC, _tf(EGO_FRAME, sensor_frame(r["channel"]), r["timestamp_us"], r,
                                   "sensor"), log_ns)
        for r in sensors:
            key = (int(r["timestamp_us"]), _pose_key(r))
            if key not in posed:
                posed.add(key)
                sink.log(TF_TOPIC, _tf(MAP_FRAME, EGO_FRAME, r["timestamp_us"], r, "ego"), log_ns)
        for r in sensors:
            self._sensor_data(r, log_ns)
        gt = self.anns.rows(sample["sample_token"])
        gt_corners = box_corners(*_box_columns(gt))
        dets = self._detections_of(sample["sample_token"])
        self._gt(gt, log_ns)
        for s, rows in zip(self.sets, dets, strict=True):
            if s.is_3d:
                self._detections_3d(s, rows, log_ns)
        for r in sensors:
            if _modality(r) == "camera":
                self._camera_annotations(r, gt, gt_corners, dets, log_ns)

    def _sweep(self, r: dict[str, Any]) -> None:
        log_ns = int(r["timestamp_us"]) * 1000
        self.sink.log(TF_TOPIC, _tf(MAP_FRAME, EGO_FRAME, r["timestamp_us"], r, "ego"), log_ns)
        self._sensor_data(r, log_ns)

    # -- sensor data ---------------------------------------------------------------------------
    def _read(self, r: dict[str, Any]) -> bytes | None:
        self.stats.sensor_files += 1
        path: Path = self.root / str(r["file_path"])
        try:
            data: bytes = path.read_bytes()
            return data
        except FileNotFoundError:
            self.stats.missing += 1
            return None

    def _sensor_data(self, r: dict[str, Any], log_ns: int) -> None:
        modality = _modality(r)
        ch = r["channel"]
        frame = sensor_frame(ch)
        if modality == "lidar":
            data = self._read(r)
            if data is None:
                return
            if len(data) % POINT_STRIDE:
                raise InputError(
                    f"expected a LiDAR file of float32 x, y, z, intensity, ring points "
                    f"({POINT_STRIDE} bytes each), got {len(data)} bytes",
                    file=str(self.root / r["file_path"]), record=r["sample_data_token"])
            self.sink.log(lidar_topic(ch), PointCloud(
                timestamp=_stamp(r["timestamp_us"]), frame_id=frame, point_stride=POINT_STRIDE,
                fields=[PackedElementField(name=n, offset=4 * i,
                                           type=PackedElementFieldNumericType.Float32)
                        for i, n in enumerate(LIDAR_FIELDS)],
                data=data), log_ns)
        elif modality == "camera":
            data = self._read(r)
            if data is not None:
                fmt = "png" if str(r["file_path"]).lower().endswith(".png") else "jpeg"
                self.sink.log(image_topic(ch), CompressedImage(
                    timestamp=_stamp(r["timestamp_us"]), frame_id=frame, data=data, format=fmt),
                    log_ns)
            k = r["camera_intrinsic"]
            if k is not None:
                kk = [float(v) for v in k]
                self.sink.log(calibration_topic(ch), CameraCalibration(
                    timestamp=_stamp(r["timestamp_us"]), frame_id=frame,
                    width=int(r["width_px"] or 0), height=int(r["height_px"] or 0),
                    distortion_model="", D=[], K=kk,
                    R=[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                    P=[kk[0], kk[1], kk[2], 0.0, kk[3], kk[4], kk[5], 0.0, kk[6], kk[7], kk[8],
                       0.0]), log_ns)
        else:
            why = modality or "unknown modality"
            self.stats.skipped[why] = self.stats.skipped.get(why, 0) + 1

    # -- boxes ---------------------------------------------------------------------------------
    def _gt(self, gt: list[dict[str, Any]], log_ns: int) -> None:
        us = log_ns // 1000
        entities = []
        for a in gt:
            colour = _colour(class_colour(a["class_nuscenes_lt3d"]), _GT_ALPHA)
            attrs = a["attribute_names"] or []
            meta = _kv([
                ("category", a["raw_category"]),
                ("instance_token", a["instance_token"]),
                ("annotation_token", a["annotation_token"]),
                ("sample_token", a["sample_token"]),
                ("class_nuscenes_lt3d", a["class_nuscenes_lt3d"]),
                ("class_nuscenes_detection", a["class_nuscenes_detection"]),
                ("num_lidar_pts", int(a["num_lidar_pts"])),
                ("num_radar_pts", int(a["num_radar_pts"])),
                ("visibility", a["visibility_level"]),
                ("visibility_token", a["visibility_token"]),
                ("attributes", ",".join(attrs) if attrs else None),
                ("vx_m_per_s", _num(a["vx_m_per_s"]) if _finite(a["vx_m_per_s"]) else None),
                ("vy_m_per_s", _num(a["vy_m_per_s"]) if _finite(a["vy_m_per_s"]) else None),
            ])
            entities.append(SceneEntity(
                timestamp=_stamp(us), frame_id=MAP_FRAME, id=a["instance_token"],
                frame_locked=True, metadata=meta,
                cubes=[CubePrimitive(pose=_box_pose(a), size=_box_size(a), color=colour)]))
        self.sink.log(GT_TOPIC, SceneUpdate(deletions=[_delete_all(us)], entities=entities),
                      log_ns)

    def _detections_3d(self, s: _DetectionSet, rows: list[dict[str, Any]], log_ns: int) -> None:
        us = log_ns // 1000
        topic = detections_topic(s.key)
        self.sink.set_channel_metadata(topic, s.channel_metadata())
        entities = []
        for d in rows:
            rgb = class_colour(d["class_name"])
            line = _colour(rgb, 1.0)
            label = Pose(position=Vector3(x=d["tx_m"], y=d["ty_m"],
                                          z=d["tz_m"] + d["height_m"] / 2.0 + 0.3),
                         orientation=Quaternion(w=1.0))
            entities.append(SceneEntity(
                timestamp=_stamp(us), frame_id=MAP_FRAME, id=str(d["detection_index"]),
                frame_locked=True, metadata=_det_metadata(s, d),
                cubes=[CubePrimitive(pose=_box_pose(d), size=_box_size(d),
                                     color=_colour(rgb, _DET_ALPHA))],
                lines=[_outline(d, line)],
                texts=[TextPrimitive(pose=label, billboard=True, font_size=14.0,
                                     scale_invariant=True, color=line,
                                     text=f"{d['class_name']} {float(d['score']):.2f}")]))
        self.sink.log(topic, SceneUpdate(deletions=[_delete_all(us)], entities=entities), log_ns)

    def _camera_annotations(self, r: dict[str, Any], gt: list[dict[str, Any]],
                            gt_corners: np.ndarray, dets: list[Any], log_ns: int) -> None:
        ch = r["channel"]
        us = int(r["timestamp_us"])
        try:
            cam = PinholeCamera.from_sensor_row(r)
        except ValueError as exc:
            raise InputError(f"expected a calibrated camera ({exc})", file=None,
                             record=r["sample_data_token"], field="camera_intrinsic") from None
        points, texts = [], []
        for a, pts in zip(gt, _wireframes(cam, gt_corners), strict=True):
            if pts is None:
                continue
            c = _colour(class_colour(a["class_nuscenes_lt3d"]), 1.0)
            name = a["class_nuscenes_lt3d"] or a["raw_category"]
            points.append(_line_list(us, pts, c, [("category", a["raw_category"]),
                                                  ("instance_token", a["instance_token"])]))
            texts.append(_text(us, _label_at(pts, cam.width_px, cam.height_px), name, c))
        self.sink.log(image_annotations_topic(ch),
                      ImageAnnotations(timestamp=_stamp(us), points=points, texts=texts), log_ns)
        for s, rows in zip(self.sets, dets, strict=True):
            topic = image_detections_topic(ch, s.key)
            self.sink.set_channel_metadata(topic, s.channel_metadata())
            points, texts = [], []
            if s.is_3d:
                frames = _wireframes(cam, box_corners(*_box_columns(rows))) if rows else []
                for d, pts in zip(rows, frames, strict=True):
                    if pts is None:
                        continue
                    c = _colour(class_colour(d["class_name"]), 1.0)
                    points.append(_line_list(us, pts, c, _det_pairs(s, d)))
                    texts.append(_text(us, _label_at(pts, cam.width_px, cam.height_px),
                                       f"{d['class_name']} {float(d['score']):.2f}", c))
            else:
                for d in rows.get(ch, []):
                    c = _colour(class_colour(d["class_name"]), 1.0)
                    corners = [Point2(x=d["x1_px"], y=d["y1_px"]), Point2(x=d["x2_px"],
                               y=d["y1_px"]), Point2(x=d["x2_px"], y=d["y2_px"]),
                               Point2(x=d["x1_px"], y=d["y2_px"])]
                    points.append(PointsAnnotation(
                        timestamp=_stamp(us), type=PointsAnnotationType.LineLoop,
                        points=corners, outline_color=c, thickness=2.0,
                        metadata=_kv(_det_pairs(s, d))))
                    texts.append(_text(us, Point2(x=d["x1_px"], y=d["y1_px"]),
                                       f"{d['class_name']} {float(d['score']):.2f}", c))
            self.sink.log(topic, ImageAnnotations(timestamp=_stamp(us), points=points, texts=texts),
                          log_ns)


def _pose_key(r: Mapping[str, Any]) -> tuple[float, ...]:
    return tuple(float(r[f"ego_{c}"]) for c in ("tx_m", "ty_m", "tz_m", "qw", "qx", "qy", "qz"))


def _modality(r: Mapping[str, Any]) -> str | None:
    m = r.get("modality")
    if m:
        return str(m)
    ch = str(r["channel"])
    if ch.startswith("CAM"):
        return "camera"
    if ch.startswith("LIDAR"):
        return "lidar"
    if ch.startswith("RADAR"):
        return "radar"
    return None


def _delete_all(us: int) -> SceneEntityDeletion:
    return SceneEntityDeletion(timestamp=_stamp(us), type=SceneEntityDeletionType.All)


def _det_pairs(s: _DetectionSet, d: Mapping[str, Any]) -> list[tuple[str, Any]]:
    pairs: list[tuple[str, Any]] = [
        ("class", d["class_name"]),
        ("score", _num(d["score"])),
        ("detection_index", int(d["detection_index"])),
        ("sample_token", d["sample_token"]),
        ("key", s.key),
        ("detector", s.detector),
    ]
    if s.is_3d:
        pairs += [
            ("attribute", d.get("attribute_name")),
            ("vx_m_per_s", _num(d["vx_m_per_s"]) if _finite(d.get("vx_m_per_s")) else None),
            ("vy_m_per_s", _num(d["vy_m_per_s"]) if _finite(d.get("vy_m_per_s")) else None),
        ]
    else:
        pairs.append(("channel", d["channel"]))
    if d.get("logit") is not None:
        pairs.append(("logit", _num(d["logit"])))
    p = d.get("_prov")
    if p is not None:
        pairs += [
            ("outcome", p["outcome"]),
            ("source", p["source"]),
            ("lidar_class", p["lidar_class_name"]),
            ("lidar_score", _num(p["lidar_score"])),
            ("camera", p["channel"]),
            ("camera_detection_index", p["camera_detection_index"]),
            ("iou", _num(p["iou"]) if p["iou"] is not None else None),
            ("center_dist_m", _num(p["center_dist_m"]) if p["center_dist_m"] is not None
             else None),
        ]
    return pairs


def _det_metadata(s: _DetectionSet, d: Mapping[str, Any]) -> list[KeyValuePair]:
    return _kv(_det_pairs(s, d))


def _line_list(us: int, pts: np.ndarray, colour: Color,
               meta: list[tuple[str, Any]]) -> PointsAnnotation:
    return PointsAnnotation(
        timestamp=_stamp(us), type=PointsAnnotationType.LineList,
        points=[Point2(x=float(p[0]), y=float(p[1])) for p in pts], outline_color=colour,
        thickness=2.0, metadata=_kv(meta))


def _text(us: int, at: Point2, text: str, colour: Color) -> TextAnnotation:
    return TextAnnotation(timestamp=_stamp(us), position=at, text=text, font_size=18.0,
                          text_color=colour, background_color=Color(r=0.0, g=0.0, b=0.0, a=0.5))


def _tokens(scene: _Scene) -> dict[str, str]:
    out: dict[str, str] = {}
    index = {r["sample_token"]: i for i, r in enumerate(scene.samples)}
    for i, r in enumerate(scene.samples):
        out[f"sample.{i}"] = r["sample_token"]
    for r in scene.sensors:
        i = index[r["sample_token"]]
        ch = r["channel"]
        out[f"sample_data.{i}.{ch}"] = r["sample_data_token"]
        out[f"ego_pose.{i}.{ch}"] = r["ego_pose_token"]
        out[f"calibrated_sensor.{i}.{ch}"] = r["calibrated_sensor_token"]
    for r in scene.sweeps:
        out[f"sweep.{r['channel']}.{int(r['timestamp_us'])}"] = r["sample_data_token"]
    return out


def _scene_info(row: Mapping[str, Any]) -> dict[str, str]:
    info = {k: row.get(k) for k in ("description", "location", "vehicle", "date_captured")}
    info["name"] = row["scene_name"]
    info["token"] = row["scene_token"]
    info["log_token"] = row["log_token"]
    return {k: str(v) for k, v in info.items() if v is not None}


# -- the export --------------------------------------------------------------------------------
def _choose_scenes(dataset: Dataset, split: str, names: Sequence[str] | None
                   ) -> list[dict[str, Any]]:
    scenes = dataset.read("scenes")
    rows: list[dict[str, Any]] = scenes.filter(in_split(scenes.column("splits"), split)).to_pylist()
    if not rows:
        raise UnknownName(f"dataset {dataset.name!r} has no scene in split {split!r}")
    if names:
        by_name = {r["scene_name"]: r for r in rows}
        unknown = [n for n in names if n not in by_name]
        if unknown:
            raise UnknownName(
                f"expected scenes of {dataset.name}/{split}, got {unknown}; its scenes: "
                f"{sorted(by_name)}")
        wanted = set(names)
        rows = [r for r in rows if r["scene_name"] in wanted]
    return rows


def _file_name(scene_name: str) -> str:
    safe = "".join(c if c.isalnum() or c in "._-" else "_" for c in scene_name)
    return f"{safe}.mcap"


def _check_out(out: Path, n_scenes: int) -> bool:
    """Whether ``out`` is one file (else a folder); refuses what cannot be written there."""
    if out.suffix.lower() == ".mcap":
        if n_scenes != 1:
            raise InputError(
                f"expected one scene for a single .mcap file, got {n_scenes}: give a folder "
                "(one <scene>.mcap per scene, as `lt3d ingest mcap` reads them) or choose one "
                "with --scene", file=str(out))
        if out.is_dir():
            raise InputError("expected a file to write, got a folder", file=str(out))
        return True
    if out.is_file() or out.is_symlink():
        raise InputError("expected a folder (or a .mcap file name) to write into, got a file",
                         file=str(out))
    if out.is_dir() and any(out.iterdir()) and not (out / MANIFEST).is_file():
        raise InputError(
            f"expected an empty folder or an earlier export (with {MANIFEST}), got a folder "
            "with other files; nothing was written", file=str(out))
    return False


def export_mcap(
    dataset: Dataset,
    split: str,
    out: Path,
    *,
    detections: Sequence[str] = (),
    scenes: Sequence[str] | None = None,
    store: Store | None = None,
    min_score: float = 0.0,
    on_scene: Callable[[str], None] | None = None,
) -> ExportResult:
    """Write a dataset split (GT, sensor data, detection sets) as MCAP, one file per scene.

    Args:
        dataset: the ingested dataset.
        split: the split whose scenes are written (scene-table order).
        out: a ``.mcap`` file (exactly one scene) or a folder (``<scene name>.mcap`` per scene
            and :data:`MANIFEST`); either is replaced atomically when complete.
        detections: detection cache keys (or unique prefixes) to add, 3D or 2D.
        scenes: only these scene names of the split.
        store: the store holding the detection cache (default: the dataset's store).
        min_score: leave out detections scored below it.
        on_scene: called with each scene name once its file is written.

    Raises:
        UnknownName: no such split, scene or detection entry.
        InputError: detections of another dataset, a bad output path, a malformed sensor file
            or camera record (nothing is left at ``out`` then).
    """
    out = Path(out)
    if store is None:
        store = Store(dataset.path.parent.parent)
    rows = _choose_scenes(dataset, split, scenes)
    single = _check_out(out, len(rows))
    notes: list[str] = []
    sets = _open_sets(store, dataset, detections, split, notes)
    for s in sets:
        if not any(r["scene_token"] in s.files for r in rows):
            notes.append(f"{s.key} has no detections in the exported scenes")
    stats = _Stats(detections={s.key: 0 for s in sets})
    topics: dict[str, int] = {}
    files: list[SceneFile] = []
    export_info = {
        "dataset": dataset.name,
        "fingerprint": dataset.fingerprint,
        "split": split,
        "detections": ",".join(s.key for s in sets),
        "layout": LAYOUT_VERSION,
        "lt3d_version": lt3d.__version__,
    }
    if dataset.manifest.get("version"):  # the nuScenes version (its splits: mini_*, ...)
        export_info["version"] = str(dataset.manifest["version"])

    def write_all(folder: Path) -> None:
        for start in range(0, len(rows), SCENES_PER_BATCH):
            for scene in _scene_batch(dataset, rows[start:start + SCENES_PER_BATCH]):
                name = scene.row["scene_name"]
                final = out if single else folder / _file_name(name)
                if not single and final.exists():
                    raise InputError(f"expected one scene per file name, got two scenes named "
                                     f"like {name!r}", file=str(out / final.name))
                path = final.with_name(f".{final.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}")
                try:
                    sink = _Sink(path)
                    try:
                        sink.metadata(SCENE_INFO, _scene_info(scene.row))
                        sink.metadata(EXPORT_INFO, export_info)
                        sink.metadata(TOKENS_INFO, _tokens(scene))
                        _SceneWriter(sink, scene, dataset, sets, min_score, stats).write()
                    finally:
                        sink.close()
                    os.replace(path, final)
                finally:
                    path.unlink(missing_ok=True)
                n = sum(sink.counts.values())
                for t, k in sink.counts.items():
                    topics[t] = topics.get(t, 0) + k
                files.append(SceneFile(name, final, final.stat().st_size, n))
                if on_scene is not None:
                    on_scene(name)

    if single:
        out.parent.mkdir(parents=True, exist_ok=True)
        write_all(out.parent)
    else:
        with staged_dir(out, record=False) as staging:
            write_all(staging)
            doc = {**export_info, "detections": [s.key for s in sets],
                   "files": [{"scene": f.scene_name, "file": f.path.name, "bytes": f.bytes,
                              "messages": f.messages} for f in files],
                   "topics": dict(sorted(topics.items()))}
            (staging / MANIFEST).write_text(json.dumps(doc, indent=2, sort_keys=True) + "\n")
        files = [SceneFile(f.scene_name, out / f.path.name, f.bytes, f.messages) for f in files]
    return ExportResult(out, dataset.name, split, tuple(files), dict(sorted(topics.items())),
                        dict(stats.detections), stats.sensor_files, stats.missing,
                        dict(stats.skipped), tuple(notes))


__all__ = [
    "DETECTIONS_PREFIX",
    "EGO_FRAME",
    "GT_TOPIC",
    "MAP_FRAME",
    "TF_TOPIC",
    "ExportResult",
    "RunSelection",
    "SceneFile",
    "calibration_topic",
    "class_colour",
    "detections_topic",
    "export_mcap",
    "image_annotations_topic",
    "image_detections_topic",
    "image_topic",
    "lidar_topic",
    "run_keys",
    "run_selection",
    "sensor_frame",
]

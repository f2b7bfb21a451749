"""Write a complete synthetic dataset in the nuScenes v1.0 format.

Layout under ``DATAROOT``: ``<version>/*.json`` (the 13 tables), ``samples/LIDAR_TOP/*.pcd.bin``,
``samples/CAM_*/*.jpg``, ``maps/<token>.png`` and ``lt3d_synth.json`` (seed, parameters, counts).
Everything is a function of the seed: tokens are hashes of (seed, table, key), random draws come
from generators seeded by (seed, scene[, sample]), nothing reads the clock, JSON is written in a
fixed order and JPEGs with a fixed quality, so the same seed gives the same bytes.

Keyframes only (no intermediate sweeps, no radar: ``num_radar_pts`` is 0). Each keyframe has one
LIDAR_TOP sweep at the sample timestamp and six images staggered as in the real rig, each
``sample_data`` with its own ``ego_pose`` (same token, as in nuScenes). ``num_lidar_pts`` is the
number of written (float32) points inside the annotation box; the visibility level bins the
annotation's visible pixels over its unoccluded pixels, both summed over the six cameras.

``metadata_only=True`` (``lt3d synth --metadata-only``, like the nuScenes metadata download)
writes the same tables, maps and summary but no sensor files: every sweep is still cast and
counted and every camera's id buffer still drawn, so ``num_lidar_pts`` and the visibility levels
(and so every table byte) are those of the full world; only the bytes of the sweeps, the images
and their encoding are skipped. ``lt3d_synth.json`` records the mode (it, and its file count,
differ between the modes; the tables do not).
"""

from __future__ import annotations

import hashlib
import json
import logging
import shutil
import time
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import datetime, timedelta, timezone
from importlib import resources
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from lt3d.io import faults
from lt3d.synth.bodies import make_bodies, part_template
from lt3d.synth.camera import CameraView, ground_layer, make_scenery, make_view, render
from lt3d.synth.catalog import Catalog, load_catalog
from lt3d.synth.geometry import SE3, quat_wxyz_to_matrix, yaw_to_quat_wxyz
from lt3d.synth.lidar import cast_sweep, count_points_in_boxes, make_scan_pattern
from lt3d.synth.rig import Rig, Sensor, load_rig
from lt3d.synth.world import WorldObject, build_scene
from lt3d.typing import NDArrayF64, NDArrayI64

logger = logging.getLogger(__name__)

SUMMARY_FILE = "lt3d_synth.json"
MINI_VERSION = "v1.0-mini"
TRAINVAL_VERSION = "v1.0-trainval"
MAX_MINI_SCENES = 10
VAL_FRACTION = 0.15
TABLES = (
    "attribute",
    "calibrated_sensor",
    "category",
    "ego_pose",
    "instance",
    "log",
    "map",
    "sample",
    "sample_annotation",
    "sample_data",
    "scene",
    "sensor",
    "visibility",
)
VISIBILITY_LEVELS = (
    ("1", "v0-40", 0.0, "visibility of the whole object is between 0 and 40%"),
    ("2", "v40-60", 0.4, "visibility of the whole object is between 40 and 60%"),
    ("3", "v60-80", 0.6, "visibility of the whole object is between 60 and 80%"),
    ("4", "v80-100", 0.8, "visibility of the whole object is between 80 and 100%"),
)
LOCATION_LOGS = {
    "boston-seaport": ("n008", -4),
    "singapore-onenorth": ("n015", 8),
    "singapore-queenstown": ("n015", 8),
    "singapore-hollandvillage": ("n015", 8),
}
CAMERA_JITTER_US = 400
KEYFRAME_JITTER_US = 2500
GENERATED_PATHS = ("samples", "sweeps", "maps", MINI_VERSION, TRAINVAL_VERSION, SUMMARY_FILE)


class Tokens:
    """32-hex tokens derived from the seed and a key, e.g. ``tokens("sample", 3, 17)``."""

    def __init__(self, seed: int) -> None:
        self._prefix = f"lt3d.synth/{seed}/"

    def __call__(self, table: str, *key: object) -> str:
        """The token of a record of ``table`` identified by ``key``."""
        text = self._prefix + table + "/" + "/".join(str(k) for k in key)
        return hashlib.blake2b(text.encode(), digest_size=16).hexdigest()


def _load_splits() -> dict[str, list[str]]:
    text = resources.files("lt3d").joinpath("data/splits/nuscenes.json").read_text("utf-8")
    splits: dict[str, list[str]] = json.loads(text)["splits"]
    return splits


def choose_scenes(
    rng: np.random.Generator, n_scenes: int, splits: dict[str, list[str]],
    val_scenes: int | None = None,
) -> tuple[str, list[tuple[str, str]]]:
    """The nuScenes version and (scene name, split) of each scene, sorted by name.

    Up to 10 scenes use ``v1.0-mini`` and the mini_train / mini_val names (8 + 2 at 10 scenes,
    at least one val scene from 2 scenes on); more use ``v1.0-trainval`` with names drawn from
    train and val (about 85 / 15, at least one of each). ``val_scenes``: how many are val scenes
    instead (e.g. all 150 nuScenes val scenes and a few dozen train scenes); at least one scene
    stays a train scene.

    Raises:
        ValueError: more scenes than the official train + val lists hold, or more val scenes
            than the val list holds (or than ``n_scenes - 1``).
    """
    if n_scenes <= MAX_MINI_SCENES:
        version, train_key, val_key = MINI_VERSION, "mini_train", "mini_val"
        n_val = 0 if n_scenes == 1 else max(1, round(n_scenes * 0.2))
    else:
        version, train_key, val_key = TRAINVAL_VERSION, "train", "val"
        n_val = max(1, round(n_scenes * VAL_FRACTION))
    if val_scenes is not None:
        most = min(len(splits[val_key]), n_scenes - 1)
        if not 1 <= val_scenes <= most:
            raise ValueError(f"val_scenes: expected 1..{most} for {n_scenes} scenes "
                             f"({version} has {len(splits[val_key])} {val_key} scenes), "
                             f"got {val_scenes}")
        n_val = val_scenes
    n_val = min(n_val, len(splits[val_key]))
    n_train = n_scenes - n_val
    if n_train > len(splits[train_key]) or n_train < 1:
        have = len(splits[train_key]) + len(splits[val_key])
        raise ValueError(f"scenes: expected 1..{have}, got {n_scenes}"
                         + (f" with {n_val} val scenes" if val_scenes is not None else ""))
    train = rng.choice(splits[train_key], size=n_train, replace=False)
    val = rng.choice(splits[val_key], size=n_val, replace=False)
    chosen = [(str(n), train_key) for n in train] + [(str(n), val_key) for n in val]
    return version, sorted(chosen)


def allocate_instances(
    rng: np.random.Generator, catalog: Catalog, scene_splits: list[str],
    instances_per_scene: int | None = None,
) -> list[dict[str, tuple[int, int]]]:
    """How many instances of each category each scene gets: category -> (count, guaranteed).

    Per split, a category gets its expected share of ``instances_per_scene * scenes`` (randomly
    rounded) but at least its ``min_per_split``; instances go to random scenes of the split.
    ``instances_per_scene``: default the catalog's ``[world]`` value.
    """
    out: list[dict[str, tuple[int, int]]] = [{} for _ in scene_splits]
    total_weight = sum(c.weight for c in catalog.categories.values())
    per_scene = instances_per_scene or catalog.world.instances_per_scene
    for split in dict.fromkeys(scene_splits):
        members = [i for i, s in enumerate(scene_splits) if s == split]
        n_instances = len(members) * per_scene
        for name, cat in catalog.categories.items():
            expected = n_instances * cat.weight / total_weight
            count = int(expected) + int(rng.random() < expected - int(expected))
            count = max(count, cat.min_per_split)
            picks = rng.integers(0, len(members), size=count)
            for j, pick in enumerate(picks):
                n, g = out[members[int(pick)]].get(name, (0, 0))
                out[members[int(pick)]][name] = (n + 1, g + int(j < cat.min_per_split))
    return out


def _visibility_token(fraction: float) -> str:
    token = VISIBILITY_LEVELS[0][0]
    for tok, _level, lo, _desc in VISIBILITY_LEVELS:
        if fraction >= lo:
            token = tok
    return token


def _floats(values: NDArrayF64 | list[float] | tuple[float, ...]) -> list[float]:
    return [float(v) for v in values]


@dataclass
class _Tables:
    """The 13 nuScenes tables being built."""

    records: dict[str, list[dict[str, Any]]] = field(
        default_factory=lambda: {name: [] for name in TABLES}
    )

    def add(self, table: str, record: dict[str, Any]) -> None:
        self.records[table].append(record)


class _Writer:
    """Writes files under the data root, encoding images on a small thread pool."""

    def __init__(self, root: Path, jpeg_quality: int) -> None:
        self.root = root
        self.jpeg_params = [int(cv2.IMWRITE_JPEG_QUALITY), jpeg_quality]
        self._pool = ThreadPoolExecutor(max_workers=2)
        self._pending: list[Future[None]] = []
        self.files = 0

    def write_bytes(self, rel: str, data: bytes) -> None:
        path = self.root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        faults.point("synth", path)
        path.write_bytes(data)
        self.files += 1

    def _write_jpeg(self, rel: str, image: np.ndarray) -> None:
        ok, buf = cv2.imencode(".jpg", image, self.jpeg_params)
        if not ok:
            raise RuntimeError(f"{rel}: JPEG encoding failed")
        faults.point("synth", self.root / rel)
        (self.root / rel).write_bytes(buf.tobytes())

    def write_jpeg(self, rel: str, image: np.ndarray) -> None:
        (self.root / rel).parent.mkdir(parents=True, exist_ok=True)
        self._pending.append(self._pool.submit(self._write_jpeg, rel, image))
        self.files += 1
        if len(self._pending) > 24:
            self._drain(12)

    def _drain(self, keep: int = 0) -> None:
        while len(self._pending) > keep:
            self._pending.pop(0).result()

    def close(self) -> None:
        self._drain()
        self._pool.shutdown()


@contextmanager
def _writer(root: Path, jpeg_quality: int) -> Iterator[_Writer]:
    writer = _Writer(root, jpeg_quality)
    try:
        yield writer
    finally:
        writer.close()


def _prepare_root(dataroot: Path) -> None:
    if dataroot.exists() and any(dataroot.iterdir()):
        marker = dataroot / SUMMARY_FILE
        previous: dict[str, Any] = {}
        if marker.is_file():
            previous = json.loads(marker.read_text())
        if previous.get("simulated") is not True:
            raise FileExistsError(
                f"{dataroot}: expected an empty folder or a previous lt3d synth world, "
                "got other files"
            )
        for name in GENERATED_PATHS:
            path = dataroot / name
            if path.is_dir():
                shutil.rmtree(path)
            elif path.exists():
                path.unlink()
    dataroot.mkdir(parents=True, exist_ok=True)


@dataclass
class _Counts:
    instances: dict[str, dict[str, int]] = field(default_factory=dict)
    annotations: dict[str, dict[str, int]] = field(default_factory=dict)
    with_points: dict[str, dict[str, int]] = field(default_factory=dict)
    visibility: dict[str, int] = field(default_factory=dict)

    def bump(self, table: dict[str, dict[str, int]], split: str, category: str) -> None:
        for key in ("all", split):
            table.setdefault(key, {})
            table[key][category] = table[key].get(category, 0) + 1


def _scene_log(rng: np.random.Generator, location: str) -> tuple[str, str, int]:
    """Log name, capture date and log start (µs since the epoch) of a synthetic drive."""
    vehicle, utc_offset_h = LOCATION_LOGS[location]
    day = datetime(2018, 7, 20) + timedelta(days=int(rng.integers(0, 110)))
    start = day.replace(
        hour=int(rng.integers(8, 19)),
        minute=int(rng.integers(0, 60)),
        second=int(rng.integers(0, 60)),
        tzinfo=timezone(timedelta(hours=utc_offset_h)),
    )
    sign = "+" if utc_offset_h >= 0 else "-"
    name = f"{vehicle}-{start:%Y-%m-%d-%H-%M-%S}{sign}{abs(utc_offset_h):02d}00"
    return name, f"{start:%Y-%m-%d}", int(start.timestamp()) * 1_000_000


def _pose_record(token: str, timestamp: int, xy: NDArrayF64, yaw: float) -> dict[str, Any]:
    quat = yaw_to_quat_wxyz(np.array([yaw]))[0]
    return {
        "token": token,
        "timestamp": timestamp,
        "rotation": _floats(quat),
        "translation": [float(xy[0]), float(xy[1]), 0.0],
    }


def _se3(record: dict[str, Any]) -> SE3:
    return SE3.from_quat(record["translation"], record["rotation"])


@dataclass
class _Context:
    seed: int
    catalog: Catalog
    rig: Rig
    tokens: Tokens
    tables: _Tables
    writer: _Writer
    counts: _Counts
    views: list[CameraView]
    metadata_only: bool = False


@dataclass(frozen=True)
class _Boxes:
    """The annotation boxes of one keyframe, exactly as written (so points are counted in them)."""

    objects: list[WorldObject]
    translation: list[list[float]]
    rotation: list[list[float]]
    size: list[list[float]]


class _SceneWriter:
    """Lays out one scene and writes its records and sensor files, keyframe by keyframe."""

    def __init__(
        self,
        ctx: _Context,
        scene_idx: int,
        name: str,
        split: str,
        location: str,
        placements: dict[str, tuple[int, int]],
        n_samples: int,
    ) -> None:
        self.ctx = ctx
        self.idx = scene_idx
        self.name = name
        self.split = split
        self.location = location
        self.world = ctx.catalog.world
        self.n_samples = n_samples
        rng = np.random.default_rng([ctx.seed, 1, scene_idx])
        self.log_name, self.date, log_start_us = _scene_log(rng, location)
        self.start_us = log_start_us + int(rng.integers(10_000_000, 900_000_000))
        jitter = rng.integers(-KEYFRAME_JITTER_US, KEYFRAME_JITTER_US + 1, size=n_samples)
        jitter[0] = 0
        steps = np.arange(n_samples) * self.world.keyframe_interval_us
        self.sample_us = self.start_us + steps + jitter
        self.times_s = (self.sample_us - self.start_us) / 1e6
        self.scene = build_scene(rng, ctx.catalog, placements, self.times_s, location)
        objects = self.scene.objects
        margin = self.world.surface_margin_m
        self.templates = [part_template(o, ctx.catalog, margin) for o in objects]
        self.pattern = make_scan_pattern(self.world)
        self.sensors: list[Sensor] = [ctx.rig.lidar, *ctx.rig.cameras]
        self.tracked = [o for o in objects if o.category is not None and o.annotated.any()]
        self.ann_token: dict[tuple[int, int], str] = {
            (o.oid, int(k)): self.tok("sample_annotation", o.oid, int(k))
            for o in self.tracked
            for k in np.nonzero(o.annotated)[0]
        }
        self.ego_xy, self.ego_yaw = self.scene.ego_pose(self.times_s)
        self.centres_xy = np.stack([o.xy_m for o in objects])  # (O, T, 2)
        self.half_diag = np.array(
            [0.5 * np.hypot(o.size_wlh_m[0], o.size_wlh_m[1]) for o in objects]
        )
        self.is_building = np.array([o.category is None for o in objects])
        self.annotated = np.stack([o.annotated for o in objects])  # (O, T)

    def tok(self, table: str, *key: object) -> str:
        """Token of a record of this scene."""
        return self.ctx.tokens(table, self.idx, *key)

    def write(self) -> None:
        """Write the scene's log, calibration, keyframes, instances and scene record."""
        tables = self.ctx.tables
        tables.add(
            "log",
            {
                "token": self.tok("log"),
                "logfile": self.log_name,
                "vehicle": self.log_name.split("-", 1)[0],
                "date_captured": self.date,
                "location": self.location,
            },
        )
        for sensor in self.sensors:
            tables.add(
                "calibrated_sensor",
                {
                    "token": self.tok("calibrated_sensor", sensor.channel),
                    "sensor_token": self.ctx.tokens("sensor", sensor.channel),
                    "translation": _floats(sensor.translation_m),
                    "rotation": _floats(sensor.rotation_wxyz),
                    "camera_intrinsic": [_floats(row) for row in sensor.intrinsic],
                },
            )
        for k in range(self.n_samples):
            self._keyframe(k)
        for obj in self.tracked:
            if obj.category is None:
                continue
            ks = np.nonzero(obj.annotated)[0]
            tables.add(
                "instance",
                {
                    "token": self.tok("instance", obj.oid),
                    "category_token": self.ctx.tokens("category", obj.category),
                    "nbr_annotations": len(ks),
                    "first_annotation_token": self.ann_token[(obj.oid, int(ks[0]))],
                    "last_annotation_token": self.ann_token[(obj.oid, int(ks[-1]))],
                },
            )
            self.ctx.counts.bump(self.ctx.counts.instances, self.split, obj.category)
        tables.add(
            "scene",
            {
                "token": self.tok("scene"),
                "log_token": self.tok("log"),
                "nbr_samples": self.n_samples,
                "first_sample_token": self.tok("sample", 0),
                "last_sample_token": self.tok("sample", self.n_samples - 1),
                "name": self.name,
                "description": self.scene.description,
            },
        )

    def _boxes(self, k: int) -> _Boxes:
        objs = [self.scene.objects[int(i)] for i in np.nonzero(self.annotated[:, k])[0]]
        return _Boxes(
            objects=objs,
            translation=[
                [float(o.xy_m[k, 0]), float(o.xy_m[k, 1]), 0.5 * o.size_wlh_m[2]] for o in objs
            ],
            rotation=[_floats(yaw_to_quat_wxyz(np.array([o.yaw_rad[k]]))[0]) for o in objs],
            size=[_floats(o.size_wlh_m) for o in objs],
        )

    def _keyframe(self, k: int) -> None:
        n = self.n_samples
        self.ctx.tables.add(
            "sample",
            {
                "token": self.tok("sample", k),
                "timestamp": int(self.sample_us[k]),
                "prev": self.tok("sample", k - 1) if k > 0 else "",
                "next": self.tok("sample", k + 1) if k + 1 < n else "",
                "scene_token": self.tok("scene"),
            },
        )
        rng = np.random.default_rng([self.ctx.seed, 2, self.idx, k])
        boxes = self._boxes(k)
        lidar_file, n_points = self._lidar(k, boxes)
        files, visibility = self._cameras(k, boxes, rng)
        files[self.ctx.rig.lidar.channel] = lidar_file
        self._sample_data(k, files)
        self._annotations(k, boxes, n_points, visibility)

    def _gap_m(self, k: int) -> NDArrayF64:
        """Lower bound of each object's xy distance to the ego at keyframe k."""
        dist = np.linalg.norm(self.centres_xy[:, k] - self.ego_xy[k], axis=1)
        gap: NDArrayF64 = dist - self.half_diag
        return gap

    def _lidar(self, k: int, boxes: _Boxes) -> tuple[tuple[str, int], NDArrayI64]:
        """Scan and write the sweep (not in metadata-only mode); count the points in each box."""
        lidar = self.ctx.rig.lidar
        ts = int(self.sample_us[k])
        token = self.tok("sample_data", lidar.channel, k)
        pose = _pose_record(token, ts, self.ego_xy[k], float(self.ego_yaw[k]))
        self.ctx.tables.add("ego_pose", pose)
        global_SE3_lidar = _se3(pose).compose(lidar.ego_SE3_sensor)
        # Annotated objects and nearby buildings; unannotated objects are never scanned.
        near_building = self.is_building & (self._gap_m(k) <= self.world.lidar_max_range_m)
        oids = np.nonzero(self.annotated[:, k] | near_building)[0].astype(np.int64)
        bodies = make_bodies(self.scene, self.templates, k, oids)
        rng = np.random.default_rng([self.ctx.seed, 3, self.idx, k])
        sweep = cast_sweep(self.pattern, global_SE3_lidar, bodies, self.world, rng,
                           intensity=not self.ctx.metadata_only)
        filename = f"samples/{lidar.channel}/{self.log_name}__{lidar.channel}__{ts}.pcd.bin"
        if not self.ctx.metadata_only:
            self.ctx.writer.write_bytes(filename, sweep.to_bytes())
        if not boxes.objects:
            return (filename, ts), np.zeros(0, dtype=np.int64)
        n_points = count_points_in_boxes(
            sweep,
            global_SE3_lidar,
            self.pattern,
            np.asarray(boxes.translation),
            quat_wxyz_to_matrix(np.asarray(boxes.rotation)),
            np.asarray(boxes.size),
        )
        return (filename, ts), n_points

    def _cameras(
        self, k: int, boxes: _Boxes, rng: np.random.Generator
    ) -> tuple[dict[str, tuple[str, int]], NDArrayF64]:
        """Render and write the six images; the visible fraction of each annotation box.

        In metadata-only mode only the id buffers are drawn (the same pixel counts), no image.
        """
        oids = np.nonzero(self._gap_m(k) <= self.world.render_radius_m)[0].astype(np.int64)
        bodies = make_bodies(self.scene, self.templates, k, oids)
        ground = None
        if not self.ctx.metadata_only:
            s_ego = float(self.scene.ego.s_at(self.times_s[k : k + 1])[0])
            ground = ground_layer(self.scene.road, s_ego, self.world, self.location)
        scenery = make_scenery(bodies, self.scene.sun_dir, self.annotated[oids, k], ground)
        visible = np.zeros(len(oids), dtype=np.int64)
        unoccluded = np.zeros(len(oids), dtype=np.int64)
        jitter = rng.integers(-CAMERA_JITTER_US, CAMERA_JITTER_US + 1, size=len(self.ctx.views))
        files: dict[str, tuple[str, int]] = {}
        for view, dt_us in zip(self.ctx.views, jitter, strict=True):
            cam = view.sensor
            ts = int(self.sample_us[k]) + cam.timestamp_offset_us + int(dt_us)
            xy, yaw = self.scene.ego_pose(np.array([(ts - self.start_us) / 1e6]))
            pose = _pose_record(self.tok("sample_data", cam.channel, k), ts, xy[0], float(yaw[0]))
            self.ctx.tables.add("ego_pose", pose)
            result = render(view, _se3(pose).compose(cam.ego_SE3_sensor), scenery)
            visible += result.visible_px
            unoccluded += result.unoccluded_px
            filename = f"samples/{cam.channel}/{self.log_name}__{cam.channel}__{ts}.jpg"
            if result.image_bgr is not None:
                self.ctx.writer.write_jpeg(filename, result.image_bgr)
            files[cam.channel] = (filename, ts)
        row_of = {int(oid): i for i, oid in enumerate(oids)}
        fraction = np.zeros(len(boxes.objects))
        for a, obj in enumerate(boxes.objects):
            row = row_of.get(obj.oid)
            if row is not None and unoccluded[row] > 0:
                fraction[a] = min(1.0, visible[row] / unoccluded[row])
        return files, fraction

    def _sample_data(self, k: int, files: dict[str, tuple[str, int]]) -> None:
        for sensor in self.sensors:
            token = self.tok("sample_data", sensor.channel, k)
            filename, ts = files[sensor.channel]
            is_cam = sensor.modality == "camera"
            self.ctx.tables.add(
                "sample_data",
                {
                    "token": token,
                    "sample_token": self.tok("sample", k),
                    "ego_pose_token": token,  # as in nuScenes, one ego pose per sample_data
                    "calibrated_sensor_token": self.tok("calibrated_sensor", sensor.channel),
                    "timestamp": ts,
                    "fileformat": "jpg" if is_cam else "pcd",
                    "is_key_frame": True,
                    "height": sensor.height_px if is_cam else 0,
                    "width": sensor.width_px if is_cam else 0,
                    "filename": filename,
                    "prev": self.tok("sample_data", sensor.channel, k - 1) if k > 0 else "",
                    "next": (
                        self.tok("sample_data", sensor.channel, k + 1)
                        if k + 1 < self.n_samples
                        else ""
                    ),
                },
            )

    def _annotations(
        self, k: int, boxes: _Boxes, n_points: NDArrayI64, visibility: NDArrayF64
    ) -> None:
        counts = self.ctx.counts
        for a, obj in enumerate(boxes.objects):
            if obj.category is None:  # buildings are never annotated
                continue
            vis_token = _visibility_token(float(visibility[a]))
            moving = obj.speed_mps[k] >= self.world.moving_speed_mps
            attr = obj.attribute if moving else obj.stopped_attribute
            self.ctx.tables.add(
                "sample_annotation",
                {
                    "token": self.ann_token[(obj.oid, k)],
                    "sample_token": self.tok("sample", k),
                    "instance_token": self.tok("instance", obj.oid),
                    "visibility_token": vis_token,
                    "attribute_tokens": []
                    if attr is None
                    else [self.ctx.tokens("attribute", attr)],
                    "translation": boxes.translation[a],
                    "size": boxes.size[a],
                    "rotation": boxes.rotation[a],
                    "prev": self.ann_token.get((obj.oid, k - 1), ""),
                    "next": self.ann_token.get((obj.oid, k + 1), ""),
                    "num_lidar_pts": int(n_points[a]),
                    "num_radar_pts": 0,
                },
            )
            counts.bump(counts.annotations, self.split, obj.category)
            if n_points[a] > 0:
                counts.bump(counts.with_points, self.split, obj.category)
            counts.visibility[vis_token] = counts.visibility.get(vis_token, 0) + 1


def _static_tables(ctx: _Context, locations_logs: dict[str, list[str]]) -> None:
    tok, tables, catalog = ctx.tokens, ctx.tables, ctx.catalog
    for name, cat in catalog.categories.items():
        tables.add(
            "category",
            {
                "token": tok("category", name),
                "name": name,
                "description": cat.description,
                "index": cat.index,
            },
        )
    for name, desc in catalog.attributes.items():
        tables.add(
            "attribute", {"token": tok("attribute", name), "name": name, "description": desc}
        )
    for token, level, _lo, desc in VISIBILITY_LEVELS:
        tables.add("visibility", {"description": desc, "token": token, "level": level})
    for sensor in (ctx.rig.lidar, *ctx.rig.cameras):
        tables.add(
            "sensor",
            {
                "token": tok("sensor", sensor.channel),
                "channel": sensor.channel,
                "modality": sensor.modality,
            },
        )
    for location in LOCATION_LOGS:
        map_token = tok("map", location)
        filename = f"maps/{map_token}.png"
        tables.add(
            "map",
            {
                "category": "semantic_prior",
                "token": map_token,
                "filename": filename,
                "log_tokens": locations_logs.get(location, []),
            },
        )
        mask = np.zeros((64, 64), dtype=np.uint8)
        mask[24:40, :] = 255
        ok, png = cv2.imencode(".png", mask)
        if not ok:
            raise RuntimeError(f"{filename}: PNG encoding failed")
        ctx.writer.write_bytes(filename, png.tobytes())


@dataclass(frozen=True)
class SceneJob:
    """One scene of a world to write: everything :func:`write_scene` needs (picklable)."""

    dataroot: str
    seed: int
    index: int
    name: str
    split: str
    location: str
    placements: dict[str, tuple[int, int]]
    samples_per_scene: int
    metadata_only: bool = False


#: Runs the scene jobs (in order or not) and returns their results in job order.
SceneMap = Callable[
    [Callable[[SceneJob], dict[str, Any]], list[SceneJob]], Iterable[dict[str, Any]]
]


def write_scene(job: SceneJob) -> dict[str, Any]:
    """Write one scene's sensor files; return its table records, counts and file count.

    With ``job.metadata_only`` no sensor file is written (the records are the same).
    Scenes are independent (generators seeded by (seed, scene), tokens derived from keys), so
    they can be written in any order or process; :func:`generate` concatenates the records in
    scene order, which gives the same tables as writing them one after the other.
    """
    catalog, rig = load_catalog(), load_rig()
    image = not job.metadata_only
    views = [make_view(cam, catalog.world, image=image) for cam in rig.cameras]
    counts = _Counts()
    tables = _Tables()
    with _writer(Path(job.dataroot), catalog.world.jpeg_quality) as writer:
        ctx = _Context(job.seed, catalog, rig, Tokens(job.seed), tables, writer, counts, views,
                       job.metadata_only)
        _SceneWriter(ctx, job.index, job.name, job.split, job.location, job.placements,
                     job.samples_per_scene).write()
        n_files = writer.files
    logger.info("scene %s (%s) written", job.name, job.split)
    return {"records": tables.records, "files": n_files,
            "counts": {"instances": counts.instances, "annotations": counts.annotations,
                       "with_points": counts.with_points, "visibility": counts.visibility}}


def plan_scenes(
    dataroot: Path, *, scenes: int = 10, samples_per_scene: int = 20, seed: int = 0,
    metadata_only: bool = False, val_scenes: int | None = None,
    instances_per_scene: int | None = None,
) -> tuple[str, list[SceneJob]]:
    """The nuScenes version and the scene jobs of a world (see :func:`generate`)."""
    if scenes < 1:
        raise ValueError(f"scenes: expected >= 1, got {scenes}")
    if samples_per_scene < 1:
        raise ValueError(f"samples_per_scene: expected >= 1, got {samples_per_scene}")
    if seed < 0:
        raise ValueError(f"seed: expected >= 0, got {seed}")
    if instances_per_scene is not None and instances_per_scene < 1:
        raise ValueError(f"instances_per_scene: expected >= 1, got {instances_per_scene}")
    catalog = load_catalog()
    rng = np.random.default_rng([seed, 0])
    version, chosen = choose_scenes(rng, scenes, _load_splits(), val_scenes)
    location_names = list(catalog.world.locations)
    probs = np.array([catalog.world.locations[n] for n in location_names])
    locations = [
        location_names[int(i)]
        for i in rng.choice(len(location_names), size=len(chosen), p=probs / probs.sum())
    ]
    allocation = allocate_instances(rng, catalog, [split for _, split in chosen],
                                    instances_per_scene)
    jobs = [
        SceneJob(str(dataroot), seed, i, name, split, locations[i], allocation[i],
                 samples_per_scene, metadata_only)
        for i, (name, split) in enumerate(chosen)
    ]
    return version, jobs


def _merge_counts(counts: _Counts, part: dict[str, Any]) -> None:
    for key in ("instances", "annotations", "with_points"):
        table: dict[str, dict[str, int]] = getattr(counts, key)
        for split, per_cat in part[key].items():
            row = table.setdefault(split, {})
            for cat, n in per_cat.items():
                row[cat] = row.get(cat, 0) + int(n)
    for tok, n in part["visibility"].items():
        counts.visibility[tok] = counts.visibility.get(tok, 0) + int(n)


def generate(
    dataroot: Path, *, scenes: int = 10, samples_per_scene: int = 20, seed: int = 0,
    scene_map: SceneMap | None = None, resume: bool = False, metadata_only: bool = False,
    val_scenes: int | None = None, instances_per_scene: int | None = None,
) -> dict[str, Any]:
    """Write a synthetic nuScenes-format dataset.

    Args:
        dataroot: output folder; it must be empty, absent, or hold a previous synthetic world
            (whose generated files are replaced).
        scenes: number of scenes; up to 10 give ``v1.0-mini`` with the official mini scene names,
            more give ``v1.0-trainval`` with train / val scene names.
        samples_per_scene: keyframes per scene (2 Hz, as nuScenes).
        seed: non-negative seed; the same seed gives the same bytes in every file.
        scene_map: runs the scene jobs (default: one after the other, here); e.g. on other
            processes sharing ``dataroot``, or returning results staged by an earlier run.
        resume: ``dataroot`` is a staging folder with scenes already written (by
            :func:`write_scene`): keep its files.
        metadata_only: write the tables, maps and summary only, no sensor files (no
            ``.pcd.bin``, no ``.jpg``); the tables are byte-identical to the full world's.
        val_scenes: how many scenes are val scenes (default: see :func:`choose_scenes`).
        instances_per_scene: the mean number of tracked objects per scene (default: the
            catalog's, 32); annotations per sample grow with it.

    Returns:
        The summary also written to ``DATAROOT/lt3d_synth.json``: ``simulated: true``, the seed
        and parameters (``metadata_only`` among them), the nuScenes version, per-table record
        counts, per-category instance and annotation counts overall and per split, and the
        rig's provenance.

    Raises:
        ValueError: a non-positive size or ``instances_per_scene``, a negative seed or an
            impossible ``val_scenes``.
        FileExistsError: ``dataroot`` holds files that are not a synthetic world.
    """
    started = time.perf_counter()
    dataroot = Path(dataroot)
    version, jobs = plan_scenes(dataroot, scenes=scenes, samples_per_scene=samples_per_scene,
                                seed=seed, metadata_only=metadata_only, val_scenes=val_scenes,
                                instances_per_scene=instances_per_scene)
    catalog, rig = load_catalog(), load_rig()
    chosen = [(j.name, j.split) for j in jobs]
    if not resume:
        _prepare_root(dataroot)
    dataroot.mkdir(parents=True, exist_ok=True)
    counts = _Counts()
    tokens = Tokens(seed)
    tables = _Tables()
    n_files = 0
    for part in (scene_map or map)(write_scene, jobs):
        for name, records in part["records"].items():
            tables.records[name].extend(records)
        _merge_counts(counts, part["counts"])
        n_files += int(part["files"])
    with _writer(dataroot, catalog.world.jpeg_quality) as writer:
        ctx = _Context(seed, catalog, rig, tokens, tables, writer, counts, [], metadata_only)
        logs_by_location: dict[str, list[str]] = {}
        for i, job in enumerate(jobs):
            logs_by_location.setdefault(job.location, []).append(tokens("log", i))
        _static_tables(ctx, logs_by_location)
        n_files += writer.files
    table_dir = dataroot / version
    table_dir.mkdir(parents=True, exist_ok=True)
    for name in TABLES:
        text = json.dumps(tables.records[name], indent=0)
        (table_dir / f"{name}.json").write_text(text + "\n")
    summary = _summary(seed, version, scenes, samples_per_scene, chosen, catalog, rig, tables,
                       counts, n_files, metadata_only, val_scenes, instances_per_scene)
    (dataroot / SUMMARY_FILE).write_text(json.dumps(summary, indent=2, sort_keys=True) + "\n")
    logger.info(
        "synthetic %s world written to %s in %.1f s",
        version,
        dataroot,
        time.perf_counter() - started,
    )
    return summary


def _summary(
    seed: int,
    version: str,
    scenes: int,
    samples_per_scene: int,
    chosen: list[tuple[str, str]],
    catalog: Catalog,
    rig: Rig,
    tables: _Tables,
    counts: _Counts,
    n_files: int,
    metadata_only: bool = False,
    val_scenes: int | None = None,
    instances_per_scene: int | None = None,
) -> dict[str, Any]:
    names = list(catalog.categories)

    def per_category(table: dict[str, dict[str, int]], key: str) -> dict[str, int]:
        got = table.get(key, {})
        return {n: got.get(n, 0) for n in names}

    splits: dict[str, Any] = {}
    for split in dict.fromkeys(s for _, s in chosen):
        scene_names = [n for n, s in chosen if s == split]
        splits[split] = {
            "scenes": scene_names,
            "samples": len(scene_names) * samples_per_scene,
            "instances_per_category": per_category(counts.instances, split),
            "annotations_per_category": per_category(counts.annotations, split),
            "annotations_with_lidar_pts_per_category": per_category(counts.with_points, split),
        }
    return {
        "simulated": True,
        "generator": "lt3d.synth",
        "format": "nuScenes v1.0",
        "version": version,
        "seed": seed,
        "parameters": {
            "scenes": scenes,
            "samples_per_scene": samples_per_scene,
            "instances_per_scene": instances_per_scene or catalog.world.instances_per_scene,
            "keyframe_interval_us": catalog.world.keyframe_interval_us,
            "keyframes_only": True,
            "radar": False,
            "metadata_only": metadata_only,
            **({"val_scenes": val_scenes} if val_scenes is not None else {}),
        },
        "rig_provenance": rig.provenance,
        "counts": {
            "tables": {name: len(tables.records[name]) for name in TABLES},
            "files": n_files,
            "instances_per_category": per_category(counts.instances, "all"),
            "annotations_per_category": per_category(counts.annotations, "all"),
            "annotations_with_lidar_pts_per_category": per_category(counts.with_points, "all"),
            "annotations_per_visibility": {
                tok: counts.visibility.get(tok, 0) for tok, *_ in VISIBILITY_LEVELS
            },
        },
        "splits": splits,
    }

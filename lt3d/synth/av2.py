"""Write a synthetic world in the Argoverse 2 sensor-dataset layout (SIMULATED data).

The world is that of :mod:`lt3d.synth` (roads, motion, bodies, the ray-cast LiDAR and the
rendered cameras), seen by the sensors of a real Argoverse 2 car (``data/av2_rig.json``, extracted
from the av2-api test log ``7fab2350-...`` by ``scripts/extract_av2_rig.py``) and labelled with the
26 AV2 categories of the LT3D AV2 protocol in long-tailed proportions
(``data/av2_categories.toml``). Layout under ``DATAROOT``::

    <split>/<log_id>/annotations.feather           one row per box and LiDAR sweep (ego frame)
    <split>/<log_id>/city_SE3_egovehicle.feather   the ego pose at every sensor timestamp
    <split>/<log_id>/calibration/intrinsics.feather
    <split>/<log_id>/calibration/egovehicle_SE3_sensor.feather
    <split>/<log_id>/sensors/lidar/<ns>.feather     the two LiDARs' points, ego frame
    <split>/<log_id>/sensors/cameras/<cam>/<ns>.jpg the seven ring cameras
    <split>/<log_id>/map/log_map_archive_<log_id>____<CITY>_city_<n>.json   drivable areas
    <split>/<log_id>/map/<log_id>___img_Sim2_city.json          ground raster's Sim(2)
    <split>/<log_id>/map/<log_id>_ground_height_surface____<CITY>.npy   ground heights
    lt3d_synth.json                                seed, parameters, counts (``simulated: true``)

Every LiDAR sweep is annotated (10 Hz, as AV2). ``num_interior_pts`` is the number of written
points (float16, ego frame, both LiDARs) inside the box, faces included. The images are rendered
with an ideal pinhole, so ``intrinsics.feather`` carries the real fx, fy, cx, cy and image sizes
but k1 = k2 = k3 = 0 (the real distortion coefficients are kept in the rig file). The ground is
the plane z = 0 of the city frame (the ground-height raster is zero); the drivable areas cover the
road's lanes, so av2's ROI (drivable area dilated by 5 m) covers the road and its edges.

``metadata_only=True`` writes the same annotations, poses, calibration and maps but no sensor
files (no ``.feather`` sweeps, no ``.jpg``): every sweep is still cast, so ``num_interior_pts``
(and so every table byte) is that of the full world. Same seed, same bytes.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import logging
import tomllib
import uuid
from collections.abc import Callable, Iterable
from dataclasses import dataclass, replace
from functools import cache
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.feather as feather

from lt3d.synth.bodies import make_bodies, part_template
from lt3d.synth.catalog import Catalog, Category, load_catalog
from lt3d.synth.geometry import SE3, yaw_to_quat_wxyz
from lt3d.synth.lidar import cast_sweep, make_scan_pattern
from lt3d.synth.rig import Sensor, _sensor
from lt3d.synth.world import build_scene
from lt3d.typing import NDArrayF64, NDArrayI64

logger = logging.getLogger(__name__)

SUMMARY_FILE = "lt3d_synth.json"
SPLITS = ("train", "val", "test")
GENERATED_PATHS = (*SPLITS, SUMMARY_FILE)
LIDARS = ("up_lidar", "down_lidar")
RING_CAMERAS = ("ring_front_center", "ring_front_left", "ring_front_right", "ring_rear_left",
                "ring_rear_right", "ring_side_left", "ring_side_right")
STEREO_CAMERAS = ("stereo_front_left", "stereo_front_right")
VAL_FRACTION = 0.15
SWEEP_JITTER_US = 2500
CAMERA_JITTER_US = 400
#: Start of the synthetic logs' clock: GPS time in ns, as AV2's timestamps (early 2020).
EPOCH_NS = 315_960_000_000_000_000
MAP_MARGIN_M = 150.0          # drivable areas and the ground raster reach this far past the ego
MAP_CHUNK_M = 25.0            # drivable-area polygons are this long along the road
GROUND_RASTER_SCALE = 1.0     # ground-height raster: pixels per metre (Sim(2) scale)


@dataclass(frozen=True)
class Av2Rig:
    """The two LiDARs, seven ring cameras and two stereo cameras of an AV2 car.

    Attributes:
        lidars: ``up_lidar`` and ``down_lidar``.
        cameras: the ring cameras in :data:`RING_CAMERAS` order (rendered).
        stereo: the stereo cameras (calibration only; no images are written for them).
        distortion: the real k1, k2, k3 of each camera (not applied: images are pinhole).
        provenance: where the numbers come from.
    """

    lidars: tuple[Sensor, Sensor]
    cameras: tuple[Sensor, ...]
    stereo: tuple[Sensor, ...]
    distortion: dict[str, tuple[float, float, float]]
    provenance: dict[str, str]


@cache
def load_av2_rig() -> Av2Rig:
    """The packaged rig (``lt3d/synth/data/av2_rig.json``)."""
    text = resources.files("lt3d.synth").joinpath("data/av2_rig.json").read_text("utf-8")
    raw = json.loads(text)
    sensors = raw["sensors"]
    missing = [c for c in (*LIDARS, *RING_CAMERAS, *STEREO_CAMERAS) if c not in sensors]
    if missing:
        raise ValueError(f"av2_rig.json: expected all 11 sensors, missing {missing}")
    distortion = {name: (float(k[0]), float(k[1]), float(k[2]))
                  for name, s in sensors.items() if (k := s.get("distortion_k1_k2_k3"))}
    up, down = (_sensor(n, sensors[n]) for n in LIDARS)
    return Av2Rig(
        lidars=(up, down),
        cameras=tuple(_sensor(c, sensors[c]) for c in RING_CAMERAS),
        stereo=tuple(_sensor(c, sensors[c]) for c in STEREO_CAMERAS),
        distortion=distortion,
        provenance={str(k): str(v) for k, v in raw["provenance"].items()},
    )


@dataclass(frozen=True)
class Av2Catalog:
    """The world's catalog with the AV2 object kinds, and each kind's AV2 category.

    Attributes:
        catalog: a :class:`~lt3d.synth.catalog.Catalog` whose categories are the AV2 object kinds
            (keys of ``av2_categories.toml``) and whose world has the AV2 overrides.
        av2_category: object kind -> AV2 category.
    """

    catalog: Catalog
    av2_category: dict[str, str]


def _av2_kind(base: Catalog, key: str, raw: dict[str, Any]) -> Category:
    like = str(raw["like"])
    if like not in base.categories:
        raise ValueError(f"av2_categories.toml category.{key}.like: expected a category of "
                         f"categories.toml, got {like!r}")
    cat = base.categories[like]
    behaviours = cat.behaviours
    if "behaviours" in raw:
        picks = [int(i) for i in raw["behaviours"]]
        if not picks or any(not 0 <= i < len(behaviours) for i in picks):
            raise ValueError(f"av2_categories.toml category.{key}.behaviours: expected indices "
                             f"in 0..{len(behaviours) - 1}, got {picks}")
        behaviours = tuple(behaviours[i] for i in picks)
    wlh_mean = tuple(float(v) for v in raw["size_wlh_mean_m"])
    wlh_std = tuple(float(v) for v in raw["size_wlh_std_m"])
    if len(wlh_mean) != 3 or len(wlh_std) != 3:
        raise ValueError(f"av2_categories.toml category.{key}: expected 3 sizes and 3 sigmas")
    return replace(cat, name=key, description=f"simulated {raw.get('av2', key)}",
                   weight=float(raw["weight"]), min_per_split=int(raw["min_per_split"]),
                   size_wlh_mean_m=(wlh_mean[0], wlh_mean[1], wlh_mean[2]),
                   size_wlh_std_m=(wlh_std[0], wlh_std[1], wlh_std[2]), behaviours=behaviours)


@cache
def load_av2_catalog() -> Av2Catalog:
    """The packaged AV2 catalog (``lt3d/synth/data/av2_categories.toml`` over the base one)."""
    from lt3d.taxonomy import load_taxonomy

    text = resources.files("lt3d.synth").joinpath("data/av2_categories.toml").read_text("utf-8")
    raw = tomllib.loads(text)
    base = load_catalog()
    world = replace(base.world, **raw["world"])
    kinds = {key: _av2_kind(base, key, c) for key, c in raw["category"].items()}
    names = {key: str(c.get("av2", key)) for key, c in raw["category"].items()}
    classes = load_taxonomy("av2-lt3d").classes
    unknown = sorted(set(names.values()) - set(classes))
    missing = [c for c in classes if c not in names.values()]
    if unknown or missing:
        raise ValueError(f"av2_categories.toml: expected the 26 classes of av2-lt3d, got "
                         f"unknown {unknown}, missing {missing}")
    return Av2Catalog(replace(base, world=world, categories=kinds), names)


def _uuid(*key: object) -> str:
    text = "lt3d.synth.av2/" + "/".join(str(k) for k in key)
    return str(uuid.UUID(bytes=hashlib.blake2b(text.encode(), digest_size=16).digest(),
                         version=4))


@dataclass(frozen=True)
class LogJob:
    """One log of a world to write (picklable).

    Attributes:
        dataroot: the world's root.
        seed: the world's seed.
        index: the log's index in the world.
        log_id: the log's id (a UUID derived from the seed and index).
        split: ``train`` or ``val``.
        city: the AV2 city code the log is labelled with.
        placements: object kind -> (instances, of which guaranteed).
        sweeps: LiDAR sweeps (annotated frames) of the log.
        metadata_only: write no sensor files.
    """

    dataroot: str
    seed: int
    index: int
    log_id: str
    split: str
    city: str
    placements: dict[str, tuple[int, int]]
    sweeps: int
    metadata_only: bool = False


def plan_logs(
    dataroot: Path, *, logs: int = 2, sweeps_per_log: int = 10, seed: int = 0,
    val_logs: int | None = None, instances_per_log: int | None = None,
    metadata_only: bool = False,
) -> list[LogJob]:
    """The log jobs of a world (see :func:`generate_av2`).

    Raises:
        ValueError: a non-positive size, a negative seed or an impossible ``val_logs``.
    """
    from lt3d.synth.generate import allocate_instances

    if logs < 1:
        raise ValueError(f"logs: expected >= 1, got {logs}")
    if sweeps_per_log < 2:
        raise ValueError(f"sweeps_per_log: expected >= 2, got {sweeps_per_log}")
    if seed < 0:
        raise ValueError(f"seed: expected >= 0, got {seed}")
    if instances_per_log is not None and instances_per_log < 1:
        raise ValueError(f"instances_per_log: expected >= 1, got {instances_per_log}")
    n_val = 0 if logs == 1 else max(1, round(logs * VAL_FRACTION))
    if val_logs is not None:
        if not 0 <= val_logs <= logs:
            raise ValueError(f"val_logs: expected 0..{logs} for {logs} logs, got {val_logs}")
        n_val = val_logs
    av2 = load_av2_catalog()
    rng = np.random.default_rng([seed, 100])
    splits = ["train"] * (logs - n_val) + ["val"] * n_val
    cities = list(av2.catalog.world.locations)
    probs = np.array([av2.catalog.world.locations[c] for c in cities])
    picks = rng.choice(len(cities), size=logs, p=probs / probs.sum())
    allocation = allocate_instances(rng, av2.catalog, splits, instances_per_log)
    return [LogJob(str(dataroot), seed, i, _uuid(seed, "log", i), splits[i], cities[int(picks[i])],
                   allocation[i], sweeps_per_log, metadata_only) for i in range(logs)]


def _pose(xy: NDArrayF64, yaw: float) -> SE3:
    q = yaw_to_quat_wxyz(np.array([yaw]))[0]
    return SE3.from_quat([float(xy[0]), float(xy[1]), 0.0], [float(v) for v in q])


def _points_in_boxes(points: NDArrayF64, centres: NDArrayF64, yaws: NDArrayF64,
                     lwh: NDArrayF64) -> NDArrayI64:
    """Points (ego frame) inside each yaw-only box (ego frame), faces included."""
    out = np.zeros(len(centres), dtype=np.int64)
    for i in range(len(centres)):
        d = points - centres[i]
        reach = 0.5 * float(np.sqrt(lwh[i, 0] ** 2 + lwh[i, 1] ** 2)) + 1e-6
        near = np.nonzero((np.abs(d[:, 0]) <= reach) & (np.abs(d[:, 1]) <= reach))[0]
        c, s = np.cos(yaws[i]), np.sin(yaws[i])
        x = d[near, 0] * c + d[near, 1] * s
        y = -d[near, 0] * s + d[near, 1] * c
        z = d[near, 2]
        out[i] = int(np.count_nonzero((np.abs(x) <= 0.5 * lwh[i, 0])
                                      & (np.abs(y) <= 0.5 * lwh[i, 1])
                                      & (np.abs(z) <= 0.5 * lwh[i, 2])))
    return out


def _write_feather(path: Path, table: pa.Table) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    feather.write_feather(table, str(path), compression="uncompressed")


def _calibration(rig: Av2Rig) -> tuple[pa.Table, pa.Table]:
    cams = (*rig.cameras, *rig.stereo)
    intr = pa.table({
        "sensor_name": pa.array([c.channel for c in cams], pa.string()),
        "fx_px": pa.array([float(c.intrinsic[0, 0]) for c in cams], pa.float64()),
        "fy_px": pa.array([float(c.intrinsic[1, 1]) for c in cams], pa.float64()),
        "cx_px": pa.array([float(c.intrinsic[0, 2]) for c in cams], pa.float64()),
        "cy_px": pa.array([float(c.intrinsic[1, 2]) for c in cams], pa.float64()),
        # the images are rendered with an ideal pinhole: no distortion
        "k1": pa.array([0.0] * len(cams), pa.float64()),
        "k2": pa.array([0.0] * len(cams), pa.float64()),
        "k3": pa.array([0.0] * len(cams), pa.float64()),
        "height_px": pa.array([c.height_px for c in cams], pa.uint16()),
        "width_px": pa.array([c.width_px for c in cams], pa.uint16()),
    })
    sensors = (*cams, *rig.lidars)
    ext = pa.table({
        "sensor_name": pa.array([s.channel for s in sensors], pa.string()),
        **{k: pa.array([float(s.rotation_wxyz[i]) for s in sensors], pa.float64())
           for i, k in enumerate(("qw", "qx", "qy", "qz"))},
        **{k: pa.array([float(s.translation_m[i]) for s in sensors], pa.float64())
           for i, k in enumerate(("tx_m", "ty_m", "tz_m"))},
    })
    return intr, ext


class _LogWriter:
    """Lays out one log and writes its files, sweep by sweep."""

    def __init__(self, job: LogJob) -> None:
        self.job = job
        self.av2 = load_av2_catalog()
        self.catalog = self.av2.catalog
        self.world = self.catalog.world
        self.rig = load_av2_rig()
        self.root = Path(job.dataroot) / job.split / job.log_id
        rng = np.random.default_rng([job.seed, 101, job.index])
        start_us = EPOCH_NS // 1000 + int(rng.integers(0, 30 * 86_400_000_000))
        jitter = rng.integers(-SWEEP_JITTER_US, SWEEP_JITTER_US + 1, size=job.sweeps)
        jitter[0] = 0
        self.start_us = start_us
        self.sweep_us = start_us + np.arange(job.sweeps) * self.world.keyframe_interval_us + jitter
        self.times_s = (self.sweep_us - start_us) / 1e6
        self.scene = build_scene(rng, self.catalog, job.placements, self.times_s, job.city)
        objects = self.scene.objects
        self.templates = [part_template(o, self.catalog, self.world.surface_margin_m)
                          for o in objects]
        self.pattern = make_scan_pattern(self.world)
        self.annotated = np.stack([o.annotated for o in objects])  # (O, T)
        self.is_building = np.array([o.category is None for o in objects])
        self.ego_xy, self.ego_yaw = self.scene.ego_pose(self.times_s)
        self.centres_xy = np.stack([o.xy_m for o in objects])
        self.half_diag = np.array([0.5 * np.hypot(o.size_wlh_m[0], o.size_wlh_m[1])
                                   for o in objects])
        self.poses: dict[int, SE3] = {}
        self.files = 0

    def _gap_m(self, k: int) -> NDArrayF64:
        dist = np.linalg.norm(self.centres_xy[:, k] - self.ego_xy[k], axis=1)
        gap: NDArrayF64 = dist - self.half_diag
        return gap

    def _ego_at(self, t_us: int) -> SE3:
        xy, yaw = self.scene.ego_pose(np.array([(t_us - self.start_us) / 1e6]))
        pose = _pose(xy[0], float(yaw[0]))
        self.poses[t_us * 1000] = pose
        return pose

    def write(self) -> dict[str, Any]:
        """Write the log; return its counts."""
        intr, ext = _calibration(self.rig)
        _write_feather(self.root / "calibration" / "intrinsics.feather", intr)
        _write_feather(self.root / "calibration" / "egovehicle_SE3_sensor.feather", ext)
        views = None
        if not self.job.metadata_only:
            from lt3d.synth.camera import make_view

            views = [make_view(cam, self.world, image=True) for cam in self.rig.cameras]
        parts = [self._sweep(k, views) for k in range(self.job.sweeps)]
        ann = pa.concat_tables(parts)
        _write_feather(self.root / "annotations.feather", ann)
        stamps = sorted(self.poses)
        poses = [self.poses[t] for t in stamps]
        quats = np.array([_quat_wxyz(p.rotation) for p in poses])
        trans = np.array([p.translation for p in poses])
        _write_feather(self.root / "city_SE3_egovehicle.feather", pa.table({
            "timestamp_ns": pa.array(stamps, pa.int64()),
            "qw": quats[:, 0], "qx": quats[:, 1], "qy": quats[:, 2], "qz": quats[:, 3],
            "tx_m": trans[:, 0], "ty_m": trans[:, 1], "tz_m": trans[:, 2],
        }))
        self._map()
        cats = ann.column("category").to_pylist()
        pts = ann.column("num_interior_pts").to_numpy()
        counts: dict[str, int] = {}
        with_pts: dict[str, int] = {}
        for c, n in zip(cats, pts, strict=True):
            counts[c] = counts.get(c, 0) + 1
            with_pts[c] = with_pts.get(c, 0) + int(n > 0)
        tracks = {str(c): len(set(u for u, cc in zip(ann.column("track_uuid").to_pylist(), cats,
                                                      strict=True) if cc == c))
                  for c in counts}
        return {"log_id": self.job.log_id, "split": self.job.split, "city": self.job.city,
                "annotations": counts, "with_points": with_pts, "tracks": tracks,
                "files": self.files + 7}

    def _sweep(self, k: int, views: list[Any] | None) -> pa.Table:
        ts_us = int(self.sweep_us[k])
        ts_ns = ts_us * 1000
        city_SE3_ego = self._ego_at(ts_us)
        near_building = self.is_building & (self._gap_m(k) <= self.world.lidar_max_range_m)
        oids = np.nonzero(self.annotated[:, k] | near_building)[0].astype(np.int64)
        bodies = make_bodies(self.scene, self.templates, k, oids)
        xyz, intensity, laser, offset = [], [], [], []
        for j, lidar in enumerate(self.rig.lidars):
            rng = np.random.default_rng([self.job.seed, 103, self.job.index, k, j])
            sweep = cast_sweep(self.pattern, city_SE3_ego.compose(lidar.ego_SE3_sensor), bodies,
                               self.world, rng, intensity=not self.job.metadata_only)
            pts = lidar.ego_SE3_sensor.transform_points(sweep.points_lidar.astype(np.float64))
            xyz.append(pts.astype(np.float16))
            laser.append((sweep.ring + 32 * j).astype(np.uint8))
            period_ns = self.world.keyframe_interval_us * 1000
            offset.append((sweep.column * period_ns // self.pattern.n_columns).astype(np.int32))
            if not self.job.metadata_only:
                intensity.append(np.clip(np.round(sweep.intensity), 0, 255).astype(np.uint8))
        points = np.concatenate(xyz)
        if not self.job.metadata_only:
            _write_feather(self.root / "sensors" / "lidar" / f"{ts_ns}.feather", pa.table({
                "x": points[:, 0], "y": points[:, 1], "z": points[:, 2],
                "intensity": np.concatenate(intensity), "laser_number": np.concatenate(laser),
                "offset_ns": np.concatenate(offset)}))
            self.files += 1
        self._cameras(k, ts_us, views)
        return self._annotations(k, ts_ns, city_SE3_ego, points.astype(np.float64))

    def _cameras(self, k: int, ts_us: int, views: list[Any] | None) -> None:
        rng = np.random.default_rng([self.job.seed, 104, self.job.index, k])
        jitter = rng.integers(-CAMERA_JITTER_US, CAMERA_JITTER_US + 1, size=len(self.rig.cameras))
        stamps = [ts_us + cam.timestamp_offset_us + int(dt)
                  for cam, dt in zip(self.rig.cameras, jitter, strict=True)]
        poses = [self._ego_at(t) for t in stamps]
        if views is None:
            return
        import cv2

        from lt3d.synth.camera import ground_layer, make_scenery, render

        oids = np.nonzero(self._gap_m(k) <= self.world.render_radius_m)[0].astype(np.int64)
        bodies = make_bodies(self.scene, self.templates, k, oids)
        s_ego = float(self.scene.ego.s_at(self.times_s[k : k + 1])[0])
        ground = ground_layer(self.scene.road, s_ego, self.world, self.job.city)
        scenery = make_scenery(bodies, self.scene.sun_dir, self.annotated[oids, k], ground)
        params = [int(cv2.IMWRITE_JPEG_QUALITY), self.world.jpeg_quality]
        for view, t_us, pose in zip(views, stamps, poses, strict=True):
            cam = view.sensor
            result = render(view, pose.compose(cam.ego_SE3_sensor), scenery)
            if result.image_bgr is None:
                continue
            ok, buf = cv2.imencode(".jpg", result.image_bgr, params)
            if not ok:
                raise RuntimeError(f"{cam.channel} {t_us}: JPEG encoding failed")
            path = self.root / "sensors" / "cameras" / cam.channel / f"{t_us * 1000}.jpg"
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(buf.tobytes())
            self.files += 1

    def _annotations(self, k: int, ts_ns: int, city_SE3_ego: SE3,
                     points: NDArrayF64) -> pa.Table:
        objs = [self.scene.objects[int(i)] for i in np.nonzero(self.annotated[:, k])[0]]
        objs = [o for o in objs if o.category is not None]
        n = len(objs)
        centre_city = np.array([[o.xy_m[k, 0], o.xy_m[k, 1], 0.5 * o.size_wlh_m[2]]
                                for o in objs]).reshape(n, 3)
        centre = city_SE3_ego.inverse().transform_points(centre_city) if n else centre_city
        yaw = np.array([o.yaw_rad[k] for o in objs]) - float(self.ego_yaw[k])
        yaw = (yaw + np.pi) % (2.0 * np.pi) - np.pi
        quat = yaw_to_quat_wxyz(yaw) if n else np.zeros((0, 4))
        lwh = np.array([[o.size_wlh_m[1], o.size_wlh_m[0], o.size_wlh_m[2]]
                        for o in objs]).reshape(n, 3)
        n_pts = _points_in_boxes(points, centre, yaw, lwh)
        return pa.table({
            "timestamp_ns": pa.array([ts_ns] * n, pa.int64()),
            "track_uuid": pa.array([_uuid(self.job.seed, self.job.index, "track", o.oid)
                                    for o in objs], pa.string()),
            "category": pa.array([self.av2.av2_category[str(o.category)] for o in objs],
                                 pa.string()),
            "length_m": lwh[:, 0], "width_m": lwh[:, 1], "height_m": lwh[:, 2],
            "qw": quat[:, 0], "qx": quat[:, 1], "qy": quat[:, 2], "qz": quat[:, 3],
            "tx_m": centre[:, 0], "ty_m": centre[:, 1], "tz_m": centre[:, 2],
            "num_interior_pts": pa.array(n_pts, pa.int64()),
        })

    def _map(self) -> None:
        """The vector map (drivable areas over the lanes), its Sim(2) and the ground raster."""
        road = self.scene.road
        s_ego = self.scene.ego.s_at(self.times_s)
        lo = max(float(road.s_m[0]), float(s_ego.min()) - MAP_MARGIN_M)
        hi = min(float(road.s_m[-1]), float(s_ego.max()) + MAP_MARGIN_M)
        edges = [*np.arange(lo, hi, MAP_CHUNK_M).tolist(), hi]
        half = road.lanes_half_width_m
        areas: dict[str, Any] = {}
        corners = []
        for i, (a, b) in enumerate(itertools.pairwise(edges)):
            s = np.linspace(a, b, 6)
            left, _ = road.to_global(s, np.full(6, half))
            right, _ = road.to_global(s, np.full(6, -half))
            ring = np.concatenate([right, left[::-1]])
            corners.append(ring)
            area_id = 1_000_000 + self.job.index * 10_000 + i
            areas[str(area_id)] = {
                "area_boundary": [{"x": round(float(x), 4), "y": round(float(y), 4), "z": 0.0}
                                  for x, y in ring],
                "id": area_id}
        doc = {"pedestrian_crossings": {}, "lane_segments": {}, "drivable_areas": areas}
        folder = self.root / "map"
        folder.mkdir(parents=True, exist_ok=True)
        log_id, city = self.job.log_id, self.job.city
        name = f"log_map_archive_{log_id}____{city}_city_{70000 + self.job.index}.json"
        (folder / name).write_text(json.dumps(doc, indent=1) + "\n")
        pts = np.concatenate(corners)
        xmin, ymin = np.floor(pts.min(axis=0)) - 10.0
        xmax, ymax = np.ceil(pts.max(axis=0)) + 10.0
        sim2 = {"R": [1.0, 0.0, 0.0, 1.0], "t": [-float(xmin), -float(ymin)],
                "s": GROUND_RASTER_SCALE}
        (folder / f"{log_id}___img_Sim2_city.json").write_text(json.dumps(sim2))
        shape = (int((ymax - ymin) * GROUND_RASTER_SCALE) + 1,
                 int((xmax - xmin) * GROUND_RASTER_SCALE) + 1)
        np.save(folder / f"{log_id}_ground_height_surface____{city}.npy",
                np.zeros(shape, dtype=np.float16))


def _quat_wxyz(rotation: NDArrayF64) -> list[float]:
    """Unit quaternion (w >= 0) of a yaw-only rotation matrix."""
    yaw = float(np.arctan2(rotation[1, 0], rotation[0, 0]))
    return [float(v) for v in yaw_to_quat_wxyz(np.array([yaw]))[0]]


def write_log(job: LogJob) -> dict[str, Any]:
    """Write one log; return its counts (logs are independent: any order, any process)."""
    out = _LogWriter(job).write()
    logger.info("log %s (%s) written", job.log_id, job.split)
    return out


#: Runs the log jobs and returns their results in job order.
LogMap = Callable[[Callable[[LogJob], dict[str, Any]], list[LogJob]], Iterable[dict[str, Any]]]


def _prepare_root(dataroot: Path) -> None:
    if dataroot.exists() and any(dataroot.iterdir()):
        marker = dataroot / SUMMARY_FILE
        previous: dict[str, Any] = {}
        if marker.is_file():
            previous = json.loads(marker.read_text())
        if previous.get("simulated") is not True:
            raise FileExistsError(f"{dataroot}: expected an empty folder or a previous lt3d "
                                  "synth world, got other files")
        import shutil

        from lt3d.synth.generate import GENERATED_PATHS as NUSCENES_PATHS

        for name in dict.fromkeys((*GENERATED_PATHS, *NUSCENES_PATHS)):
            path = dataroot / name
            if path.is_dir():
                shutil.rmtree(path)
            elif path.exists():
                path.unlink()
    dataroot.mkdir(parents=True, exist_ok=True)


def generate_av2(
    dataroot: Path, *, logs: int = 2, sweeps_per_log: int = 10, seed: int = 0,
    val_logs: int | None = None, instances_per_log: int | None = None,
    metadata_only: bool = False, log_map: LogMap | None = None,
) -> dict[str, Any]:
    """Write a synthetic Argoverse 2 sensor-format dataset (SIMULATED).

    Args:
        dataroot: output folder; empty, absent, or a previous synthetic world (replaced).
        logs: number of logs (one ``train`` log, more with about 15 % ``val``, at least one of
            each from 2 logs on; ``val_logs`` says otherwise).
        sweeps_per_log: annotated LiDAR sweeps per log (10 Hz).
        seed: non-negative seed; the same seed gives the same bytes in every file.
        val_logs: how many logs are val logs, 0 to ``logs`` (default: see above); e.g. all of
            them for a benchmark that ingests the val split only.
        instances_per_log: the mean number of tracked objects per log (default 32).
        metadata_only: annotations, poses, calibration and maps only, no sensor files.
        log_map: runs the log jobs (default: one after the other, here), e.g. on a process
            pool; the results in job order.

    Returns:
        The summary also written to ``DATAROOT/lt3d_synth.json``.

    Raises:
        ValueError: a non-positive size, a negative seed or an impossible ``val_logs``.
        FileExistsError: ``dataroot`` holds files that are not a synthetic world.
    """
    dataroot = Path(dataroot)
    jobs = plan_logs(dataroot, logs=logs, sweeps_per_log=sweeps_per_log, seed=seed,
                     val_logs=val_logs, instances_per_log=instances_per_log,
                     metadata_only=metadata_only)
    _prepare_root(dataroot)
    parts = list((log_map or map)(write_log, jobs))
    av2 = load_av2_catalog()
    classes = sorted(set(av2.av2_category.values()))

    def total(key: str, split: str | None = None) -> dict[str, int]:
        return {c: sum(p[key].get(c, 0) for p in parts if split in (None, p["split"]))
                for c in classes}

    summary = {
        "simulated": True,
        "generator": "lt3d.synth.av2",
        "format": "Argoverse 2 sensor dataset",
        "seed": seed,
        "parameters": {
            "logs": logs, "sweeps_per_log": sweeps_per_log,
            "instances_per_log": instances_per_log or av2.catalog.world.instances_per_scene,
            "sweep_interval_us": av2.catalog.world.keyframe_interval_us,
            "metadata_only": metadata_only,
            **({"val_logs": val_logs} if val_logs is not None else {}),
        },
        "rig_provenance": load_av2_rig().provenance,
        "logs": [{"log_id": p["log_id"], "split": p["split"], "city": p["city"]} for p in parts],
        "counts": {
            "files": sum(int(p["files"]) for p in parts) + 1,
            "annotations_per_category": total("annotations"),
            "annotations_with_points_per_category": total("with_points"),
            "tracks_per_category": total("tracks"),
        },
        "splits": {split: {"logs": [p["log_id"] for p in parts if p["split"] == split],
                           "annotations_per_category": total("annotations", split),
                           "tracks_per_category": total("tracks", split)}
                   for split in dict.fromkeys(p["split"] for p in parts)},
    }
    (dataroot / SUMMARY_FILE).write_text(json.dumps(summary, indent=2, sort_keys=True) + "\n")
    return summary

"""Generate a metadata-only nuScenes v1.0 table set at trainval scale, deterministic by seed.

Writes ``DATAROOT/<version>/*.json`` (the 13 tables that ``NuScenes()`` loads, as JSON arrays of
objects in the ``json.dump(..., indent=0)`` layout of the real files) and one placeholder PNG per
map under ``DATAROOT/maps/`` (the devkit asserts that the map files exist; it never reads them at
load time), and ``DATAROOT/gen_stats.json`` (rows and bytes per table) when done. No sensor files
are written: this is a table-only set for ingestion benchmarks.

Defaults give the trainval scale: 850 scenes (the names of the nuScenes train+val splits), about
40 samples a scene (~34k samples), about 35 annotations a sample (~1.2M sample_annotation rows),
12 keyframe sample_data per sample plus 66.5 non-keyframe sweeps per sample interval (~2.6M
sample_data and as many ego_pose rows; the real trainval has 2,631,083 of each).

Every scene is generated from its own random stream ``default_rng([seed, scene_index])``, so the
output depends only on the parameters, and scenes are streamed to disk one at a time (memory stays
well under 1 GB at full size).

    python bench/gen_trainval_tables.py DATAROOT [--scenes 850] [--seed 0]
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import struct
import sys
import time
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np

REPO = Path(__file__).resolve().parent.parent
SPLITS_JSON = REPO / "lt3d" / "data" / "splits" / "nuscenes.json"
GENERATOR_VERSION = 1

# --- Fixed vocabularies -------------------------------------------------------------------------

# (channel, modality, keyframe offset to the sample time in us, mean sweeps per sample interval)
# Sample timestamps are the LIDAR_TOP keyframe timestamps, as in the real data. Sweep counts follow
# the sensor rates (lidar 20 Hz, cameras 12 Hz, radars ~13 Hz) between 2 Hz keyframes: 9, 5 and
# 5.5 non-keyframes per interval (a fractional rate alternates between floor and ceil).
CHANNELS: list[tuple[str, str, int, float]] = [
    ("CAM_FRONT", "camera", 12_000, 5),
    ("CAM_FRONT_RIGHT", "camera", 20_000, 5),
    ("CAM_BACK_RIGHT", "camera", 37_000, 5),
    ("CAM_BACK", "camera", -45_000, 5),
    ("CAM_BACK_LEFT", "camera", -20_000, 5),
    ("CAM_FRONT_LEFT", "camera", 3_000, 5),
    ("LIDAR_TOP", "lidar", 0, 9),
    ("RADAR_FRONT", "radar", -13_000, 5.5),
    ("RADAR_FRONT_LEFT", "radar", 22_000, 5.5),
    ("RADAR_FRONT_RIGHT", "radar", -31_000, 5.5),
    ("RADAR_BACK_LEFT", "radar", 8_000, 5.5),
    ("RADAR_BACK_RIGHT", "radar", -27_000, 5.5),
]
BASE_SWEEPS = sum(c[3] for c in CHANNELS)  # 66.5

# Camera yaw in the ego frame (x forward, y left), degrees.
CAMERA_YAW_DEG = {
    "CAM_FRONT": 0.0,
    "CAM_FRONT_RIGHT": -55.0,
    "CAM_BACK_RIGHT": -110.0,
    "CAM_BACK": 180.0,
    "CAM_BACK_LEFT": 110.0,
    "CAM_FRONT_LEFT": 55.0,
}
# Sensor mounting (translation in the ego frame, yaw in degrees) for the non-camera sensors.
MOUNTS: dict[str, tuple[tuple[float, float, float], float]] = {
    "CAM_FRONT": ((1.70, 0.02, 1.51), 0.0),
    "CAM_FRONT_RIGHT": ((1.55, -0.49, 1.50), 0.0),
    "CAM_BACK_RIGHT": ((1.04, -0.48, 1.56), 0.0),
    "CAM_BACK": ((0.03, 0.01, 1.58), 0.0),
    "CAM_BACK_LEFT": ((1.05, 0.48, 1.56), 0.0),
    "CAM_FRONT_LEFT": ((1.52, 0.49, 1.51), 0.0),
    "LIDAR_TOP": ((0.943713, 0.0, 1.84023), -90.0),
    "RADAR_FRONT": ((3.412, 0.0, 0.5), 0.0),
    "RADAR_FRONT_LEFT": ((2.422, 0.8, 0.78), 90.0),
    "RADAR_FRONT_RIGHT": ((2.422, -0.8, 0.77), -90.0),
    "RADAR_BACK_LEFT": ((-0.562, 0.628, 0.53), 180.0),
    "RADAR_BACK_RIGHT": ((-0.562, -0.618, 0.53), 180.0),
}
FILE_EXT = {"camera": (".jpg", "jpg"), "lidar": (".pcd.bin", "pcd"), "radar": (".pcd", "pcd")}

# The 23 raw nuScenes categories with long-tailed weights (roughly the trainval annotation
# counts), mean box size [w, l, h] and a motion class (max speed in m/s).
CATEGORIES: list[tuple[str, int, tuple[float, float, float], float]] = [
    ("animal", 787, (0.36, 0.73, 0.51), 2.0),
    ("human.pedestrian.adult", 208_240, (0.67, 0.73, 1.77), 1.6),
    ("human.pedestrian.child", 2_066, (0.52, 0.50, 1.38), 1.4),
    ("human.pedestrian.construction_worker", 9_161, (0.72, 0.71, 1.74), 1.2),
    ("human.pedestrian.personal_mobility", 395, (0.62, 1.20, 1.71), 3.0),
    ("human.pedestrian.police_officer", 727, (0.73, 0.72, 1.80), 1.2),
    ("human.pedestrian.stroller", 1_072, (0.62, 0.96, 1.17), 1.3),
    ("human.pedestrian.wheelchair", 503, (0.73, 1.11, 1.34), 1.0),
    ("movable_object.barrier", 152_087, (2.53, 0.50, 0.98), 0.0),
    ("movable_object.debris", 3_016, (0.96, 1.02, 0.62), 0.0),
    ("movable_object.pushable_pullable", 24_605, (0.61, 0.68, 1.06), 0.5),
    ("movable_object.trafficcone", 97_959, (0.41, 0.41, 1.07), 0.0),
    ("static_object.bicycle_rack", 2_713, (2.42, 7.14, 1.19), 0.0),
    ("vehicle.bicycle", 11_859, (0.60, 1.70, 1.28), 5.0),
    ("vehicle.bus.bendy", 1_820, (2.94, 17.0, 3.48), 9.0),
    ("vehicle.bus.rigid", 14_501, (2.94, 11.0, 3.47), 9.0),
    ("vehicle.car", 493_322, (1.95, 4.62, 1.73), 12.0),
    ("vehicle.construction", 14_671, (2.85, 6.37, 3.19), 3.0),
    ("vehicle.emergency.ambulance", 49, (2.45, 6.52, 2.39), 10.0),
    ("vehicle.emergency.police", 638, (2.00, 5.00, 1.80), 10.0),
    ("vehicle.motorcycle", 12_617, (0.77, 2.11, 1.47), 8.0),
    ("vehicle.trailer", 24_860, (2.90, 12.3, 3.87), 6.0),
    ("vehicle.truck", 88_519, (2.51, 6.93, 2.84), 9.0),
]

ATTRIBUTES = [
    ("vehicle.moving", "Vehicle is moving."),
    ("vehicle.stopped", "Vehicle, with a driver/rider in/on it, is currently stationary."),
    ("vehicle.parked", "Vehicle is stationary (usually for longer duration) with no driver."),
    ("cycle.with_rider", "There is someone riding a bicycle or motorcycle."),
    ("cycle.without_rider", "There is NO rider on a bicycle or motorcycle."),
    ("pedestrian.sitting_lying_down", "The human is sitting or lying down."),
    ("pedestrian.standing", "The human is standing."),
    ("pedestrian.moving", "The human is moving."),
]
VISIBILITY = [
    ("1", "v0-40", "visibility of whole object is between 0 and 40%"),
    ("2", "v40-60", "visibility of whole object is between 40 and 60%"),
    ("3", "v60-80", "visibility of whole object is between 60 and 80%"),
    ("4", "v80-100", "visibility of whole object is between 80 and 100%"),
]
VISIBILITY_P = np.array([0.18, 0.09, 0.11, 0.62])

# (location, vehicle, timezone suffix, UTC offset hours)
LOCATIONS = [
    ("singapore-onenorth", "n015", "+0800", 8),
    ("boston-seaport", "n008", "-0400", -4),
    ("singapore-queenstown", "n015", "+0800", 8),
    ("singapore-hollandvillage", "n015", "+0800", 8),
]
LOCATION_P = np.array([0.30, 0.45, 0.15, 0.10])
SCENE_WORDS = [
    "Parked cars",
    "peds crossing",
    "turn left",
    "turn right",
    "wait at intersection",
    "construction zone",
    "bus stop",
    "night",
    "rain",
    "congestion",
    "overtake truck",
    "cyclists",
    "parking lot",
    "narrow street",
    "high speed",
]
REAL_TRAINVAL_LOGS = 68
CAMERA_INTRINSIC = [
    [1266.417203046554, 0.0, 816.2670197447984],
    [0.0, 1266.417203046554, 491.50706579294757],
    [0.0, 0.0, 1.0],
]
# Rotation taking camera axes (x right, y down, z forward) to ego axes (x forward, y left, z up).
CAM_TO_EGO_Q = np.array([0.5, -0.5, 0.5, -0.5])

# --- Record templates (the exact text json.dumps(record, indent=0) gives) ---------------------

SAMPLE_T = (
    '{\n"token": "%s",\n"timestamp": %d,\n"prev": "%s",\n"next": "%s",\n"scene_token": "%s"\n}'
)
SAMPLE_DATA_T = (
    '{\n"token": "%s",\n"sample_token": "%s",\n"ego_pose_token": "%s",\n'
    '"calibrated_sensor_token": "%s",\n"timestamp": %d,\n"fileformat": "%s",\n'
    '"is_key_frame": %s,\n"height": %d,\n"width": %d,\n"filename": "%s",\n'
    '"prev": "%s",\n"next": "%s"\n}'
)
EGO_POSE_T = (
    '{\n"token": "%s",\n"timestamp": %d,\n"rotation": [\n%r,\n0.0,\n0.0,\n%r\n],\n'
    '"translation": [\n%r,\n%r,\n0.0\n]\n}'
)
ANN_T = (
    '{\n"token": "%s",\n"sample_token": "%s",\n"instance_token": "%s",\n'
    '"visibility_token": "%s",\n"attribute_tokens": %s,\n"translation": [\n%r,\n%r,\n%r\n],\n'
    '"size": [\n%r,\n%r,\n%r\n],\n"rotation": [\n%r,\n0.0,\n0.0,\n%r\n],\n"prev": "%s",\n'
    '"next": "%s",\n"num_lidar_pts": %d,\n"num_radar_pts": %d\n}'
)
INSTANCE_T = (
    '{\n"token": "%s",\n"category_token": "%s",\n"nbr_annotations": %d,\n'
    '"first_annotation_token": "%s",\n"last_annotation_token": "%s"\n}'
)
SCENE_T = (
    '{\n"token": "%s",\n"log_token": "%s",\n"nbr_samples": %d,\n"first_sample_token": "%s",\n'
    '"last_sample_token": "%s",\n"name": "%s",\n"description": "%s"\n}'
)

TABLES = [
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
]


@dataclass(frozen=True)
class Config:
    scenes: int = 850
    samples_per_scene: int = 40
    anns_per_sample: float = 35.0
    sweeps_per_sample: float = BASE_SWEEPS
    seed: int = 0
    version: str = "v1.0-trainval"


def tokens(rng: np.random.Generator, n: int) -> list[str]:
    """n random 32-hex-digit tokens."""
    h = rng.bytes(16 * n).hex()
    return [h[i : i + 32] for i in range(0, 32 * n, 32)]


def yaw_quat(yaw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(w, z) of the quaternion of a rotation by yaw about +z."""
    return np.cos(yaw / 2.0), np.sin(yaw / 2.0)


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def channel_sweeps(sweeps_per_sample: float) -> list[float]:
    """Mean non-keyframe sweeps per sample interval for each channel (summing to the total)."""
    return [c[3] * sweeps_per_sample / BASE_SWEEPS for c in CHANNELS]


def interval_counts(rate: float, n_intervals: int, phase: float) -> np.ndarray:
    """Integer sweep counts for consecutive intervals whose running mean is rate."""
    edges = np.floor(np.arange(n_intervals + 1) * rate + phase).astype(np.int64)
    counts: np.ndarray = np.diff(edges)
    return counts


def scene_names(n: int) -> list[str]:
    """n scene names from the nuScenes train+val splits (evenly spread when n < 850)."""
    splits = json.loads(SPLITS_JSON.read_text())["splits"]
    names = sorted(set(splits["train"]) | set(splits["val"]))
    if n <= len(names):
        idx = np.linspace(0, len(names) - 1, n).round().astype(int)
        return [names[i] for i in idx]
    extra = [f"scene-{9000 + i:04d}" for i in range(n - len(names))]
    return names + extra


def png_placeholder() -> bytes:
    """A valid 1x1 8-bit greyscale PNG."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        body = kind + data
        return struct.pack(">I", len(data)) + body + struct.pack(">I", zlib.crc32(body))

    ihdr = struct.pack(">IIBBBBB", 1, 1, 8, 0, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", ihdr)
        + chunk(b"IDAT", zlib.compress(b"\x00\x00"))
        + chunk(b"IEND", b"")
    )


class TableWriter:
    """Streams pre-formatted records into a JSON array in the indent=0 layout."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.f: IO[str] = path.open("w", encoding="ascii", buffering=1 << 22)
        self.rows = 0

    def write(self, records: list[str]) -> None:
        if not records:
            return
        self.f.write("[\n" if self.rows == 0 else ",\n")
        self.f.write(",\n".join(records))
        self.rows += len(records)

    def close(self) -> None:
        self.f.write("\n]" if self.rows else "[]")
        self.f.close()


def write_small(path: Path, records: list[dict[str, Any]]) -> int:
    path.write_text(json.dumps(records, indent=0), encoding="ascii")
    return len(records)


def ego_xy(
    t: np.ndarray, x0: float, y0: float, h0: float, v: float, w: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ego position and heading at times t (s) on a constant-speed, constant-turn-rate path."""
    h = h0 + w * t
    x = x0 + v / w * (np.sin(h) - np.sin(h0))
    y = y0 - v / w * (np.cos(h) - np.cos(h0))
    return x, y, h


def generate(dataroot: Path, cfg: Config, verbose: bool = True) -> dict[str, Any]:
    """Write the table set; return {'rows': {table: n}, 'bytes': {table: n}, 'seconds': s}."""
    t_start = time.perf_counter()
    table_root = dataroot / cfg.version
    table_root.mkdir(parents=True, exist_ok=True)
    (dataroot / "maps").mkdir(parents=True, exist_ok=True)

    grng = np.random.default_rng([cfg.seed, 1_000_003])
    names = scene_names(cfg.scenes)
    n_scenes = len(names)
    sweeps = channel_sweeps(cfg.sweeps_per_sample)

    # Fixed tables.
    cat_tokens = tokens(grng, len(CATEGORIES))
    attr_tokens = tokens(grng, len(ATTRIBUTES))
    sensor_tokens = tokens(grng, len(CHANNELS))
    map_tokens = tokens(grng, len(LOCATIONS))
    rows: dict[str, int] = {}
    rows["category"] = write_small(
        table_root / "category.json",
        [
            {"token": tok, "name": name, "description": f"Synthetic category {name}."}
            for tok, (name, *_rest) in zip(cat_tokens, CATEGORIES, strict=True)
        ],
    )
    rows["attribute"] = write_small(
        table_root / "attribute.json",
        [
            {"token": tok, "name": name, "description": desc}
            for tok, (name, desc) in zip(attr_tokens, ATTRIBUTES, strict=True)
        ],
    )
    rows["visibility"] = write_small(
        table_root / "visibility.json",
        [{"description": desc, "token": tok, "level": level} for tok, level, desc in VISIBILITY],
    )
    rows["sensor"] = write_small(
        table_root / "sensor.json",
        [
            {"token": tok, "channel": ch, "modality": mod}
            for tok, (ch, mod, _off, _sw) in zip(sensor_tokens, CHANNELS, strict=True)
        ],
    )

    # Logs: scenes in contiguous groups (~12.5 a log as in trainval), one location each.
    n_logs = max(1, round(n_scenes * REAL_TRAINVAL_LOGS / 850))
    log_of_scene = np.repeat(
        np.arange(n_logs), [len(a) for a in np.array_split(np.arange(n_scenes), n_logs)]
    )
    log_tokens = tokens(grng, n_logs)
    log_loc = grng.choice(len(LOCATIONS), size=n_logs, p=LOCATION_P)
    log_day = grng.integers(0, 180, size=n_logs)
    log_sec = grng.integers(7 * 3600, 19 * 3600, size=n_logs)
    logs: list[dict[str, Any]] = []
    log_start_us: list[int] = []
    for i in range(n_logs):
        loc, vehicle, tz, utc_off = LOCATIONS[int(log_loc[i])]
        local = dt.datetime(2018, 5, 21) + dt.timedelta(
            days=int(log_day[i]), seconds=int(log_sec[i])
        )
        utc = (local - dt.timedelta(hours=utc_off)).replace(tzinfo=dt.UTC)
        logfile = f"{vehicle}-{local:%Y-%m-%d-%H-%M-%S}{tz}"
        logs.append(
            {
                "token": log_tokens[i],
                "logfile": logfile,
                "vehicle": vehicle,
                "date_captured": f"{local:%Y-%m-%d}",
                "location": loc,
            }
        )
        log_start_us.append(int(utc.timestamp() * 1_000_000))
    rows["log"] = write_small(table_root / "log.json", logs)
    maps = [
        {
            "category": "semantic_prior",
            "token": map_tokens[j],
            "filename": f"maps/{map_tokens[j]}.png",
            "log_tokens": [log_tokens[i] for i in range(n_logs) if log_loc[i] == j],
        }
        for j in range(len(LOCATIONS))
    ]
    maps = [rec for rec in maps if rec["log_tokens"]]
    rows["map"] = write_small(table_root / "map.json", maps)
    png = png_placeholder()
    for rec in maps:
        (dataroot / str(rec["filename"])).write_bytes(png)

    # Per-log calibration (the same for every scene of a log), one calibrated_sensor row per
    # (scene, channel) as in the real trainval (850 x 12 = 10,200 rows).
    log_calib: list[list[tuple[list[float], list[float]]]] = []
    for _ in range(n_logs):
        per_ch = []
        for ch, mod, _off, _sw in CHANNELS:
            (mx, my, mz), yaw_deg = MOUNTS[ch]
            jit = grng.normal(0.0, 0.01, size=3)
            mount = [
                round(float(mx + jit[0]), 6),
                round(float(my + jit[1]), 6),
                round(float(mz + jit[2]), 6),
            ]
            if mod == "camera":
                yaw = np.deg2rad(CAMERA_YAW_DEG[ch] + grng.normal(0.0, 0.3))
                qz = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
                q = quat_mul(qz, CAM_TO_EGO_Q)
            else:
                yaw = np.deg2rad(yaw_deg + grng.normal(0.0, 0.3))
                q = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
            per_ch.append((mount, [float(v) for v in q / np.linalg.norm(q)]))
        log_calib.append(per_ch)

    cat_w = np.array([c[1] for c in CATEGORIES], dtype=float)
    cat_p = cat_w / cat_w.sum()
    cat_size = np.array([c[2] for c in CATEGORIES])
    cat_speed = np.array([c[3] for c in CATEGORIES])
    # Attribute choices per category: vehicle.*, cycle, pedestrian or none.
    veh_attr = [f'[\n"{attr_tokens[i]}"\n]' for i in (0, 1, 2)]
    cyc_attr = [f'[\n"{attr_tokens[i]}"\n]' for i in (3, 4)]
    ped_attr = [f'[\n"{attr_tokens[i]}"\n]' for i in (5, 6, 7)]
    cat_kind = []
    for name, *_ in CATEGORIES:
        if name in ("vehicle.bicycle", "vehicle.motorcycle"):
            cat_kind.append("cycle")
        elif name.startswith("vehicle."):
            cat_kind.append("vehicle")
        elif name.startswith("human.pedestrian."):
            cat_kind.append("pedestrian")
        else:
            cat_kind.append("none")

    writers = {
        t: TableWriter(table_root / f"{t}.json")
        for t in ("scene", "sample", "sample_data", "ego_pose", "sample_annotation", "instance")
    }
    cs_records: list[dict[str, Any]] = []
    ch_names = [c[0] for c in CHANNELS]
    ch_ext = [FILE_EXT[c[1]][0] for c in CHANNELS]
    ch_fmt = [FILE_EXT[c[1]][1] for c in CHANNELS]
    ch_hw = [(900, 1600) if c[1] == "camera" else (0, 0) for c in CHANNELS]
    next_start = list(log_start_us)
    report_every = max(1, n_scenes // 10)

    for si, name in enumerate(names):
        rng = np.random.default_rng([cfg.seed, si])
        li = int(log_of_scene[si])
        logfile = logs[li]["logfile"]
        (scene_tok,) = tokens(rng, 1)

        # calibrated_sensor rows of this scene.
        cs_tok = tokens(rng, len(CHANNELS))
        for ci, (trans, rot) in enumerate(log_calib[li]):
            cs_records.append(
                {
                    "token": cs_tok[ci],
                    "sensor_token": sensor_tokens[ci],
                    "translation": trans,
                    "rotation": rot,
                    "camera_intrinsic": CAMERA_INTRINSIC if CHANNELS[ci][1] == "camera" else [],
                }
            )

        # Samples at ~2 Hz.
        spc = cfg.samples_per_scene
        n = int(rng.integers(max(1, spc - 1), spc + 2))
        t0 = next_start[li] + int(rng.integers(1_000_000, 30_000_000))
        dts = 500_000 + rng.integers(-8_000, 8_000, size=n)
        dts[0] = 0
        sample_ts = t0 + np.cumsum(dts)
        next_start[li] = int(sample_ts[-1]) + 1_000_000
        s_tok = tokens(rng, n)
        s_prev = ["", *s_tok[:-1]]
        s_next = [*s_tok[1:], ""]
        writers["sample"].write(
            [
                SAMPLE_T % r
                for r in zip(
                    s_tok, sample_ts.tolist(), s_prev, s_next, [scene_tok] * n, strict=True
                )
            ]
        )
        desc = ", ".join(rng.choice(SCENE_WORDS, size=int(rng.integers(1, 4)), replace=False))
        writers["scene"].write(
            [SCENE_T % (scene_tok, log_tokens[li], n, s_tok[0], s_tok[-1], name, desc)]
        )

        # Ego path.
        x0, y0 = rng.uniform(300.0, 2000.0, size=2)
        h0 = float(rng.uniform(-np.pi, np.pi))
        v = 0.0 if rng.random() < 0.12 else float(rng.uniform(1.0, 12.0))
        w = float(rng.uniform(0.002, 0.06)) * float(rng.choice([-1.0, 1.0]))

        # sample_data: per channel, key0, then (sweeps..., key_k) for each interval k.
        sd_ts_parts, sd_key_parts, sd_sidx_parts, sd_ch_parts = [], [], [], []
        for ci, (_ch, mod, off, _base) in enumerate(CHANNELS):
            jitter = 0 if mod == "lidar" else rng.integers(-3_000, 3_000, size=n)
            kt = sample_ts + off + jitter
            per_iv = interval_counts(sweeps[ci], n - 1, float(rng.random()))
            n_sw = int(per_iv.sum())
            # Sweep j (1..m_k) of interval k lies at fraction j / (m_k + 1) between keyframes.
            iv = np.repeat(np.arange(n - 1), per_iv)
            j = np.arange(n_sw) - np.repeat(np.cumsum(per_iv) - per_iv, per_iv) + 1
            sw = kt[iv] + ((kt[iv + 1] - kt[iv]) * j / (per_iv[iv] + 1)).astype(np.int64)
            ts_all = np.concatenate([kt, sw])
            order = np.argsort(ts_all, kind="stable")
            ts_c = ts_all[order]
            key_c = np.concatenate([np.ones(n, bool), np.zeros(n_sw, bool)])[order]
            sidx_c = np.concatenate([np.arange(n), iv + 1])[order]
            sd_ts_parts.append(ts_c)
            sd_key_parts.append(key_c)
            sd_sidx_parts.append(sidx_c)
            sd_ch_parts.append(np.full(len(ts_c), ci))
        sd_len = [len(p) for p in sd_ts_parts]
        sd_ts = np.concatenate(sd_ts_parts)
        sd_key = np.concatenate(sd_key_parts)
        sd_sidx = np.concatenate(sd_sidx_parts)
        sd_ch = np.concatenate(sd_ch_parts)
        n_sd = len(sd_ts)
        sd_tok = tokens(rng, n_sd)
        first = np.zeros(n_sd, bool)
        first[np.cumsum([0, *sd_len[:-1]])] = True
        last = np.zeros(n_sd, bool)
        last[np.cumsum(sd_len) - 1] = True
        sd_prev = ["", *sd_tok[:-1]]
        sd_next = [*sd_tok[1:], ""]
        for i in np.flatnonzero(first).tolist():
            sd_prev[i] = ""
        for i in np.flatnonzero(last).tolist():
            sd_next[i] = ""
        ts_list = sd_ts.tolist()
        ch_list = sd_ch.tolist()
        key_list = sd_key.tolist()
        filenames = [
            f"{'samples' if k else 'sweeps'}/{ch_names[c]}/{logfile}__{ch_names[c]}__{t}{ch_ext[c]}"
            for t, c, k in zip(ts_list, ch_list, key_list, strict=True)
        ]
        writers["sample_data"].write(
            [
                SAMPLE_DATA_T
                % (
                    tok,
                    s_tok[si_],
                    tok,
                    cs_tok[c],
                    t,
                    ch_fmt[c],
                    "true" if k else "false",
                    ch_hw[c][0],
                    ch_hw[c][1],
                    fn,
                    pv,
                    nx,
                )
                for tok, si_, c, t, k, fn, pv, nx in zip(
                    sd_tok,
                    sd_sidx.tolist(),
                    ch_list,
                    ts_list,
                    key_list,
                    filenames,
                    sd_prev,
                    sd_next,
                    strict=True,
                )
            ]
        )
        ex, ey, eh = ego_xy((sd_ts - t0) * 1e-6, x0, y0, h0, v, w)
        qw, qz = yaw_quat(eh)
        writers["ego_pose"].write(
            [
                EGO_POSE_T % r
                for r in zip(
                    sd_tok, ts_list, qw.tolist(), qz.tolist(), ex.tolist(), ey.tolist(), strict=True
                )
            ]
        )

        # Instances: tracks over contiguous sample ranges until the scene's annotation budget.
        target = max(1, round(cfg.anns_per_sample * n))
        lens = rng.integers(1, n + 1, size=int(3 * target / max(1, n // 2)) + 16)
        csum = np.cumsum(lens)
        m_inst = int(np.searchsorted(csum, target)) + 1
        while m_inst > len(lens):  # pragma: no cover - the draw above is ample
            lens = np.concatenate([lens, rng.integers(1, n + 1, size=len(lens))])
            csum = np.cumsum(lens)
            m_inst = int(np.searchsorted(csum, target)) + 1
        lens = lens[:m_inst]
        starts = rng.integers(0, n - lens + 1)
        cat = rng.choice(len(CATEGORIES), size=m_inst, p=cat_p)
        scale = rng.normal(1.0, 0.08, size=(m_inst, 3)).clip(0.7, 1.3)
        inst_size = np.round(cat_size[cat] * scale, 3)
        moving = rng.random(m_inst) < np.where(cat_speed[cat] > 0, 0.55, 0.0)
        speed = np.where(moving, rng.uniform(0.2, 1.0, size=m_inst) * cat_speed[cat], 0.0)
        heading = rng.uniform(-np.pi, np.pi, size=m_inst)
        vel = np.stack([np.cos(heading), np.sin(heading)], axis=1) * speed[:, None]
        ax, ay, _ = ego_xy((sample_ts[starts] - t0) * 1e-6, x0, y0, h0, v, w)
        r = rng.uniform(3.0, 60.0, size=m_inst)
        th = rng.uniform(-np.pi, np.pi, size=m_inst)
        anchor = np.stack([ax + r * np.cos(th), ay + r * np.sin(th)], axis=1)
        z_c = inst_size[:, 2] / 2 + rng.normal(0.0, 0.1, size=m_inst)
        attr_s: list[str] = []
        for k in range(m_inst):
            kind = cat_kind[int(cat[k])]
            if kind == "vehicle":
                attr_s.append(veh_attr[0] if moving[k] else veh_attr[1 + int(rng.integers(0, 2))])
            elif kind == "cycle":
                attr_s.append(cyc_attr[0] if moving[k] else cyc_attr[int(rng.integers(0, 2))])
            elif kind == "pedestrian":
                attr_s.append(ped_attr[2] if moving[k] else ped_attr[int(rng.integers(0, 2))])
            else:
                attr_s.append("[]")

        n_ann = int(lens.sum())
        inst_of = np.repeat(np.arange(m_inst), lens)
        ann_first = np.cumsum(np.r_[0, lens[:-1]])
        within = np.arange(n_ann) - ann_first[inst_of]
        a_sidx = starts[inst_of] + within
        tt = (sample_ts[a_sidx] - sample_ts[starts[inst_of]]) * 1e-6
        pos = anchor[inst_of] + vel[inst_of] * tt[:, None] + rng.normal(0, 0.02, size=(n_ann, 2))
        a_tx = np.round(pos[:, 0], 3).tolist()
        a_ty = np.round(pos[:, 1], 3).tolist()
        a_tz = np.round(z_c[inst_of] + rng.normal(0, 0.01, size=n_ann), 3).tolist()
        yaw = heading[inst_of] + rng.normal(0, 0.01, size=n_ann)
        a_qw, a_qz = yaw_quat(yaw)
        sz = inst_size[inst_of]
        ego_ax, ego_ay, _ = ego_xy((sample_ts[a_sidx] - t0) * 1e-6, x0, y0, h0, v, w)
        dist2 = (pos[:, 0] - ego_ax) ** 2 + (pos[:, 1] - ego_ay) ** 2
        vol = np.prod(sz, axis=1)
        n_lidar = rng.poisson(np.minimum(4000.0, 4000.0 * vol ** (2 / 3) / (dist2 + 4.0)))
        n_radar = rng.poisson(
            np.where(cat_speed[cat[inst_of]] > 3.0, 2.0, 0.2) * np.exp(-np.sqrt(dist2) / 40.0)
        )
        vis = rng.choice(4, size=n_ann, p=VISIBILITY_P)
        a_tok = tokens(rng, n_ann)
        a_prev = ["", *a_tok[:-1]]
        a_next = [*a_tok[1:], ""]
        for i in ann_first.tolist():
            a_prev[i] = ""
        for i in (ann_first + lens - 1).tolist():
            a_next[i] = ""
        i_tok = tokens(rng, m_inst)
        inst_list = inst_of.tolist()
        writers["sample_annotation"].write(
            [
                ANN_T
                % (
                    tok,
                    s_tok[s_],
                    i_tok[k],
                    VISIBILITY[vi][0],
                    attr_s[k],
                    tx,
                    ty,
                    tz,
                    sw_,
                    sl_,
                    sh_,
                    qw_,
                    qz_,
                    pv,
                    nx,
                    nl,
                    nr,
                )
                for tok, s_, k, vi, tx, ty, tz, (sw_, sl_, sh_), qw_, qz_, pv, nx, nl, nr in zip(
                    a_tok,
                    a_sidx.tolist(),
                    inst_list,
                    vis.tolist(),
                    a_tx,
                    a_ty,
                    a_tz,
                    sz.tolist(),
                    a_qw.tolist(),
                    a_qz.tolist(),
                    a_prev,
                    a_next,
                    n_lidar.tolist(),
                    n_radar.tolist(),
                    strict=True,
                )
            ]
        )
        writers["instance"].write(
            [
                INSTANCE_T
                % (
                    i_tok[k],
                    cat_tokens[int(cat[k])],
                    int(lens[k]),
                    a_tok[int(ann_first[k])],
                    a_tok[int(ann_first[k] + lens[k] - 1)],
                )
                for k in range(m_inst)
            ]
        )
        if verbose and (si + 1) % report_every == 0:
            print(
                f"  {si + 1}/{n_scenes} scenes, {time.perf_counter() - t_start:.1f}s",
                file=sys.stderr,
                flush=True,
            )

    for t, wtr in writers.items():
        wtr.close()
        rows[t] = wtr.rows
    rows["calibrated_sensor"] = write_small(table_root / "calibrated_sensor.json", cs_records)
    sizes = {t: (table_root / f"{t}.json").stat().st_size for t in TABLES}
    return {
        "rows": {t: rows[t] for t in TABLES},
        "bytes": sizes,
        "seconds": round(time.perf_counter() - t_start, 2),
        "config": cfg.__dict__ | {"generator_version": GENERATOR_VERSION},
        "sweeps_per_channel": dict(zip(ch_names, sweeps, strict=True)),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dataroot", type=Path)
    ap.add_argument("--version", default="v1.0-trainval")
    ap.add_argument("--scenes", type=int, default=850)
    ap.add_argument(
        "--samples-per-scene",
        type=int,
        default=40,
        help="mean samples per scene (each scene gets N-1..N+1)",
    )
    ap.add_argument("--anns-per-sample", type=float, default=35.0)
    ap.add_argument(
        "--sweeps-per-sample",
        type=float,
        default=BASE_SWEEPS,
        help="mean non-keyframe sample_data per sample interval over all 12 channels "
        f"(default {BASE_SWEEPS}: lidar 9, each camera 5, each radar 5.5)",
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--stats-json", type=Path, help="also write gen_stats.json here")
    ap.add_argument("-q", "--quiet", action="store_true")
    args = ap.parse_args(argv)
    if args.scenes < 1 or args.samples_per_scene < 1 or args.sweeps_per_sample < 0:
        ap.error("--scenes and --samples-per-scene must be >= 1, --sweeps-per-sample >= 0")
    cfg = Config(
        scenes=args.scenes,
        samples_per_scene=args.samples_per_scene,
        anns_per_sample=args.anns_per_sample,
        sweeps_per_sample=args.sweeps_per_sample,
        seed=args.seed,
        version=args.version,
    )
    stats = generate(args.dataroot, cfg, verbose=not args.quiet)
    # Written last: its presence marks a complete set (bench/ingest_vs_devkit.py caches on it).
    (args.dataroot / "gen_stats.json").write_text(json.dumps(stats, indent=2))
    if args.stats_json:
        args.stats_json.write_text(json.dumps(stats, indent=2))
    if not args.quiet:
        total = sum(stats["bytes"].values())
        print(
            f"wrote {args.dataroot / args.version} in {stats['seconds']:.1f}s "
            f"({total / 1e6:.1f} MB)"
        )
        print(f"{'table':<20}{'rows':>12}{'MB':>10}")
        for t in TABLES:
            print(f"{t:<20}{stats['rows'][t]:>12,}{stats['bytes'][t] / 1e6:>10.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

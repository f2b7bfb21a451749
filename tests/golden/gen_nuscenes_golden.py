"""Golden files for lt3d's nuScenes evaluation parity: inputs and the real devkit's outputs.

Generates small nuScenes-format datasets (v1.0 JSON tables, metadata only: the evaluator reads no
sensor file) and detection submissions that cover the edge cases of the official detection
evaluation (``detection_cvpr_2019``), runs nuscenes-devkit 1.2.0 on them in the devkit venv
(``bench/.venv-devkit``, made by ``bench/refenv.sh``) through ``tests/golden/_run_devkit.py``, and
stores inputs and outputs under ``tests/golden/nuscenes/`` (layout in ``tests/golden/README.md``).

Runs in the project venv; deterministic (numpy Generator seeded per case): two runs write the same
bytes, except ``eval_time`` in the devkit's ``metrics_summary.json``.

    .venv/bin/python tests/golden/gen_nuscenes_golden.py           # (re)write tests/golden/nuscenes
    .venv/bin/python tests/golden/gen_nuscenes_golden.py --check   # regenerate elsewhere, compare
    .venv/bin/python tests/golden/gen_nuscenes_golden.py --out DIR [--no-devkit]
"""

from __future__ import annotations

import argparse
import filecmp
import itertools
import json
import math
import re
import shutil
import struct
import subprocess
import sys
import tempfile
import tomllib
import zlib
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
GOLDEN = HERE / "nuscenes"
RUNNER = HERE / "_run_devkit.py"
DEVKIT_PY = REPO / "bench" / ".venv-devkit" / "bin" / "python"
TAXONOMY = REPO / "lt3d" / "taxonomy" / "data" / "nuscenes-lt3d.toml"

VERSION = "v1.0-mini"
EVAL_SET = "mini_val"
DEVKIT_VERSION = "1.2.0"
MINI_VAL = ("scene-0103", "scene-0916")
MINI_TRAIN = (
    "scene-0061",
    "scene-0553",
    "scene-0655",
    "scene-0757",
    "scene-0796",
    "scene-1077",
    "scene-1094",
    "scene-1100",
)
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
KEYFRAME_US = 500_000  # key frames (samples) are 0.5 s apart
SWEEP_OFFSET_US = -250_000  # one LIDAR_TOP sweep between key frames, before its sample
CAM_OFFSET_US = -21_000  # CAM_FRONT key frame, a little before the LIDAR_TOP one
MAX_BOXES = 500
TAU = 2.0 * math.pi

# --- nuScenes vocabulary --------------------------------------------------------------------------

ATTRIBUTES = {
    "vehicle.moving": "Vehicle is moving.",
    "vehicle.stopped": "Vehicle, with a driver/rider in/on it, is currently stationary.",
    "vehicle.parked": (
        "Vehicle is stationary (usually for longer duration) with no immediate intent to move."
    ),
    "cycle.with_rider": "There is a rider on the bicycle or motorcycle.",
    "cycle.without_rider": "There is NO rider on the bicycle or motorcycle.",
    "pedestrian.sitting_lying_down": "The human is sitting or lying down.",
    "pedestrian.standing": "The human is standing.",
    "pedestrian.moving": "The human is moving.",
}
GROUP_ATTRS = {
    "vehicle": ("vehicle.moving", "vehicle.stopped", "vehicle.parked"),
    "pedestrian": ("pedestrian.moving", "pedestrian.standing", "pedestrian.sitting_lying_down"),
    "cycle": ("cycle.with_rider", "cycle.without_rider"),
}
VISIBILITY = (
    ("1", "v0-40", "visibility of whole object is between 0 and 40%"),
    ("2", "v40-60", "visibility of whole object is between 40 and 60%"),
    ("3", "v60-80", "visibility of whole object is between 60 and 80%"),
    ("4", "v80-100", "visibility of whole object is between 80 and 100%"),
)
VIS_WEIGHTS = (0.18, 0.12, 0.15, 0.55)
VIS_PTS = {"1": 0.25, "2": 0.5, "3": 0.8, "4": 1.0}

DETECTION_CLASSES = (
    "car",
    "truck",
    "bus",
    "trailer",
    "construction_vehicle",
    "pedestrian",
    "motorcycle",
    "bicycle",
    "traffic_cone",
    "barrier",
)
CLASS_RANGE = {
    "car": 50.0,
    "truck": 50.0,
    "bus": 50.0,
    "trailer": 50.0,
    "construction_vehicle": 50.0,
    "pedestrian": 40.0,
    "motorcycle": 40.0,
    "bicycle": 40.0,
    "traffic_cone": 30.0,
    "barrier": 30.0,
}
DETECTION_OF = {
    "vehicle.car": "car",
    "vehicle.truck": "truck",
    "vehicle.bus.bendy": "bus",
    "vehicle.bus.rigid": "bus",
    "vehicle.trailer": "trailer",
    "vehicle.construction": "construction_vehicle",
    "human.pedestrian.adult": "pedestrian",
    "human.pedestrian.child": "pedestrian",
    "human.pedestrian.construction_worker": "pedestrian",
    "human.pedestrian.police_officer": "pedestrian",
    "vehicle.motorcycle": "motorcycle",
    "vehicle.bicycle": "bicycle",
    "movable_object.trafficcone": "traffic_cone",
    "movable_object.barrier": "barrier",
}
CLASS_GROUP = {
    "car": "vehicle",
    "truck": "vehicle",
    "bus": "vehicle",
    "trailer": "vehicle",
    "construction_vehicle": "vehicle",
    "pedestrian": "pedestrian",
    "motorcycle": "cycle",
    "bicycle": "cycle",
    "traffic_cone": None,
    "barrier": None,
}
CLASS_CAT = {  # a raw category of each detection class, for sizes of false positives
    "car": "vehicle.car",
    "truck": "vehicle.truck",
    "bus": "vehicle.bus.rigid",
    "trailer": "vehicle.trailer",
    "construction_vehicle": "vehicle.construction",
    "pedestrian": "human.pedestrian.adult",
    "motorcycle": "vehicle.motorcycle",
    "bicycle": "vehicle.bicycle",
    "traffic_cone": "movable_object.trafficcone",
    "barrier": "movable_object.barrier",
}
CONFUSION = {
    "car": ("truck",),
    "truck": ("car", "bus", "trailer", "construction_vehicle"),
    "bus": ("truck",),
    "trailer": ("truck",),
    "construction_vehicle": ("truck",),
    "pedestrian": ("bicycle",),
    "motorcycle": ("bicycle",),
    "bicycle": ("motorcycle",),
    "traffic_cone": ("barrier",),
    "barrier": ("traffic_cone",),
}
FP_WEIGHTS = {
    "car": 0.3,
    "truck": 0.08,
    "bus": 0.03,
    "trailer": 0.03,
    "construction_vehicle": 0.03,
    "pedestrian": 0.2,
    "motorcycle": 0.04,
    "bicycle": 0.05,
    "traffic_cone": 0.12,
    "barrier": 0.12,
}
TRANS_SIGMA = {
    "car": 0.25,
    "truck": 0.5,
    "bus": 0.6,
    "trailer": 0.8,
    "construction_vehicle": 0.7,
    "pedestrian": 0.15,
    "motorcycle": 0.25,
    "bicycle": 0.2,
    "traffic_cone": 0.12,
    "barrier": 0.25,
}


@dataclass(frozen=True)
class CatInfo:
    """How synthetic objects of a raw category look and move."""

    size: tuple[float, float, float]  # mean w, l, h (m)
    group: str | None  # attribute group
    p_move: float
    speed: tuple[float, float]  # m/s when moving
    max_r: float  # placement radius around the ego (m)
    weight: float  # relative frequency in random scenes
    description: str


CATS: dict[str, CatInfo] = {
    "animal": CatInfo((0.35, 0.8, 0.6), None, 0.5, (0.5, 2.0), 40, 0.2, "All animals."),
    "human.pedestrian.adult": CatInfo(
        (0.67, 0.73, 1.75), "pedestrian", 0.6, (0.6, 1.8), 45, 8.0, "Adult subcategory."
    ),
    "human.pedestrian.child": CatInfo(
        (0.52, 0.5, 1.3), "pedestrian", 0.6, (0.5, 1.5), 45, 0.5, "Child subcategory."
    ),
    "human.pedestrian.construction_worker": CatInfo(
        (0.7, 0.72, 1.78), "pedestrian", 0.3, (0.3, 1.2), 45, 1.0, "Construction worker."
    ),
    "human.pedestrian.personal_mobility": CatInfo(
        (0.6, 1.1, 1.7), "pedestrian", 0.7, (1.0, 4.0), 45, 0.3, "A small electric vehicle."
    ),
    "human.pedestrian.police_officer": CatInfo(
        (0.7, 0.7, 1.8), "pedestrian", 0.3, (0.3, 1.2), 45, 0.3, "Police officer."
    ),
    "human.pedestrian.stroller": CatInfo(
        (0.6, 0.95, 1.15), "pedestrian", 0.7, (0.5, 1.5), 45, 0.3, "Strollers."
    ),
    "human.pedestrian.wheelchair": CatInfo(
        (0.75, 1.1, 1.3), "pedestrian", 0.6, (0.5, 1.5), 45, 0.2, "Wheelchairs."
    ),
    "movable_object.barrier": CatInfo(
        (2.4, 0.5, 1.0), None, 0.0, (0.0, 0.0), 36, 6.0, "Temporary road barrier."
    ),
    "movable_object.debris": CatInfo(
        (0.6, 1.0, 0.4), None, 0.0, (0.0, 0.0), 40, 0.5, "Movable object left on the road."
    ),
    "movable_object.pushable_pullable": CatInfo(
        (0.6, 0.7, 1.1), None, 0.1, (0.3, 1.0), 40, 1.0, "Objects that a pedestrian may push."
    ),
    "movable_object.trafficcone": CatInfo(
        (0.41, 0.41, 1.05), None, 0.0, (0.0, 0.0), 36, 6.0, "All types of traffic cone."
    ),
    "static_object.bicycle_rack": CatInfo(
        (2.5, 8.0, 1.2), None, 0.0, (0.0, 0.0), 40, 0.3, "Area or device to park bicycles."
    ),
    "vehicle.bicycle": CatInfo(
        (0.6, 1.7, 1.3), "cycle", 0.4, (2.0, 6.0), 45, 1.5, "Human or electric powered 2-wheeler."
    ),
    "vehicle.bus.bendy": CatInfo(
        (2.9, 16.5, 3.4), "vehicle", 0.5, (2.0, 10.0), 58, 0.2, "Bendy bus subcategory."
    ),
    "vehicle.bus.rigid": CatInfo(
        (2.9, 11.0, 3.5), "vehicle", 0.5, (2.0, 10.0), 58, 1.0, "Rigid bus subcategory."
    ),
    "vehicle.car": CatInfo(
        (1.95, 4.6, 1.72), "vehicle", 0.4, (2.0, 12.0), 58, 14.0, "Vehicle designed for people."
    ),
    "vehicle.construction": CatInfo(
        (2.8, 6.4, 3.2), "vehicle", 0.1, (0.5, 3.0), 58, 0.8, "Construction vehicles."
    ),
    "vehicle.emergency.ambulance": CatInfo(
        (2.3, 6.3, 2.6), "vehicle", 0.5, (3.0, 12.0), 58, 0.1, "All types of ambulances."
    ),
    "vehicle.emergency.police": CatInfo(
        (2.0, 5.0, 1.8), "vehicle", 0.5, (3.0, 12.0), 58, 0.2, "All types of police vehicles."
    ),
    "vehicle.motorcycle": CatInfo(
        (0.8, 2.1, 1.5), "cycle", 0.5, (2.0, 10.0), 45, 1.2, "Gasoline or electric 2-wheeler."
    ),
    "vehicle.trailer": CatInfo(
        (2.9, 12.0, 3.9), "vehicle", 0.2, (2.0, 8.0), 58, 1.0, "Any vehicle trailer."
    ),
    "vehicle.truck": CatInfo(
        (2.5, 7.0, 2.9), "vehicle", 0.3, (2.0, 10.0), 58, 3.0, "Vehicles primarily for cargo."
    ),
}

LOCATIONS = {  # a plausible region of global coordinates per map location
    "boston-seaport": (420.0, 1120.0),
    "singapore-onenorth": (760.0, 1640.0),
    "singapore-queenstown": (1250.0, 860.0),
    "singapore-hollandvillage": (1620.0, 2440.0),
}


def raw_categories() -> list[str]:
    """The 23 nuScenes raw categories, from the lt3d taxonomy file."""
    with TAXONOMY.open("rb") as f:
        cats = list(tomllib.load(f)["raw_categories"])
    assert len(cats) == 23 and set(cats) == set(CATS), cats
    return cats


# --- geometry and small helpers -------------------------------------------------------------------


def yaw_quat(yaw: float) -> list[float]:
    """Rotation about z as a (w, x, y, z) quaternion."""
    return [math.cos(yaw / 2.0), 0.0, 0.0, math.sin(yaw / 2.0)]


def ypr_quat(yaw: float, pitch: float, roll: float) -> list[float]:
    """Quaternion (w, x, y, z) of R = Rz(yaw) Ry(pitch) Rx(roll)."""
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    return [
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    ]


def wrap(a: float) -> float:
    return (a + math.pi) % TAU - math.pi


def f32(x: float) -> float:
    """A float32 value, as a detector writing float32 outputs produces it."""
    return float(np.float32(x))


def r3(x: float) -> float:
    """Millimetre rounding, as in the nuScenes annotation tables."""
    return round(x, 3)


def token(rng: np.random.Generator) -> str:
    return rng.bytes(16).hex()


def png_1x1() -> bytes:
    """A valid 1x1 8-bit grayscale PNG: the map masks must exist (only their path is checked)."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        body = kind + data
        return struct.pack(">I", len(data)) + body + struct.pack(">I", zlib.crc32(body))

    header = struct.pack(">IIBBBBB", 1, 1, 8, 0, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", header)
        + chunk(b"IDAT", zlib.compress(b"\x00\xff", 9))
        + chunk(b"IEND", b"")
    )


# --- the synthetic world --------------------------------------------------------------------------


@dataclass(frozen=True)
class EgoPath:
    """Ego motion: constant speed on a circular arc (or a straight line when omega is 0)."""

    x0: float
    y0: float
    yaw0: float
    speed: float
    omega: float

    def at(self, t: float) -> tuple[float, float, float]:
        """Global (x, y, yaw) at t seconds after the first key frame."""
        if self.omega == 0.0:
            c, s = math.cos(self.yaw0), math.sin(self.yaw0)
            return self.x0 + self.speed * t * c, self.y0 + self.speed * t * s, self.yaw0
        yaw = self.yaw0 + self.omega * t
        r = self.speed / self.omega
        x = self.x0 + r * (math.sin(yaw) - math.sin(self.yaw0))
        y = self.y0 - r * (math.cos(yaw) - math.cos(self.yaw0))
        return x, y, yaw

    def velocity(self, t: float) -> tuple[float, float]:
        yaw = self.yaw0 + self.omega * t
        return self.speed * math.cos(yaw), self.speed * math.sin(yaw)


@dataclass
class Ann:
    """One box of a track in one key frame (global frame)."""

    k: int
    xyz: tuple[float, float, float]
    yaw: float
    rot: list[float]
    attr: str | None
    lidar: int
    radar: int
    vis: str
    vel: tuple[float, float]  # true velocity: the base of the predicted velocity
    gen_pred: bool = True  # the generic detector may detect it
    uid: int = -1
    token: str = ""


@dataclass
class Track:
    cat: str
    size: tuple[float, float, float]
    anns: list[Ann]
    trap: bool = False  # an edge-case object placed on purpose


@dataclass
class Scene:
    name: str
    location: str
    n: int
    t0: int  # µs timestamp of the first key frame
    path: EgoPath
    tracks: list[Track] = field(default_factory=list)
    empty_gt_frames: tuple[int, ...] = ()  # key frames whose annotations are all removed
    jitter_us: tuple[int, ...] = ()  # per key frame: timestamp offset from the 0.5 s grid

    def timestamp(self, k: int) -> int:
        return self.t0 + k * KEYFRAME_US + (self.jitter_us[k] if self.jitter_us else 0)

    def time(self, k: int) -> float:
        """Seconds from the first key frame to key frame k."""
        return (self.timestamp(k) - self.t0) / 1e6

    @property
    def split(self) -> bool:
        return self.name in MINI_VAL

    def pose(self, k: int) -> tuple[float, float, float]:
        return self.path.at(self.time(k))

    def ego_rel(self, k: int, ox: float, oy: float) -> tuple[float, float]:
        """Global (x, y) of an offset given in the ego frame of key frame k."""
        px, py, yaw = self.pose(k)
        c, s = math.cos(yaw), math.sin(yaw)
        return px + c * ox - s * oy, py + s * ox + c * oy


def lidar_points(rng: np.random.Generator, d: float, size: Sequence[float], vis: str) -> int:
    vol = size[0] * size[1] * size[2]
    lam = 4000.0 * vol ** (2.0 / 3.0) / max(d, 2.0) ** 2 * VIS_PTS[vis]
    return int(rng.poisson(lam))


def radar_points(rng: np.random.Generator, d: float, cat: str) -> int:
    lam = 4.0 * math.exp(-d / 40.0) if cat.startswith("vehicle.") else 0.2
    return int(rng.poisson(lam))


def pick_attr(
    rng: np.random.Generator, group: str | None, moving: bool, p_missing: float
) -> str | None:
    if group is None or rng.random() < p_missing:
        return None
    if group == "vehicle":
        return (
            "vehicle.moving"
            if moving
            else ("vehicle.parked" if rng.random() < 0.8 else "vehicle.stopped")
        )
    if group == "pedestrian":
        if moving:
            return "pedestrian.moving"
        return "pedestrian.standing" if rng.random() < 0.85 else "pedestrian.sitting_lying_down"
    return "cycle.with_rider" if moving or rng.random() < 0.2 else "cycle.without_rider"


def inst_size(rng: np.random.Generator, cat: str) -> tuple[float, float, float]:
    w, l, h = CATS[cat].size  # noqa: E741
    f = np.exp(rng.normal(0.0, 0.06, 3))
    return r3(w * f[0]), r3(l * f[1]), r3(h * f[2])


def random_track(
    rng: np.random.Generator,
    scene: Scene,
    cat: str,
    *,
    p_missing_attr: float = 0.03,
    p_gap: float = 0.04,
    avoid: Callable[[int, float, float], bool] | None = None,
) -> Track | None:
    """A realistic object near the ego path: static or moving, visible for a window of frames."""
    info = CATS[cat]
    size = inst_size(rng, cat)
    k0 = int(rng.integers(scene.n))
    r = float(rng.uniform(4.0, info.max_r))
    theta = float(rng.uniform(-math.pi, math.pi))
    cx, cy = scene.ego_rel(k0, r * math.cos(theta), r * math.sin(theta))
    moving = bool(rng.random() < info.p_move)
    speed = float(rng.uniform(*info.speed)) if moving else 0.0
    heading = float(rng.uniform(-math.pi, math.pi))
    vx, vy = speed * math.cos(heading), speed * math.sin(heading)
    yaw0 = heading if moving else float(rng.uniform(-math.pi, math.pi))
    z = size[2] / 2.0 - 0.15 + float(rng.normal(0.0, 0.08))
    before, after = int(rng.integers(0, 10)), int(rng.integers(0, 10))
    static_attr = pick_attr(rng, info.group, moving, 0.0)
    anns: list[Ann] = []
    for k in range(max(0, k0 - before), min(scene.n, k0 + after + 1)):
        if k != k0 and rng.random() < p_gap:
            continue
        dt = scene.time(k) - scene.time(k0)
        x, y = cx + vx * dt, cy + vy * dt
        px, py, _ = scene.pose(k)
        d = math.hypot(x - px, y - py)
        if d > 62.0 or (avoid is not None and avoid(k, x, y)):
            continue
        yaw = yaw0 + float(rng.normal(0.0, 0.01))
        vis = str(rng.choice(["1", "2", "3", "4"], p=VIS_WEIGHTS))
        attr = static_attr if rng.random() >= p_missing_attr else None
        anns.append(
            Ann(
                k=k,
                xyz=(r3(x), r3(y), r3(z)),
                yaw=yaw,
                rot=yaw_quat(yaw),
                attr=attr,
                lidar=lidar_points(rng, d, size, vis),
                radar=radar_points(rng, d, cat),
                vis=vis,
                vel=(vx, vy),
            )
        )
    return Track(cat, size, anns) if anns else None


def follow_track(
    scene: Scene,
    cat: str,
    size: tuple[float, float, float],
    frames: Iterable[int],
    offset: tuple[float, float, float],
    *,
    yaw_rel: float = 0.0,
    rot: list[float] | None = None,
    attr: str | None = None,
    pts: tuple[int, int] = (60, 2),
    vis: str = "4",
    rounding: bool = True,
    gen_pred: Callable[[int], bool] | None = None,
) -> Track:
    """A trap object that keeps a fixed offset in the ego frame (so it moves with the ego)."""
    anns = []
    for k in frames:
        x, y = scene.ego_rel(k, offset[0], offset[1])
        yaw = scene.pose(k)[2] + yaw_rel
        xyz = (r3(x), r3(y), r3(offset[2])) if rounding else (x, y, offset[2])
        anns.append(
            Ann(
                k=k,
                xyz=xyz,
                yaw=yaw,
                rot=list(rot) if rot is not None else yaw_quat(yaw),
                attr=attr,
                lidar=pts[0],
                radar=pts[1],
                vis=vis,
                vel=scene.path.velocity(scene.time(k)),
                gen_pred=gen_pred(k) if gen_pred is not None else True,
            )
        )
    return Track(cat, size, anns, trap=True)


def static_track(
    scene: Scene,
    cat: str,
    size: tuple[float, float, float],
    frames: Iterable[int],
    xyz: tuple[float, float, float],
    yaw: float,
    *,
    attr: str | None = None,
    rng: np.random.Generator,
) -> Track:
    """A trap object at a fixed global position."""
    anns = []
    for k in frames:
        px, py, _ = scene.pose(k)
        d = math.hypot(xyz[0] - px, xyz[1] - py)
        anns.append(
            Ann(
                k=k,
                xyz=xyz,
                yaw=yaw,
                rot=yaw_quat(yaw),
                attr=attr,
                lidar=max(3, lidar_points(rng, d, size, "4")),
                radar=radar_points(rng, d, cat),
                vis="4",
                vel=(0.0, 0.0),
            )
        )
    return Track(cat, size, anns, trap=True)


def add_random_tracks(
    rng: np.random.Generator,
    scene: Scene,
    cats: Sequence[str],
    n: int,
    *,
    forced: Sequence[str] = (),
    exclude: Sequence[str] = (),
    avoid: Callable[[int, float, float], bool] | None = None,
) -> None:
    """n random objects (category by frequency), after one object of each forced category."""
    pool = [c for c in cats if c not in exclude]
    weights = np.array([CATS[c].weight for c in pool])
    weights /= weights.sum()
    for cat in forced:  # retried until the category is there
        for _ in range(50):
            track = random_track(rng, scene, cat, avoid=avoid)
            if track is not None:
                scene.tracks.append(track)
                break
        else:
            raise RuntimeError(f"could not place a {cat} in {scene.name}")
    made = 0
    for cat in [str(c) for c in rng.choice(pool, size=4 * n, p=weights)]:
        if made >= n:
            break
        track = random_track(rng, scene, cat, avoid=avoid)
        if track is not None:
            scene.tracks.append(track)
            made += 1


# --- nuScenes tables ------------------------------------------------------------------------------


@dataclass
class SampleRef:
    token: str
    scene: Scene
    k: int
    pose: tuple[float, float, float]  # x, y, yaw of the key-frame LIDAR_TOP ego pose
    anns: list[tuple[Track, Ann]]


@dataclass
class Dataset:
    tables: dict[str, list[dict[str, Any]]]
    samples: list[SampleRef]  # chronological per scene, scenes in order
    sample_table_order: list[str]

    @property
    def split_samples(self) -> list[SampleRef]:
        return [s for s in self.samples if s.scene.split]


def build_dataset(
    scenes: Sequence[Scene],
    cats: Sequence[str],
    rng: np.random.Generator,
    *,
    shuffle_samples: bool,
) -> Dataset:
    """nuScenes v1.0 tables of the scenes; the sample_annotation table is in shuffled order."""
    t: dict[str, list[dict[str, Any]]] = {name: [] for name in TABLES}
    cat_token = {}
    for cat in cats:
        cat_token[cat] = token(rng)
        t["category"].append(
            {"token": cat_token[cat], "name": cat, "description": CATS[cat].description}
        )
    attr_token = {}
    for name, desc in ATTRIBUTES.items():
        attr_token[name] = token(rng)
        t["attribute"].append({"token": attr_token[name], "name": name, "description": desc})
    for tok, level, desc in VISIBILITY:
        t["visibility"].append({"description": desc, "token": tok, "level": level})
    sensor_token = {"LIDAR_TOP": token(rng), "CAM_FRONT": token(rng)}
    t["sensor"] += [
        {"token": sensor_token["LIDAR_TOP"], "channel": "LIDAR_TOP", "modality": "lidar"},
        {"token": sensor_token["CAM_FRONT"], "channel": "CAM_FRONT", "modality": "camera"},
    ]
    map_rec: dict[str, dict[str, Any]] = {}
    for loc in LOCATIONS:
        mt = token(rng)
        map_rec[loc] = {
            "category": "semantic_prior",
            "token": mt,
            "filename": f"maps/{mt}.png",
            "log_tokens": [],
        }

    samples: list[SampleRef] = []
    ann_rows: list[dict[str, Any]] = []
    uid = 0
    for si, scene in enumerate(scenes):
        vehicle = f"n0{15 + si % 2}"
        date = f"2018-0{7 + si % 3}-{10 + si:02d}"
        logfile = f"{vehicle}-{date}-11-{20 + si:02d}-45+0800"
        log_token, scene_token = token(rng), token(rng)
        t["log"].append(
            {
                "token": log_token,
                "logfile": logfile,
                "vehicle": vehicle,
                "date_captured": date,
                "location": scene.location,
            }
        )
        map_rec[scene.location]["log_tokens"].append(log_token)
        cs_lidar, cs_cam = token(rng), token(rng)
        t["calibrated_sensor"] += [
            {
                "token": cs_lidar,
                "sensor_token": sensor_token["LIDAR_TOP"],
                "translation": [0.985793, 0.0, 1.84019],
                "rotation": [0.7067, -0.0153, 0.0174, -0.707085],
                "camera_intrinsic": [],
            },
            {
                "token": cs_cam,
                "sensor_token": sensor_token["CAM_FRONT"],
                "translation": [1.70079, 0.01595, 1.51096],
                "rotation": [0.4998, -0.503, 0.4998, -0.4974],
                "camera_intrinsic": [
                    [1266.417, 0.0, 816.267],
                    [0.0, 1266.417, 491.507],
                    [0.0, 0.0, 1.0],
                ],
            },
        ]
        tokens = [token(rng) for _ in range(scene.n)]
        for k in range(scene.n):
            t["sample"].append(
                {
                    "token": tokens[k],
                    "timestamp": scene.timestamp(k),
                    "prev": tokens[k - 1] if k > 0 else "",
                    "next": tokens[k + 1] if k + 1 < scene.n else "",
                    "scene_token": scene_token,
                }
            )
        t["scene"].append(
            {
                "token": scene_token,
                "log_token": log_token,
                "nbr_samples": scene.n,
                "first_sample_token": tokens[0],
                "last_sample_token": tokens[-1],
                "name": scene.name,
                "description": "lt3d golden file: synthetic "
                + ("mini_val" if scene.split else "mini_train")
                + " scene",
            }
        )

        # sample_data: LIDAR_TOP key frame + one sweep before it, CAM_FRONT key frame; each with
        # its own ego pose at its own timestamp.
        chains: dict[str, list[dict[str, Any]]] = {"LIDAR_TOP": [], "CAM_FRONT": []}
        for k in range(scene.n):
            ts = scene.timestamp(k)
            entries = []
            if k > 0:
                entries.append(("LIDAR_TOP", ts + SWEEP_OFFSET_US, False))
            entries += [("LIDAR_TOP", ts, True), ("CAM_FRONT", ts + CAM_OFFSET_US, True)]
            for channel, sts, key in entries:
                x, y, yaw = scene.path.at((sts - scene.t0) / 1e6)
                pose_token = token(rng)
                t["ego_pose"].append(
                    {
                        "token": pose_token,
                        "timestamp": sts,
                        "rotation": yaw_quat(yaw),
                        "translation": [x, y, 0.0],
                    }
                )
                lidar = channel == "LIDAR_TOP"
                folder = "samples" if key else "sweeps"
                ext = "pcd.bin" if lidar else "jpg"
                chains[channel].append(
                    {
                        "token": token(rng),
                        "sample_token": tokens[k],
                        "ego_pose_token": pose_token,
                        "calibrated_sensor_token": cs_lidar if lidar else cs_cam,
                        "timestamp": sts,
                        "fileformat": "pcd" if lidar else "jpg",
                        "is_key_frame": key,
                        "height": 0 if lidar else 900,
                        "width": 0 if lidar else 1600,
                        "filename": f"{folder}/{channel}/{logfile}__{channel}__{sts}.{ext}",
                        "prev": "",
                        "next": "",
                    }
                )
        for rows in chains.values():
            for prev_row, next_row in itertools.pairwise(rows):
                prev_row["next"], next_row["prev"] = next_row["token"], prev_row["token"]
            t["sample_data"] += rows

        refs = [SampleRef(tokens[k], scene, k, scene.pose(k), []) for k in range(scene.n)]
        for track in scene.tracks:
            anns = [a for a in track.anns if a.k not in scene.empty_gt_frames]
            if not anns:
                continue
            inst_token = token(rng)
            for a in anns:
                a.token, a.uid = token(rng), uid
                uid += 1
            for i, a in enumerate(anns):
                ann_rows.append(
                    {
                        "token": a.token,
                        "sample_token": tokens[a.k],
                        "instance_token": inst_token,
                        "visibility_token": a.vis,
                        "attribute_tokens": [attr_token[a.attr]] if a.attr else [],
                        "translation": list(a.xyz),
                        "size": list(track.size),
                        "rotation": a.rot,
                        "prev": anns[i - 1].token if i > 0 else "",
                        "next": anns[i + 1].token if i + 1 < len(anns) else "",
                        "num_lidar_pts": a.lidar,
                        "num_radar_pts": a.radar,
                    }
                )
                refs[a.k].anns.append((track, a))
            t["instance"].append(
                {
                    "token": inst_token,
                    "category_token": cat_token[track.cat],
                    "nbr_annotations": len(anns),
                    "first_annotation_token": anns[0].token,
                    "last_annotation_token": anns[-1].token,
                }
            )
        samples += refs

    order = rng.permutation(len(ann_rows))
    t["sample_annotation"] = [ann_rows[i] for i in order]
    by_token = {a["token"]: a for a in ann_rows}
    position = {tok: i for i, tok in enumerate(a["token"] for a in t["sample_annotation"])}
    for ref in samples:  # each sample's annotations in table order, as the devkit lists them
        ref.anns.sort(key=lambda ta: position[ta[1].token])
        assert all(by_token[a.token]["sample_token"] == ref.token for _, a in ref.anns)
    if shuffle_samples:
        perm = rng.permutation(len(t["sample"]))
        t["sample"] = [t["sample"][i] for i in perm]
    t["map"] = [m for m in map_rec.values() if m["log_tokens"]]
    return Dataset(t, samples, [s["token"] for s in t["sample"]])


# --- predictions ----------------------------------------------------------------------------------


Box = dict[str, Any]


def make_box(
    sample_token: str,
    xyz: Sequence[float],
    size: Sequence[float],
    rot: Sequence[float],
    vel: Sequence[float],
    name: str,
    score: float | int,
    attr: str,
    *,
    as_f32: bool = False,
) -> Box:
    conv: Callable[[float], float] = f32 if as_f32 else float
    return {
        "sample_token": sample_token,
        "translation": [conv(v) for v in xyz],
        "size": [conv(v) for v in size],
        "rotation": [conv(v) for v in rot],
        "velocity": [conv(v) for v in vel],
        "detection_name": name,
        "detection_score": score if isinstance(score, int) else conv(score),
        "attribute_name": attr,
    }


@dataclass
class PredConfig:
    p_det: float = 0.85
    fp_rate: float = 6.0
    no_pred_classes: tuple[str, ...] = ()
    p_nan_vel: float = 0.03
    p_empty_attr: float = 0.05
    p_confuse: float = 0.04
    p_duplicate: float = 0.05
    quantize: float | None = None  # scores rounded to multiples of this
    as_f32: bool = False


def clip_score(score: float, cfg: PredConfig) -> float:
    if cfg.quantize is not None:
        q = cfg.quantize
        return min(max(round(score / q) * q, q), 1.0 - q)
    return min(max(score, 1e-4), 0.9999)


def predicted_attr(
    rng: np.random.Generator, cls: str, gt_attr: str | None, moving: bool, cfg: PredConfig
) -> str:
    group = CLASS_GROUP[cls]
    if group is None or rng.random() < cfg.p_empty_attr:
        return ""
    options = GROUP_ATTRS[group]
    if gt_attr in options and rng.random() < 0.85:
        return gt_attr
    if gt_attr is None and rng.random() < 0.7:
        return options[0] if moving else options[-1]
    return str(rng.choice(options))


def detect(
    rng: np.random.Generator, ref: SampleRef, track: Track, ann: Ann, cfg: PredConfig
) -> list[Box]:
    """The generic detector's boxes for one GT annotation (none when missed)."""
    cls = DETECTION_OF.get(track.cat)
    if cls is None or cls in cfg.no_pred_classes or not ann.gen_pred:
        return []
    px, py, _ = ref.pose
    d = math.hypot(ann.xyz[0] - px, ann.xyz[1] - py)
    p = cfg.p_det * (1.0 - 0.45 * min(d / 60.0, 1.0) ** 2) * (0.4 if ann.lidar == 0 else 1.0)
    if rng.random() >= p:
        return []
    name = cls
    if rng.random() < cfg.p_confuse:
        alt = str(rng.choice(CONFUSION[cls]))
        if alt not in cfg.no_pred_classes:
            name = alt
    boxes = []
    for dup in range(2 if rng.random() < cfg.p_duplicate else 1):
        sigma = (
            TRANS_SIGMA[cls]
            * (0.5 + d / 40.0)
            * (4.0 if rng.random() < 0.05 else 1.0)
            * (1 + 2 * dup)
        )
        dx, dy = (float(v) for v in rng.normal(0.0, sigma, 2))
        dz = float(rng.normal(0.0, 0.1))
        size = [s * math.exp(float(rng.normal(0.0, 0.07))) for s in track.size]
        if cls == "traffic_cone":
            yaw = float(rng.uniform(-math.pi, math.pi))
        else:
            flip = {"barrier": 0.3, "pedestrian": 0.08}.get(cls, 0.05)
            yaw = ann.yaw + float(rng.normal(0.0, 0.08)) + (math.pi if rng.random() < flip else 0.0)
        if rng.random() < cfg.p_nan_vel:
            vel = [math.nan, math.nan]
        else:
            vel = [
                ann.vel[0] + float(rng.normal(0.0, 0.4)),
                ann.vel[1] + float(rng.normal(0.0, 0.4)),
            ]
        err = math.hypot(dx, dy) / max(TRANS_SIGMA[cls], 0.1)
        q = (
            (1.8 if cls == "car" else 1.0)
            - 0.35 * err
            - 0.02 * d
            - 1.5 * dup
            + float(rng.normal(0.0, 0.8))
        )
        score = clip_score(1.0 / (1.0 + math.exp(-q)), cfg)
        moving = math.hypot(*ann.vel) > 0.3
        boxes.append(
            make_box(
                ref.token,
                (ann.xyz[0] + dx, ann.xyz[1] + dy, ann.xyz[2] + dz),
                size,
                yaw_quat(wrap(yaw)),
                vel,
                name,
                score,
                predicted_attr(rng, name, ann.attr if name == cls else None, moving, cfg),
                as_f32=cfg.as_f32,
            )
        )
    return boxes


def false_positive(
    rng: np.random.Generator,
    ref: SampleRef,
    cfg: PredConfig,
    *,
    cls: str | None = None,
    low: bool = False,
    avoid: Callable[[int, float, float], bool] | None = None,
) -> Box:
    if cls is None:
        pool = [c for c in DETECTION_CLASSES if c not in cfg.no_pred_classes]
        w = np.array([FP_WEIGHTS[c] for c in pool])
        cls = str(rng.choice(pool, p=w / w.sum()))
    for _ in range(100):
        r = float(rng.uniform(2.0, 60.0))
        theta = float(rng.uniform(-math.pi, math.pi))
        x, y = ref.scene.ego_rel(ref.k, r * math.cos(theta), r * math.sin(theta))
        if avoid is None or not avoid(ref.k, x, y):
            break
    size = [s * math.exp(float(rng.normal(0.0, 0.12))) for s in CATS[CLASS_CAT[cls]].size]
    z = size[2] / 2.0 - 0.15 + float(rng.normal(0.0, 0.2))
    raw = (
        float(rng.beta(1.2, 9.0))
        if low
        else float(rng.beta(3.0, 3.0) if rng.random() < 0.1 else rng.beta(1.3, 6.0))
    )
    vel = [float(v) for v in rng.normal(0.0, 1.0, 2)]
    attr = predicted_attr(rng, cls, None, bool(rng.random() < 0.5), cfg)
    yaw = float(rng.uniform(-math.pi, math.pi))
    return make_box(
        ref.token,
        (x, y, z),
        size,
        yaw_quat(yaw),
        vel,
        cls,
        clip_score(raw, cfg),
        attr,
        as_f32=cfg.as_f32,
    )


def generic_predictions(
    rng: np.random.Generator,
    ds: Dataset,
    cfg: PredConfig,
    *,
    avoid: Callable[[int, float, float], bool] | None = None,
) -> dict[str, list[Box]]:
    """Perturbed GT plus false positives for every split sample, each list in shuffled order."""
    out: dict[str, list[Box]] = {}
    for ref in ds.split_samples:
        boxes = [b for track, ann in ref.anns for b in detect(rng, ref, track, ann, cfg)]
        n_fp = int(rng.poisson(cfg.fp_rate))
        boxes += [false_positive(rng, ref, cfg, avoid=avoid) for _ in range(n_fp)]
        out[ref.token] = [boxes[i] for i in rng.permutation(len(boxes))]
    return out


def near_gt(
    ref: SampleRef,
    track: Track,
    ann: Ann,
    offset: tuple[float, float],
    score: float | int,
    *,
    dyaw: float = 0.0,
    name: str | None = None,
    attr: str | None = None,
    vel: Sequence[float] | None = None,
    size: Sequence[float] | None = None,
    rot: Sequence[float] | None = None,
    dz: float = 0.0,
) -> Box:
    """A prediction at a chosen offset from a GT box (exact arithmetic on the given numbers)."""
    cls = name or DETECTION_OF[track.cat]
    if attr is None:
        attr = (
            ann.attr
            if ann.attr and CLASS_GROUP[cls] and ann.attr in GROUP_ATTRS[str(CLASS_GROUP[cls])]
            else ""
        )
    return make_box(
        ref.token,
        (ann.xyz[0] + offset[0], ann.xyz[1] + offset[1], ann.xyz[2] + dz),
        size if size is not None else track.size,
        rot if rot is not None else yaw_quat(wrap(ann.yaw + dyaw)),
        vel if vel is not None else ann.vel,
        cls,
        score,
        attr,
    )


# --- cases ----------------------------------------------------------------------------------------


@dataclass
class Case:
    name: str
    seed: int
    description: str
    covers: list[str]
    dataset: Dataset
    results: dict[str, list[Box]]


SMALL_DOC = (
    "60 samples in 3 scenes (scene-0103 and scene-0916 of mini_val, 20 each; scene-0061 of "
    "mini_train), realistic random objects of all 23 categories, predictions = perturbed GT + "
    "false positives, plus hand-placed edge cases."
)
SMALL_COVERS = [
    "all 23 raw categories; the 8 attributes; visibility 1-4; ego moving on an arc; a LIDAR_TOP "
    "sweep and CAM_FRONT key frames with ego poses of their own",
    "sample_annotation table in shuffled order (the GT list order of a sample is table order)",
    "GT velocity: single annotations (NaN), one-sided gaps of 1.5 s (finite) and 2.0 s (NaN), "
    "centred gaps of 2.5 s and 3.0 s (finite)",
    "GT without attribute (3 %) and with one; GT with num_lidar_pts + num_radar_pts == 0, and "
    "with lidar 0 / radar > 0 (kept)",
    "GT and predictions at R - 5 cm, R - 1e-7 m, R, R + 1e-7 m, R + 5 cm from the ego (class "
    "range R = 30/40/50 m), predictions at R - 0.3, R, R + 0.3 m, and beyond",
    "bicycle rack with bicycles and a motorcycle inside (GT and predictions, dropped), bicycles "
    "above / beyond / beside it (kept), a pedestrian inside (kept); a rack without bikes",
    "sample scene-0103 #15 without GT (predictions only); sample scene-0916 #3 with GT but an "
    "empty prediction list",
    "trailer: GT but no predictions at all; construction_vehicle: predictions but no GT in the "
    "split (its GT only in scene-0061 of mini_train)",
    "predictions at 0.49/0.5/0.51, 0.99/1/1.01, 1.99/2/2.01, 3.99/4/4.01 m from a GT",
    "barrier yaw errors near pi and pi/2 (period pi); car/pedestrian yaw flips near pi",
    "predictions with NaN velocity, integer score 1 (JSON 1), attribute_name '' and real "
    "attributes, duplicates, class confusions",
    "10 % of the predictions share their exact score with another box of the class (in the same "
    "sample or another one)",
]
TIES_DOC = (
    "17 samples in 3 scenes (scene-0103 and scene-0916 of mini_val, 7 each; scene-0655 of "
    "mini_train), straight ego paths at binary-exact coordinates, hand-placed traps at exact "
    "offsets, random objects around them; every score a multiple of 0.05 (heavy ties)."
)
TIES_COVERS = [
    "all 10 detection classes with GT and predictions",
    "scores on a 0.05 grid: ties within a sample and across samples; integer scores 1 (TP and "
    "FP) and 0 (TP); 0.1 + 0.2 vs 0.3",
    "equal-score predictions competing for one GT (the later-listed one is matched first); "
    "identical duplicate boxes",
    "second-chance matching (nearest GT taken, the next one matched); a prediction equidistant "
    "to two GT (GT list order decides)",
    "prediction-GT distances exactly 0.5/1/2/4 m (not < d) and 2^-20 below; 3-4-5 decimal "
    "diagonals (length d within an ulp)",
    "GT and predictions exactly at the class range (50, 40, 30 m; axis-aligned and 3-4-5 "
    "triangles) and 2^-16 inside",
    "axis-aligned bicycle rack at exact coordinates: bicycles on its faces (inside, inclusive) "
    "and 2^-20 outside, in x, y and z; a rack rotated by 90 degrees",
    "yaw wrap around +-pi, barrier yaw + pi - 0.02 (period pi) and + pi/2, pedestrian facing "
    "backwards, a quaternion of norm 2, a GT with pitch and roll",
    "velocity [NaN, 0.5] and [NaN, NaN] on matched boxes; a GT without attribute matched; GT "
    "with 0 points; lidar 0 + radar 2",
    "sample table and sample_annotation table in shuffled order; results in a shuffled sample "
    "order",
    "sample scene-0103 #6 without GT; sample scene-0916 #6 with an empty prediction list",
]
C500_DOC = (
    "46 samples in 3 scenes (scene-0103 and scene-0916 of mini_val, 20 each; scene-0553 of "
    "mini_train), realistic random objects, float32-valued predictions (as a detector writes "
    "them), one sample with exactly 500 predictions."
)
C500_COVERS = [
    "exactly 500 predictions in sample scene-0916 #10 (the devkit's limit; 501 is rejected, see "
    "bad/too_many_boxes)",
    "predictions with float32 values: quaternions not of unit norm to float64 precision "
    "(normalised by pyquaternion)",
    "key-frame timestamps 0.5 s apart up to +-2.5 ms (as in the real data), so GT velocity "
    "time differences are not exact and gaps of 3 key frames fall on both sides of 1.5 s",
    "sample table and sample_annotation table in shuffled order; results in chronological order",
    "a bicycle rack with bicycles/motorcycle inside and around it, predictions inside it",
    "natural zero-point GT (far, small, occluded), out-of-range GT and predictions, NaN GT "
    "velocities, missing attributes",
    "5 % of the predictions share their exact score with another box of the class",
]


def new_scene(name: str, location: str, n: int, t0: int, path: EgoPath) -> Scene:
    return Scene(name=name, location=location, n=n, t0=t0, path=path)


def arc_path(rng: np.random.Generator, location: str) -> EgoPath:
    bx, by = LOCATIONS[location]
    return EgoPath(
        x0=bx + float(rng.uniform(-80.0, 80.0)),
        y0=by + float(rng.uniform(-80.0, 80.0)),
        yaw0=float(rng.uniform(-math.pi, math.pi)),
        speed=float(rng.uniform(3.0, 8.0)),
        omega=float(rng.choice([-1.0, 1.0]) * rng.uniform(0.01, 0.05)),
    )


def samples_of(ds: Dataset, scene: Scene) -> list[SampleRef]:
    return [s for s in ds.samples if s.scene is scene]


def add_velocity_tracks(scene: Scene) -> None:
    """Annotations with no neighbour (NaN velocity) and neighbours across gaps around 1.5/3 s."""
    car, ped = (1.93, 4.62, 1.71), (0.68, 0.74, 1.76)
    patterns = [
        ("vehicle.car", car, (4,), (9.0, 4.0)),  # single annotation: NaN
        ("vehicle.car", car, (3, 7), (-9.0, 4.5)),  # one-sided 2.0 s: NaN
        ("vehicle.car", car, (5, 8), (14.0, -4.5)),  # one-sided 1.5 s: at the 1.5 s limit
        ("vehicle.car", car, (10, 12, 16), (-14.0, -4.0)),  # centred 3.0 s at 12 (limit 3.0 s)
        ("vehicle.truck", (2.6, 7.2, 3.0), (9, 10, 14), (22.0, 6.0)),  # centred 2.5 s at 10
        ("human.pedestrian.adult", ped, (2,), (6.0, -7.0)),
        ("human.pedestrian.adult", ped, (6, 9), (-6.0, 7.5)),  # 1.5 s
        ("human.pedestrian.adult", ped, (11, 12, 13), (7.0, 8.0)),  # regular track
    ]
    for cat, size, frames, (ox, oy) in patterns:
        group = CATS[cat].group
        attr = GROUP_ATTRS[group][0] if group else None
        scene.tracks.append(
            follow_track(scene, cat, size, frames, (ox, oy, size[2] / 2), attr=attr)
        )


def add_gap_tracks(scene: Scene) -> None:
    """Tracks whose neighbours are 3 key frames (about 1.5 s) and 6 (about 3 s, centred) away."""
    size = (0.68, 0.74, 1.76)
    for i, k in enumerate(range(0, scene.n - 3, 2)):
        off = (-20.0 + 3.0 * i, 11.0 if i % 2 else -11.0, 0.9)
        scene.tracks.append(
            follow_track(
                scene, "human.pedestrian.adult", size, (k, k + 3), off, attr="pedestrian.moving"
            )
        )
    for i, k in enumerate(range(2, scene.n - 4, 3)):
        off = (-18.0 + 4.0 * i, 15.0 if i % 2 else -15.0, 0.85)
        frames = (k - 2, k, k + 4)
        scene.tracks.append(
            follow_track(scene, "vehicle.car", (1.9, 4.5, 1.7), frames, off, attr="vehicle.moving")
        )


def add_bike_rack(
    scene: Scene,
    k_mid: int,
    offset: tuple[float, float],
    rel_yaw: float,
    *,
    bikes: bool,
    rng: np.random.Generator,
) -> None:
    """A static bicycle rack with bicycles/motorcycles inside (dropped) and around it (kept)."""
    size = (2.4, 8.0, 1.2)  # w, l, h: 8 m long (box x axis), 2.4 m wide, 0 <= z <= 1.2
    cx, cy = scene.ego_rel(k_mid, *offset)
    yaw = scene.pose(k_mid)[2] + rel_yaw
    frames = range(max(0, k_mid - 4), min(scene.n, k_mid + 5))
    scene.tracks.append(
        static_track(
            scene, "static_object.bicycle_rack", size, frames, (r3(cx), r3(cy), 0.6), yaw, rng=rng
        )
    )
    c, s = math.cos(yaw), math.sin(yaw)

    def at(lx: float, ly: float) -> tuple[float, float]:
        return r3(cx + c * lx - s * ly), r3(cy + s * lx + c * ly)

    inside: list[tuple[str, float, float, float]] = [
        ("vehicle.bicycle", -2.5, 0.4, 0.62),
        ("vehicle.bicycle", 2.5, -0.4, 0.6),
        ("vehicle.bicycle", 0.0, 0.0, 0.65),
        ("vehicle.motorcycle", 1.2, 0.3, 0.72),
        ("human.pedestrian.adult", -1.0, 0.5, 0.9),  # a pedestrian in a rack is not filtered
    ]
    outside = [
        ("vehicle.bicycle", 0.0, 0.0, 1.5),  # above the rack: outside in z
        ("vehicle.bicycle", 4.3, 0.0, 0.6),  # beyond the rack's end
        ("vehicle.motorcycle", 0.0, 1.6, 0.7),  # beside it
    ]
    for cat, lx, ly, z in (inside if bikes else []) + outside:
        attr = "cycle.without_rider" if cat != "human.pedestrian.adult" else "pedestrian.standing"
        track = static_track(
            scene,
            cat,
            inst_size(rng, cat),
            frames,
            (*at(lx, ly), z),
            yaw + 0.05,
            attr=attr,
            rng=rng,
        )
        scene.tracks.append(track)


def inject_ties(rng: np.random.Generator, results: dict[str, list[Box]], frac: float) -> None:
    """Give a fraction of the boxes the exact score of another box of the same class.

    Half of the partners are in the same sample, half anywhere, so equal floats occur within and
    across samples (their processing order is then decided by the list position).
    """
    keys = list(results)
    for key in keys:
        for box in results[key]:
            if rng.random() >= frac or isinstance(box["detection_score"], int):
                continue
            local = rng.random() < 0.5
            pool = results[key] if local else results[keys[int(rng.integers(len(keys)))]]
            same = [
                b for b in pool if b is not box and b["detection_name"] == box["detection_name"]
            ]
            if same:
                box["detection_score"] = same[int(rng.integers(len(same)))]["detection_score"]


def rack_predictions(rng: np.random.Generator, ds: Dataset, out: dict[str, list[Box]]) -> None:
    """Extra bicycle predictions inside racks, with no GT bicycle there (dropped by the filter)."""
    for ref in ds.split_samples:
        for track, ann in ref.anns:
            if track.cat != "static_object.bicycle_rack":
                continue
            c, s = math.cos(ann.yaw), math.sin(ann.yaw)
            lx, ly = float(rng.uniform(-3.5, 3.5)), float(rng.uniform(-1.0, 1.0))
            x, y = ann.xyz[0] + c * lx - s * ly, ann.xyz[1] + s * lx + c * ly
            box = make_box(
                ref.token,
                (x, y, 0.6),
                (0.6, 1.7, 1.3),
                yaw_quat(ann.yaw),
                (0.0, 0.0),
                "bicycle",
                float(rng.uniform(0.1, 0.6)),
                "cycle.without_rider",
            )
            out[ref.token].append(box)


def add_range_edges(scene: Scene, frames: Sequence[int]) -> list[Track]:
    """GT right around the class range: R - 5 cm, R - 1e-7 m, R (float), R + 1e-7 m, R + 5 cm."""
    specs = [
        ("vehicle.car", 50.0, 0.3),
        ("vehicle.truck", 50.0, 2.2),
        ("human.pedestrian.adult", 40.0, -0.9),
        ("vehicle.bicycle", 40.0, 1.4),
        ("movable_object.trafficcone", 30.0, -2.4),
        ("movable_object.barrier", 30.0, 2.9),
    ]
    made = []
    deltas = (-0.05, -1e-7, 0.0, 1e-7, 0.05)
    for i, (cat, rng_m, theta) in enumerate(specs):
        for j, delta in enumerate(deltas):
            k = frames[(i + j) % len(frames)]
            r = rng_m + delta
            th = theta + 0.07 * j
            px, py, _ = scene.pose(k)
            x, y = px + r * math.cos(th), py + r * math.sin(th)
            size = CATS[cat].size
            group = CATS[cat].group
            attr = GROUP_ATTRS[group][-1] if group else None
            ann = Ann(
                k=k,
                xyz=(x, y, size[2] / 2),
                yaw=th,
                rot=yaw_quat(th),
                attr=attr,
                lidar=5,
                radar=1,
                vis="2",
                vel=(0.0, 0.0),
                gen_pred=False,
            )
            track = Track(cat, size, [ann], trap=True)
            scene.tracks.append(track)
            made.append(track)
    return made


def case_small(cats: list[str]) -> Case:
    seed = 20190601
    rng = np.random.default_rng(seed)
    a = new_scene(
        "scene-0103", "boston-seaport", 20, 1533151603547590, arc_path(rng, "boston-seaport")
    )
    b = new_scene(
        "scene-0916",
        "singapore-queenstown",
        20,
        1538984233547259,
        arc_path(rng, "singapore-queenstown"),
    )
    c = new_scene(
        "scene-0061",
        "singapore-onenorth",
        20,
        1532402927647951,
        arc_path(rng, "singapore-onenorth"),
    )
    a.empty_gt_frames = (15,)
    split_cats = [x for x in cats if x != "vehicle.construction"]
    add_random_tracks(rng, a, cats, 52, forced=split_cats[:12], exclude=("vehicle.construction",))
    add_random_tracks(rng, b, cats, 52, forced=split_cats[12:], exclude=("vehicle.construction",))
    add_random_tracks(rng, c, cats, 50, forced=["vehicle.construction"] * 3 + cats)
    add_velocity_tracks(a)
    add_bike_rack(b, 10, (14.0, -7.0), 0.5, bikes=True, rng=rng)
    add_bike_rack(a, 6, (-12.0, 9.0), -0.3, bikes=False, rng=rng)
    range_tracks = add_range_edges(b, (2, 4, 5, 7, 12))
    # GT with 0 points in a few annotations, and with lidar 0 but radar > 0 (kept)
    zero = [(t, an) for sc in (a, b) for t in sc.tracks if not t.trap for an in t.anns]
    for i in rng.choice(len(zero), size=25, replace=False):
        ann = zero[int(i)][1]
        ann.lidar, ann.radar = (0, 0) if i % 2 else (0, 2)

    ds = build_dataset((a, b, c), cats, np.random.default_rng([seed, 1]), shuffle_samples=False)
    prng = np.random.default_rng([seed, 2])
    cfg = PredConfig(no_pred_classes=("trailer",), fp_rate=6.0)
    refs = ds.split_samples
    # GT that get a hand-made prediction instead of the generic one
    candidates = [
        (ref, t, an)
        for ref in refs
        for t, an in ref.anns
        if not t.trap
        and DETECTION_OF.get(t.cat) in ("car", "pedestrian", "barrier", "truck")
        and an.lidar > 0
        and math.hypot(an.xyz[0] - ref.pose[0], an.xyz[1] - ref.pose[1]) < 25.0
    ]
    picks = [candidates[int(i)] for i in prng.choice(len(candidates), size=30, replace=False)]
    for _, _, an in picks:
        an.gen_pred = False
    results = generic_predictions(prng, ds, cfg)
    special: list[tuple[SampleRef, Box]] = []
    # threshold boundaries: 0.49 / 0.5 / 0.51, 0.99 / 1 / 1.01, ... in a random direction
    dists = (0.49, 0.5, 0.51, 0.99, 1.0, 1.01, 1.99, 2.0, 2.01, 3.99, 4.0, 4.01, 0.5, 1.0, 2.0, 4.0)
    for (ref, t, an), dist in zip(picks[:16], dists, strict=True):
        th = float(prng.uniform(-math.pi, math.pi))
        special.append(
            (
                ref,
                near_gt(
                    ref,
                    t,
                    an,
                    (dist * math.cos(th), dist * math.sin(th)),
                    float(prng.uniform(0.3, 0.9)),
                ),
            )
        )
    # barrier yaw near pi (period pi for barriers) and half pi; car yaw flipped
    yaw_specs = [
        (math.pi - 0.04, "barrier"),
        (-math.pi + 0.03, "barrier"),
        (math.pi / 2 + 0.02, "barrier"),
        (math.pi, None),
        (math.pi - 0.1, None),
        (-math.pi / 2, None),
    ]
    rest = picks[16:]
    barriers = [p for p in rest if p[1].cat == "movable_object.barrier"]
    others = [p for p in rest if p[1].cat != "movable_object.barrier"]
    for dyaw, kind in yaw_specs:
        pool = barriers if kind == "barrier" and barriers else others
        ref, t, an = pool.pop(0)
        special.append(
            (ref, near_gt(ref, t, an, (0.08, -0.05), float(prng.uniform(0.4, 0.8)), dyaw=dyaw))
        )
    # integer scores (JSON 1), NaN velocity, empty attribute on matched boxes
    for ref, t, an in (barriers + others)[:2]:
        special.append((ref, near_gt(ref, t, an, (0.1, 0.1), 1, vel=[math.nan, math.nan], attr="")))
    leftovers = (barriers + others)[2:]
    for ref, t, an in leftovers:
        special.append((ref, near_gt(ref, t, an, (-0.2, 0.15), float(prng.uniform(0.2, 0.7)))))
    ped_ref = refs[7]
    special.append(
        (ped_ref, false_positive(prng, ped_ref, cfg, cls="pedestrian") | {"detection_score": 1})
    )
    # range edges: a prediction at each edge GT (2 cm off) and some without GT
    for track in range_tracks:
        ann = track.anns[0]
        ref = next(r for r in samples_of(ds, b) if r.k == ann.k)
        special.append(
            (ref, near_gt(ref, track, ann, (0.02, -0.01), float(prng.uniform(0.3, 0.9))))
        )
    for i, (cls, rmax) in enumerate(CLASS_RANGE.items()):
        if cls in cfg.no_pred_classes:
            continue
        ref = refs[3 + 2 * i]
        for delta in (-0.3, 0.0, 0.3):
            th = float(prng.uniform(-math.pi, math.pi))
            px, py, _ = ref.pose
            box = false_positive(prng, ref, cfg, cls=cls)
            box["translation"][:2] = [
                px + (rmax + delta) * math.cos(th),
                py + (rmax + delta) * math.sin(th),
            ]
            special.append((ref, box))
    # construction_vehicle: predictions only (no GT of the class in the split)
    for _ in range(10):
        ref = refs[int(prng.integers(len(refs)))]
        special.append((ref, false_positive(prng, ref, cfg, cls="construction_vehicle")))
    for ref, box in special:
        results[ref.token].append(box)
    rack_predictions(prng, ds, results)
    inject_ties(prng, results, 0.1)
    empty_pred = next(r for r in samples_of(ds, b) if r.k == 3)
    results[empty_pred.token] = []
    return Case(
        "case_small",
        seed,
        SMALL_DOC,
        SMALL_COVERS,
        ds,
        results,
    )


def case_ties(cats: list[str]) -> Case:
    """Binary-exact ego poses and trap offsets: exact ties in scores, distances and ranges."""
    seed = 20190602
    rng = np.random.default_rng(seed)
    a = new_scene(
        "scene-0103", "boston-seaport", 7, 1533151603547590, EgoPath(1024.5, 640.75, 0.0, 8.5, 0.0)
    )
    b = new_scene(
        "scene-0916",
        "singapore-queenstown",
        7,
        1538984233547259,
        EgoPath(1500.25, 900.5, 0.0, 6.0, 0.0),
    )
    c = new_scene(
        "scene-0655", "boston-seaport", 3, 1533201470448696, EgoPath(300.125, 1200.0, 0.0, 4.0, 0.0)
    )
    a.empty_gt_frames = (6,)
    e = 2.0**-20
    traps: list[
        tuple[Scene, int, Track, list[tuple[tuple[float, float], float | int, dict[str, Any]]], str]
    ] = []

    def trap(
        scene: Scene,
        k: int,
        cat: str,
        off: tuple[float, float, float],
        preds: list[tuple[tuple[float, float], float | int, dict[str, Any]]],
        *,
        yaw: float = 0.0,
        rot: list[float] | None = None,
        attr: str | None = "",
        pts: tuple[int, int] = (40, 1),
        size: tuple[float, float, float] | None = None,
        two: bool = True,
        group: str | None = None,
    ) -> None:
        group = CATS[cat].group
        if attr == "":
            attr = GROUP_ATTRS[group][0] if group else None
        frames = (
            (k, k + 1) if two and k + 1 < scene.n and (k + 1) not in scene.empty_gt_frames else (k,)
        )
        tr = follow_track(
            scene,
            cat,
            size or CATS[cat].size,
            frames,
            off,
            yaw_rel=yaw,
            rot=rot,
            attr=attr,
            pts=pts,
            rounding=False,
            gen_pred=lambda kk: kk != k,
        )
        scene.tracks.append(tr)
        traps.append((scene, k, tr, preds, group or f"trap{len(traps)}"))

    # second chance: the 0.8 prediction's nearest GT is taken, the next one is 0.5625 m away
    trap(a, 1, "vehicle.car", (10.0, 5.0, 0.85), [((0.375, 0.0), 0.9, {})], yaw=0.2, group="2nd")
    trap(a, 1, "vehicle.car", (11.0, 5.0, 0.85), [((-0.5625, 0.0), 0.85, {})], yaw=0.2, group="2nd")
    # equal distances: the prediction is 1 m from two pedestrians; the first in GT list order wins
    trap(
        a,
        2,
        "human.pedestrian.adult",
        (8.0, -4.0, 0.9),
        [
            ((0.0, 1.0), 0.8, {"attr": "pedestrian.standing"}),
            ((0.0, 0.75), 0.6, {"attr": "pedestrian.moving"}),
        ],
        attr="pedestrian.moving",
        group="equi",
    )
    trap(
        a,
        2,
        "human.pedestrian.adult",
        (8.0, -2.0, 0.9),
        [],
        attr="pedestrian.standing",
        group="equi",
    )
    # equal scores in one sample competing for one GT: the later-listed box is matched first
    trap(a, 3, "vehicle.truck", (15.0, 0.0, 1.5), [((0.25, 0.0), 0.55, {}), ((1.5, 0.0), 0.55, {})])
    # equal scores across samples (TP in one, FP in another): order by the results' sample order
    trap(a, 4, "vehicle.bus.rigid", (20.0, -6.0, 1.7), [((0.25, 0.0), 0.7, {})])
    trap(b, 2, "vehicle.bus.rigid", (20.0, -6.0, 1.7), [((6.0, 0.0), 0.7, {})])
    # exact threshold distances (binary exact): d is not < d
    trap(b, 0, "vehicle.bicycle", (6.0, 6.0, 0.6), [((0.5, 0.0), 0.65, {})])
    trap(b, 0, "vehicle.motorcycle", (-6.0, 6.0, 0.7), [((-1.0, 0.0), 0.65, {})])
    trap(b, 0, "movable_object.barrier", (6.0, -8.0, 0.5), [((0.0, 2.0), 0.65, {})])
    trap(b, 0, "movable_object.trafficcone", (-5.0, -5.0, 0.5), [((4.0, 0.0), 0.65, {})])
    trap(b, 1, "movable_object.trafficcone", (-9.0, -12.0, 0.5), [((4.0 - e, 0.0), 0.65, {})])
    trap(b, 1, "vehicle.bicycle", (9.0, 16.0, 0.6), [((0.5 - e, 0.0), 0.4, {})])
    # decimal diagonals: 3-4-5 triangles whose float length is d within an ulp
    trap(b, 1, "vehicle.car", (25.0, 10.0, 0.85), [((0.3, 0.4), 0.75, {})])
    trap(b, 1, "human.pedestrian.child", (-3.0, 12.0, 0.7), [((0.6, 0.8), 0.75, {})])
    trap(
        b,
        1,
        "vehicle.trailer",
        (-22.0, -14.0, 1.9),
        [((1.2, 1.6), 0.75, {})],
        size=(2.9, 12.0, 3.9),
    )
    trap(
        b,
        1,
        "vehicle.construction",
        (24.0, -15.0, 1.6),
        [((2.4, 3.2), 0.75, {}), ((0.0, 0.0), 0.3, {"size": [5.6, 12.8, 6.4]})],
    )
    # class ranges, exactly: ego_dist == R is out (strict <)
    for k, cat, off in [
        (3, "vehicle.car", (50.0, 0.0)),
        (3, "vehicle.car", (30.0, 40.0)),
        (3, "vehicle.car", (-50.0 + 2.0**-16, 0.0)),
        (3, "human.pedestrian.adult", (0.0, 40.0)),
        (3, "human.pedestrian.adult", (0.0, -40.0 + 2.0**-16)),
        (3, "movable_object.trafficcone", (-30.0, 0.0)),
        (3, "movable_object.barrier", (-18.0, 24.0)),
        (3, "movable_object.barrier", (-18.0, -24.0 + 2.0**-16)),
        (3, "vehicle.bicycle", (40.0, 0.0)),
        (3, "vehicle.motorcycle", (24.0, -32.0 + 2.0**-16)),
    ]:
        trap(b, k, cat, (*off, 0.8), [((0.0, 0.0), 0.6, {})])
    # bicycle rack, axis-aligned at exact coordinates: faces are inside (inclusive)
    rack_c = (16.0, 8.0, 0.5)  # size w=2, l=6, h=1: x in [13, 19], y in [7, 9], z in [0, 1]
    trap(b, 4, "static_object.bicycle_rack", rack_c, [], size=(2.0, 6.0, 1.0), group="rack")
    rack_bikes = [
        (19.0, 8.0, 0.5),
        (16.0, 8.0, 1.0),
        (14.0, 9.0, 0.0),  # on a face: inside
        (19.0 + 8 * e, 8.0, 0.5),
        (16.0, 8.0, 1.0 + e),
        (14.0, 7.0 - 8 * e, 0.4),  # just outside
    ]
    for pos in rack_bikes:
        trap(
            b,
            4,
            "vehicle.bicycle",
            pos,
            [((0.0, 0.0), 0.55, {})],
            size=(0.6, 1.7, 1.3),
            attr="cycle.without_rider",
            group="rack",
        )
    trap(
        b,
        4,
        "vehicle.motorcycle",
        (14.5, 8.5, 0.4),
        [((0.0, 0.0), 0.5, {})],
        attr="cycle.without_rider",
        group="rack",
    )
    trap(
        b,
        4,
        "human.pedestrian.adult",
        (15.0, 8.25, 0.9),
        [((0.0, 0.0), 0.5, {})],
        attr="pedestrian.standing",
        group="rack",
    )
    s2 = math.sqrt(0.5)
    trap(
        b,
        4,
        "static_object.bicycle_rack",
        (-16.0, 8.0, 0.5),
        [],
        size=(2.0, 6.0, 1.0),
        rot=[s2, 0.0, 0.0, s2],
        group="rack2",
    )
    trap(
        b,
        4,
        "vehicle.bicycle",
        (-16.0, 10.5, 0.5),
        [((0.0, 0.0), 0.55, {})],
        attr="cycle.without_rider",
        group="rack2",
    )
    trap(
        b,
        4,
        "vehicle.bicycle",
        (-14.5, 8.0, 0.5),
        [((0.0, 0.0), 0.55, {})],
        attr="cycle.without_rider",
        group="rack2",
    )
    # identical duplicate boxes with the same score
    trap(
        a,
        5,
        "movable_object.trafficcone",
        (-4.0, 3.0, 0.5),
        [((0.125, 0.0), 0.45, {}), ((0.125, 0.0), 0.45, {})],
    )
    # integer scores: 1 on a TP and (in another sample) on an FP, 0 on a TP
    trap(a, 1, "vehicle.car", (-12.0, 3.0, 0.85), [((0.0, 0.25), 1, {})])
    trap(b, 1, "vehicle.car", (-26.0, 4.0, 0.85), [((3.0, 3.0), 1, {})])
    trap(a, 3, "movable_object.barrier", (4.0, 11.0, 0.5), [((0.0, 0.125), 0, {})])
    # near tie: 0.1 + 0.2 is not 0.3
    trap(a, 0, "human.pedestrian.adult", (3.0, -9.0, 0.9), [((0.125, 0.0), 0.1 + 0.2, {})])
    trap(a, 0, "human.pedestrian.adult", (-3.0, -9.0, 0.9), [((0.125, 0.0), 0.3, {})])
    # velocity with one NaN component, and all NaN
    trap(
        a,
        0,
        "vehicle.motorcycle",
        (9.0, 12.0, 0.7),
        [((0.0, 0.125), 0.6, {"vel": [math.nan, 0.5]})],
    )
    trap(
        a,
        2,
        "vehicle.car",
        (-9.0, 12.0, 0.85),
        [((0.125, 0.0), 0.6, {"vel": [math.nan, math.nan]})],
    )
    # yaw wrap around +-pi; barrier period pi; pedestrian facing backwards
    trap(
        a,
        2,
        "vehicle.car",
        (-20.0, -10.0, 0.85),
        [((0.0, 0.125), 0.6, {"dyaw": -TAU + 0.02})],
        yaw=math.pi - 0.01,
    )
    trap(
        a,
        4,
        "movable_object.barrier",
        (8.0, 18.0, 0.5),
        [((0.0, 0.125), 0.6, {"dyaw": math.pi - 0.02})],
        yaw=0.3,
    )
    trap(
        a,
        5,
        "movable_object.barrier",
        (-6.0, -12.0, 0.5),
        [((0.0, 0.125), 0.6, {"dyaw": math.pi / 2 + 0.01})],
        yaw=-1.2,
    )
    trap(
        b,
        1,
        "human.pedestrian.adult",
        (12.0, -4.0, 0.9),
        [((0.125, 0.0), 0.6, {"dyaw": math.pi})],
        yaw=0.5,
    )
    # quaternion of norm 2 (normalised by the devkit) and a GT with pitch and roll
    trap(
        b,
        2,
        "vehicle.truck",
        (-12.0, -6.0, 1.5),
        [((0.25, 0.0), 0.6, {"rot": [2 * v for v in yaw_quat(0.4)]})],
        yaw=0.4,
    )
    trap(
        b,
        3,
        "vehicle.car",
        (-15.0, -12.0, 0.85),
        [((0.0, 0.25), 0.6, {})],
        rot=ypr_quat(0.7, 0.05, -0.03),
    )
    # zero points (dropped GT, the prediction is a FP), lidar 0 + radar 2 (kept), no attribute
    trap(a, 1, "vehicle.car", (12.0, -8.0, 0.85), [((0.0, 0.0), 0.6, {})], pts=(0, 0))
    trap(a, 1, "vehicle.car", (-12.0, -12.0, 0.85), [((0.0, 0.0), 0.6, {})], pts=(0, 2))
    trap(
        a,
        3,
        "vehicle.car",
        (-10.0, -6.0, 0.85),
        [((0.125, 0.0), 0.6, {"attr": "vehicle.moving"})],
        attr=None,
    )
    # size: identical size (scale error 0)
    trap(
        a, 3, "vehicle.trailer", (22.0, 12.0, 1.9), [((0.25, 0.0), 0.55, {})], size=(2.9, 12.0, 3.9)
    )
    trap(a, 4, "vehicle.construction", (-22.0, 8.0, 1.6), [((0.5, 0.25), 0.55, {})])

    # keep random objects and random false positives away from the traps
    trap_xy: dict[tuple[str, int], list[tuple[float, float]]] = {}
    for scene, _, tr, _, _ in traps:
        for an in tr.anns:
            trap_xy.setdefault((scene.name, an.k), []).append(an.xyz[:2])

    def avoid_in(scene: Scene) -> Callable[[int, float, float], bool]:
        def avoid(k: int, x: float, y: float) -> bool:
            return any(
                math.hypot(x - tx, y - ty) < 6.0 for tx, ty in trap_xy.get((scene.name, k), [])
            )

        return avoid

    det_cats = [x for x in cats if x in DETECTION_OF]
    for scene, n in ((a, 14), (b, 14), (c, 10)):
        add_random_tracks(
            rng, scene, cats, n, forced=det_cats if scene is not c else (), avoid=avoid_in(scene)
        )

    ds = build_dataset((a, b, c), cats, np.random.default_rng([seed, 1]), shuffle_samples=True)
    prng = np.random.default_rng([seed, 2])
    cfg = PredConfig(quantize=0.05, fp_rate=4.0)
    results: dict[str, list[Box]] = {}
    for scene in (a, b):
        for ref in samples_of(ds, scene):
            results.update(generic_predictions_one(prng, ref, cfg, avoid_in(scene)))
    trap_box_group: dict[int, str] = {}
    for scene, k, tr, preds, group in traps:
        ref = next(r for r in samples_of(ds, scene) if r.k == k)
        ann = tr.anns[0]
        for off, score, kw in preds:
            box = near_gt(ref, tr, ann, off, score, **kw)
            trap_box_group[id(box)] = group
            results[ref.token].append(box)
    check_traps(ds, results, traps, trap_box_group)
    # empty prediction list for a sample with GT; the results in a shuffled sample order
    no_pred = next(r for r in samples_of(ds, b) if r.k == 6)
    results[no_pred.token] = []
    order = [ref.token for ref in ds.split_samples]
    perm = prng.permutation(len(order))
    results = {order[i]: results[order[i]] for i in perm}
    return Case(
        "case_ties",
        seed,
        TIES_DOC,
        TIES_COVERS,
        ds,
        results,
    )


def check_traps(
    ds: Dataset,
    results: dict[str, list[Box]],
    traps: Sequence[tuple[Scene, int, Track, Any, str]],
    trap_box_group: dict[int, str],
) -> None:
    """Each trap sees only its own boxes: no other same-class GT or prediction within 4.5 m."""
    group_of = {id(tr): g for _, _, tr, _, g in traps}
    for scene, k, tr, _, group in traps:
        ref = next(r for r in samples_of(ds, scene) if r.k == k)
        cls = DETECTION_OF.get(tr.cat)
        if cls is None:
            continue
        gx, gy = tr.anns[0].xyz[:2]
        for box in results[ref.token]:
            if box["detection_name"] != cls:
                continue
            near = math.hypot(box["translation"][0] - gx, box["translation"][1] - gy) < 4.5
            assert not near or trap_box_group.get(id(box)) == group, (scene.name, k, tr.cat, box)
        for other, ann in ref.anns:
            if other is tr or DETECTION_OF.get(other.cat) != cls:
                continue
            near = math.hypot(ann.xyz[0] - gx, ann.xyz[1] - gy) < 4.5
            assert not near or group_of.get(id(other)) == group, (scene.name, k, tr.cat, other.cat)


def generic_predictions_one(
    rng: np.random.Generator,
    ref: SampleRef,
    cfg: PredConfig,
    avoid: Callable[[int, float, float], bool],
) -> dict[str, list[Box]]:
    boxes = [b for track, ann in ref.anns for b in detect(rng, ref, track, ann, cfg)]
    boxes += [
        false_positive(rng, ref, cfg, avoid=avoid) for _ in range(int(rng.poisson(cfg.fp_rate)))
    ]
    return {ref.token: [boxes[i] for i in rng.permutation(len(boxes))]}


def case_500(cats: list[str]) -> Case:
    seed = 20190603
    rng = np.random.default_rng(seed)
    a = new_scene(
        "scene-0103", "boston-seaport", 20, 1533151603547590, arc_path(rng, "boston-seaport")
    )
    b = new_scene(
        "scene-0916",
        "singapore-queenstown",
        20,
        1538984233547259,
        arc_path(rng, "singapore-queenstown"),
    )
    c = new_scene(
        "scene-0553", "boston-seaport", 6, 1531883530449377, arc_path(rng, "boston-seaport")
    )
    for scene in (a, b, c):  # key frames 0.5 s apart up to a few ms, as in the real data
        scene.jitter_us = (0, *(int(v) for v in rng.integers(-2500, 2501, scene.n - 1)))
    add_random_tracks(rng, a, cats, 66, forced=cats)
    add_random_tracks(rng, b, cats, 66, forced=cats)
    add_random_tracks(rng, c, cats, 30)
    add_velocity_tracks(b)
    add_gap_tracks(a)
    add_bike_rack(a, 12, (-15.0, -6.0), 1.1, bikes=True, rng=rng)
    ds = build_dataset((a, b, c), cats, np.random.default_rng([seed, 1]), shuffle_samples=True)
    prng = np.random.default_rng([seed, 2])
    cfg = PredConfig(fp_rate=12.0, as_f32=True, p_nan_vel=0.01)
    results = generic_predictions(prng, ds, cfg)
    rack_predictions(prng, ds, results)
    inject_ties(prng, results, 0.05)
    full = next(r for r in samples_of(ds, b) if r.k == 10)
    boxes = results[full.token]
    while len(boxes) < MAX_BOXES:  # low-score boxes, a detector's top-500 tail
        if full.anns and prng.random() < 0.5:
            track, ann = full.anns[int(prng.integers(len(full.anns)))]
            cls = DETECTION_OF.get(track.cat)
            if cls is None:
                continue
            off = [float(v) for v in prng.normal(0.0, 1.2, 2)]
            box = near_gt(
                full,
                track,
                ann,
                (off[0], off[1]),
                f32(float(prng.uniform(0.005, 0.12))),
                dyaw=float(prng.normal(0, 0.5)),
            )
            for key in ("translation", "size", "rotation", "velocity"):
                box[key] = [f32(v) for v in box[key]]
        else:
            box = false_positive(prng, full, cfg, low=True)
        boxes.append(box)
    assert len(boxes) == MAX_BOXES
    assert all(len(v) <= MAX_BOXES for v in results.values())
    return Case(
        "case_500",
        seed,
        C500_DOC,
        C500_COVERS,
        ds,
        results,
    )


# --- bad submissions ------------------------------------------------------------------------------


def clean_minimal(case: Case) -> dict[str, list[Box]]:
    """A valid small submission on a case's dataset: one near-exact box per GT (<= 6 per sample)."""
    out: dict[str, list[Box]] = {}
    for ref in case.dataset.split_samples:
        boxes: list[Box] = []
        for track, ann in ref.anns:
            cls = DETECTION_OF.get(track.cat)
            if cls is None or ann.lidar + ann.radar == 0:
                continue
            if (
                math.hypot(ann.xyz[0] - ref.pose[0], ann.xyz[1] - ref.pose[1])
                >= CLASS_RANGE[cls] - 1.0
            ):
                continue
            box = near_gt(ref, track, ann, (0.125, -0.125), round(0.5 + 0.01 * len(boxes), 2))
            for key in ("translation", "size", "velocity"):
                box[key] = [round(v, 3) for v in box[key]]
            box["rotation"] = [round(v, 6) for v in box["rotation"]]
            boxes.append(box)
            if len(boxes) == 6:
                break
        out[ref.token] = boxes
    return out


def bad_submissions(case: Case) -> list[tuple[str, dict[str, Any], str]]:
    """(name, submission document, note) for the error tests, on a case's dataset."""
    base = clean_minimal(case)
    first = next(t for t, v in base.items() if v)
    train = next(r.token for r in case.dataset.samples if not r.scene.split)

    def doc(results: Any) -> dict[str, Any]:
        return {"meta": dict(META), "results": results}

    def edited(fn: Callable[[dict[str, list[Box]]], None]) -> dict[str, list[Box]]:
        res: dict[str, list[Box]] = json.loads(json.dumps(base))
        fn(res)
        return res

    def too_many(res: dict[str, list[Box]]) -> None:
        b0 = res[first][0]
        res[first] = [
            dict(b0, translation=[b0["translation"][0] + 0.01 * i, *b0["translation"][1:]])
            for i in range(501)
        ]

    def set_box(key: str, value: Any) -> Callable[[dict[str, list[Box]]], None]:
        def fn(res: dict[str, list[Box]]) -> None:
            res[first][0][key] = value

        return fn

    def zero_rotations(res: dict[str, list[Box]]) -> None:
        for boxes in res.values():
            for box in boxes:
                box["rotation"] = [0.0, 0.0, 0.0, 0.0]

    def drop_key(key: str) -> Callable[[dict[str, list[Box]]], None]:
        def fn(res: dict[str, list[Box]]) -> None:
            del res[first][0][key]

        return fn

    missing = json.loads(json.dumps(base))
    del missing[first]
    extra = dict(json.loads(json.dumps(base)), **{train: []})
    as_list = [box for boxes in base.values() for box in boxes]
    return [
        (
            "valid_reference",
            doc(base),
            "the unmodified base of the other bad/ submissions (valid)",
        ),
        (
            "too_many_boxes",
            doc(edited(too_many)),
            "501 boxes in one sample (the limit is 500; an error, not a truncation)",
        ),
        (
            "missing_split_sample",
            doc(missing),
            "one sample of the split is missing from results",
        ),
        (
            "sample_not_in_split",
            doc(extra),
            "results has an extra key: a mini_train sample (with an empty list)",
        ),
        (
            "unknown_detection_name",
            doc(edited(set_box("detection_name", "vehicle.car"))),
            "detection_name is a raw category name",
        ),
        (
            "unknown_attribute_name",
            doc(edited(set_box("attribute_name", "pedestrian.walking"))),
            "attribute_name not among the 8 attributes",
        ),
        (
            "nan_score",
            doc(edited(set_box("detection_score", math.nan))),
            "detection_score is the JSON literal NaN",
        ),
        (
            "nan_translation",
            doc(edited(set_box("translation", [math.nan, 0.0, 1.0]))),
            "translation contains the JSON literal NaN",
        ),
        (
            "results_list",
            doc(as_list),
            "results is a list of boxes instead of a mapping sample_token -> list",
        ),
        (
            "zero_norm_quaternion",
            doc(edited(zero_rotations)),
            "rotation [0, 0, 0, 0] on every box (all near a GT): pyquaternion leaves a zero "
            "quaternion as it is and the devkit's yaw of it is 0.0; compare tp_errors.orient_err "
            "with valid_reference",
        ),
        (
            "missing_score",
            doc(edited(drop_key("detection_score"))),
            "no detection_score key: DetectionBox.deserialize uses -1.0",
        ),
        (
            "string_score",
            doc(edited(set_box("detection_score", "0.75"))),
            'detection_score "0.75" (a JSON string): deserialize applies float()',
        ),
    ]


# --- writing --------------------------------------------------------------------------------------

META = {
    "use_camera": False,
    "use_lidar": True,
    "use_radar": False,
    "use_map": False,
    "use_external": False,
}


def dumps(obj: Any) -> str:
    return json.dumps(obj, separators=(",", ":"))


def table_text(rows: list[dict[str, Any]]) -> str:
    """A table as a JSON array, one record per line (compact, diffable)."""
    if not rows:
        return "[]\n"
    return (
        "[\n"
        + ",\n".join(json.dumps(r, separators=(",", ":"), allow_nan=False) for r in rows)
        + "\n]\n"
    )


def submission_text(doc: dict[str, Any]) -> str:
    """A submission, one sample per line (NaN written as the JSON literal NaN)."""
    results = doc["results"]
    head = '{"meta":' + dumps(doc["meta"]) + ',"results":'
    if isinstance(results, dict):
        lines = [f"{json.dumps(k)}:{dumps(v)}" for k, v in results.items()]
        return head + "{\n" + ",\n".join(lines) + "\n}}\n"
    return head + "[\n" + ",\n".join(dumps(v) for v in results) + "\n]}\n"


def write_dataset(ds: Dataset, dataroot: Path) -> None:
    tdir = dataroot / VERSION
    tdir.mkdir(parents=True)
    for name in TABLES:
        (tdir / f"{name}.json").write_text(table_text(ds.tables[name]))
    (dataroot / "maps").mkdir()
    for rec in ds.tables["map"]:
        (dataroot / rec["filename"]).write_bytes(png_1x1())


def case_stats(case: Case) -> dict[str, Any]:
    t = case.dataset.tables
    n_pred = [len(v) for v in case.results.values()]
    return {
        "seed": case.seed,
        "description": case.description,
        "covers": case.covers,
        "scenes": [s["name"] for s in t["scene"]],
        "samples": len(t["sample"]),
        "split_samples": len(case.dataset.split_samples),
        "sample_annotations": len(t["sample_annotation"]),
        "instances": len(t["instance"]),
        "split_sample_annotations": sum(len(r.anns) for r in case.dataset.split_samples),
        "predictions": sum(n_pred),
        "max_predictions_in_a_sample": max(n_pred),
        "empty_prediction_lists": sum(n == 0 for n in n_pred),
    }


def generate(out: Path, *, run_devkit: bool) -> dict[str, Any]:
    cats = raw_categories()
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    cases = [case_small(cats), case_ties(cats), case_500(cats)]
    jobs: list[dict[str, Any]] = []
    index: dict[str, Any] = {
        "devkit": f"nuscenes-devkit {DEVKIT_VERSION}",
        "config": "detection_cvpr_2019",
        "version": VERSION,
        "eval_set": EVAL_SET,
        "generator": "tests/golden/gen_nuscenes_golden.py",
        "cases": {},
        "bad": {},
    }
    for case in cases:
        cdir = out / case.name
        write_dataset(case.dataset, cdir / "dataroot")
        (cdir / "submission.json").write_text(
            submission_text({"meta": dict(META), "results": case.results})
        )
        jobs.append(
            {
                "kind": "eval",
                "dataroot": str(cdir / "dataroot"),
                "submission": str(cdir / "submission.json"),
                "out": str(cdir / "devkit"),
            }
        )
        index["cases"][case.name] = case_stats(case)
    bad_dir = out / "bad"
    bad_dir.mkdir()
    small = cases[0]
    for name, doc, note in bad_submissions(small):
        path = bad_dir / f"{name}.json"
        path.write_text(submission_text(doc))
        jobs.append(
            {
                "kind": "bad",
                "dataroot": str(out / small.name / "dataroot"),
                "submission": str(path),
                "error_file": str(bad_dir / f"{name}.devkit_error.txt"),
                "label": name,
                "dataset_label": f"{small.name}/dataroot",
                "note": note,
            }
        )
        index["bad"][name] = {"dataset": small.name, "note": note}
    if run_devkit:
        if not DEVKIT_PY.exists():
            sys.exit(f"error: {DEVKIT_PY} missing; run `bash bench/refenv.sh` first")
        with tempfile.TemporaryDirectory(prefix="lt3d-golden-") as tmp:
            job_file = Path(tmp) / "jobs.json"
            job_file.write_text(
                json.dumps({"eval_set": EVAL_SET, "version": VERSION, "jobs": jobs})
            )
            subprocess.run([str(DEVKIT_PY), str(RUNNER), str(job_file)], check=True, cwd=tmp)
        for case in cases:
            summary = json.loads((out / case.name / "devkit" / "metrics_summary.json").read_text())
            index["cases"][case.name]["mean_ap"] = summary["mean_ap"]
            index["cases"][case.name]["nd_score"] = summary["nd_score"]
        for name in index["bad"]:
            text = (bad_dir / f"{name}.devkit_error.txt").read_text()
            result = re.search(r"^result: (\w+)", text, re.M)
            exc = re.search(r"^exception: (.+)$", text, re.M)
            index["bad"][name]["devkit"] = result.group(1) if result else "?"
            index["bad"][name]["exception"] = exc.group(1) if exc else None
    (out / "index.json").write_text(json.dumps(index, indent=1) + "\n")
    return index


EVAL_TIME = re.compile(rb'^\s*"eval_time": [^\n]*\n', re.M)


def compare(a: Path, b: Path) -> list[str]:
    """Files that differ between two golden trees (eval_time lines ignored)."""
    diffs = []
    names_a = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    names_b = sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    if names_a != names_b:
        diffs.append(f"file lists differ: {sorted(set(names_a) ^ set(names_b))}")
    for rel in sorted(set(names_a) & set(names_b)):
        if rel.name == "metrics_summary.json":
            if EVAL_TIME.sub(b"", (a / rel).read_bytes()) != EVAL_TIME.sub(
                b"", (b / rel).read_bytes()
            ):
                diffs.append(str(rel))
        elif not filecmp.cmp(a / rel, b / rel, shallow=False):
            diffs.append(str(rel))
    return diffs


def print_summary(index: dict[str, Any]) -> None:
    for name, st in index["cases"].items():
        print(
            f"{name}: {st['samples']} samples ({st['split_samples']} in {EVAL_SET}), "
            f"{st['sample_annotations']} annotations, {st['predictions']} predictions "
            f"(max {st['max_predictions_in_a_sample']}/sample), "
            f"mAP {st.get('mean_ap', float('nan')):.6f}, NDS {st.get('nd_score', float('nan')):.6f}"
        )
    for name, st in index["bad"].items():
        print(f"bad/{name}: {st.get('devkit', '-')} {st.get('exception') or ''}")


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--out", type=Path, default=GOLDEN, help="output folder (default: %(default)s)"
    )
    parser.add_argument("--no-devkit", action="store_true", help="write the inputs only")
    parser.add_argument(
        "--check",
        action="store_true",
        help="regenerate in a temporary folder and compare with --out",
    )
    args = parser.parse_args(argv)
    if args.check:
        with tempfile.TemporaryDirectory(prefix="lt3d-golden-check-") as tmp:
            index = generate(Path(tmp) / "nuscenes", run_devkit=not args.no_devkit)
            diffs = compare(args.out, Path(tmp) / "nuscenes")
        print_summary(index)
        for d in diffs:
            print(f"DIFFERS: {d}")
        print(
            "check: identical (apart from eval_time)"
            if not diffs
            else f"check: {len(diffs)} differences"
        )
        return 1 if diffs else 0
    index = generate(args.out, run_devkit=not args.no_devkit)
    print_summary(index)
    return 0


if __name__ == "__main__":
    sys.exit(main())

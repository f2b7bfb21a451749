"""The real nuScenes sensor rig (LIDAR_TOP + six cameras), from ``data/nuscenes_rig.json``.

The file is extracted once from a real nuScenes v1.0-mini sample by
``scripts/extract_nuscenes_rig.py`` (its provenance is inside the file); the package only reads the
committed copy.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cache
from importlib import resources
from typing import Any

import numpy as np

from lt3d.synth.geometry import SE3
from lt3d.typing import NDArrayF64

LIDAR_CHANNEL = "LIDAR_TOP"
# Channels in the order their sample_data records are written (the LiDAR, then the cameras).
CAMERA_CHANNELS = (
    "CAM_FRONT",
    "CAM_FRONT_RIGHT",
    "CAM_BACK_RIGHT",
    "CAM_BACK",
    "CAM_BACK_LEFT",
    "CAM_FRONT_LEFT",
)


@dataclass(frozen=True)
class Sensor:
    """One calibrated sensor.

    Attributes:
        channel: nuScenes channel name.
        modality: "lidar" or "camera".
        translation_m: (3,) sensor position in the ego frame.
        rotation_wxyz: (4,) sensor -> ego rotation.
        intrinsic: (3, 3) camera matrix, or an empty (0, 0) array for the LiDAR.
        width_px: image width (0 for the LiDAR).
        height_px: image height (0 for the LiDAR).
        timestamp_offset_us: capture time minus the LiDAR keyframe time.
    """

    channel: str
    modality: str
    translation_m: tuple[float, float, float]
    rotation_wxyz: tuple[float, float, float, float]
    intrinsic: NDArrayF64
    width_px: int
    height_px: int
    timestamp_offset_us: int

    @property
    def ego_SE3_sensor(self) -> SE3:
        """Sensor -> ego pose."""
        return SE3.from_quat(list(self.translation_m), list(self.rotation_wxyz))


@dataclass(frozen=True)
class Rig:
    """The LiDAR and the six cameras.

    Attributes:
        lidar: the LIDAR_TOP sensor.
        cameras: the cameras in :data:`CAMERA_CHANNELS` order.
        provenance: where the numbers come from.
    """

    lidar: Sensor
    cameras: tuple[Sensor, ...]
    provenance: dict[str, str]


def _sensor(channel: str, raw: dict[str, Any]) -> Sensor:
    t = [float(v) for v in raw["translation_m"]]
    q = [float(v) for v in raw["rotation_wxyz"]]
    if len(t) != 3 or len(q) != 4:
        raise ValueError(f"rig {channel}: expected 3 + 4 pose numbers, got {len(t)} + {len(q)}")
    k = raw.get("camera_intrinsic", [])
    intrinsic = np.asarray(k, dtype=np.float64).reshape((3, 3) if k else (0, 0))
    return Sensor(
        channel=channel,
        modality=str(raw["modality"]),
        translation_m=(t[0], t[1], t[2]),
        rotation_wxyz=(q[0], q[1], q[2], q[3]),
        intrinsic=intrinsic,
        width_px=int(raw.get("width_px", 0)),
        height_px=int(raw.get("height_px", 0)),
        timestamp_offset_us=int(raw.get("timestamp_offset_us", 0)),
    )


@cache
def load_rig() -> Rig:
    """The packaged rig (``lt3d/synth/data/nuscenes_rig.json``)."""
    text = resources.files("lt3d.synth").joinpath("data/nuscenes_rig.json").read_text("utf-8")
    raw = json.loads(text)
    sensors = raw["sensors"]
    missing = [c for c in (LIDAR_CHANNEL, *CAMERA_CHANNELS) if c not in sensors]
    if missing:
        raise ValueError(f"nuscenes_rig.json: expected all 7 channels, missing {missing}")
    return Rig(
        lidar=_sensor(LIDAR_CHANNEL, sensors[LIDAR_CHANNEL]),
        cameras=tuple(_sensor(c, sensors[c]) for c in CAMERA_CHANNELS),
        provenance={str(k): str(v) for k, v in raw["provenance"].items()},
    )

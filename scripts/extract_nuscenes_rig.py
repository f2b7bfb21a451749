"""Extract the real nuScenes sensor rig into ``lt3d/synth/data/nuscenes_rig.json``.

The synthetic world of :mod:`lt3d.synth` uses the camera intrinsics and the sensor extrinsics of a
real nuScenes car. They are read once from the mmdetection3d demo info file of nuScenes v1.0-mini
sample ``ca9a282c9e77460f8360f564131a8af5`` (scene-0061, log ``n015-2018-07-24-11-22-45+0800``)::

    .venv/bin/python scripts/extract_nuscenes_rig.py --info \
        ../shared/fixtures/nuscenes_mmdet3d_demo/infos/n015-2018-07-24-11-22-45+0800.info.json

The output is committed; the package never reads the fixture at run time. Rotations are written as
unit quaternions in scalar-first (w, x, y, z) order, as nuScenes stores them; the camera timestamps
are kept as offsets from the LiDAR keyframe timestamp (how the real keyframes are staggered).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_INFO = (
    ROOT.parent
    / "shared"
    / "fixtures"
    / "nuscenes_mmdet3d_demo"
    / "infos"
    / "n015-2018-07-24-11-22-45+0800.info.json"
)
OUT = ROOT / "lt3d" / "synth" / "data" / "nuscenes_rig.json"
CAMERAS = (
    "CAM_FRONT",
    "CAM_FRONT_RIGHT",
    "CAM_BACK_RIGHT",
    "CAM_BACK",
    "CAM_BACK_LEFT",
    "CAM_FRONT_LEFT",
)
PROVENANCE = {
    "source": "open-mmlab/mmdetection3d demo/data/nuscenes",
    "commit": "fe25f7a51d36e3702f961e198894580d83c4387b",
    "file": "n015-2018-07-24-11-22-45+0800.pkl (read through its lossless JSON twin)",
    "dataset": "nuScenes v1.0-mini",
    "sample_token": "ca9a282c9e77460f8360f564131a8af5",
    "scene": "scene-0061",
    "log": "n015-2018-07-24-11-22-45+0800",
    "licence": "CC BY-NC-SA 4.0 (nuScenes data)",
    "fields": (
        "translation_m and rotation_wxyz are sensor -> ego (ego_SE3_sensor) from cam2ego / "
        "lidar_points.lidar2ego; camera_intrinsic is cam2img; timestamp_offset_us is the camera "
        "keyframe timestamp minus the LiDAR keyframe timestamp of that sample"
    ),
    "regenerate": "python scripts/extract_nuscenes_rig.py --info PATH/TO/info.json",
}


def quat_wxyz_from_rotation(rot: list[list[float]]) -> list[float]:
    """Unit quaternion (w, x, y, z), w >= 0, of a 3x3 rotation matrix (Shepperd's method)."""
    m = rot
    trace = m[0][0] + m[1][1] + m[2][2]
    if trace > 0.0:
        s = 2.0 * math.sqrt(1.0 + trace)
        q = [0.25 * s, (m[2][1] - m[1][2]) / s, (m[0][2] - m[2][0]) / s, (m[1][0] - m[0][1]) / s]
    elif m[0][0] > m[1][1] and m[0][0] > m[2][2]:
        s = 2.0 * math.sqrt(1.0 + m[0][0] - m[1][1] - m[2][2])
        q = [(m[2][1] - m[1][2]) / s, 0.25 * s, (m[0][1] + m[1][0]) / s, (m[0][2] + m[2][0]) / s]
    elif m[1][1] > m[2][2]:
        s = 2.0 * math.sqrt(1.0 + m[1][1] - m[0][0] - m[2][2])
        q = [(m[0][2] - m[2][0]) / s, (m[0][1] + m[1][0]) / s, 0.25 * s, (m[1][2] + m[2][1]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + m[2][2] - m[0][0] - m[1][1])
        q = [(m[1][0] - m[0][1]) / s, (m[0][2] + m[2][0]) / s, (m[1][2] + m[2][1]) / s, 0.25 * s]
    norm = math.sqrt(sum(c * c for c in q))
    q = [c / norm for c in q]
    if q[0] < 0.0:
        q = [-c for c in q]
    return q


def _pose(mat: list[list[float]]) -> dict[str, Any]:
    rot = [row[:3] for row in mat[:3]]
    return {
        "translation_m": [float(mat[0][3]), float(mat[1][3]), float(mat[2][3])],
        "rotation_wxyz": quat_wxyz_from_rotation(rot),
    }


def _timestamp_us(file_name: str) -> int:
    """The microsecond timestamp in a nuScenes file name ``<log>__<CHANNEL>__<us>.<ext>``."""
    return int(file_name.rsplit("__", 1)[1].split(".", 1)[0])


def extract(info_path: Path) -> dict[str, Any]:
    """Build the rig record from an mmdet3d nuScenes info JSON."""
    info = json.loads(info_path.read_text())
    entry = info["data_list"][0]
    lidar = entry["lidar_points"]
    lidar_ts_us = _timestamp_us(lidar["lidar_path"])
    sensors: dict[str, Any] = {
        "LIDAR_TOP": {"modality": "lidar", **_pose(lidar["lidar2ego"]), "camera_intrinsic": []}
    }
    for cam in CAMERAS:
        img = entry["images"][cam]
        cam_ts_us = _timestamp_us(img["img_path"])
        sensors[cam] = {
            "modality": "camera",
            **_pose(img["cam2ego"]),
            "camera_intrinsic": [[float(v) for v in row] for row in img["cam2img"]],
            "width_px": 1600,
            "height_px": 900,
            "timestamp_offset_us": cam_ts_us - lidar_ts_us,
        }
    return {"provenance": PROVENANCE, "sensors": sensors}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--info", type=Path, default=DEFAULT_INFO)
    parser.add_argument("--out", type=Path, default=OUT)
    args = parser.parse_args()
    rig = extract(args.info)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(rig, indent=2) + "\n")


if __name__ == "__main__":
    main()

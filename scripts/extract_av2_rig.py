"""Extract the real Argoverse 2 sensor rig into ``lt3d/synth/data/av2_rig.json``.

The AV2-format synthetic world (:mod:`lt3d.synth.av2`) uses the calibration of a real Argoverse 2
car: the seven ring cameras and the two stereo cameras (pinhole intrinsics, radial distortion
k1..k3, image size) of ``calibration/intrinsics.feather`` and every sensor's
``egovehicle_SE3_sensor`` (the two LiDARs included) of
``calibration/egovehicle_SE3_sensor.feather``, of the sensor-dataset val log
``7fab2350-7eaf-3b7e-a39d-6937a4c1bede`` (av2-api test data)::

    .venv/bin/python scripts/extract_av2_rig.py --calibration \
        ../shared/fixtures/av2_api/sensor/val/7fab2350-7eaf-3b7e-a39d-6937a4c1bede/calibration

The output is committed; the package never reads the fixture at run time. Rotations are the
feather's scalar-first (qw, qx, qy, qz) values unchanged, translations its (tx_m, ty_m, tz_m).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import pyarrow.feather as feather

ROOT = Path(__file__).resolve().parents[1]
LOG = "7fab2350-7eaf-3b7e-a39d-6937a4c1bede"
DEFAULT = ROOT.parent / "shared" / "fixtures" / "av2_api" / "sensor" / "val" / LOG / "calibration"
OUT = ROOT / "lt3d" / "synth" / "data" / "av2_rig.json"
RING = ("ring_front_center", "ring_front_left", "ring_front_right", "ring_rear_left",
        "ring_rear_right", "ring_side_left", "ring_side_right")
STEREO = ("stereo_front_left", "stereo_front_right")
LIDARS = ("up_lidar", "down_lidar")
# Capture time of each ring camera minus the LiDAR sweep time: a modelling choice of lt3d (the
# real cameras fire at 20 Hz as the LiDAR sweeps past them; these offsets follow the sweep's
# rotation), not a measurement. They stay within 20 ms: av2's loader takes a ring image as the
# sweep's only within 25 ms (half its 20 Hz period).
OFFSET_US = {"ring_front_center": 0, "ring_front_left": -6000, "ring_front_right": 6000,
             "ring_side_left": -12000, "ring_side_right": 12000, "ring_rear_left": -18000,
             "ring_rear_right": 18000, "stereo_front_left": 0, "stereo_front_right": 0}
PROVENANCE = {
    "source": "argoverse/av2-api test data, as copied into the shared fixtures",
    "dataset": "Argoverse 2 Sensor Dataset",
    "log": LOG,
    "split": "val",
    "files": "calibration/intrinsics.feather, calibration/egovehicle_SE3_sensor.feather",
    "licence": "CC BY-NC-SA 4.0 (Argoverse 2 data)",
    "fields": (
        "translation_m / rotation_wxyz: egovehicle_SE3_sensor (tx_m, ty_m, tz_m; qw, qx, qy, qz) "
        "unchanged; camera_intrinsic: [[fx_px, 0, cx_px], [0, fy_px, cy_px], [0, 0, 1]]; "
        "distortion_k1_k2_k3: k1, k2, k3; width_px / height_px as in intrinsics.feather"
    ),
    "timestamp_offset_us": "lt3d's modelling choice (not in the calibration files)",
    "regenerate": "python scripts/extract_av2_rig.py --calibration PATH/TO/calibration",
}


def extract(calibration: Path) -> dict[str, Any]:
    """The rig document of one AV2 log's calibration folder."""
    intr = {r["sensor_name"]: r for r in
            feather.read_table(calibration / "intrinsics.feather").to_pylist()}
    poses = {r["sensor_name"]: r for r in
             feather.read_table(calibration / "egovehicle_SE3_sensor.feather").to_pylist()}
    sensors: dict[str, Any] = {}
    for name in (*LIDARS, *RING, *STEREO):
        pose = poses[name]
        doc: dict[str, Any] = {
            "modality": "lidar" if name in LIDARS else "camera",
            "translation_m": [float(pose[k]) for k in ("tx_m", "ty_m", "tz_m")],
            "rotation_wxyz": [float(pose[k]) for k in ("qw", "qx", "qy", "qz")],
            "camera_intrinsic": [],
        }
        if name not in LIDARS:
            i = intr[name]
            doc["camera_intrinsic"] = [[float(i["fx_px"]), 0.0, float(i["cx_px"])],
                                       [0.0, float(i["fy_px"]), float(i["cy_px"])],
                                       [0.0, 0.0, 1.0]]
            doc["distortion_k1_k2_k3"] = [float(i[k]) for k in ("k1", "k2", "k3")]
            doc["width_px"] = int(i["width_px"])
            doc["height_px"] = int(i["height_px"])
            doc["timestamp_offset_us"] = OFFSET_US[name]
        sensors[name] = doc
    return {"provenance": PROVENANCE, "sensors": sensors}


def main() -> None:
    """Write ``lt3d/synth/data/av2_rig.json``."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calibration", type=Path, default=DEFAULT)
    parser.add_argument("--out", type=Path, default=OUT)
    args = parser.parse_args()
    args.out.write_text(json.dumps(extract(args.calibration), indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()

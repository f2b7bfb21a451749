"""Robustness of late fusion to camera-LiDAR calibration noise (the paper's study).

Each camera's extrinsics (``ego_SE3_sensor``) are perturbed, once per (scene, channel) as a fixed
calibration error would be: a Gaussian translation offset (sigma per axis, metres) and a rotation
by Gaussian yaw, pitch and roll angles (sigma in degrees) applied in the camera's own frame
(``ego_SE3_cam @ R_noise``). The LiDAR boxes are then projected with the wrong extrinsics, while
the 2D detections stay where the images put them; the fused output is evaluated as usual.
"""

from __future__ import annotations

import dataclasses
import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from lt3d.fusion.calibrate import load_inputs
from lt3d.geometry.se3 import quat_to_rotmat, rotmat_to_quat
from lt3d.io.store import Store
from lt3d.typing import NDArrayF64

#: The paper's grid: translation sigma 0.01-0.04 m and rotation sigma 1-4 degrees (with 0).
TRANSLATION_SIGMAS_M = (0.0, 0.01, 0.02, 0.03, 0.04)
ROTATION_SIGMAS_DEG = (0.0, 1.0, 2.0, 3.0, 4.0)


@dataclass(frozen=True)
class NoiseRow:
    """One noise setting and the fused output's metrics (LCA0 means over the groups)."""

    translation_sigma_m: float
    rotation_sigma_deg: float
    groups: dict[str, float]
    nd_score: float


def _euler_rotations(yaw: NDArrayF64, pitch: NDArrayF64, roll: NDArrayF64) -> NDArrayF64:
    """(N, 3, 3) rotations Rz(yaw) @ Ry(pitch) @ Rx(roll)."""
    cy, sy, cp, sp, cr, sr = (np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch),
                              np.cos(roll), np.sin(roll))
    r = np.empty((len(yaw), 3, 3))
    r[:, 0, 0] = cy * cp
    r[:, 0, 1] = cy * sp * sr - sy * cr
    r[:, 0, 2] = cy * sp * cr + sy * sr
    r[:, 1, 0] = sy * cp
    r[:, 1, 1] = sy * sp * sr + cy * cr
    r[:, 1, 2] = sy * sp * cr - cy * sr
    r[:, 2, 0] = -sp
    r[:, 2, 1] = cp * sr
    r[:, 2, 2] = cp * cr
    return r


def perturb_extrinsics(
    sensors: pa.Table, translation_sigma_m: float, rotation_sigma_deg: float, seed: int
) -> pa.Table:
    """The ``sensors`` rows with each camera calibration (``calibrated_sensor``) perturbed.

    The error of a calibration record depends only on the seed and the record, so a setting is
    reproducible and a camera keeps the same error over all its images.
    """
    n = sensors.num_rows
    if n == 0 or (translation_sigma_m == 0 and rotation_sigma_deg == 0):
        return sensors
    # One error per calibrated_sensor record (nuScenes has one per log/scene and channel).
    keys = sensors.column("calibrated_sensor_token").to_pylist()
    uniq = sorted(set(keys))
    noise_t = np.empty((len(uniq), 3))
    noise_a = np.empty((len(uniq), 3))
    for i, k in enumerate(uniq):
        h = int.from_bytes(hashlib.sha256(k.encode()).digest()[:8], "little")
        rng = np.random.default_rng([seed, h])
        noise_t[i] = rng.normal(0.0, translation_sigma_m, 3) if translation_sigma_m else 0.0
        noise_a[i] = (np.deg2rad(rng.normal(0.0, rotation_sigma_deg, 3))
                      if rotation_sigma_deg else 0.0)
    position = {k: i for i, k in enumerate(uniq)}
    idx = np.array([position[k] for k in keys], dtype=np.int64)
    q = np.column_stack([np.asarray(sensors.column(f"sensor_{c}").to_numpy(), dtype=float)
                         for c in ("qw", "qx", "qy", "qz")])
    rot = quat_to_rotmat(q) @ _euler_rotations(noise_a[idx, 0], noise_a[idx, 1], noise_a[idx, 2])
    q2 = rotmat_to_quat(rot)
    out = sensors
    for j, c in enumerate(("qw", "qx", "qy", "qz")):
        out = out.set_column(out.column_names.index(f"sensor_{c}"), f"sensor_{c}",
                             pa.array(q2[:, j]))
    for j, c in enumerate(("tx_m", "ty_m", "tz_m")):
        t = np.asarray(out.column(f"sensor_{c}").to_numpy(), dtype=float) + noise_t[idx, j]
        out = out.set_column(out.column_names.index(f"sensor_{c}"), f"sensor_{c}", pa.array(t))
    return out


def noise_study(
    dataset: str,
    split: str,
    lidar_key: str,
    camera_key: str,
    store: Store | str | Path | None = None,
    *,
    method: str = "mmlf",
    params: dict[str, Any] | None = None,
    translation_sigmas_m: tuple[float, ...] = TRANSLATION_SIGMAS_M,
    rotation_sigmas_deg: tuple[float, ...] = ROTATION_SIGMAS_DEG,
    seed: int = 0,
) -> list[NoiseRow]:
    """The mAP of ``method`` per noise setting: each translation sigma alone, then each rotation.

    The first row (both sigmas 0) is the unperturbed fusion.
    """
    inputs = load_inputs(dataset, split, lidar_key, camera_key, store)
    settings = [(t, 0.0) for t in translation_sigmas_m]
    settings += [(0.0, r) for r in rotation_sigmas_deg if r]
    rows = []
    for t, r in settings:
        noisy = dataclasses.replace(inputs, sensors=perturb_extrinsics(inputs.sensors, t, r, seed))
        s = noisy.evaluate(noisy.fuse(method, params)).summary
        groups = {g: float(v["LCA0"]) for g, v in s["groups"].items()}
        rows.append(NoiseRow(t, r, groups, float(s["nd_score"])))
    return rows

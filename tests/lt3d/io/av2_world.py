"""An AV2 sensor-dataset root for the tests: the real fixture logs plus stand-in camera files.

``tests/fixtures/av2/val/`` holds two real logs (tests/fixtures/README.md): 7fab2350 (annotations,
poses, calibration, one LiDAR sweep, map) and adcf7d18 (annotations, poses, map; no calibration
and no sensor files: metadata-only). AV2 publishes no camera images for these logs, so
:func:`make_root` adds **stand-in camera files** (empty files named ``<timestamp_ns>.jpg``; the
ingestion only lists camera folders, it never decodes an image) to the copy of 7fab2350:

* ``ring_front_center``: for each of the first :data:`RING_FRAMES` sweeps, a frame at the first
  pose time after the sweep (an exact pose), except sweep :data:`INTERP_SWEEP`, whose frame lies
  between two pose times (its pose is interpolated);
* ``stereo_front_left``: one frame, 30 ms after the first sweep (within 100 ms of sweeps 0 and 1
  only; its pose time is not a pose row either).
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pyarrow.feather as feather

FIXTURE = Path(__file__).resolve().parents[2] / "fixtures" / "av2"
FULL_LOG = "7fab2350-7eaf-3b7e-a39d-6937a4c1bede"
META_LOG = "adcf7d18-0510-35b0-a2fa-b4cea13a6d76"
RING_FRAMES = 6
INTERP_SWEEP = 4


def sweep_times(log_dir: Path) -> np.ndarray:
    """The distinct annotation timestamps of a log, sorted (plain pyarrow + numpy)."""
    ts = feather.read_table(log_dir / "annotations.feather").column("timestamp_ns").to_numpy()
    return np.unique(ts)


def camera_frames(log_dir: Path) -> dict[str, list[int]]:
    """The stand-in camera frame times :func:`make_root` writes (module docstring)."""
    poses = np.sort(feather.read_table(log_dir / "city_SE3_egovehicle.feather")
                    .column("timestamp_ns").to_numpy())
    sweeps = sweep_times(log_dir)
    ring = []
    for i in range(RING_FRAMES):
        j = int(np.searchsorted(poses, sweeps[i], side="right"))  # first pose after the sweep
        if i == INTERP_SWEEP:
            t = int(poses[j]) + (int(poses[j + 1]) - int(poses[j])) // 3
            assert t not in set(poses.tolist())
        else:
            t = int(poses[j])
        ring.append(t)
    stereo = [int(sweeps[0]) + 30_000_000]
    assert stereo[0] not in set(poses.tolist())
    return {"ring_front_center": ring, "stereo_front_left": stereo}


def make_root(tmp: Path) -> Path:
    """A copy of ``tests/fixtures/av2`` with the stand-in camera files; returns the root."""
    root = tmp / "av2"
    shutil.copytree(FIXTURE, root, ignore=shutil.ignore_patterns(".*"))
    log_dir = root / "val" / FULL_LOG
    for cam, stamps in camera_frames(log_dir).items():
        folder = log_dir / "sensors" / "cameras" / cam
        folder.mkdir(parents=True)
        for t in stamps:
            (folder / f"{t}.jpg").write_bytes(b"")
    return root

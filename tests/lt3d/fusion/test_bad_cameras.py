"""Bad camera records (issue 5 item 5): a camera without calibration, degenerate intrinsics.

Each case is either defined behaviour or a clear error naming the record and the field.
"""

from __future__ import annotations

import math
from typing import Any

import pyarrow as pa
import pytest

from lt3d.errors import InputError
from lt3d.fusion.api import fuse

from .test_fusion import CLIP, dets2d, lidar, sensors


def _with(sens: pa.Table, column: str, value: Any) -> pa.Table:
    """``sens`` with a ``modality`` column, and ``column`` = ``value`` on the CAM_FRONT row."""
    rows = sens.to_pylist()
    for r in rows:
        r["modality"] = "lidar" if r["channel"] == "LIDAR_TOP" else "camera"
        if r["channel"] == "CAM_FRONT":
            r[column] = value
    return pa.Table.from_pylist(rows, schema=sens.schema.append(pa.field("modality",
                                                                         pa.string())))


K_ZERO_FOCAL = [0.0, 0.0, 50.0, 0.0, 0.0, 40.0, 0.0, 0.0, 1.0]
K_NAN = [math.nan, 0.0, 50.0, 0.0, 80.0, 40.0, 0.0, 0.0, 1.0]
K_NOT_PINHOLE = [80.0, 0.0, 50.0, 0.0, 80.0, 40.0, 0.0, 0.0, 0.0]


@pytest.mark.parametrize(
    ("column", "value", "field"),
    [
        ("camera_intrinsic", None, "camera_intrinsic"),
        ("camera_intrinsic", K_ZERO_FOCAL, "camera_intrinsic"),
        ("camera_intrinsic", K_NAN, "camera_intrinsic"),
        ("camera_intrinsic", K_NOT_PINHOLE, "camera_intrinsic"),
        ("width_px", 0, "width_px"),
        ("height_px", None, "height_px"),
        ("sensor_qw", None, "sensor_qw"),
        ("ego_tx_m", math.nan, "ego_tx_m"),
    ],
    ids=["no-intrinsic", "zero-focal", "nan-intrinsic", "not-pinhole", "zero-width",
         "no-height", "no-sensor-rotation", "nan-ego-translation"],
)
@pytest.mark.parametrize("method", ["mmlf", "mmlf-reference"])
def test_a_bad_camera_record_is_a_clear_error(method: str, column: str, value: Any,
                                              field: str) -> None:
    lid = lidar([{"cls": "car", "score": 0.5}])
    d2 = dets2d([{"cls": "car", "score": 0.9, "box": CLIP}])
    bad = _with(sensors(["s0"]), column, value)
    with pytest.raises(InputError) as info:
        fuse(method, lid, d2, None, bad)
    assert info.value.field == field, str(info.value)
    assert info.value.record is not None and "s0" in info.value.record


def test_a_bad_camera_without_detections_is_still_refused() -> None:
    # No 2D detection on the broken camera: the LiDAR boxes would be projected into it all the
    # same, so the record is refused rather than silently skipped.
    lid = lidar([{"cls": "car", "score": 0.5}])
    bad = _with(sensors(["s0"]), "camera_intrinsic", K_ZERO_FOCAL)
    with pytest.raises(InputError, match="camera_intrinsic"):
        fuse("mmlf", lid, dets2d([]), None, bad)


def test_lidar_only_and_mmf_ignore_cameras() -> None:
    lid = lidar([{"cls": "car", "score": 0.5}])
    bad = _with(sensors(["s0"]), "camera_intrinsic", None)
    assert fuse("lidar-only", lid, None, None, bad).detections.num_rows == 1

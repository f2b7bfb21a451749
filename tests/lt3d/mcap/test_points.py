"""Point clouds of any field layout to ``.pcd.bin`` rows (structured dtypes, NaN points dropped)."""

from __future__ import annotations

import base64

import numpy as np
import pytest

from lt3d.errors import InputError
from lt3d.mcap.points import decode_cloud, points_in_boxes


def _foxglove(rec: np.ndarray, fields: list[tuple[str, int, int]], stride: int) -> dict:
    return {"point_stride": stride, "data": base64.b64encode(rec.tobytes()).decode(),
            "fields": [{"name": n, "offset": o, "type": t} for n, o, t in fields]}


def test_foxglove_mixed_types_and_nan() -> None:
    dt = np.dtype({"names": ["ring", "z", "x", "y", "i"],
                   "formats": ["u1", "<f8", "<f4", "<f4", "<u2"],
                   "offsets": [0, 2, 10, 14, 18], "itemsize": 24})
    rec = np.zeros(4, dtype=dt)
    rec["x"] = [1, 2, np.nan, 4]
    rec["y"] = [5, 6, 7, 8]
    rec["z"] = [9, 10, 11, np.inf]
    rec["i"] = [100, 200, 300, 400]
    rec["ring"] = [1, 2, 3, 4]
    msg = _foxglove(rec, [("ring", 0, 1), ("z", 2, 8), ("x", 10, 7), ("y", 14, 7),
                          ("i", 18, 3)], 24)  # types: UINT8=1, FLOAT64=8, FLOAT32=7, UINT16=3
    cloud = decode_cloud(msg, "foxglove.PointCloud")
    assert cloud.dropped_nan == 2
    assert cloud.points.dtype == np.float32 and cloud.points.shape == (2, 5)
    assert cloud.points.tolist() == [[1, 5, 9, 100, 1], [2, 6, 10, 200, 2]]


def test_ros_organised_padded_big_endian() -> None:
    dt = np.dtype({"names": ["x", "y", "z", "intensity", "ring"],
                   "formats": [">f4", ">f4", ">f4", ">f4", ">u2"],
                   "offsets": [0, 4, 8, 16, 20], "itemsize": 24})
    rows, width = 3, 4
    rec = np.zeros(rows * width, dtype=dt)
    rec["x"] = np.arange(12, dtype=np.float32)
    rec["y"] = 1.0
    rec["z"] = 2.0
    rec["intensity"] = np.arange(12) * 10
    rec["ring"] = np.repeat(np.arange(rows), width)
    rec["x"][[3, 7]] = np.nan
    raw = rec.tobytes()
    pad = b"\x00" * 8
    data = b"".join(raw[r * width * 24:(r + 1) * width * 24] + pad for r in range(rows))
    msg = {"height": rows, "width": width, "point_step": 24, "row_step": width * 24 + 8,
           "is_bigendian": True, "data": base64.b64encode(data).decode(),
           "fields": [{"name": n, "offset": o, "datatype": d, "count": 1} for n, o, d in
                      (("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("intensity", 16, 7),
                       ("ring", 20, 4))]}
    cloud = decode_cloud(msg, "sensor_msgs/PointCloud2")
    assert cloud.dropped_nan == 2
    keep = [i for i in range(12) if i not in (3, 7)]
    assert cloud.points[:, 0].tolist() == [float(i) for i in keep]
    assert cloud.points[:, 3].tolist() == [10.0 * i for i in keep]
    assert cloud.points[:, 4].tolist() == [float(i // width) for i in keep]


def test_origin_points_dropped_only_when_asked_and_missing_fields() -> None:
    rec = np.zeros((3, 3), dtype="<f4")
    rec[1] = (1, 2, 3)
    msg = _foxglove(rec, [("x", 0, 7), ("y", 4, 7), ("z", 8, 7)], 12)
    assert decode_cloud(msg, "foxglove.PointCloud").points.shape == (3, 5)
    cloud = decode_cloud(msg, "foxglove.PointCloud", drop_origin=True)
    assert cloud.points[:, :3].tolist() == [[1, 2, 3]] and cloud.dropped_origin == 2
    bad = _foxglove(rec, [("x", 0, 7), ("y", 4, 7)], 12)
    with pytest.raises(InputError, match="expected point fields x, y and z"):
        decode_cloud(bad, "foxglove.PointCloud", origin="f.mcap", where="/points at 1 ns")
    outside = _foxglove(rec, [("x", 0, 7), ("y", 4, 7), ("z", 10, 7)], 12)
    with pytest.raises(InputError, match="does not fit in the point stride"):
        decode_cloud(outside, "foxglove.PointCloud")


def test_points_in_boxes_counts_faces_as_inside() -> None:
    pts = np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [2.01, 0.0, 0.0], [0.0, 1.0, 0.5],
                    [10.0, 10.0, 0.0]])
    counts = points_in_boxes(pts, np.zeros((1, 3)), np.eye(3)[None], np.array([[2.0, 1.0, 0.5]]))
    assert counts.tolist() == [3]


def test_points_in_boxes_kernel_is_the_numpy_rule() -> None:
    """The compiled count is the per-box numpy test ``all(|R^T (p - c)| <= half)`` exactly."""
    rng = np.random.default_rng(3)
    pts = rng.uniform(-20, 20, (5000, 3))
    n = 40
    centres = rng.uniform(-15, 15, (n, 3))
    yaw = rng.uniform(-np.pi, np.pi, n)
    rot = np.zeros((n, 3, 3))
    rot[:, 0, 0], rot[:, 0, 1], rot[:, 1, 0], rot[:, 1, 1] = (np.cos(yaw), -np.sin(yaw),
                                                              np.sin(yaw), np.cos(yaw))
    rot[:, 2, 2] = 1.0
    half = rng.uniform(0.3, 4.0, (n, 3))
    # points exactly on the corners of an axis-aligned box count as inside
    rot[0], centres[0], half[0] = np.eye(3), (1.0, 2.0, 0.5), (2.0, 1.0, 0.5)
    pts[:8] = centres[0] + np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1)
                                     for sz in (-1, 1)]) * half[0]
    want = [int(np.count_nonzero(np.all(np.abs((pts - centres[i]) @ rot[i]) <= half[i], axis=1)))
            for i in range(n)]
    got = points_in_boxes(pts, centres, rot, half).tolist()
    assert got == want and sum(want) > 100 and got[0] >= 8
    assert points_in_boxes(pts[:0], centres, rot, half).tolist() == [0] * n

"""The split-wide late fusion (``lt3d.fusion.batch``) against the per-sample rule, bit for bit.

A random world of several samples, each with a ring of six cameras around a moving ego, LiDAR
boxes all around (some behind the cameras, some straddling their planes), 2D detections that are
jittered projections of the boxes, exact duplicates of them (assignment ties) and random boxes.
The reference is the per-sample loop the library ran before (``match_sample`` and
``fuse_sample`` on each sample's rows); ``fuse`` must give the same floats, classes, sources and
matches.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pyarrow as pa
import pytest

from lt3d.fusion import fuse
from lt3d.fusion.late_fusion import SOURCES, fuse_sample
from lt3d.fusion.match import camera_order, match_sample
from lt3d.fusion.params import FusionParams, resolve_params
from lt3d.geometry.boxes import Boxes3D
from lt3d.geometry.camera import CameraBatch, project_boxes_to_cameras
from lt3d.io.parquet import conform

CLASSES = ("car", "adult", "barrier", "truck", "bicycle")
CHANNELS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_RIGHT", "CAM_BACK", "CAM_BACK_LEFT",
            "CAM_FRONT_LEFT")


def _quat_yaw(yaw: np.ndarray) -> np.ndarray:
    return np.column_stack([np.cos(yaw / 2), np.zeros(yaw.size), np.zeros(yaw.size),
                            np.sin(yaw / 2)])


def _qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    w1, x1, y1, z1 = a.T
    w2, x2, y2, z2 = b.T
    return np.column_stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
                            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
                            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def world(seed: int, n_samples: int = 12, n_boxes: int = 120) -> dict[str, pa.Table]:
    rng = np.random.default_rng(seed)
    mount = np.array([[0.5, -0.5, 0.5, -0.5]])  # camera looking along the ego +x
    sens: dict[str, list[Any]] = {k: [] for k in (
        "sample_token", "sample_data_token", "channel", "camera_intrinsic", "width_px",
        "height_px", *(f"{p}_{a}" for p in ("ego", "sensor")
                       for a in ("tx_m", "ty_m", "tz_m", "qw", "qx", "qy", "qz")))}
    lid: dict[str, list[Any]] = {k: [] for k in (
        "sample_token", "scene_token", "detection_index", "class_name", "score", "tx_m", "ty_m",
        "tz_m", "length_m", "width_m", "height_m", "qw", "qx", "qy", "qz", "vx_m_per_s",
        "vy_m_per_s", "attribute_name", "logit")}
    d2: dict[str, list[Any]] = {k: [] for k in (
        "sample_token", "scene_token", "sample_data_token", "channel", "detection_index",
        "class_name", "score", "x1_px", "y1_px", "x2_px", "y2_px", "logit")}
    for s in range(n_samples):
        tok = f"sample-{s:03d}"
        ego = np.array([rng.uniform(-500, 500), rng.uniform(-500, 500), 1.0])
        ego_q = _quat_yaw(np.array([rng.uniform(-np.pi, np.pi)]))[0]
        n_cam = 6 if s != 3 else 4  # one sample with fewer cameras
        for c in range(n_cam):
            yaw = -c * np.pi / 3 + rng.normal(0.0, 0.05)
            q = _qmul(_quat_yaw(np.array([yaw])), mount)[0]
            f = rng.uniform(800.0, 1300.0)
            sens["sample_token"].append(tok)
            sens["sample_data_token"].append(f"{tok}/{CHANNELS[c]}")
            sens["channel"].append(CHANNELS[c])
            sens["camera_intrinsic"].append([f, 0.0, 800.0, 0.0, f, 450.0, 0.0, 0.0, 1.0])
            sens["width_px"].append(1600)
            sens["height_px"].append(900)
            for p, t, qq in (("ego", ego, ego_q), ("sensor", [1.0, 0.0, 1.5], q)):
                for a, v in zip(("tx_m", "ty_m", "tz_m", "qw", "qx", "qy", "qz"),
                                [*t, *qq], strict=True):
                    sens[f"{p}_{a}"].append(float(v))
        rad = np.sqrt(rng.uniform(0.0, 40.0**2, n_boxes))
        ang = rng.uniform(-np.pi, np.pi, n_boxes)
        xyz = ego + np.column_stack([rad * np.cos(ang), rad * np.sin(ang),
                                     rng.normal(0.0, 0.5, n_boxes)])
        size = rng.uniform(0.4, 8.0, (n_boxes, 3))
        quat = _quat_yaw(rng.uniform(-np.pi, np.pi, n_boxes))
        cls = rng.choice(CLASSES, n_boxes)
        score = rng.uniform(0.0, 1.0, n_boxes)
        score[:3] = (0.0, 1.0, 0.1)  # the clipped logits, a gate's edge
        for i in range(n_boxes):
            lid["sample_token"].append(tok)
            lid["scene_token"].append("scene")
            lid["detection_index"].append(i)
            lid["class_name"].append(str(cls[i]))
            lid["score"].append(float(score[i]))
            for k, v in zip(("tx_m", "ty_m", "tz_m", "length_m", "width_m", "height_m", "qw",
                             "qx", "qy", "qz"), [*xyz[i], *size[i], *quat[i]], strict=True):
                lid[k].append(float(v))
            lid["vx_m_per_s"].append(0.0)
            lid["vy_m_per_s"].append(0.0)
            lid["attribute_name"].append("vehicle.moving" if i % 2 else None)
            lid["logit"].append(float(rng.normal()) if i % 7 == 0 else None)
        # 2D: jittered projections, duplicates, random boxes.
        cams = pa.table({k: v[-n_cam:] for k, v in sens.items()},
                        schema=pa.schema([(k, pa.list_(pa.float64(), 9)) if k ==
                                          "camera_intrinsic" else (k, pa.int32()) if k in
                                          ("width_px", "height_px") else
                                          (k, pa.string() if k in ("sample_token",
                                           "sample_data_token", "channel") else pa.float64())
                                          for k in sens]))
        proj = project_boxes_to_cameras(Boxes3D(xyz, size, quat), CameraBatch.from_columns(cams))
        for c in range(n_cam):
            vis = np.nonzero(proj.valid[:, c])[0]
            take = rng.permutation(vis)[: max(1, vis.size * 2 // 3)] if vis.size else vis
            boxes = [proj.xyxy[i, c] + rng.normal(0.0, 3.0, 4) for i in take]
            classes = [str(cls[i]) if rng.random() < 0.7 else str(rng.choice(CLASSES))
                       for i in take]
            for k in range(min(3, len(boxes))):  # exact duplicates, another class
                boxes.append(boxes[k].copy())
                classes.append(str(rng.choice(CLASSES)))
            for _ in range(10):
                x, y = rng.uniform(0, 1500), rng.uniform(0, 800)
                boxes.append(np.array([x, y, x + rng.uniform(5, 200), y + rng.uniform(5, 200)]))
                classes.append(str(rng.choice(CLASSES)))
            for j, (b, k) in enumerate(zip(boxes, classes, strict=True)):
                x1, y1 = min(max(b[0], 0.0), 1598.0), min(max(b[1], 0.0), 898.0)
                d2["sample_token"].append(tok)
                d2["scene_token"].append("scene")
                d2["sample_data_token"].append(f"{tok}/{CHANNELS[c]}")
                d2["channel"].append(CHANNELS[c])
                d2["detection_index"].append(j)
                d2["class_name"].append(k)
                d2["score"].append(float(rng.uniform(0.05, 1.0)))
                d2["x1_px"].append(x1)
                d2["y1_px"].append(y1)
                d2["x2_px"].append(min(max(b[2], x1 + 1.0), 1600.0))
                d2["y2_px"].append(min(max(b[3], y1 + 1.0), 900.0))
                d2["logit"].append(float(rng.normal()) if j % 5 == 0 else None)
    lidar = conform(pa.table(lid), "detections_3d")
    cam2d = conform(pa.table(d2), "detections_2d")
    # Rows in no particular order (samples interleaved, cameras shuffled).
    lidar = lidar.take(pa.array(rng.permutation(lidar.num_rows)))
    cam2d = cam2d.take(pa.array(rng.permutation(cam2d.num_rows)))
    sensors = pa.table({k: v for k, v in sens.items()}, schema=cams.schema)
    sensors = sensors.take(pa.array(rng.permutation(sensors.num_rows)))
    return {"lidar": lidar, "camera_2d": cam2d, "sensors": sensors}


def _floats(t: pa.Table, name: str) -> np.ndarray:
    col = t.column(name)
    v = np.asarray(col.to_numpy(zero_copy_only=False), dtype=np.float64)
    return np.where(np.asarray(col.is_null().to_numpy(zero_copy_only=False)), np.nan, v)


def per_sample(lidar: pa.Table, cam2d: pa.Table, sensors: pa.Table,
               p: FusionParams) -> dict[tuple[str, int], tuple[Any, ...]]:
    """The per-sample loop: (score, class, source, channel, 2D index, IoU) per LiDAR row."""
    tok = np.asarray(lidar.column("sample_token").to_pylist(), dtype=object)
    cls3 = np.asarray(lidar.column("class_name").to_pylist()).astype(np.str_)
    s3, l3 = _floats(lidar, "score"), _floats(lidar, "logit")
    boxes = Boxes3D.from_columns({f: _floats(lidar, f) for f in (
        "tx_m", "ty_m", "tz_m", "length_m", "width_m", "height_m", "qw", "qx", "qy", "qz")})
    gate3 = {"gt": s3 > p.lidar_score_threshold, "ge": s3 >= p.lidar_score_threshold}.get(
        p.lidar_score_gate, np.ones(s3.size, bool))
    s2a = _floats(cam2d, "score")
    keep2 = {"gt": s2a > p.camera_score_threshold, "ge": s2a >= p.camera_score_threshold}.get(
        p.camera_score_gate, np.ones(s2a.size, bool))
    c2d = cam2d.filter(pa.array(keep2))
    tok2 = np.asarray(c2d.column("sample_token").to_pylist(), dtype=object)
    ch2 = np.asarray(c2d.column("channel").to_pylist(), dtype=object)
    cls2 = np.asarray(c2d.column("class_name").to_pylist()).astype(np.str_)
    s2, l2 = _floats(c2d, "score"), _floats(c2d, "logit")
    xy2 = np.column_stack([_floats(c2d, f) for f in ("x1_px", "y1_px", "x2_px", "y2_px")])
    idx2 = np.asarray(c2d.column("detection_index").to_pylist())
    batch = CameraBatch.from_columns(sensors)
    cam_tok = np.asarray(sensors.column("sample_token").to_pylist(), dtype=object)
    cam_ch = [str(c) for c in sensors.column("channel").to_pylist()]
    det_i = lidar.column("detection_index").to_pylist()
    out: dict[tuple[str, int], tuple[Any, ...]] = {}
    for sample in sorted(set(tok)):
        rows = np.nonzero((tok == sample) & gate3)[0]
        if rows.size == 0:
            continue
        crow = np.nonzero(cam_tok == sample)[0]
        crow = crow[camera_order([cam_ch[i] for i in crow])]
        slot = {cam_ch[i]: k for k, i in enumerate(crow)}
        drow = np.nonzero(tok2 == sample)[0]
        sub = CameraBatch(batch.intrinsics[crow], batch.cam_SE3_global_rotation[crow],
                          batch.cam_SE3_global_translation[crow], batch.width_px[crow],
                          batch.height_px[crow])
        cam_of = np.array([slot[str(c)] for c in ch2[drow]], dtype=np.int64)
        m = match_sample(boxes.subset(rows), cls3[rows], sub, cam_of, xy2[drow], cls2[drow], p)
        f = fuse_sample(m, cls3[rows], s3[rows], l3[rows], cls2[drow], s2[drow], l2[drow], p)
        for k, r in enumerate(rows):
            d = int(f.match[k])
            out[(sample, det_i[r])] = (
                float(f.score[k]), str(f.class_name[k]), SOURCES[int(f.source[k])],
                None if d < 0 else str(ch2[drow[d]]), None if d < 0 else int(idx2[drow[d]]),
                None if d < 0 else float(f.iou[k]),
            )
    return out


CASES = [
    ("mmlf", None),
    ("mmlf-reference", None),
    ("agreement-only", None),
    ("mmlf", {"hull": True, "not_projected": "unmatched", "disagreement": "relabel_raw"}),
    ("mmlf", {"iou_threshold": 0.05, "near_m": 2.0, "tau_2d": {"car": 0.5}, "prior": {"adult":
                                                                                        0.3}}),
    ("mmlf-reference", {"iou_threshold": 0.0, "truncate": False, "min_depth_m": 0.0}),
    ("mmlf-reference", {"assignment_objective": "iou", "class_aware_matching": True,
                        "factor": {"car": 3.0}, "w": 0.0}),
]


@pytest.mark.parametrize(("method", "params"), CASES)
def test_fuse_equals_the_per_sample_rule_bit_for_bit(
    method: str, params: dict[str, Any] | None
) -> None:
    w = world(7)
    p = resolve_params(method, params)
    want = per_sample(w["lidar"], w["camera_2d"], w["sensors"], p)
    res = fuse(method, w["lidar"], w["camera_2d"], None, w["sensors"], params)
    det, prov = res.detections, res.provenance
    keys = list(zip(prov.column("sample_token").to_pylist(),
                    prov.column("lidar_detection_index").to_pylist(), strict=True))
    assert sorted(keys) == sorted(want)
    got = list(zip(det.column("score").to_pylist(), det.column("class_name").to_pylist(),
                   prov.column("source").to_pylist(), prov.column("channel").to_pylist(),
                   prov.column("camera_detection_index").to_pylist(),
                   prov.column("iou").to_pylist(), strict=True))
    sources = set()
    for key, g in zip(keys, got, strict=True):
        exp = want[key]
        assert g[1:5] == exp[1:5], key
        assert np.float64(g[0]).tobytes() == np.float64(exp[0]).tobytes(), key
        assert (g[5] is None and exp[5] is None) or g[5] == exp[5], key
        sources.add(g[2])
    assert {"fused", "unmatched_lidar"} <= sources
    assert ("relabelled" in sources) != p.class_aware_matching

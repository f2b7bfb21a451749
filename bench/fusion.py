"""Benchmark: MMLF late fusion and its calibration search at nuScenes-val scale.

Targets (issue): on 2 cores, at nuScenes-val scale (6019 samples, 6 cameras, 300 LiDAR detections
per sample, 50 2D detections per image), ``fuse("mmlf", ...)`` over the split in <= 15 s and a full
calibration search over the 18 classes in <= 120 s; and the per-sample cost of the library against
a plain per-box Python implementation of the same MMLF rule, in the same run.

Inputs are synthetic but shaped like the real ones, built with vectorised numpy from a seed for
the ``val`` samples of a store dataset (default ``bench/.cache/eval-store`` / ``bench-s850``: 850
trainval-like scenes, 5,989 val samples, the six key-frame cameras per sample with intrinsics):

* LiDAR: 300 boxes per sample around the ego (uniform in a 50 m disc), the 18 LT3D classes with a
  long-tailed frequency, class-typical sizes, random yaw, score ~ Beta(2, 5), no logit. The first
  ``--gt-per-sample`` (30) of a sample are its GT annotations with a small jitter, so the AP the
  calibration maximises is not all zero.
* 2D: 50 per image: up to half of them the projections (``CameraBatch.project_pairs``, the batch
  form of ``project_boxes_to_cameras``, with the ``mmlf`` preset's clip rule) of random LiDAR boxes
  visible in that camera, jittered, 80 % with the LiDAR class; the rest random boxes.

The calibration search is :func:`lt3d.fusion.calibrate.calibrate` itself (its greedy per-class
search, its "before"/"after" full fusions and evaluations), given the in-memory inputs
(``FusionInputs`` with synthetic cache entries) and a temporary store for its artifact.

The per-box Python version loops over samples, cameras and boxes (pure-Python projection with the
clip rule, IoU, the score rule; scipy ``linear_sum_assignment`` with the library's tie-break
weights); it runs on ``--python-samples`` samples, and its fused scores are checked against
``fuse("mmlf")`` on the same samples.

Run from the repository root::

    .venv/bin/python bench/fusion.py                       # all of it (a few minutes)
    .venv/bin/python bench/fusion.py --calibrate none      # fusion timings only
    .venv/bin/python bench/fusion.py --json-out bench/.cache/fusion.json
"""

from __future__ import annotations

import os

_CORES = os.environ.get("LT3D_BENCH_CORES", "2")
for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ.setdefault(_v, _CORES)

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from dataclasses import replace  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402
import pyarrow as pa  # noqa: E402
import pyarrow.compute as pc  # noqa: E402
from scipy.optimize import linear_sum_assignment  # noqa: E402

from lt3d.detections.cache import CacheEntry  # noqa: E402
from lt3d.fusion.api import fuse  # noqa: E402
from lt3d.fusion.calibrate import FusionInputs, calibrate  # noqa: E402
from lt3d.fusion.match import TIE_EPS, camera_order  # noqa: E402
from lt3d.fusion.params import FusionParams, resolve_params  # noqa: E402
from lt3d.geometry.boxes import BOX_EDGES, Boxes3D  # noqa: E402
from lt3d.geometry.camera import CameraBatch  # noqa: E402
from lt3d.io.schemas import schema_of  # noqa: E402
from lt3d.io.store import Store  # noqa: E402
from lt3d.metrics.inputs import load_split_gt  # noqa: E402
from lt3d.metrics.presets import load_preset  # noqa: E402

TARGET_FUSE_S = 15.0
TARGET_CALIB_S = 120.0
TARGET_SAMPLES = 6019

#: (frequency weight, (length, width, height) m) per LT3D class.
CLASS_STATS: dict[str, tuple[float, tuple[float, float, float]]] = {
    "car": (400.0, (4.6, 1.9, 1.7)),
    "truck": (70.0, (7.0, 2.5, 2.9)),
    "bus": (12.0, (11.0, 2.9, 3.5)),
    "trailer": (20.0, (12.0, 2.9, 3.9)),
    "construction_vehicle": (12.0, (6.5, 2.8, 3.2)),
    "emergency_vehicle": (1.0, (5.5, 2.2, 2.3)),
    "adult": (160.0, (0.7, 0.7, 1.75)),
    "child": (1.0, (0.5, 0.5, 1.2)),
    "police_officer": (1.0, (0.7, 0.7, 1.8)),
    "construction_worker": (8.0, (0.75, 0.75, 1.8)),
    "motorcycle": (10.0, (2.1, 0.8, 1.5)),
    "bicycle": (10.0, (1.7, 0.6, 1.3)),
    "personal_mobility": (1.0, (1.2, 0.6, 1.6)),
    "pushable_pullable": (10.0, (0.8, 0.6, 1.0)),
    "stroller": (1.0, (0.95, 0.6, 1.2)),
    "barrier": (120.0, (0.5, 2.5, 1.0)),
    "traffic_cone": (70.0, (0.4, 0.4, 1.1)),
    "debris": (3.0, (1.0, 1.0, 0.5)),
}


# --------------------------------------------------------------------------------------------
# Synthetic inputs
# --------------------------------------------------------------------------------------------


class Inputs:
    """The split's tables and the facts about them."""

    def __init__(self, lidar: pa.Table, camera_2d: pa.Table, sensors: pa.Table,
                 samples: np.ndarray, n_cams: int, n_proj2d: int) -> None:
        self.lidar = lidar
        self.camera_2d = camera_2d
        self.sensors = sensors
        self.samples = samples
        self.n_cams = n_cams
        self.n_proj2d = n_proj2d


def _rank_in_group(group: np.ndarray) -> np.ndarray:
    """Position of each element within its run of equal (sorted) group ids."""
    n = group.size
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    start = np.r_[True, group[1:] != group[:-1]]
    first = np.maximum.accumulate(np.where(start, np.arange(n), 0))
    return np.arange(n) - first


def build_inputs(ds: Any, split: str, args: argparse.Namespace, classes: list[str]) -> Inputs:
    rng = np.random.default_rng(args.seed)
    samples = ds.read("samples")
    samples = samples.filter(pc.field("split") == split)
    if args.max_samples:
        samples = samples.slice(0, args.max_samples)
    s_tok = np.asarray(samples.column("sample_token").to_pylist(), dtype=object)
    s_scene = np.asarray(samples.column("scene_token").to_pylist(), dtype=object)
    ns = s_tok.size
    index = {t: i for i, t in enumerate(s_tok)}
    ego = np.column_stack([samples.column(f"ego_t{a}_m").to_numpy() for a in "xyz"])

    sensors = ds.read("sensors")
    sensors = sensors.filter(pc.field("modality") == "camera")
    sensors = sensors.filter(pc.field("sample_token").isin(pa.array(list(s_tok), pa.string())))
    cam_sample = np.array([index[t] for t in sensors.column("sample_token").to_pylist()])
    cam_ch = sensors.column("channel").to_pylist()
    chs = sorted(set(cam_ch))
    ch_rank = {chs[int(j)]: k for k, j in enumerate(camera_order(chs))}
    order = np.lexsort((np.array([ch_rank[c] for c in cam_ch]), cam_sample))
    sensors = sensors.take(pa.array(order))
    cam_sample = cam_sample[order]
    counts = np.bincount(cam_sample, minlength=ns)
    if not (counts == counts[0]).all():
        raise SystemExit(f"expected the same number of cameras per sample, got {set(counts)}")
    ncam = int(counts[0])
    batch = CameraBatch.from_columns(sensors)
    cam_w = np.asarray(sensors.column("width_px").to_numpy(), dtype=np.float64)
    cam_h = np.asarray(sensors.column("height_px").to_numpy(), dtype=np.float64)
    cam_sdt = np.asarray(sensors.column("sample_data_token").to_pylist(), dtype=object)
    cam_chan = np.asarray(sensors.column("channel").to_pylist(), dtype=object)

    # ---- LiDAR: GT-seeded rows first, then random ones, 300 per sample ----
    n_per = args.lidar_per_sample
    weights = np.array([CLASS_STATS.get(c, (1.0, (1.0, 1.0, 1.0)))[0] for c in classes])
    sizes = np.array([CLASS_STATS.get(c, (1.0, (1.0, 1.0, 1.0)))[1] for c in classes])
    cls_code = np.empty(0, dtype=np.int64)
    gt_parts: dict[str, np.ndarray] = {}
    gt_sample = np.empty(0, dtype=np.int64)
    if args.gt_per_sample > 0:
        ann = ds.read("annotations")
        ann = ann.filter(pc.field("sample_token").isin(pa.array(list(s_tok), pa.string()))
                         & pc.field("class_nuscenes_lt3d").is_valid())
        a_s = np.array([index[t] for t in ann.column("sample_token").to_pylist()], dtype=np.int64)
        o = np.argsort(a_s, kind="stable")
        a_s = a_s[o]
        take = _rank_in_group(a_s) < min(args.gt_per_sample, n_per)
        o = o[take]
        gt_sample = a_s[take]
        code_of = {c: i for i, c in enumerate(classes)}
        gt_cls = np.array([code_of[c] for c in
                           ann.column("class_nuscenes_lt3d").take(pa.array(o)).to_pylist()])
        for f in ("tx_m", "ty_m", "tz_m", "length_m", "width_m", "height_m", "qw", "qx", "qy",
                  "qz"):
            gt_parts[f] = np.asarray(ann.column(f).take(pa.array(o)).to_numpy(), dtype=np.float64)
        cls_code = gt_cls
    n_gt = np.bincount(gt_sample, minlength=ns)
    n_rand = n_per - n_gt
    r_sample = np.repeat(np.arange(ns), n_rand)
    nr = r_sample.size
    r_cls = rng.choice(len(classes), size=nr, p=weights / weights.sum())
    r_size = sizes[r_cls] * rng.uniform(0.85, 1.15, size=(nr, 3))
    rad = np.sqrt(rng.uniform(1.0, 50.0**2, size=nr))
    ang = rng.uniform(-np.pi, np.pi, size=nr)
    yaw = rng.uniform(-np.pi, np.pi, size=nr)
    r_xyz = np.column_stack([
        ego[r_sample, 0] + rad * np.cos(ang),
        ego[r_sample, 1] + rad * np.sin(ang),
        ego[r_sample, 2] + r_size[:, 2] / 2 + rng.normal(0.0, 0.1, size=nr),
    ])
    # GT rows: centre jitter 0.2 m, sizes +-5 %.
    ng = gt_sample.size
    if ng:
        g_xyz = np.column_stack([gt_parts["tx_m"], gt_parts["ty_m"], gt_parts["tz_m"]])
        g_xyz = g_xyz + rng.normal(0.0, 0.2, size=(ng, 3)) * np.array([1.0, 1.0, 0.25])
        g_size = np.column_stack([gt_parts["length_m"], gt_parts["width_m"],
                                  gt_parts["height_m"]]) * rng.uniform(0.95, 1.05, (ng, 3))
        g_q = np.column_stack([gt_parts[f] for f in ("qw", "qx", "qy", "qz")])
    else:
        g_xyz = np.zeros((0, 3))
        g_size = np.zeros((0, 3))
        g_q = np.zeros((0, 4))
    r_q = np.column_stack([np.cos(yaw / 2), np.zeros(nr), np.zeros(nr), np.sin(yaw / 2)])
    sample = np.r_[gt_sample, r_sample]
    order = np.argsort(sample, kind="stable")  # per sample: GT rows, then random rows
    sample = sample[order]
    code = np.r_[cls_code, r_cls][order]
    xyz = np.r_[g_xyz, r_xyz][order]
    size = np.r_[g_size, r_size][order]
    quat = np.r_[g_q, r_q][order]
    n3 = sample.size
    score = np.r_[rng.beta(5.0, 2.0, size=ng), rng.beta(2.0, 5.0, size=nr)][order]
    det_index = _rank_in_group(sample)
    cls_names = np.asarray(classes, dtype=object)
    lidar = pa.table(
        {
            "sample_token": pa.array(s_tok[sample], pa.string()),
            "scene_token": pa.array(s_scene[sample], pa.string()),
            "detection_index": pa.array(det_index, pa.int32()),
            "class_name": pa.array(cls_names[code], pa.string()),
            "score": pa.array(score, pa.float64()),
            "tx_m": xyz[:, 0], "ty_m": xyz[:, 1], "tz_m": xyz[:, 2],
            "length_m": size[:, 0], "width_m": size[:, 1], "height_m": size[:, 2],
            "qw": quat[:, 0], "qx": quat[:, 1], "qy": quat[:, 2], "qz": quat[:, 3],
            "vx_m_per_s": np.full(n3, np.nan), "vy_m_per_s": np.full(n3, np.nan),
            "attribute_name": pa.nulls(n3, pa.string()),
            "logit": pa.nulls(n3, pa.float64()),
        },
        schema=schema_of("detections_3d"),
    )

    # ---- 2D: projections of visible LiDAR boxes (jittered) + random boxes, 50 per image ----
    p = resolve_params("mmlf")
    corners = Boxes3D(xyz, size, quat).corners()
    half = args.dets_per_image // 2
    pb, pc_, pxy = [], [], []
    chunk = 200 * n_per
    for s in range(0, n3, chunk):
        rows = np.arange(s, min(n3, s + chunk))
        pair_box = np.repeat(rows, ncam)
        pair_cam = ncam * np.repeat(sample[rows], ncam) + np.tile(np.arange(ncam), rows.size)
        proj = batch.project_pairs(corners[pair_box], pair_cam, rule=p.projection_rule,
                                   near_m=p.near_m, truncate=p.truncate, hull=p.hull)
        ok = proj.valid
        pb.append(pair_box[ok])
        pc_.append(pair_cam[ok])
        pxy.append(proj.xyxy[ok])
    vb, vc, vxy = np.concatenate(pb), np.concatenate(pc_), np.concatenate(pxy)
    o = np.lexsort((rng.random(vb.size), vc))  # per image, a random order of its visible boxes
    vb, vc, vxy = vb[o], vc[o], vxy[o]
    keep = _rank_in_group(vc) < half
    vb, vc, vxy = vb[keep], vc[keep], vxy[keep]
    npj = vb.size
    wh = np.maximum(vxy[:, 2:] - vxy[:, :2], 1.0)
    jit = vxy + rng.normal(0.0, 0.04, size=(npj, 4)) * np.tile(wh, 2)
    same = rng.random(npj) < 0.8
    p_cls = np.where(same, code[vb], rng.integers(0, len(classes), npj))
    p_score = rng.beta(5.0, 2.0, npj)
    n_img = ns * ncam
    n_r2 = args.dets_per_image - np.bincount(vc, minlength=n_img)
    rc = np.repeat(np.arange(n_img), n_r2)
    m = rc.size
    bw = np.exp(rng.normal(np.log(80.0), 0.7, m))
    bh = bw * rng.uniform(0.5, 2.0, m)
    cx = rng.uniform(0.0, 1.0, m) * cam_w[rc]
    cy = rng.uniform(0.0, 1.0, m) * cam_h[rc]
    rxy = np.column_stack([cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2])
    r2_cls = rng.choice(len(classes), size=m, p=weights / weights.sum())
    r2_score = rng.beta(2.0, 5.0, m)
    img = np.r_[vc, rc]
    xy = np.r_[jit, rxy]
    w_i, h_i = cam_w[img], cam_h[img]
    x1 = np.clip(xy[:, 0], 0.0, w_i - 2.0)
    y1 = np.clip(xy[:, 1], 0.0, h_i - 2.0)
    x2 = np.clip(np.maximum(xy[:, 2], x1 + 1.0), 0.0, w_i)
    y2 = np.clip(np.maximum(xy[:, 3], y1 + 1.0), 0.0, h_i)
    c2 = np.r_[p_cls, r2_cls]
    s2 = np.r_[p_score, r2_score]
    o = np.argsort(img, kind="stable")
    img, x1, y1, x2, y2, c2, s2 = (a[o] for a in (img, x1, y1, x2, y2, c2, s2))
    n2 = img.size
    smp = cam_sample[img]
    camera_2d = pa.table(
        {
            "sample_token": pa.array(s_tok[smp], pa.string()),
            "scene_token": pa.array(s_scene[smp], pa.string()),
            "sample_data_token": pa.array(cam_sdt[img], pa.string()),
            "channel": pa.array(cam_chan[img], pa.string()),
            "detection_index": pa.array(_rank_in_group(img), pa.int32()),
            "class_name": pa.array(cls_names[c2], pa.string()),
            "score": s2, "x1_px": x1, "y1_px": y1, "x2_px": x2, "y2_px": y2,
            "logit": pa.nulls(n2, pa.float64()),
        },
        schema=schema_of("detections_2d"),
    )
    return Inputs(lidar, camera_2d, sensors, s_tok, ncam, npj)


# --------------------------------------------------------------------------------------------
# The per-box Python version of MMLF (the ``mmlf`` preset's rule)
# --------------------------------------------------------------------------------------------


def _check_python_rule(p: FusionParams) -> None:
    want = {
        "method": "late", "lidar_score_gate": "none", "camera_score_gate": "none",
        "projection_rule": "clip", "truncate": False, "hull": False,
        "assignment_objective": "iou", "class_aware_matching": False,
        "calibration": "temperature", "disagreement": "relabel_calibrated",
        "not_projected": "keep",
    }
    bad = {k: getattr(p, k) for k, v in want.items() if getattr(p, k) != v}
    if bad:
        raise SystemExit(f"the per-box Python version implements the mmlf preset only; got {bad}")


def _py_logit(s: float) -> float:
    q = min(max(s, 1e-15), 1.0 - 1e-15)
    return math.log(q) - math.log1p(-q)


def _py_sigmoid(x: float) -> float:
    if x >= 0:
        return 1.0 / (1.0 + math.exp(-x))
    e = math.exp(x)
    return e / (1.0 + e)


def _py_corners(cx: float, cy: float, cz: float, ln: float, wd: float, ht: float,
                qw: float, qx: float, qy: float, qz: float) -> list[tuple[float, float, float]]:
    n = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    w, x, y, z = qw / n, qx / n, qy / n, qz / n
    r = (
        (1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)),
        (2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)),
        (2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)),
    )
    out = []
    for sx, sy, sz in ((1, 1, 1), (1, -1, 1), (1, -1, -1), (1, 1, -1),
                       (-1, 1, 1), (-1, -1, 1), (-1, -1, -1), (-1, 1, -1)):
        px, py, pz = sx * ln / 2, sy * wd / 2, sz * ht / 2
        out.append((cx + r[0][0] * px + r[0][1] * py + r[0][2] * pz,
                    cy + r[1][0] * px + r[1][1] * py + r[1][2] * pz,
                    cz + r[2][0] * px + r[2][1] * py + r[2][2] * pz))
    return out


_EDGES = [tuple(int(v) for v in e) for e in BOX_EDGES]


def _py_project(corners: list[tuple[float, float, float]], rot: list[list[float]],
                tr: list[float], k: list[list[float]], w: float, h: float,
                near: float) -> tuple[float, float, float, float] | None:
    """The clip rule for one box in one camera; None if not projected."""
    cam = []
    for x, y, z in corners:
        cam.append((rot[0][0] * x + rot[0][1] * y + rot[0][2] * z + tr[0],
                    rot[1][0] * x + rot[1][1] * y + rot[1][2] * z + tr[1],
                    rot[2][0] * x + rot[2][1] * y + rot[2][2] * z + tr[2]))
    pts = [c for c in cam if c[2] >= near]
    for i, j in _EDGES:
        a, b = cam[i], cam[j]
        if (a[2] >= near) != (b[2] >= near):
            t = (near - a[2]) / (b[2] - a[2])
            pts.append((a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1]), near))
    if not pts:
        return None
    x1 = y1 = math.inf
    x2 = y2 = -math.inf
    for x, y, z in pts:
        d = k[2][0] * x + k[2][1] * y + k[2][2] * z
        u = (k[0][0] * x + k[0][1] * y + k[0][2] * z) / d
        v = (k[1][0] * x + k[1][1] * y + k[1][2] * z) / d
        x1, x2, y1, y2 = min(x1, u), max(x2, u), min(y1, v), max(y2, v)
    x1, x2 = min(max(x1, 0.0), w), min(max(x2, 0.0), w)
    y1, y2 = min(max(y1, 0.0), h), min(max(y2, 0.0), h)
    if not (x2 > x1 and y2 > y1):
        return None
    return (x1, y1, x2, y2)


def _py_iou(a: tuple[float, ...], b: tuple[float, ...]) -> float:
    iw = min(a[2], b[2]) - max(a[0], b[0])
    ih = min(a[3], b[3]) - max(a[1], b[1])
    if iw <= 0 or ih <= 0:
        return 0.0
    inter = iw * ih
    return inter / ((a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter)


def python_mmlf(lidar: pa.Table, camera_2d: pa.Table, sensors: pa.Table,
                p: FusionParams) -> dict[tuple[str, int], tuple[float, str]]:
    """Fused (score, class) per (sample_token, LiDAR detection_index): per sample, camera, box."""
    _check_python_rule(p)
    lid = lidar.to_pylist()
    dets = camera_2d.select(["sample_token", "channel", "class_name", "score", "x1_px", "y1_px",
                             "x2_px", "y2_px"]).to_pylist()
    cams = sensors.filter(sensors.column("camera_intrinsic").is_valid())
    batch = CameraBatch.from_columns(cams)  # cam_SE3_global of each sensors row
    cam_rows: dict[str, list[int]] = {}
    for i, t in enumerate(cams.column("sample_token").to_pylist()):
        cam_rows.setdefault(t, []).append(i)
    cam_chan = cams.column("channel").to_pylist()
    by_sample: dict[str, list[dict[str, Any]]] = {}
    for r in lid:
        by_sample.setdefault(r["sample_token"], []).append(r)
    det_by: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for d in dets:
        det_by.setdefault((d["sample_token"], d["channel"]), []).append(d)
    thr, near, w_unm = p.iou_threshold, p.near_m, p.w
    out: dict[tuple[str, int], tuple[float, str]] = {}
    for sample, boxes in by_sample.items():
        rows = cam_rows.get(sample, [])
        rank = {c: i for i, c in enumerate(
            [cam_chan[rows[int(j)]] for j in camera_order([cam_chan[r] for r in rows])])}
        rows = sorted(rows, key=lambda r: rank[cam_chan[r]])
        corners = [_py_corners(b["tx_m"], b["ty_m"], b["tz_m"], b["length_m"], b["width_m"],
                               b["height_m"], b["qw"], b["qx"], b["qy"], b["qz"]) for b in boxes]
        n = len(boxes)
        projected = [False] * n
        best: list[tuple[float, str] | None] = [None] * n
        for r in rows:
            rot = batch.cam_SE3_global_rotation[r].tolist()
            tr = batch.cam_SE3_global_translation[r].tolist()
            k = batch.intrinsics[r].tolist()
            wpx, hpx = float(batch.width_px[r]), float(batch.height_px[r])
            proj_rows, proj_xy = [], []
            for i in range(n):
                xy = _py_project(corners[i], rot, tr, k, wpx, hpx, near)
                if xy is not None:
                    projected[i] = True
                    proj_rows.append(i)
                    proj_xy.append(xy)
            cd = det_by.get((sample, cam_chan[r]), [])
            if not proj_rows or not cd:
                continue
            cd_xy = [(d["x1_px"], d["y1_px"], d["x2_px"], d["y2_px"]) for d in cd]
            ious = [[_py_iou(a, b) for b in cd_xy] for a in proj_xy]
            # Rows and columns with an allowed pair, the library's tie-break weights.
            rr = [i for i, row in enumerate(ious) if any(v > thr for v in row)]
            if not rr:
                continue
            cc = [j for j in range(len(cd)) if any(ious[i][j] > thr for i in rr)]
            np_rows = len(proj_rows)
            sub = [[(ious[i][j] + TIE_EPS * (np_rows - i) / np_rows) if ious[i][j] > thr
                    else 0.0 for j in cc] for i in rr]
            ri, ci = linear_sum_assignment(np.array(sub), maximize=True)
            for a, b in zip(ri.tolist(), ci.tolist(), strict=True):
                i, j = rr[a], cc[b]
                if not ious[i][j] > thr:
                    continue
                box = boxes[proj_rows[i]]
                det = cd[j]
                l2 = _py_logit(det["score"]) / p.class_value("tau_2d", det["class_name"])
                if det["class_name"] == box["class_name"]:
                    prior = p.class_value("prior", box["class_name"])
                    l3 = _py_logit(box["score"]) / p.class_value("tau_3d", box["class_name"])
                    cand = (_py_sigmoid(l2 + l3 - math.log(prior / (1.0 - prior))),
                            box["class_name"])
                else:
                    cand = (_py_sigmoid(l2), det["class_name"])
                cur = best[proj_rows[i]]
                if cur is None or cand[0] > cur[0]:  # a tie keeps the earlier camera
                    best[proj_rows[i]] = cand
        for i, b in enumerate(boxes):
            key = (sample, b["detection_index"])
            got = best[i]
            if got is not None:
                out[key] = got
            elif projected[i]:
                out[key] = (b["score"] * w_unm, b["class_name"])
            else:
                out[key] = (b["score"], b["class_name"])
    return out


# --------------------------------------------------------------------------------------------
# Runs
# --------------------------------------------------------------------------------------------


def _median_time(fn: Any, repeats: int) -> tuple[float, list[float], Any]:
    times, res = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        res = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), times, res


def _entry(key: str, table: str, taxonomy: str, root: Path) -> CacheEntry:
    manifest = {"key": key, "table": table, "inputs": {"detector": {"taxonomy": taxonomy}},
                "scenes": []}
    return CacheEntry(key, root, "cached", manifest)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--store", default="bench/.cache/eval-store")
    ap.add_argument("--dataset", default="bench-s850")
    ap.add_argument("--split", default="val")
    ap.add_argument("--max-samples", type=int, default=0, help="0: the whole split")
    ap.add_argument("--lidar-per-sample", type=int, default=300)
    ap.add_argument("--dets-per-image", type=int, default=50)
    ap.add_argument("--gt-per-sample", type=int, default=30,
                    help="LiDAR rows per sample seeded from its GT boxes (0: none)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--methods", default="mmlf,mmlf-reference")
    ap.add_argument("--calibrate", default="mmlf",
                    help="comma-separated methods to calibrate, or 'none' (default: mmlf)")
    ap.add_argument("--calibrate-samples", type=int, default=300,
                    help="calibrate on the first N samples and scale linearly to 6019 "
                         "(0: the whole split; that takes tens of minutes)")
    ap.add_argument("--train-split", default="train",
                    help="split whose annotation counts order the classes")
    ap.add_argument("--python-samples", type=int, default=100)
    ap.add_argument("--cores", type=int, default=int(_CORES),
                    help="pin the process to this many CPUs (also: LT3D_BENCH_CORES for BLAS)")
    ap.add_argument("--json-out", default=None)
    args = ap.parse_args(argv)

    if hasattr(os, "sched_setaffinity") and args.cores > 0:
        cpus = sorted(os.sched_getaffinity(0))
        os.sched_setaffinity(0, cpus[: args.cores])
    ncpu = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()

    store = Store(args.store)
    ds = store.open_dataset(args.dataset)
    preset = load_preset("lt3d")
    classes = list(preset.class_names)
    t0 = time.perf_counter()
    inp = build_inputs(ds, args.split, args, classes)
    t_build = time.perf_counter() - t0
    ns = inp.samples.size
    print(f"inputs: {ns} samples x {inp.n_cams} cameras, {inp.lidar.num_rows} LiDAR dets, "
          f"{inp.camera_2d.num_rows} 2D dets ({inp.n_proj2d} projected), built in "
          f"{t_build:.1f} s; {ncpu} CPUs", flush=True)

    report: dict[str, Any] = {
        "samples": ns, "cameras": inp.n_cams, "lidar_rows": inp.lidar.num_rows,
        "camera_2d_rows": inp.camera_2d.num_rows, "projected_2d_rows": inp.n_proj2d,
        "cpus": ncpu, "seed": args.seed, "build_s": t_build, "fuse": {}, "calibration": {},
    }
    scale = TARGET_SAMPLES / ns
    for method in [m for m in args.methods.split(",") if m]:
        med, times, res = _median_time(
            lambda m=method: fuse(m, inp.lidar, inp.camera_2d, None, inp.sensors),
            args.repeats)
        src = pc.value_counts(res.provenance.column("source")).to_pylist()
        report["fuse"][method] = {
            "median_s": med, "times_s": times, "per_sample_ms": 1e3 * med / ns,
            "scaled_to_6019_s": med * scale, "output_rows": res.detections.num_rows,
            "sources": {d["values"]: d["counts"] for d in src},
        }
        print(f"fuse {method}: median {med:.2f} s of {[round(t, 2) for t in times]} "
              f"({1e3 * med / ns:.2f} ms/sample); sources "
              f"{report['fuse'][method]['sources']}", flush=True)

    # ---- per-box Python vs the library, on a subset ----
    k = min(args.python_samples, ns)
    if k > 0:
        sub_tok = pa.array(list(inp.samples[:k]), pa.string())
        sl = inp.lidar.filter(pc.field("sample_token").isin(sub_tok))
        s2 = inp.camera_2d.filter(pc.field("sample_token").isin(sub_tok))
        ss = inp.sensors.filter(pc.field("sample_token").isin(sub_tok))
        p = resolve_params("mmlf")
        lib_s, _, lib = _median_time(lambda: fuse("mmlf", sl, s2, None, ss), args.repeats)
        t0 = time.perf_counter()
        py = python_mmlf(sl, s2, ss, p)
        py_s = time.perf_counter() - t0
        prov = lib.provenance
        keys = zip(prov.column("sample_token").to_pylist(),
                   prov.column("lidar_detection_index").to_pylist(), strict=True)
        lib_score = lib.detections.column("score").to_numpy()
        lib_cls = lib.detections.column("class_name").to_pylist()
        diffs, cls_mismatch, missing = [], 0, 0
        for (key, s, c) in zip(keys, lib_score, lib_cls, strict=True):
            got = py.get(key)
            if got is None:
                missing += 1
                continue
            diffs.append(abs(got[0] - float(s)))
            cls_mismatch += got[1] != c
        max_diff = max(diffs) if diffs else float("nan")
        report["python"] = {
            "samples": k, "lib_s": lib_s, "python_s": py_s,
            "lib_per_sample_ms": 1e3 * lib_s / k, "python_per_sample_ms": 1e3 * py_s / k,
            "ratio": py_s / lib_s, "max_abs_score_diff": max_diff,
            "class_mismatches": int(cls_mismatch), "missing": missing + (len(py) - len(diffs)),
        }
        print(f"per-box Python on {k} samples: {1e3 * py_s / k:.1f} ms/sample vs library "
              f"{1e3 * lib_s / k:.2f} ms/sample (x{py_s / lib_s:.1f}); max |score diff| "
              f"{max_diff:.3g}, class mismatches {cls_mismatch}", flush=True)

    # ---- calibration search ----
    cal_methods = [] if args.calibrate == "none" else [m for m in args.calibrate.split(",") if m]
    if cal_methods:
        t0 = time.perf_counter()
        gt = load_split_gt(ds, args.split, preset)
        t_gt = time.perf_counter() - t0
        if list(gt.sample_tokens[:ns]) != list(inp.samples):
            raise SystemExit("expected the split's GT samples in the order of the inputs")
        nc = ns if args.calibrate_samples <= 0 else min(args.calibrate_samples, ns)
        lidar, cam2d, sensors = inp.lidar, inp.camera_2d, inp.sensors
        if nc < len(gt.sample_tokens):  # the first nc samples, their GT only
            sel = pc.field("sample_token").isin(pa.array(list(inp.samples[:nc]), pa.string()))
            lidar, cam2d, sensors = lidar.filter(sel), cam2d.filter(sel), sensors.filter(sel)
            gidx = np.nonzero(gt.gt.sample < nc)[0]
            gt = replace(
                gt, sample_tokens=list(gt.sample_tokens[:nc]), ego_xyz=gt.ego_xyz[:nc],
                gt=gt.gt.subset(gidx), gt_tokens=[gt.gt_tokens[int(i)] for i in gidx],
                gt_visibility=[gt.gt_visibility[int(i)] for i in gidx],
                racks=gt.racks.subset(np.nonzero(gt.racks.sample < nc)[0]),
            )
        cal_scale = TARGET_SAMPLES / nc
        print(f"calibration on {nc} samples ({len(gt.gt)} GT boxes); GT loaded in {t_gt:.1f} s",
              flush=True)
        with tempfile.TemporaryDirectory(prefix="lt3d-bench-fusion-") as tmp:
            root = Path(tmp)
            inputs = FusionInputs(
                dataset=ds, split=args.split,
                lidar_entry=_entry(f"bench-lidar-{args.seed}-{nc}", "detections_3d",
                                   preset.taxonomy, root),
                camera_entry=_entry(f"bench-cam2d-{args.seed}-{nc}", "detections_2d",
                                    preset.taxonomy, root),
                lidar=lidar, camera=cam2d, sensors=sensors, preset=preset, gt=gt,
            )
            for method in cal_methods:
                t0 = time.perf_counter()
                res = calibrate(method, ds.name, args.split, inputs.lidar_entry.key,
                                inputs.camera_entry.key, Store(root / "store"),
                                train_split=args.train_split, inputs=inputs)
                dt = time.perf_counter() - t0
                art = res.artifact
                tuned = sum(1 for s in art["steps"] if "skipped" not in s and s.get("class"))
                report["calibration"][method] = {
                    "samples": nc, "s": dt, "scaled_to_6019_s": dt * cal_scale,
                    "candidates": art["candidates"],
                    "classes": len(art["order"]), "class_steps": tuned,
                    "before_all": art["before"]["All"], "after_all": art["after"]["All"],
                    "accepted": art["accepted"], "gt_load_s": t_gt,
                }
                print(f"calibrate {method}: {dt:.1f} s, {art['candidates']} candidates, "
                      f"{len(art['order'])} classes; All mAP {art['before']['All']:.4f} -> "
                      f"{art['after']['All']:.4f} (accepted {art['accepted']})", flush=True)

    # ---- table ----
    print()
    print(f"MMLF fusion benchmark: {ns} {args.split} samples x {inp.n_cams} cameras, "
          f"{args.lidar_per_sample} LiDAR dets/sample, {args.dets_per_image} 2D dets/image, "
          f"{ncpu} CPUs (targets at 6019 samples, 2 cores)")
    print(f"{'what':44} {'measured':>12} {'at 6019':>10} {'target':>8}  ok")
    for method, r in report["fuse"].items():
        print(f"{'fuse ' + method + ' (median s)':44} {r['median_s']:12.2f} "
              f"{r['scaled_to_6019_s']:10.2f} {TARGET_FUSE_S:8.0f}  "
              f"{'yes' if r['scaled_to_6019_s'] <= TARGET_FUSE_S else 'NO'}")
    for method, r in report["calibration"].items():
        label = f"calibrate {method} (s, {r['classes']} cl, {r['samples']} smp)"
        print(f"{label:44} {r['s']:12.1f} "
              f"{r['scaled_to_6019_s']:10.1f} {TARGET_CALIB_S:8.0f}  "
              f"{'yes' if r['scaled_to_6019_s'] <= TARGET_CALIB_S else 'NO'}")
    if not report["calibration"]:
        print(f"{'calibrate (skipped: --calibrate none)':44}")
    if "python" in report:
        r = report["python"]
        print(f"{'lib mmlf per sample (ms, ' + str(r['samples']) + ' samples)':44} "
              f"{r['lib_per_sample_ms']:12.2f}")
        print(f"{'per-box Python per sample (ms)':44} {r['python_per_sample_ms']:12.2f}")
        print(f"{'ratio Python / lib':44} {r['ratio']:12.1f}")
        print(f"{'max |fused score diff| (class mismatches)':44} "
              f"{r['max_abs_score_diff']:12.3g} ({r['class_mismatches']})")
    if args.json_out:
        Path(args.json_out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json_out).write_text(json.dumps(report, indent=2, sort_keys=True) + "\n")
        print(f"wrote {args.json_out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

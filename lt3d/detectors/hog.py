"""A real 2D detector on real pixels: OpenCV's HOG + linear-SVM people detector (``adult``).

OpenCV 4.x ships the detector compiled in (``HOGDescriptor_getDefaultPeopleDetector``); version 5
removed it, hence ``opencv-python-headless<5``. The score is ``sigmoid(margin)`` and the raw SVM
margin is kept as the logit.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pyarrow as pa

from lt3d.detectors.scene import SceneInputs
from lt3d.errors import InputError


def _detector() -> Any:
    if not hasattr(cv2, "HOGDescriptor"):
        raise InputError("this OpenCV has no HOG people detector; install opencv-python-headless<5")
    hog = cv2.HOGDescriptor()
    hog.setSVMDetector(cv2.HOGDescriptor_getDefaultPeopleDetector())  # type: ignore[attr-defined]
    return hog


def detect_image(image_bgr: np.ndarray, p: dict[str, Any], hog: Any = None) -> tuple[Any, Any]:
    """HOG people boxes (N, 4) xyxy pixels and margins (N,) of one image."""
    hog = hog or _detector()
    img = image_bgr
    up = float(p.get("upscale", 1.0))
    if up != 1.0:
        img = cv2.resize(img, None, fx=up, fy=up, interpolation=cv2.INTER_LINEAR)
    rects, weights = hog.detectMultiScale(
        img, hitThreshold=float(p["hit_threshold"]), winStride=tuple(p["win_stride"]),
        padding=tuple(p["padding"]), scale=float(p["scale"]),
        groupThreshold=int(p["group_threshold"]),
    )
    rects = np.asarray(rects, dtype=np.float64).reshape(-1, 4) / up
    boxes = np.column_stack([rects[:, 0], rects[:, 1], rects[:, 0] + rects[:, 2],
                             rects[:, 1] + rects[:, 3]]).reshape(-1, 4)
    return boxes, np.asarray(weights, dtype=np.float64).reshape(-1)


def hog_people(scene: SceneInputs, dataroot: Path, p: dict[str, Any]) -> pa.Table:
    """Run the HOG detector on the scene's camera images (the configured channels)."""
    hog = _detector()
    root = dataroot.resolve()
    cams = scene.cameras
    rows: dict[str, list[Any]] = {k: [] for k in ("sample_token", "sample_data_token", "channel",
                                                  "boxes", "margins")}
    channels = set(p["channels"])
    for r in cams.to_pylist():
        if r["channel"] not in channels:
            continue
        path = (root / r["file_path"]).resolve()
        if not path.is_relative_to(root):
            raise InputError(f"file path resolves outside the dataset root {root}",
                             file="sensors", record=r["sample_data_token"], field="file_path")
        img = cv2.imread(str(path))
        if img is None:
            raise InputError(f"cannot read image {path}", file="sensors",
                             record=r["sample_data_token"], field="file_path")
        boxes, margins = detect_image(img, p, hog)
        order = np.argsort(-margins, kind="stable")
        rows["sample_token"].append(r["sample_token"])
        rows["sample_data_token"].append(r["sample_data_token"])
        rows["channel"].append(r["channel"])
        rows["boxes"].append(boxes[order])
        rows["margins"].append(margins[order])
    counts = [len(m) for m in rows["margins"]]
    n = sum(counts)
    boxes = np.concatenate(rows["boxes"]).reshape(-1, 4) if n else np.zeros((0, 4))
    margins = np.concatenate(rows["margins"]) if n else np.zeros(0)
    rep = np.repeat(np.arange(len(counts)), counts)
    idx = np.concatenate([np.arange(c) for c in counts]) if n else np.zeros(0, int)

    def col(key: str) -> pa.Array:
        return pa.array([rows[key][i] for i in rep], pa.string())

    return pa.table({
        "sample_token": col("sample_token"),
        "scene_token": pa.array([scene.scene_token] * n, pa.string()),
        "sample_data_token": col("sample_data_token"),
        "channel": col("channel"),
        "detection_index": pa.array(idx.astype(np.int32)),
        "class_name": pa.array([p["class_name"]] * n, pa.string()),
        "score": pa.array(1.0 / (1.0 + np.exp(-margins))),
        "x1_px": boxes[:, 0], "y1_px": boxes[:, 1], "x2_px": boxes[:, 2], "y2_px": boxes[:, 3],
        "logit": pa.array(margins),
    })

"""Matching LiDAR 3D boxes to camera 2D detections on the image plane, one sample at a time.

Each box is projected into each of the sample's cameras at once (:mod:`lt3d.geometry.camera`).
Per camera, a projected box and a 2D detection of that camera can match when their IoU is
strictly above the threshold (and, if matching is class-aware, when their classes agree); the
matches are one-to-one and optimal: :func:`assign` maximises the sum over matched pairs of the
IoU (``objective="iou"``) or of ``IoU - threshold`` (``"iou_minus_threshold"``: the reference's
Jonker-Volgenant on the cost ``1 - IoU`` with cost limit ``1 - threshold``). Among solutions of
equal total (to 1e-9), the one matching the lower LiDAR indices wins.

This is the rule as it reads; :func:`lt3d.fusion.fuse` runs it on all samples at once
(:mod:`lt3d.fusion.batch`), with the same results bit for bit (``tests/lt3d/fusion/test_batch.py``
compares the two).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.optimize import linear_sum_assignment  # type: ignore[import-untyped,unused-ignore]

from lt3d.fusion.params import FusionParams
from lt3d.geometry.boxes import Boxes3D
from lt3d.geometry.camera import CameraBatch, project_boxes_to_cameras
from lt3d.geometry.iou import iou_2d
from lt3d.typing import NDArrayBool, NDArrayF64, NDArrayI64

#: The reference's camera order (mayechi/lt3d-lf); it breaks exact ties across cameras.
CAMERA_ORDER = (
    "CAM_FRONT_LEFT",
    "CAM_FRONT",
    "CAM_FRONT_RIGHT",
    "CAM_BACK_LEFT",
    "CAM_BACK",
    "CAM_BACK_RIGHT",
)

#: Weight added to a pair of LiDAR row ``i`` of ``n``: ``TIE_EPS * (n - i) / n`` (tie-break).
TIE_EPS = 1e-9


def camera_order(channels: Sequence[str]) -> NDArrayI64:
    """Indices that sort ``channels`` into :data:`CAMERA_ORDER` (other channels after, by name)."""
    rank = {c: i for i, c in enumerate(CAMERA_ORDER)}
    keys = [(rank.get(c, len(CAMERA_ORDER)), c, i) for i, c in enumerate(channels)]
    return np.array([k[2] for k in sorted(keys)], dtype=np.int64)


def assign(weights: npt.ArrayLike, allowed: npt.ArrayLike) -> tuple[NDArrayI64, NDArrayI64]:
    """Optimal one-to-one matching of rows (LiDAR boxes) to columns (2D detections).

    Args:
        weights: (N, M) weight of each pair, > 0 where allowed.
        allowed: (N, M) pairs that may match.

    Returns:
        ``(rows, cols)`` of the matched pairs, sorted by row: the matching of allowed pairs with
        the largest total weight; among equal totals (to :data:`TIE_EPS`), the one preferring
        lower rows.
    """
    w = np.asarray(weights, dtype=np.float64)
    ok = np.asarray(allowed, dtype=bool)
    empty = np.zeros(0, dtype=np.int64)
    if w.shape != ok.shape or w.ndim != 2:
        raise ValueError(f"weights/allowed: expected one (N, M) shape, got {w.shape}, {ok.shape}")
    if not ok.any():
        return empty, empty
    r = np.nonzero(ok.any(axis=1))[0]
    c = np.nonzero(ok.any(axis=0))[0]
    sub_ok = ok[np.ix_(r, c)]
    n = w.shape[0]
    bonus = TIE_EPS * (n - r.astype(np.float64)) / n
    sub = np.where(sub_ok, w[np.ix_(r, c)] + bonus[:, None], 0.0)
    rows, cols = linear_sum_assignment(sub, maximize=True)
    keep = sub_ok[rows, cols]
    out_r, out_c = r[rows[keep]], c[cols[keep]]
    order = np.argsort(out_r, kind="stable")
    return out_r[order].astype(np.int64), out_c[order].astype(np.int64)


@dataclass(frozen=True)
class SampleMatch:
    """The matches of one sample's N LiDAR boxes in its C cameras.

    Attributes:
        projected: (N, C) the box projects to a 2D box in the camera.
        xyxy: (N, C, 4) the projected boxes (NaN where not projected).
        match: (N, C) index of the matched 2D detection in the sample's 2D rows, -1 if none.
        iou: (N, C) IoU of the match, NaN if none.
    """

    projected: NDArrayBool
    xyxy: NDArrayF64
    match: NDArrayI64
    iou: NDArrayF64


def project_sample(
    boxes: Boxes3D, cameras: CameraBatch | None, params: FusionParams
) -> tuple[NDArrayF64, NDArrayBool]:
    """Project N boxes into the C cameras (none: C = 0) with the preset's rule."""
    n = len(boxes)
    if cameras is None or len(cameras) == 0 or n == 0:
        c = 0 if cameras is None else len(cameras)
        return np.full((n, c, 4), np.nan), np.zeros((n, c), dtype=bool)
    proj = project_boxes_to_cameras(
        boxes,
        cameras,
        rule=params.projection_rule,
        near_m=params.near_m,
        min_depth_m=params.min_depth_m,
        truncate=params.truncate,
        hull=params.hull,
    )
    return proj.xyxy, proj.valid


def match_sample(
    boxes: Boxes3D,
    classes_3d: npt.ArrayLike,
    cameras: CameraBatch | None,
    camera_2d: npt.ArrayLike,
    xyxy_2d: npt.ArrayLike,
    classes_2d: npt.ArrayLike,
    params: FusionParams,
) -> SampleMatch:
    """Project and match one sample (module docstring).

    Args:
        boxes: the N LiDAR boxes, global frame.
        classes_3d: (N,) their classes.
        cameras: the sample's C cameras, in tie-break order (``None``: no camera).
        camera_2d: (M,) index in ``cameras`` of each 2D detection's image.
        xyxy_2d: (M, 4) the 2D boxes.
        classes_2d: (M,) their classes.
        params: the fusion parameters (projection, threshold, objective, class awareness).

    Returns:
        The projections and the per-camera matches.
    """
    xyxy, projected = project_sample(boxes, cameras, params)
    n, ncam = projected.shape
    cls3 = np.asarray(classes_3d)
    cam2 = np.asarray(camera_2d, dtype=np.int64).reshape(-1)
    box2 = np.asarray(xyxy_2d, dtype=np.float64).reshape(-1, 4)
    cls2 = np.asarray(classes_2d)
    match = np.full((n, ncam), -1, dtype=np.int64)
    iou = np.full((n, ncam), np.nan)
    thr = params.iou_threshold
    for c in range(ncam):
        rows = np.nonzero(projected[:, c])[0]
        dets = np.nonzero(cam2 == c)[0]
        if rows.size == 0 or dets.size == 0:
            continue
        ious = iou_2d(xyxy[rows, c], box2[dets])
        allowed = ious > thr
        if params.class_aware_matching:
            allowed &= cls3[rows][:, None] == cls2[dets][None, :]
        weights = ious - thr if params.assignment_objective == "iou_minus_threshold" else ious
        r, d = assign(weights, allowed)
        match[rows[r], c] = dets[d]
        iou[rows[r], c] = ious[r, d]
    return SampleMatch(projected, xyxy, match, iou)

"""Camera-3D detections as 2D detections: each box projected into the cameras of its sample.

Used by the matching grid of :mod:`lt3d.fusion.ablate` (the paper's "2D vs 3D RGB detectors for
fusion"): a camera 3D detector's boxes become, per camera they project into (the ``clip`` rule
of :mod:`lt3d.geometry.camera`, 2D box cut to the image), one ``detections_2d`` row with the
box's class, score and logit, so that ``mmlf`` can match them on the image plane, and, with
their 3D centres (:func:`lt3d.fusion.fuse`'s ``det_centers``), ``mmlf-3d`` by centre distance.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import pyarrow as pa

from lt3d.errors import InputError, SchemaError
from lt3d.fusion.cameras import camera_rows
from lt3d.geometry.boxes import Boxes3D
from lt3d.geometry.camera import NEAR_M, CameraBatch, candidate_pairs, project_box_pairs
from lt3d.io.parquet import conform
from lt3d.io.schemas import BOX_FIELDS
from lt3d.typing import NDArrayF64


class Camera3DAs2D(NamedTuple):
    """The 2D view of camera-3D detections.

    Attributes:
        detections: ``detections_2d`` rows, by image (sample, channel) then box.
        centers: (M, 3) the global-frame centre of each row's 3D box.
    """

    detections: pa.Table
    centers: NDArrayF64


def camera_3d_as_2d(camera_3d: pa.Table, sensors: pa.Table, *, near_m: float = NEAR_M
                    ) -> Camera3DAs2D:
    """Project camera-3D detections into the cameras of their samples (module docstring).

    Args:
        camera_3d: ``detections_3d`` rows, global frame.
        sensors: ``sensors`` rows (the camera rows, with intrinsics, are used).
        near_m: near plane of the ``clip`` projection.

    Returns:
        The ``detections_2d`` rows (``detection_index`` renumbered per image) and 3D centres.

    Raises:
        InputError: a table not matching its schema, a NaN box value, a bad camera row.
    """
    try:
        dets = conform(camera_3d, "detections_3d", origin="camera_3d")
    except SchemaError as exc:
        raise InputError(str(exc), file="camera_3d") from None
    cams = camera_rows(sensors)
    tok = np.asarray(cams.column("sample_token").to_numpy(zero_copy_only=False), dtype=np.str_)
    order = np.argsort(tok, kind="stable")
    cams = cams.take(pa.array(order, type=pa.int64()))
    tok = tok[order]
    cols = {f: np.asarray(dets.column(f).to_numpy(zero_copy_only=False), dtype=np.float64)
            for f in BOX_FIELDS}
    for f, v in cols.items():
        if not np.isfinite(v).all():
            raise InputError("expected finite box values, got NaN or inf", file="camera_3d",
                             field=f)
    boxes = Boxes3D.from_columns(cols)
    btok = np.asarray(dets.column("sample_token").to_numpy(zero_copy_only=False), dtype=np.str_)
    start = np.searchsorted(tok, btok, side="left").astype(np.int64)
    count = np.searchsorted(tok, btok, side="right").astype(np.int64) - start
    if cams.num_rows == 0 or len(boxes) == 0:
        cb = ci = np.zeros(0, dtype=np.int64)
        xyxy = np.zeros((0, 4))
    else:
        try:
            batch = CameraBatch.from_columns(cams)
        except ValueError as exc:
            raise InputError(str(exc), file="sensors") from None
        radius = 0.5 * np.sqrt(np.sum(boxes.size_lwh_m**2, axis=1))
        cb, ci = candidate_pairs(batch, boxes.center_m, radius, start, count, near_m=near_m)
        proj = project_box_pairs(batch, boxes.corners(), cb, ci, near_m=near_m)
        cb, ci, xyxy = cb[proj.valid], ci[proj.valid], proj.xyxy[proj.valid]
    o = np.lexsort((cb, ci))
    cb, ci, xyxy = cb[o], ci[o], xyxy[o]
    first = np.r_[True, ci[1:] != ci[:-1]] if ci.size else np.zeros(0, dtype=bool)
    run_start = np.maximum.accumulate(np.where(first, np.arange(ci.size), 0))
    index = np.arange(ci.size) - run_start
    take_d = pa.array(cb, type=pa.int64())
    take_c = pa.array(ci, type=pa.int64())
    table = pa.table({
        "sample_token": dets.column("sample_token").take(take_d),
        "scene_token": dets.column("scene_token").take(take_d),
        "sample_data_token": cams.column("sample_data_token").take(take_c),
        "channel": cams.column("channel").take(take_c),
        "detection_index": pa.array(index, type=pa.int32()),
        "class_name": dets.column("class_name").take(take_d),
        "score": dets.column("score").take(take_d),
        "x1_px": pa.array(xyxy[:, 0], type=pa.float64()),
        "y1_px": pa.array(xyxy[:, 1], type=pa.float64()),
        "x2_px": pa.array(xyxy[:, 2], type=pa.float64()),
        "y2_px": pa.array(xyxy[:, 3], type=pa.float64()),
        "logit": dets.column("logit").take(take_d),
    })
    return Camera3DAs2D(conform(table, "detections_2d", origin="camera_3d as 2D"),
                        boxes.center_m[cb])

"""Geometry: rigid poses, 3D boxes, pinhole cameras and 2D IoU. Pure, vectorised numpy; no I/O.

Conventions (as in the store, ``lt3d.io.schemas``): quaternions are scalar-first ``(w, x, y, z)``;
poses are named ``target_SE3_src`` and map points of frame ``src`` into frame ``target``
(``p_target = R @ p_src + t``); boxes are ``tx_m, ty_m, tz_m, length_m, width_m, height_m, qw, qx,
qy, qz`` with the centre at the box's geometric centre and the box frame's x axis along the length;
2D boxes are ``(x1, y1, x2, y2)`` pixels, x to the right, y down, the image spanning
``[0, W] x [0, H]``.

The names below are imported on first use (PEP 562), so that importing the package (or a
light submodule of it, such as a ``cli`` module) does not load the compiled kernels.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from lt3d._lazy import lazy_exports

if TYPE_CHECKING:
    from lt3d.geometry.boxes import BOX_EDGES, Boxes3D, box_corners
    from lt3d.geometry.camera import (
        CameraBatch,
        PinholeCamera,
        Projection2D,
        ProjectionRule,
        project_boxes_to_cameras,
        project_corners_cam,
    )
    from lt3d.geometry.iou import box_area_2d, iou_2d, iou_2d_pairs
    from lt3d.geometry.se3 import (
        SE3,
        poses_from_columns,
        quat_from_yaw,
        quat_to_rotmat,
        rotmat_to_quat,
        yaw_from_quat,
        yaw_from_rotmat,
    )

__all__ = [
    "BOX_EDGES",
    "SE3",
    "Boxes3D",
    "CameraBatch",
    "PinholeCamera",
    "Projection2D",
    "ProjectionRule",
    "box_area_2d",
    "box_corners",
    "iou_2d",
    "iou_2d_pairs",
    "poses_from_columns",
    "project_boxes_to_cameras",
    "project_corners_cam",
    "quat_from_yaw",
    "quat_to_rotmat",
    "rotmat_to_quat",
    "yaw_from_quat",
    "yaw_from_rotmat",
]

_HOME = {
    "BOX_EDGES": "lt3d.geometry.boxes",
    "Boxes3D": "lt3d.geometry.boxes",
    "CameraBatch": "lt3d.geometry.camera",
    "PinholeCamera": "lt3d.geometry.camera",
    "Projection2D": "lt3d.geometry.camera",
    "ProjectionRule": "lt3d.geometry.camera",
    "SE3": "lt3d.geometry.se3",
    "box_area_2d": "lt3d.geometry.iou",
    "box_corners": "lt3d.geometry.boxes",
    "iou_2d": "lt3d.geometry.iou",
    "iou_2d_pairs": "lt3d.geometry.iou",
    "poses_from_columns": "lt3d.geometry.se3",
    "project_boxes_to_cameras": "lt3d.geometry.camera",
    "project_corners_cam": "lt3d.geometry.camera",
    "quat_from_yaw": "lt3d.geometry.se3",
    "quat_to_rotmat": "lt3d.geometry.se3",
    "rotmat_to_quat": "lt3d.geometry.se3",
    "yaw_from_quat": "lt3d.geometry.se3",
    "yaw_from_rotmat": "lt3d.geometry.se3",
}


__getattr__, __dir__ = lazy_exports(__name__, _HOME, __all__)

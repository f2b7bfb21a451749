"""Geometry: rigid poses, 3D boxes, pinhole cameras and 2D IoU. Pure, vectorised numpy; no I/O.

Conventions (as in the store, ``lt3d.io.schemas``): quaternions are scalar-first ``(w, x, y, z)``;
poses are named ``target_SE3_src`` and map points of frame ``src`` into frame ``target``
(``p_target = R @ p_src + t``); boxes are ``tx_m, ty_m, tz_m, length_m, width_m, height_m, qw, qx,
qy, qz`` with the centre at the box's geometric centre and the box frame's x axis along the length;
2D boxes are ``(x1, y1, x2, y2)`` pixels, x to the right, y down, the image spanning
``[0, W] x [0, H]``.
"""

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

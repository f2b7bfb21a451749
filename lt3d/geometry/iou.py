"""Intersection over union of axis-aligned 2D boxes ``(x1, y1, x2, y2)``, vectorised, empty-safe.

Arithmetic (the same as COCO's ``bbIou`` on ``x2 = x + w``): the intersection's width is
``min(x2a, x2b) - max(x1a, x1b)`` and its height likewise; if either is ``<= 0`` the IoU is 0;
otherwise ``inter = w * h`` and ``IoU = inter / (area_a + area_b - inter)`` with
``area = (x2 - x1) * (y2 - y1)``.

Defined cases: an empty input gives an empty ``(N, 0)`` / ``(0, M)`` result; a box with zero
width or height, an inverted box (``x2 < x1``) or a box with a NaN coordinate (a projection that
is not valid) has IoU 0 with every box, itself included.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from lt3d.typing import NDArrayF64


def _boxes(value: npt.ArrayLike, what: str) -> NDArrayF64:
    b = np.asarray(value, dtype=np.float64)
    if b.ndim != 2 or b.shape[1] != 4:
        if b.size == 0:
            return np.zeros((0, 4))
        raise ValueError(f"{what}: expected shape (N, 4), got {b.shape}")
    return b


def box_area_2d(boxes: npt.ArrayLike) -> NDArrayF64:
    """Areas ``max(x2 - x1, 0) * max(y2 - y1, 0)`` of (N, 4) boxes; NaN boxes have area 0.

    Returns:
        (N,) areas in square pixels.
    """
    b = _boxes(boxes, "boxes")
    w = b[:, 2] - b[:, 0]
    h = b[:, 3] - b[:, 1]
    ok = (w > 0) & (h > 0)
    return np.where(ok, np.where(ok, w, 0.0) * np.where(ok, h, 0.0), 0.0)


def _iou(a: NDArrayF64, b: NDArrayF64) -> NDArrayF64:
    """IoU of broadcast (..., 4) box arrays (module docstring rules)."""
    iw = np.minimum(a[..., 2], b[..., 2]) - np.maximum(a[..., 0], b[..., 0])
    ih = np.minimum(a[..., 3], b[..., 3]) - np.maximum(a[..., 1], b[..., 1])
    ok = (iw > 0) & (ih > 0)
    inter = np.where(ok, iw, 0.0) * np.where(ok, ih, 0.0)
    area_a = (a[..., 2] - a[..., 0]) * (a[..., 3] - a[..., 1])
    area_b = (b[..., 2] - b[..., 0]) * (b[..., 3] - b[..., 1])
    union = np.where(ok, area_a + area_b - inter, 1.0)
    out = np.zeros(np.broadcast_shapes(iw.shape, ih.shape))
    np.divide(inter, union, out=out, where=ok)
    return out


def iou_2d(boxes_a: npt.ArrayLike, boxes_b: npt.ArrayLike) -> NDArrayF64:
    """IoU of every box of ``boxes_a`` with every box of ``boxes_b``.

    Args:
        boxes_a: (N, 4) boxes ``(x1, y1, x2, y2)``.
        boxes_b: (M, 4) boxes.

    Returns:
        (N, M) IoU in ``[0, 1]``.
    """
    a = _boxes(boxes_a, "boxes_a")
    b = _boxes(boxes_b, "boxes_b")
    if a.shape[0] == 0 or b.shape[0] == 0:
        return np.zeros((a.shape[0], b.shape[0]))
    return _iou(a[:, None, :], b[None, :, :])


def iou_2d_pairs(boxes_a: npt.ArrayLike, boxes_b: npt.ArrayLike) -> NDArrayF64:
    """IoU of paired boxes: ``boxes_a[i]`` with ``boxes_b[i]``.

    Args:
        boxes_a: (P, 4) boxes.
        boxes_b: (P, 4) boxes.

    Returns:
        (P,) IoU.
    """
    a = _boxes(boxes_a, "boxes_a")
    b = _boxes(boxes_b, "boxes_b")
    if a.shape != b.shape:
        raise ValueError(f"boxes_b: expected shape {a.shape} (as boxes_a), got {b.shape}")
    if a.shape[0] == 0:
        return np.zeros(0)
    return _iou(a, b)

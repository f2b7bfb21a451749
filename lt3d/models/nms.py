"""Rotated bird's-eye-view IoU and the within-class NMS of the reference post-processing (numpy).

The reference (spec §4c) runs rotated BEV NMS (IoU threshold 0.2) once per class over that
class's candidates and keeps the union of the survivors: boxes of different classes never
suppress each other. The IoU here is exact for rotated rectangles: the intersection polygon is
the Sutherland-Hodgman clipping of one rectangle by the other's four edges, vectorised over
every pair.
"""

from __future__ import annotations

import numpy as np

from lt3d.typing import NDArrayBool, NDArrayF64, NDArrayI64

_MAX_VERTS = 8  # two convex quadrilaterals intersect in at most 8 vertices


def bev_corners(x: NDArrayF64, y: NDArrayF64, length: NDArrayF64, width: NDArrayF64,
                yaw: NDArrayF64) -> NDArrayF64:
    """(N, 4, 2) BEV corners, counter-clockwise (length along the heading)."""
    c, s = np.cos(yaw), np.sin(yaw)
    hx = np.array([1.0, -1.0, -1.0, 1.0]) * 0.5
    hy = np.array([1.0, 1.0, -1.0, -1.0]) * 0.5
    lx = length[:, None] * hx[None, :]
    ly = width[:, None] * hy[None, :]
    cx = x[:, None] + lx * c[:, None] - ly * s[:, None]
    cy = y[:, None] + lx * s[:, None] + ly * c[:, None]
    return np.stack([cx, cy], axis=-1)


def _clip(poly: NDArrayF64, cnt: NDArrayI64, a: NDArrayF64, b: NDArrayF64
          ) -> tuple[NDArrayF64, NDArrayI64]:
    """Clip polygons (M, K, 2) with ``cnt`` vertices to the left of the edges a -> b."""
    m, k, _ = poly.shape
    rows = np.arange(m)
    e = b - a
    out = np.zeros((m, 2 * k, 2))
    emit = np.zeros((m, 2 * k), dtype=bool)
    safe = np.maximum(cnt, 1)
    for i in range(k):
        cur = poly[:, i]
        nxt = poly[rows, (i + 1) % safe]
        valid = i < cnt
        s_cur = e[:, 0] * (cur[:, 1] - a[:, 1]) - e[:, 1] * (cur[:, 0] - a[:, 0])
        s_nxt = e[:, 0] * (nxt[:, 1] - a[:, 1]) - e[:, 1] * (nxt[:, 0] - a[:, 0])
        in_cur, in_nxt = s_cur >= 0, s_nxt >= 0
        out[:, 2 * i] = cur
        emit[:, 2 * i] = valid & in_cur
        cross = valid & (in_cur != in_nxt)
        denom = np.where(cross, s_cur - s_nxt, 1.0)
        t = np.where(cross, s_cur / denom, 0.0)
        out[:, 2 * i + 1] = cur + t[:, None] * (nxt - cur)
        emit[:, 2 * i + 1] = cross
    order = np.argsort(~emit, axis=1, kind="stable")[:, :_MAX_VERTS]
    new = np.take_along_axis(out, order[:, :, None], axis=1)
    return new, np.minimum(emit.sum(axis=1), _MAX_VERTS).astype(np.int64)


def _area(poly: NDArrayF64, cnt: NDArrayI64) -> NDArrayF64:
    k = poly.shape[1]
    pad = np.arange(k)[None, :] >= cnt[:, None]
    p = np.where(pad[:, :, None], poly[:, :1], poly)
    q = np.roll(p, -1, axis=1)
    area = 0.5 * (p[:, :, 0] * q[:, :, 1] - q[:, :, 0] * p[:, :, 1]).sum(axis=1)
    return np.where(cnt >= 3, np.abs(area), 0.0)


def rotated_iou_pairs(ca: NDArrayF64, cb: NDArrayF64) -> NDArrayF64:
    """IoU of corresponding BEV rectangles: corners (M, 4, 2) and (M, 4, 2) -> (M,)."""
    m = len(ca)
    if m == 0:
        return np.zeros(0)
    poly = np.zeros((m, _MAX_VERTS, 2))
    poly[:, :4] = ca
    cnt = np.full(m, 4, dtype=np.int64)
    for j in range(4):
        poly, cnt = _clip(poly, cnt, cb[:, j], cb[:, (j + 1) % 4])
    inter = _area(poly, cnt)
    four = np.full(m, 4, dtype=np.int64)
    union = _area(ca, four) + _area(cb, four) - inter
    return np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0)


def nms_bev(corners: NDArrayF64, scores: NDArrayF64, threshold: float) -> NDArrayI64:
    """Greedy NMS of one class: indices kept, by descending score (ties by index)."""
    n = len(scores)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    order = np.lexsort((np.arange(n), -scores))
    c = corners[order]
    ii, jj = np.triu_indices(n, k=1)
    # only pairs whose circumscribed circles meet can overlap
    centre = c.mean(axis=1)
    rad = np.linalg.norm(c[:, 0] - centre, axis=1)
    near = np.linalg.norm(centre[ii] - centre[jj], axis=1) < rad[ii] + rad[jj]
    ii, jj = ii[near], jj[near]
    iou = np.zeros((n, n))
    iou[ii, jj] = rotated_iou_pairs(c[ii], c[jj])
    alive = np.ones(n, dtype=bool)
    for i in range(n):
        if alive[i]:
            alive[i + 1:] &= iou[i, i + 1:] <= threshold
    return order[alive].astype(np.int64)


def nms_within_class(corners: NDArrayF64, scores: NDArrayF64, labels: NDArrayI64,
                     threshold: float) -> NDArrayBool:
    """Within-class NMS: a mask of the boxes kept (each class suppressed on its own)."""
    keep = np.zeros(len(scores), dtype=bool)
    for cls in np.unique(labels):
        idx = np.flatnonzero(labels == cls)
        keep[idx[nms_bev(corners[idx], scores[idx], threshold)]] = True
    return keep

"""Projection and matching of a whole split at once (the per-sample rule of :mod:`.match`).

:func:`match_split` gives the same projections and matches as :func:`lt3d.fusion.match.
match_sample` run sample by sample, bit for bit, without a Python step per sample or per box:

* the (box, camera) pairs of every sample are listed at once, less those whose bounding sphere
  misses the camera's frustum (:func:`lt3d.geometry.camera.candidate_pairs`, which only drops
  pairs that cannot project), and projected by
  :func:`~lt3d.geometry.camera.project_box_pairs` (compiled; the bits of
  :meth:`~lt3d.geometry.camera.CameraBatch.project_pairs`, whose result for a pair does not
  depend on the other pairs of its batch);
* per image (sample, camera), the IoU of every projected box (by LiDAR row) with every 2D
  detection of the image (in the given order) is computed by a compiled loop with the
  arithmetic of :func:`lt3d.geometry.iou.iou_2d`. Where the allowed pairs (IoU above the
  threshold, same class if class-aware) are disjoint (no box with two allowed detections, no
  detection with two allowed boxes), the optimal one-to-one assignment is exactly those pairs
  (every allowed weight is > 0, every other one 0), which is what
  :func:`~lt3d.fusion.match.assign` returns. Any other image gets the matrix ``assign`` builds
  (the rows and columns with an allowed pair, the weights plus the tie-break bonus), built by a
  compiled loop with the same arithmetic, and scipy's ``linear_sum_assignment`` on it, as
  ``assign`` does.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment  # type: ignore[import-untyped,unused-ignore]

from lt3d.fusion.match import TIE_EPS, assign
from lt3d.fusion.params import FusionParams
from lt3d.geometry.boxes import Boxes3D
from lt3d.geometry.camera import CameraBatch, candidate_pairs, project_box_pairs
from lt3d.jit import njit
from lt3d.typing import NDArrayBool, NDArrayF64, NDArrayI64

#: Candidate (box, camera) pairs projected per call (bounds the temporary arrays).
PROJECT_CHUNK = 1 << 18
#: LiDAR boxes per call of the candidate-pair search.
_BOX_CHUNK = 1 << 17
#: (box, detection) pairs of the images per call of the assignment-matrix builder (bounds its
#: buffers, 17 bytes a pair).
_MATRIX_CHUNK = 1 << 21


@dataclass(frozen=True)
class SplitMatch:
    """The matches of a split's LiDAR boxes (rows of the LiDAR table) in their samples' cameras.

    Attributes:
        projected: (N,) the box projects into some camera of its sample.
        row: (K,) LiDAR row of each matched pair, sorted by row then camera.
        cam: (K,) the pair's camera: its position in the sample's cameras in tie-break order.
        det: (K,) the matched 2D detection (a row of the 2D arrays given).
        iou: (K,) the pair's IoU.
        n_cams: the largest number of cameras of a sample (0 if none).
    """

    projected: NDArrayBool
    row: NDArrayI64
    cam: NDArrayI64
    det: NDArrayI64
    iou: NDArrayF64
    n_cams: int


@njit(cache=True, nogil=True)
def _match_images(
    p_start: NDArrayI64,
    d_start: NDArrayI64,
    pxy: NDArrayF64,
    dxy: NDArrayF64,
    pcls: NDArrayI64,
    dcls: NDArrayI64,
    class_aware: bool,
    thr: float,
    out_p: NDArrayI64,
    out_d: NDArrayI64,
    out_iou: NDArrayF64,
    hard: NDArrayBool,
) -> int:
    """Per image: the allowed pairs if they are disjoint (else ``hard``); their count."""
    m = 0
    n_img = p_start.shape[0] - 1
    deg = np.zeros(dxy.shape[0], dtype=np.int64)
    for g in range(n_img):
        p0, p1, d0, d1 = p_start[g], p_start[g + 1], d_start[g], d_start[g + 1]
        if p0 == p1 or d0 == d1:
            continue
        m0 = m
        bad = False
        for i in range(p0, p1):
            a0, a1, a2, a3 = pxy[i, 0], pxy[i, 1], pxy[i, 2], pxy[i, 3]
            area_a = (a2 - a0) * (a3 - a1)
            cnt = 0
            for j in range(d0, d1):
                if class_aware and pcls[i] != dcls[j]:
                    continue
                b0, b1, b2, b3 = dxy[j, 0], dxy[j, 1], dxy[j, 2], dxy[j, 3]
                iw = (a2 if a2 < b2 else b2) - (a0 if a0 > b0 else b0)
                ih = (a3 if a3 < b3 else b3) - (a1 if a1 > b1 else b1)
                if not (iw > 0 and ih > 0):
                    continue
                inter = iw * ih
                area_b = (b2 - b0) * (b3 - b1)
                iou = inter / (area_a + area_b - inter)
                if iou > thr:
                    cnt += 1
                    deg[j] += 1
                    if cnt == 1:
                        out_p[m] = i
                        out_d[m] = j
                        out_iou[m] = iou
                        m += 1
                    else:
                        bad = True
        for j in range(d0, d1):
            if deg[j] > 1:
                bad = True
            deg[j] = 0
        if bad:
            hard[g] = True
            m = m0
    return m


@njit(cache=True, nogil=True)
def _image_matrices(
    images: NDArrayI64,
    p_start: NDArrayI64,
    d_start: NDArrayI64,
    pxy: NDArrayF64,
    dxy: NDArrayF64,
    pcls: NDArrayI64,
    dcls: NDArrayI64,
    class_aware: bool,
    thr: float,
    minus_thr: bool,
    tie_eps: float,
) -> tuple[
    NDArrayI64, NDArrayI64, NDArrayI64, NDArrayI64, NDArrayI64, NDArrayF64, NDArrayF64, NDArrayBool
]:
    """Per image, the matrix :func:`~lt3d.fusion.match.assign` would solve.

    The rows and columns with an allowed pair, the weights plus the row bonus where allowed
    (else 0), the IoU, allowed.

    Returns:
        ``r_start, c_start, m_start`` ((G + 1,) offsets), ``r, c`` (rows / columns within the
        image), ``weights, iou, allowed`` (row-major matrices, concatenated).
    """
    g_n = images.shape[0]
    r_start = np.zeros(g_n + 1, dtype=np.int64)
    c_start = np.zeros(g_n + 1, dtype=np.int64)
    m_start = np.zeros(g_n + 1, dtype=np.int64)
    total_r = 0
    total_c = 0
    total_m = 0
    for t in range(g_n):
        g = images[t]
        np_ = p_start[g + 1] - p_start[g]
        nd = d_start[g + 1] - d_start[g]
        total_r += np_
        total_c += nd
        total_m += np_ * nd
    r_all = np.empty(total_r, dtype=np.int64)
    c_all = np.empty(total_c, dtype=np.int64)
    w_all = np.empty(total_m)
    iou_all = np.empty(total_m)
    ok_all = np.empty(total_m, dtype=np.bool_)
    iou_img = np.empty(0)
    for t in range(g_n):
        g = images[t]
        p0, p1, d0, d1 = p_start[g], p_start[g + 1], d_start[g], d_start[g + 1]
        n = p1 - p0
        m = d1 - d0
        if iou_img.shape[0] < n * m:
            iou_img = np.empty(n * m)
        row_any = np.zeros(n, dtype=np.bool_)
        col_any = np.zeros(m, dtype=np.bool_)
        for i in range(n):
            a0, a1, a2, a3 = pxy[p0 + i, 0], pxy[p0 + i, 1], pxy[p0 + i, 2], pxy[p0 + i, 3]
            area_a = (a2 - a0) * (a3 - a1)
            for j in range(m):
                b0, b1, b2, b3 = dxy[d0 + j, 0], dxy[d0 + j, 1], dxy[d0 + j, 2], dxy[d0 + j, 3]
                iw = (a2 if a2 < b2 else b2) - (a0 if a0 > b0 else b0)
                ih = (a3 if a3 < b3 else b3) - (a1 if a1 > b1 else b1)
                iou = 0.0
                if iw > 0 and ih > 0:
                    inter = iw * ih
                    area_b = (b2 - b0) * (b3 - b1)
                    iou = inter / (area_a + area_b - inter)
                iou_img[i * m + j] = iou
                if iou > thr and (not class_aware or pcls[p0 + i] == dcls[d0 + j]):
                    row_any[i] = True
                    col_any[j] = True
        nr = 0
        r0 = r_start[t]
        for i in range(n):
            if row_any[i]:
                r_all[r0 + nr] = i
                nr += 1
        nc = 0
        c0 = c_start[t]
        for j in range(m):
            if col_any[j]:
                c_all[c0 + nc] = j
                nc += 1
        m0 = m_start[t]
        for a in range(nr):
            i = r_all[r0 + a]
            bonus = tie_eps * (float(n) - float(i)) / float(n)
            for b in range(nc):
                j = c_all[c0 + b]
                iou = iou_img[i * m + j]
                ok = iou > thr and (not class_aware or pcls[p0 + i] == dcls[d0 + j])
                w = iou - thr if minus_thr else iou
                k = m0 + a * nc + b
                w_all[k] = w + bonus if ok else 0.0
                iou_all[k] = iou
                ok_all[k] = ok
        r_start[t + 1] = r0 + nr
        c_start[t + 1] = c0 + nc
        m_start[t + 1] = m0 + nr * nc
    return r_start, c_start, m_start, r_all, c_all, w_all, iou_all, ok_all


def _runs(sorted_keys: NDArrayI64, n: int) -> NDArrayI64:
    """(n + 1,) offsets of the runs of keys 0 .. n - 1 in a sorted key array."""
    return np.searchsorted(sorted_keys, np.arange(n + 1), side="left").astype(np.int64)


def project_split(
    boxes: Boxes3D,
    box_sample: NDArrayI64,
    batch: CameraBatch | None,
    cam_start: NDArrayI64,
    cam_count: NDArrayI64,
    params: FusionParams,
) -> tuple[NDArrayBool, NDArrayI64, NDArrayI64, NDArrayF64] | None:
    """The projected (box, image) pairs of all samples (arguments: :func:`match_split`).

    Returns:
        ``None`` if no box projects, else ``projected`` (N,) and, sorted by image then box,
        the pairs' box ``pb``, image ``pi`` and 2D box ``pxy`` (P, 4).
    """
    n = len(boxes)
    n_img = 0 if batch is None else len(batch)
    projected = np.zeros(n, dtype=bool)
    if batch is None or n == 0 or n_img == 0:
        return None
    depth_rule = params.projection_rule
    pair_box: list[NDArrayI64] = []
    pair_img: list[NDArrayI64] = []
    pair_xyxy: list[NDArrayF64] = []
    for s in range(0, n, _BOX_CHUNK):
        sl = slice(s, min(n, s + _BOX_CHUNK))
        sub = Boxes3D(boxes.center_m[sl], boxes.size_lwh_m[sl], boxes.quat_wxyz[sl])
        radius = 0.5 * np.sqrt(np.sum(sub.size_lwh_m**2, axis=1))
        smp = box_sample[sl]
        cb, ci = candidate_pairs(
            batch, sub.center_m, radius, cam_start[smp], cam_count[smp], rule=depth_rule,
            near_m=params.near_m, min_depth_m=params.min_depth_m,
        )
        if cb.size == 0:
            continue
        corners = sub.corners()
        for t in range(0, cb.size, PROJECT_CHUNK):
            b, c = cb[t : t + PROJECT_CHUNK], ci[t : t + PROJECT_CHUNK]
            proj = project_box_pairs(
                batch, corners, b, c, rule=params.projection_rule, near_m=params.near_m,
                min_depth_m=params.min_depth_m, truncate=params.truncate, hull=params.hull,
            )
            ok = proj.valid
            pair_box.append(b[ok] + s)
            pair_img.append(c[ok])
            pair_xyxy.append(proj.xyxy[ok])
    if not pair_box:
        return None
    pb = np.concatenate(pair_box)
    pi = np.concatenate(pair_img)
    pxy = np.concatenate(pair_xyxy)
    projected[pb] = True
    o = np.lexsort((pb, pi))
    return projected, pb[o], pi[o], np.ascontiguousarray(pxy[o])


def match_split(
    boxes: Boxes3D,
    box_class: NDArrayI64,
    box_sample: NDArrayI64,
    batch: CameraBatch | None,
    cam_start: NDArrayI64,
    cam_count: NDArrayI64,
    det_image: NDArrayI64,
    det_xyxy: NDArrayF64,
    det_class: NDArrayI64,
    params: FusionParams,
) -> SplitMatch:
    """Project and match the boxes of all samples (module docstring).

    Args:
        boxes: the N LiDAR boxes to fuse (global frame), grouped or not by sample.
        box_class: (N,) their class codes.
        box_sample: (N,) their sample (0 .. S - 1).
        batch: every camera, each sample's cameras consecutive in tie-break order (``None``:
            no camera).
        cam_start: (S,) first camera of each sample in ``batch``.
        cam_count: (S,) number of cameras of each sample.
        det_image: (M,) image of each 2D detection: ``cam_start[sample] + camera``.
        det_xyxy: (M, 4) the 2D boxes.
        det_class: (M,) their class codes (same code book as ``box_class``).
        params: the fusion parameters (projection, threshold, objective, class awareness).

    Returns:
        The projections and matches; a box's camera index counts within its sample.
    """
    n = len(boxes)
    n_img = 0 if batch is None else len(batch)
    ncam = int(cam_count.max()) if cam_count.size else 0
    empty_i = np.zeros(0, dtype=np.int64)
    proj = project_split(boxes, box_sample, batch, cam_start, cam_count, params)
    if proj is None:
        return SplitMatch(np.zeros(n, dtype=bool), empty_i, empty_i, empty_i, np.zeros(0), ncam)
    projected, pb, pi, pxy = proj
    # Per image: projected boxes by LiDAR row (the per-sample order), detections in given order.
    od = np.argsort(det_image, kind="stable")
    d_img = det_image[od]
    dxy = np.ascontiguousarray(np.asarray(det_xyxy, dtype=np.float64).reshape(-1, 4)[od])
    p_start = _runs(pi, n_img)
    d_start = _runs(d_img, n_img)
    cap = int(pb.size)
    out_p = np.empty(cap, dtype=np.int64)
    out_d = np.empty(cap, dtype=np.int64)
    out_iou = np.empty(cap, dtype=np.float64)
    hard = np.zeros(n_img, dtype=bool)
    thr = float(params.iou_threshold)
    pcls = np.ascontiguousarray(box_class[pb], dtype=np.int64)
    dcls = np.ascontiguousarray(np.asarray(det_class, dtype=np.int64)[od])
    m = _match_images(p_start, d_start, pxy, dxy, pcls, dcls, bool(params.class_aware_matching),
                      thr, out_p, out_d, out_iou, hard)
    rows = [pb[out_p[:m]]]
    dets = [od[out_d[:m]]]
    ious = [out_iou[:m]]
    imgs = [pi[out_p[:m]]]
    hard_img = np.nonzero(hard)[0].astype(np.int64)
    hr: list[NDArrayI64] = []
    hd: list[NDArrayI64] = []
    hi: list[NDArrayF64] = []
    hg: list[NDArrayI64] = []
    # Chunks of images whose IoU matrices hold about _MATRIX_CHUNK pairs in all.
    size = (p_start[hard_img + 1] - p_start[hard_img]) * (d_start[hard_img + 1]
                                                          - d_start[hard_img])
    part = np.cumsum(size) // _MATRIX_CHUNK
    cuts = np.nonzero(np.diff(part))[0] + 1
    for chunk in np.split(hard_img, cuts) if hard_img.size else []:
        r_start, c_start, m_start, r_all, c_all, w_all, iou_all, ok_all = _image_matrices(
            chunk, p_start, d_start, pxy, dxy, pcls, dcls,
            bool(params.class_aware_matching), thr,
            params.assignment_objective == "iou_minus_threshold", TIE_EPS,
        )
        for t, g in enumerate(chunk.tolist()):
            r = r_all[r_start[t] : r_start[t + 1]]
            c = c_all[c_start[t] : c_start[t + 1]]
            sl = slice(m_start[t], m_start[t + 1])
            w = w_all[sl].reshape(r.size, c.size)
            ok = ok_all[sl].reshape(r.size, c.size)
            ri, ci = linear_sum_assignment(w, maximize=True)
            keep = ok[ri, ci]
            ri, ci = ri[keep], ci[keep]
            hr.append(p_start[g] + r[ri])
            hd.append(d_start[g] + c[ci])
            hi.append(iou_all[sl].reshape(r.size, c.size)[ri, ci])
            hg.append(np.full(ri.size, g, dtype=np.int64))
    if hr:
        rows.append(pb[np.concatenate(hr)])
        dets.append(od[np.concatenate(hd)])
        ious.append(np.concatenate(hi))
        imgs.append(np.concatenate(hg))
    row = np.concatenate(rows)
    img = np.concatenate(imgs)
    cam = img - cam_start[box_sample[row]]
    o = np.lexsort((cam, row))
    return SplitMatch(projected, row[o], cam[o], np.concatenate(dets)[o],
                      np.concatenate(ious)[o], ncam)


@njit(cache=True, nogil=True)
def _center_pairs(
    p_start: NDArrayI64,
    d_start: NDArrayI64,
    pxy: NDArrayF64,
    dxy: NDArrayF64,
    pcls: NDArrayI64,
    dcls: NDArrayI64,
    class_aware: bool,
    thr: float,
    count_only: bool,
    out_p: NDArrayI64,
    out_d: NDArrayI64,
    out_dist: NDArrayF64,
) -> int:
    """Per image, the (projected box, detection) pairs with a BEV centre distance ``< thr``."""
    m = 0
    for g in range(p_start.shape[0] - 1):
        for i in range(p_start[g], p_start[g + 1]):
            for j in range(d_start[g], d_start[g + 1]):
                if class_aware and pcls[i] != dcls[j]:
                    continue
                dx = pxy[i, 0] - dxy[j, 0]
                dy = pxy[i, 1] - dxy[j, 1]
                d = np.sqrt(dx * dx + dy * dy)
                if d < thr:  # False for a NaN (not inflated) centre
                    if not count_only:
                        out_p[m] = i
                        out_d[m] = j
                        out_dist[m] = d
                    m += 1
    return m


def match_split_center(
    boxes: Boxes3D,
    box_class: NDArrayI64,
    box_sample: NDArrayI64,
    box_xy: NDArrayF64,
    batch: CameraBatch | None,
    cam_start: NDArrayI64,
    cam_count: NDArrayI64,
    det_image: NDArrayI64,
    det_xy: NDArrayF64,
    det_class: NDArrayI64,
    params: FusionParams,
) -> SplitMatch:
    """Match the boxes of all samples to 3D detection centres by BEV distance, per image.

    The ``center_3d`` rule (``mmlf-3d``): a box is a candidate in the images it projects into
    (as :func:`match_split`, so ``projected`` is the same); in each image, a box and a
    detection of the image can match when their centres lie at a BEV distance strictly below
    ``center_dist_m`` (and, if class-aware, their classes agree); the matching is one-to-one,
    maximising the summed ``center_dist_m - distance`` (:func:`lt3d.fusion.match.assign`, with
    its tie-break toward lower LiDAR rows). Where the allowed pairs of an image are disjoint
    they are its matching.

    Args:
        boxes: the N LiDAR boxes (global frame).
        box_class: (N,) their class codes.
        box_sample: (N,) their sample.
        box_xy: (N, 2) their centres in the BEV frame the distance is measured in.
        batch: the cameras (as :func:`match_split`).
        cam_start: (S,) first camera of each sample in ``batch``.
        cam_count: (S,) number of cameras of each sample.
        det_image: (M,) image of each detection.
        det_xy: (M, 2) the detections' centres in the same frame, NaN where unknown.
        det_class: (M,) their class codes.
        params: the fusion parameters.

    Returns:
        The matches; ``iou`` holds each pair's centre distance (metres).
    """
    n = len(boxes)
    n_img = 0 if batch is None else len(batch)
    ncam = int(cam_count.max()) if cam_count.size else 0
    empty_i = np.zeros(0, dtype=np.int64)
    proj = project_split(boxes, box_sample, batch, cam_start, cam_count, params)
    if proj is None:
        return SplitMatch(np.zeros(n, dtype=bool), empty_i, empty_i, empty_i, np.zeros(0), ncam)
    projected, pb, pi, _ = proj
    od = np.argsort(det_image, kind="stable")
    dxy = np.ascontiguousarray(np.asarray(det_xy, dtype=np.float64).reshape(-1, 2)[od])
    p_start = _runs(pi, n_img)
    d_start = _runs(det_image[od], n_img)
    pxy = np.ascontiguousarray(np.asarray(box_xy, dtype=np.float64).reshape(-1, 2)[pb])
    pcls = np.ascontiguousarray(box_class[pb], dtype=np.int64)
    dcls = np.ascontiguousarray(np.asarray(det_class, dtype=np.int64)[od])
    thr = float(params.center_dist_m)
    aware = bool(params.class_aware_matching)
    args = (p_start, d_start, pxy, dxy, pcls, dcls, aware, thr)
    k = _center_pairs(*args, True, empty_i, empty_i, np.zeros(0))
    out_p = np.empty(k, dtype=np.int64)
    out_d = np.empty(k, dtype=np.int64)
    out_dist = np.empty(k)
    _center_pairs(*args, False, out_p, out_d, out_dist)
    img = pi[out_p]
    # Images whose allowed pairs share a box or a detection need the assignment.
    shared = (np.bincount(out_p, minlength=pb.size)[out_p] > 1) | (
        np.bincount(out_d, minlength=dxy.shape[0])[out_d] > 1)
    hard = np.zeros(n_img, dtype=bool)
    hard[img[shared]] = True
    easy = ~hard[img]
    rows, dets, dist = [out_p[easy]], [out_d[easy]], [out_dist[easy]]
    sel = np.nonzero(~easy)[0]
    for g_sel in np.split(sel, np.nonzero(np.diff(img[sel]))[0] + 1) if sel.size else []:
        g = int(img[g_sel[0]])
        p_loc = out_p[g_sel] - p_start[g]
        d_loc = out_d[g_sel] - d_start[g]
        w = np.zeros((int(p_start[g + 1] - p_start[g]), int(d_start[g + 1] - d_start[g])))
        ok = np.zeros(w.shape, dtype=bool)
        w[p_loc, d_loc] = thr - out_dist[g_sel]
        ok[p_loc, d_loc] = True
        r, c = assign(w, ok)
        rows.append(p_start[g] + r)
        dets.append(d_start[g] + c)
        dmat = np.zeros(w.shape)
        dmat[p_loc, d_loc] = out_dist[g_sel]
        dist.append(dmat[r, c])
    pr = np.concatenate(rows)
    row = pb[pr]
    cam = pi[pr] - cam_start[box_sample[row]]
    det = od[np.concatenate(dets)]
    o = np.lexsort((cam, row))
    return SplitMatch(projected, row[o], cam[o], det[o], np.concatenate(dist)[o], ncam)

"""COCO-style 2D detection AP, computed from arrays as pycocotools' ``COCOeval`` (bbox) does.

Protocol (COCOeval's defaults, area ``all``, no crowd boxes):

* IoU thresholds ``0.50:0.05:0.95`` (:data:`COCO_IOU_THRESHOLDS`), recall thresholds
  ``0:0.01:1`` (101 points, :data:`COCO_RECALL_THRESHOLDS`); IoU as :func:`lt3d.geometry.iou_2d`.
* Per image and class, the detections are sorted by score (descending; ties keep input order) and
  only the first ``max_dets`` (100) are kept: COCOeval's ``maxDets`` applies per image **and
  class**.
* Matching, per image, class and IoU threshold t: the detections in that order each take the
  not-yet-matched GT of highest IoU, if that IoU is ``>= t``; among GT of equal IoU the last one in
  input order wins (COCOeval's loop replaces its candidate on ``>=``).
* Per class, all kept detections are ranked by score (ties: image id ascending, then the order
  within the image); with ``tp``/``fp`` their cumulative sums, recall = ``tp / num_gt`` and
  precision = ``tp / (tp + fp + eps)`` (``eps = np.spacing(1)``), precision made non-increasing
  from the right, then read at the first rank whose recall reaches each recall threshold (0 where
  none does).
* AP of a class is the mean of that curve over recall and IoU thresholds; mAP is the mean over
  classes. Defined cases, as COCOeval: a class with no GT has no AP (NaN here, COCO's -1) and is
  left out of the means, even if it has detections; a class with GT and no detection has AP 0;
  detections on images without GT of their class are false positives; with no class having GT
  the mAP is NaN.

The matching loop is compiled with numba; everything else is vectorised, with loops only over
classes and IoU thresholds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from lt3d.geometry.iou import iou_2d_pairs
from lt3d.jit import njit
from lt3d.typing import NDArrayBool, NDArrayF64, NDArrayI64

#: COCOeval's IoU thresholds: ``np.linspace(.5, 0.95, 10)``.
COCO_IOU_THRESHOLDS: NDArrayF64 = np.linspace(0.5, 0.95, 10)
COCO_IOU_THRESHOLDS.flags.writeable = False
#: COCOeval's recall thresholds: ``np.linspace(0, 1, 101)``.
COCO_RECALL_THRESHOLDS: NDArrayF64 = np.linspace(0.0, 1.0, 101)
COCO_RECALL_THRESHOLDS.flags.writeable = False
#: COCOeval's largest ``maxDets``.
COCO_MAX_DETS = 100


@dataclass(frozen=True, eq=False)
class Coco2DResult:
    """AP of a 2D detection set.

    Attributes:
        iou_thresholds: (T,) IoU thresholds.
        recall_thresholds: (R,) recall thresholds.
        precision: (T, R, K) interpolated precision (COCOeval's ``eval['precision']`` at area
            ``all`` and the largest ``maxDets``); NaN for classes without GT.
        recall: (T, K) final recall; NaN for classes without GT.
        ap_per_threshold: (K, T) AP per class and IoU threshold (mean over recall thresholds).
        ap: (K,) AP per class (mean over IoU and recall thresholds); NaN for classes without GT.
        num_gt: (K,) GT boxes per class.
        dt_kept: (M,) detections inside the per-image, per-class ``max_dets`` (input order).
        dt_match: (M, T) index (into the GT input arrays) of the GT each detection matched at
            each threshold, -1 if none (false positive or not kept).
        map: mean AP over the classes with GT (NaN if none).
        map50: mean AP at IoU 0.5 over the classes with GT (NaN if none or 0.5 not a threshold).
    """

    iou_thresholds: NDArrayF64
    recall_thresholds: NDArrayF64
    precision: NDArrayF64
    recall: NDArrayF64
    ap_per_threshold: NDArrayF64
    ap: NDArrayF64
    num_gt: NDArrayI64
    dt_kept: NDArrayBool
    dt_match: NDArrayI64
    map: float
    map50: float

    @property
    def ap50(self) -> NDArrayF64:
        """(K,) AP per class at IoU 0.5 (NaN where no GT or 0.5 is not a threshold)."""
        hit = np.nonzero(np.isclose(self.iou_thresholds, 0.5, rtol=0, atol=1e-12))[0]
        if hit.size == 0:
            return np.full(self.ap.shape, np.nan)
        return np.asarray(self.ap_per_threshold[:, int(hit[0])], dtype=np.float64)


@njit(cache=True, nogil=True)
def _match(  # pragma: no cover - compiled
    gt_start: NDArrayI64,
    gt_end: NDArrayI64,
    pair_start: NDArrayI64,
    ious: NDArrayF64,
    thresholds: NDArrayF64,
    n_gt: int,
) -> NDArrayI64:
    """Greedy matching of detections (in group, then score order) to their group's GT.

    Returns:
        (T, D) matched GT position (in the sorted GT arrays) per threshold, -1 if none.
    """
    n_t = thresholds.shape[0]
    n_d = gt_start.shape[0]
    taken = np.zeros((n_t, n_gt), dtype=np.bool_)
    match = np.full((n_t, n_d), -1, dtype=np.int64)
    for d in range(n_d):
        gs = gt_start[d]
        ge = gt_end[d]
        off = pair_start[d] - gs
        for t in range(n_t):
            best = -1
            best_iou = min(thresholds[t], 1.0 - 1e-10)
            for g in range(gs, ge):
                if taken[t, g]:
                    continue
                iou = ious[off + g]
                if iou < best_iou:
                    continue
                best_iou = iou
                best = g
            if best >= 0:
                taken[t, best] = True
                match[t, d] = best
    return match


def _ints(value: npt.ArrayLike, n: int | None, what: str) -> NDArrayI64:
    a = np.asarray(value)
    if a.size == 0:
        a = a.reshape(0)
    if a.ndim != 1 or (n is not None and a.shape[0] != n):
        want = "(N,)" if n is None else f"({n},)"
        raise ValueError(f"{what}: expected shape {want}, got {a.shape}")
    if a.size and not np.issubdtype(a.dtype, np.integer):
        raise ValueError(f"{what}: expected integers, got dtype {a.dtype}")
    return a.astype(np.int64)


def _xyxy(value: npt.ArrayLike, n: int, what: str) -> NDArrayF64:
    b = np.asarray(value, dtype=np.float64)
    if b.size == 0 and n == 0:
        return np.zeros((0, 4))
    if b.shape != (n, 4):
        raise ValueError(f"{what}: expected shape ({n}, 4), got {b.shape}")
    if not np.isfinite(b).all():
        raise ValueError(f"{what}: expected finite coordinates, got NaN or inf")
    if ((b[:, 2] < b[:, 0]) | (b[:, 3] < b[:, 1])).any():
        raise ValueError(f"{what}: expected x2 >= x1 and y2 >= y1, got an inverted box")
    return b


def coco_map_2d(
    gt_image: npt.ArrayLike,
    gt_class: npt.ArrayLike,
    gt_xyxy: npt.ArrayLike,
    dt_image: npt.ArrayLike,
    dt_class: npt.ArrayLike,
    dt_score: npt.ArrayLike,
    dt_xyxy: npt.ArrayLike,
    num_classes: int,
    *,
    iou_thresholds: npt.ArrayLike = COCO_IOU_THRESHOLDS,
    max_dets: int = COCO_MAX_DETS,
) -> Coco2DResult:
    """COCO bbox AP (module docstring) of detections against GT.

    Images are integer ids; only their order matters (it breaks score ties). An image without GT
    needs no declaration: its detections are false positives.

    Args:
        gt_image: (N,) image id of each GT box.
        gt_class: (N,) class of each GT box, in ``[0, num_classes)``.
        gt_xyxy: (N, 4) GT boxes ``(x1, y1, x2, y2)``, pixels.
        dt_image: (M,) image id of each detection.
        dt_class: (M,) class of each detection, in ``[0, num_classes)``.
        dt_score: (M,) detection scores (finite).
        dt_xyxy: (M, 4) detection boxes.
        num_classes: K.
        iou_thresholds: (T,) IoU thresholds (COCO's by default).
        max_dets: detections kept per image and class (highest scores first).

    Returns:
        Per-class AP, the curves and the matches.

    Raises:
        ValueError: a shape, a class out of range, a non-finite score or coordinate, an inverted
            box, ``max_dets < 1`` or thresholds outside ``[0, 1]``.
    """
    gi = _ints(gt_image, None, "gt_image")
    n = gi.shape[0]
    gc = _ints(gt_class, n, "gt_class")
    gb = _xyxy(gt_xyxy, n, "gt_xyxy")
    di = _ints(dt_image, None, "dt_image")
    m = di.shape[0]
    dc = _ints(dt_class, m, "dt_class")
    ds = np.asarray(dt_score, dtype=np.float64).reshape(-1)
    if ds.shape != (m,):
        raise ValueError(f"dt_score: expected shape ({m},), got {ds.shape}")
    if not np.isfinite(ds).all():
        raise ValueError("dt_score: expected finite scores, got NaN or inf")
    db = _xyxy(dt_xyxy, m, "dt_xyxy")
    k_cls = int(num_classes)
    if k_cls < 0:
        raise ValueError(f"num_classes: expected >= 0, got {num_classes}")
    for what, c in (("gt_class", gc), ("dt_class", dc)):
        if c.size and (c.min() < 0 or c.max() >= k_cls):
            raise ValueError(f"{what}: expected classes in [0, {k_cls}), got {c.min()}..{c.max()}")
    thr = np.asarray(iou_thresholds, dtype=np.float64).reshape(-1)
    if thr.size == 0 or not ((thr >= 0) & (thr <= 1)).all():
        raise ValueError(f"iou_thresholds: expected values in [0, 1], got {thr.tolist()}")
    if max_dets < 1:
        raise ValueError(f"max_dets: expected >= 1, got {max_dets}")
    rthr = COCO_RECALL_THRESHOLDS
    n_t, n_r = thr.shape[0], rthr.shape[0]

    # Image ids -> codes in ascending id order (COCOeval's sorted imgIds).
    _, codes = np.unique(np.concatenate([gi, di]), return_inverse=True)
    g_img, d_img = codes[:n].astype(np.int64), codes[n:].astype(np.int64)

    # GT sorted by (image, class), input order within; detections by (image, class, -score, input).
    g_ord = np.lexsort((np.arange(n), gc, g_img))
    g_key = g_img[g_ord] * k_cls + gc[g_ord]
    d_ord = np.lexsort((np.arange(m), -ds, dc, d_img))
    d_key = d_img[d_ord] * k_cls + dc[d_ord]
    first = np.searchsorted(d_key, d_key, side="left")
    rank = np.arange(m) - first
    kept = rank < max_dets
    d_ord, d_key, rank = d_ord[kept], d_key[kept], rank[kept]

    gs = np.searchsorted(g_key, d_key, side="left").astype(np.int64)
    ge = np.searchsorted(g_key, d_key, side="right").astype(np.int64)
    counts = ge - gs
    pair_start = (np.cumsum(counts) - counts).astype(np.int64)
    total = int(counts.sum())
    pair_det = np.repeat(np.arange(d_ord.shape[0]), counts)
    pair_gt = np.repeat(gs, counts) + (np.arange(total) - np.repeat(pair_start, counts))
    ious = iou_2d_pairs(db[d_ord[pair_det]], gb[g_ord[pair_gt]])
    match_sorted = _match(gs, ge, pair_start, ious, thr, n)  # (T, D) positions in g_ord

    num_gt = np.bincount(gc, minlength=k_cls).astype(np.int64)
    precision = np.full((n_t, n_r, k_cls), np.nan)
    recall = np.full((n_t, k_cls), np.nan)
    d_cls = dc[d_ord]
    d_scr = ds[d_ord]
    d_im = d_img[d_ord]
    eps = np.spacing(1)
    for k in range(k_cls):
        if num_gt[k] == 0:
            continue
        sel = np.nonzero(d_cls == k)[0]
        nd = sel.shape[0]
        if nd == 0:
            precision[:, :, k] = 0.0
            recall[:, k] = 0.0
            continue
        sel = sel[np.lexsort((rank[sel], d_im[sel], -d_scr[sel]))]
        tps = match_sorted[:, sel] >= 0  # (T, nd)
        tp = np.cumsum(tps, axis=1).astype(np.float64)
        fp = np.cumsum(~tps, axis=1).astype(np.float64)
        rc = tp / num_gt[k]
        pr = tp / (fp + tp + eps)
        pr = np.maximum.accumulate(pr[:, ::-1], axis=1)[:, ::-1]
        recall[:, k] = rc[:, -1]
        for t in range(n_t):
            inds = np.searchsorted(rc[t], rthr, side="left")
            ok = inds < nd
            precision[t, :, k] = np.where(ok, pr[t, np.minimum(inds, nd - 1)], 0.0)

    has_gt = num_gt > 0
    ap_t = np.full((k_cls, n_t), np.nan)
    ap = np.full(k_cls, np.nan)
    if has_gt.any():
        ap_t[has_gt] = precision[:, :, has_gt].mean(axis=1).T
        ap[has_gt] = precision[:, :, has_gt].reshape(n_t * n_r, -1).mean(axis=0)
    # Means over all valid entries, as COCOeval's summarize (np.mean(s[s > -1])).
    mean_all = float(np.mean(precision[:, :, has_gt])) if has_gt.any() else float("nan")
    hit50 = np.nonzero(np.isclose(thr, 0.5, rtol=0, atol=1e-12))[0]
    mean50 = (
        float(np.mean(precision[int(hit50[0])][:, has_gt]))
        if has_gt.any() and hit50.size
        else float("nan")
    )

    dt_kept = np.zeros(m, dtype=bool)
    dt_kept[d_ord] = True
    dt_match = np.full((m, n_t), -1, dtype=np.int64)
    matched = match_sorted >= 0
    dt_match[d_ord] = np.where(matched, g_ord[np.where(matched, match_sorted, 0)], -1).T
    return Coco2DResult(
        iou_thresholds=thr,
        recall_thresholds=rthr.copy(),
        precision=precision,
        recall=recall,
        ap_per_threshold=ap_t,
        ap=ap,
        num_gt=num_gt,
        dt_kept=dt_kept,
        dt_match=dt_match,
        map=mean_all,
        map50=mean50,
    )

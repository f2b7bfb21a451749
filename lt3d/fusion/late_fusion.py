"""The score rules of 2D late fusion (MMLF), vectorised over one sample's boxes x cameras.

Per LiDAR box and camera with a match (:mod:`lt3d.fusion.match`), a candidate (class, score):

* same class (agreement): the calibrated scores ``a`` (2D) and ``b`` (LiDAR) are fused with the
  class prior ``p``: ``s = (a b / p) / (a b / p + (1 - a)(1 - b) / (1 - p))``; the class is kept
  (source ``fused``);
* different classes (disagreement): the 2D class and the calibrated (``relabel_calibrated``) or raw
  (``relabel_raw``) 2D score (source ``relabelled``).

Calibration ``temperature``: ``a = sigmoid(logit_2d / tau_2d[c2])``, ``b = sigmoid(logit_3d /
tau_3d[c3])``, the logit being the detector's, or ``logit(score)`` where it has none (a score of
exactly 0 or 1 is taken as ``1e-15`` / ``1 - 1e-15``); the fusion is then computed on log-odds,
``logit(s) = logit(a) + logit(b) - logit(p)``, which is the same value. Calibration ``linear``
(the reference): ``a = factor[c2] * s2``, ``b = s3``, with the formula as written (``a`` may exceed
1, and so may ``s``).

A box with candidates takes the best one over cameras (an exact tie: the earlier camera). A box
with none is ``unmatched_lidar`` (score ``* w``) if it projects into some camera, else
``not_projected`` (score kept, or ``* w`` with ``not_projected = "unmatched"``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from lt3d.fusion.match import SampleMatch
from lt3d.fusion.params import FusionParams
from lt3d.typing import NDArrayBool, NDArrayF64, NDArrayI64

#: Provenance sources, by code (``suppressed``: a LiDAR detection the method deleted).
SOURCES = ("fused", "relabelled", "unmatched_lidar", "not_projected", "passthrough", "suppressed")
FUSED, RELABELLED, UNMATCHED, NOT_PROJECTED, PASSTHROUGH, SUPPRESSED = range(6)

#: A score of exactly 0 or 1 is moved this far inside (0, 1) before taking its logit.
SCORE_EPS = 1e-15


def score_logit(scores: npt.ArrayLike, logits: npt.ArrayLike) -> NDArrayF64:
    """The detector's logit where given (not NaN), else ``logit(score)``."""
    s = np.asarray(scores, dtype=np.float64)
    lg = np.asarray(logits, dtype=np.float64)
    p = np.clip(s, SCORE_EPS, 1.0 - SCORE_EPS)
    return np.where(np.isnan(lg), np.log(p) - np.log1p(-p), lg)


def sigmoid(x: npt.ArrayLike) -> NDArrayF64:
    """``1 / (1 + exp(-x))`` without overflow warnings."""
    v = np.asarray(x, dtype=np.float64)
    out = np.empty_like(v)
    pos = v >= 0
    out[pos] = 1.0 / (1.0 + np.exp(-v[pos]))
    e = np.exp(v[~pos])
    out[~pos] = e / (1.0 + e)
    return out


def bayes_fuse(a: npt.ArrayLike, b: npt.ArrayLike, p: npt.ArrayLike) -> NDArrayF64:
    """``(a b / p) / (a b / p + (1 - a)(1 - b) / (1 - p))`` as written (any real a, b)."""
    a_, b_, p_ = (np.asarray(x, dtype=np.float64) for x in (a, b, p))
    num = a_ * b_ / p_
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.asarray(num / (num + (1.0 - a_) * (1.0 - b_) / (1.0 - p_)), dtype=np.float64)


def class_values(params: FusionParams, table: str, classes: npt.ArrayLike) -> NDArrayF64:
    """The per-class value of ``table`` for each class of ``classes``."""
    cls = np.asarray(classes)
    if cls.size == 0:
        return np.zeros(cls.shape)
    names, inverse = np.unique(cls, return_inverse=True)
    values = np.array([params.class_value(table, str(c)) for c in names], dtype=np.float64)
    return values[inverse.reshape(cls.shape)]


@dataclass(frozen=True)
class FusedSample:
    """The late-fusion result of one sample's N LiDAR boxes.

    Attributes:
        score: (N,) fused score.
        class_name: (N,) fused class.
        source: (N,) provenance code (index into :data:`SOURCES`).
        camera: (N,) index of the camera of the chosen match, -1 if none.
        match: (N,) index of the chosen 2D detection in the sample's 2D rows, -1 if none.
        iou: (N,) IoU of the chosen match, NaN if none.
    """

    score: NDArrayF64
    class_name: npt.NDArray[np.object_]
    source: NDArrayI64
    camera: NDArrayI64
    match: NDArrayI64
    iou: NDArrayF64


def fuse_sample(
    m: SampleMatch,
    classes_3d: npt.ArrayLike,
    scores_3d: npt.ArrayLike,
    logits_3d: npt.ArrayLike,
    classes_2d: npt.ArrayLike,
    scores_2d: npt.ArrayLike,
    logits_2d: npt.ArrayLike,
    params: FusionParams,
) -> FusedSample:
    """Apply the score rules (module docstring) to one sample's matches.

    Args:
        m: the matches of the N boxes in the C cameras.
        classes_3d: (N,) LiDAR classes.
        scores_3d: (N,) LiDAR scores.
        logits_3d: (N,) LiDAR logits, NaN where none.
        classes_2d: (M,) 2D classes (the rows ``m.match`` indexes).
        scores_2d: (M,) 2D scores.
        logits_2d: (M,) 2D logits, NaN where none.
        params: the fusion parameters.

    Returns:
        Per box: score, class, source, chosen camera and 2D detection.
    """
    cls3 = np.asarray(classes_3d).astype(np.str_)
    s3 = np.asarray(scores_3d, dtype=np.float64)
    cls2 = np.asarray(classes_2d).astype(np.str_)
    s2 = np.asarray(scores_2d, dtype=np.float64)
    n, ncam = m.match.shape
    matched: NDArrayBool = m.match >= 0
    j = np.where(matched, m.match, 0)
    if cls2.size == 0:  # nothing can be matched; keep the gathers below valid
        cls2, s2 = np.array([""]), np.zeros(1)
        logits_2d = np.full(1, np.nan)
    c2 = cls2[j]  # (N, C)
    agree = c2 == cls3[:, None]
    prior = class_values(params, "prior", cls3)[:, None]
    if params.calibration == "temperature":
        l2 = score_logit(s2, logits_2d) / class_values(params, "tau_2d", cls2)
        l3 = score_logit(s3, logits_3d) / class_values(params, "tau_3d", cls3)
        a = sigmoid(l2)
        fused = sigmoid(l2[j] + l3[:, None] - np.log(prior / (1.0 - prior)))
    else:
        a = class_values(params, "factor", cls2) * s2
        fused = bayes_fuse(a[j], s3[:, None], prior)
    relabel = a[j] if params.disagreement == "relabel_calibrated" else s2[j]
    cand = np.where(matched, np.where(agree, fused, relabel), -np.inf)
    best = np.argmax(cand, axis=1) if ncam else np.zeros(n, dtype=np.int64)
    rows = np.arange(n)
    any_match = matched.any(axis=1)
    projected = m.projected.any(axis=1)
    down = projected | (params.not_projected == "unmatched")
    score = np.where(down, s3 * params.w, s3)
    source = np.where(projected, UNMATCHED, NOT_PROJECTED).astype(np.int64)
    class_name = cls3.astype(object)
    camera = np.full(n, -1, dtype=np.int64)
    match = np.full(n, -1, dtype=np.int64)
    iou = np.full(n, np.nan)
    if any_match.any():
        r = rows[any_match]
        b = best[any_match]
        score[r] = cand[r, b]
        relabelled = ~agree[r, b]
        source[r] = np.where(relabelled, RELABELLED, FUSED)
        class_name[r] = np.where(relabelled, c2[r, b], cls3[r])
        camera[r] = b
        match[r] = m.match[r, b]
        iou[r] = m.iou[r, b]
    return FusedSample(score, class_name, source, camera, match, iou)


@dataclass(frozen=True)
class FusedRows:
    """The late-fusion result of LiDAR boxes of many samples (:func:`fuse_pairs`).

    Attributes:
        score: (N,) fused score.
        class_code: (N,) fused class (a code of the code book given).
        source: (N,) provenance code (index into :data:`SOURCES`).
        det: (N,) the chosen 2D detection (a row of the 2D arrays given), -1 if none.
        iou: (N,) IoU of the chosen match, NaN if none.
    """

    score: NDArrayF64
    class_code: NDArrayI64
    source: NDArrayI64
    det: NDArrayI64
    iou: NDArrayF64


def fuse_pairs(
    names: npt.ArrayLike,
    class_3d: NDArrayI64,
    scores_3d: NDArrayF64,
    logits_3d: NDArrayF64,
    projected: NDArrayBool,
    first_det: NDArrayI64,
    pair_box: NDArrayI64,
    pair_cam: NDArrayI64,
    pair_det: NDArrayI64,
    pair_iou: NDArrayF64,
    n_cams: int,
    class_2d: NDArrayI64,
    scores_2d: NDArrayF64,
    logits_2d: NDArrayF64,
    params: FusionParams,
) -> FusedRows:
    """:func:`fuse_sample`'s rules for the boxes of many samples at once, by matched pair.

    The same values as :func:`fuse_sample` run sample by sample, bit for bit (the same
    element-wise arithmetic; the best camera by ``argmax`` over a (boxes, cameras) grid).

    Args:
        names: the class code book (``class_3d`` and ``class_2d`` index it).
        class_3d: (N,) LiDAR class codes.
        scores_3d: (N,) LiDAR scores.
        logits_3d: (N,) LiDAR logits, NaN where none.
        projected: (N,) the box projects into some camera.
        first_det: (N,) the first 2D detection of the box's sample, -1 if none (what the
            per-sample rule reads for a box whose best camera has no match: only when every
            candidate score is ``-inf``).
        pair_box: (K,) box of each matched pair (pairs sorted by box, then camera).
        pair_cam: (K,) camera of the pair within its sample (tie-break order).
        pair_det: (K,) the pair's 2D detection.
        pair_iou: (K,) the pair's IoU.
        n_cams: number of cameras of the sample with the most (> every ``pair_cam``).
        class_2d: (M,) 2D class codes.
        scores_2d: (M,) 2D scores.
        logits_2d: (M,) 2D logits, NaN where none.
        params: the fusion parameters.

    Returns:
        Per box: score, class code, source, chosen 2D detection and its IoU.
    """
    book = np.asarray(names).astype(np.str_)
    s3 = np.asarray(scores_3d, dtype=np.float64)
    n = s3.shape[0]
    down = projected | (params.not_projected == "unmatched")
    score = np.where(down, s3 * params.w, s3)
    source = np.where(projected, UNMATCHED, NOT_PROJECTED).astype(np.int64)
    class_code = np.asarray(class_3d, dtype=np.int64).copy()
    det = np.full(n, -1, dtype=np.int64)
    iou = np.full(n, np.nan)
    if pair_box.size == 0:
        return FusedRows(score, class_code, source, det, iou)
    # The boxes with a match, and their pairs' values.
    boxes, inv = np.unique(pair_box, return_inverse=True)
    c3 = class_3d[boxes]
    prior_book = class_values(params, "prior", book)
    prior = prior_book[c3]
    c2 = class_2d[pair_det]
    agree = c2 == c3[inv]
    s2 = scores_2d[pair_det]
    if params.calibration == "temperature":
        l2 = score_logit(s2, logits_2d[pair_det]) / class_values(params, "tau_2d", book)[c2]
        l3 = score_logit(s3[boxes], logits_3d[boxes]) / class_values(params, "tau_3d", book)[c3]
        a = sigmoid(l2)
        lp = np.log(prior / (1.0 - prior))
        fused = sigmoid(l2 + l3[inv] - lp[inv])
    else:
        a = class_values(params, "factor", book)[c2] * s2
        fused = bayes_fuse(a, s3[boxes][inv], prior[inv])
    relabel = a if params.disagreement == "relabel_calibrated" else s2
    cand = np.where(agree, fused, relabel)
    nb = boxes.size
    grid = np.full((nb, max(n_cams, 1)), -np.inf)
    grid[inv, pair_cam] = cand
    at = np.full(grid.shape, -1, dtype=np.int64)
    at[inv, pair_cam] = np.arange(pair_box.size)
    best = np.argmax(grid, axis=1)
    k = at[np.arange(nb), best]
    score[boxes] = grid[np.arange(nb), best]
    hit = k >= 0
    kk = np.where(hit, k, 0)
    chosen_cls = np.where(hit, c2[kk], -1)
    if not hit.all():  # every candidate -inf and the first camera unmatched: its dummy column
        miss = np.nonzero(~hit)[0]
        fd = first_det[boxes[miss]]
        dummy = np.where(fd >= 0, class_2d[np.maximum(fd, 0)], -1)
        if (fd < 0).any():  # no 2D detection in the sample: the per-sample rule's class ""
            empty = np.nonzero(book == "")[0]
            code = int(empty[0]) if empty.size else -2
            dummy = np.where(fd >= 0, dummy, code)
        chosen_cls[miss] = dummy
    relabelled = chosen_cls != c3
    source[boxes] = np.where(relabelled, RELABELLED, FUSED)
    class_code[boxes] = np.where(relabelled, chosen_cls, c3)
    det[boxes] = np.where(hit, pair_det[kk], -1)
    iou[boxes] = np.where(hit, pair_iou[kk], np.nan)
    return FusedRows(score, class_code, source, det, iou)

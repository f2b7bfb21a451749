"""Greedy centre-distance matching, as nuscenes-devkit ``accumulate`` and the LT3D fork do it.

The matching loop is compiled with numba: it walks the predictions of one class in processing
order and, per prediction, the GT list of its sample. No Python object is made per box. The
distance is the devkit's ``np.linalg.norm`` of the 2-vector, with the same rounding as numpy's
on this machine (:mod:`lt3d.metrics.arith`).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from lt3d.jit import njit
from lt3d.metrics.arith import NORM_MODE, norm2
from lt3d.typing import NDArrayBool, NDArrayF64, NDArrayI64

#: Status of a prediction after matching.
FP, TP, IGNORED = 0, 1, 2


@njit(cache=True, nogil=True)
def _greedy(  # pragma: no cover - compiled
    pred_sample: NDArrayI64,
    pred_x: NDArrayF64,
    pred_y: NDArrayF64,
    gt_x: NDArrayF64,
    gt_y: NDArrayF64,
    gt_fine: NDArrayBool,
    gt_lca: NDArrayBool,
    gt_start: NDArrayI64,
    gt_end: NDArrayI64,
    dist_th: float,
    use_lca: bool,
    mode: int,
) -> tuple[NDArrayI64, NDArrayI64, NDArrayF64]:
    n = pred_sample.shape[0]
    taken = np.zeros(gt_x.shape[0], dtype=np.bool_)
    status = np.zeros(n, dtype=np.int64)
    match = np.full(n, -1, dtype=np.int64)
    dist = np.full(n, np.inf, dtype=np.float64)
    for p in range(n):
        s = pred_sample[p]
        min_d = np.inf
        best = -1
        for g in range(gt_start[s], gt_end[s]):
            if gt_fine[g] and not taken[g]:
                d = norm2(pred_x[p] - gt_x[g], pred_y[p] - gt_y[g], mode)
                if d < min_d:
                    min_d = d
                    best = g
        if min_d < dist_th:
            taken[best] = True
            status[p] = 1
            match[p] = best
            dist[p] = min_d
            continue
        if use_lca:
            cand = -1
            for g in range(gt_start[s], gt_end[s]):
                if gt_lca[g] and not taken[g]:
                    d = norm2(pred_x[p] - gt_x[g], pred_y[p] - gt_y[g], mode)
                    if d < min_d:
                        min_d = d
                        cand = g
            if cand >= 0 and min_d < dist_th:
                status[p] = 2
                match[p] = cand
        dist[p] = min_d
    return status, match, dist


def greedy_match(
    pred_sample: NDArrayI64,
    pred_xy: NDArrayF64,
    gt_xy: NDArrayF64,
    gt_fine: NDArrayBool,
    gt_lca: NDArrayBool | None,
    gt_start: NDArrayI64,
    gt_end: NDArrayI64,
    dist_th: float,
) -> tuple[NDArrayI64, NDArrayI64, NDArrayF64]:
    """Match predictions, already in processing order, to GT.

    Each prediction takes the nearest GT with ``gt_fine`` set and not yet taken in its sample
    (BEV centre distance, the first in list order on ties); it is a TP iff that distance is
    ``< dist_th``. With ``gt_lca`` (hierarchy mode at LCA 1 or 2), an unmatched prediction is
    IGNORED instead of FP when an untaken GT with ``gt_lca`` set lies strictly closer than the
    fine candidate and within ``dist_th``; ignoring takes no GT.

    Args:
        pred_sample: (P,) sample index of each prediction, in processing order.
        pred_xy: (P, 2) prediction centres.
        gt_xy: (G, 2) GT centres, grouped by sample in list order.
        gt_fine: (G,) GT of the evaluated class.
        gt_lca: (G,) GT that make an unmatched prediction ignored, or None (LCA 0).
        gt_start: (S,) first GT row of each sample.
        gt_end: (S,) one past the last GT row of each sample.
        dist_th: matching threshold, metres.

    Returns:
        status (P,) FP/TP/IGNORED, matched GT row (P,) (-1 if none; the GT that made it ignored
        for IGNORED), and distance (P,) to the nearest fine candidate (inf if none).
    """
    lca = gt_lca if gt_lca is not None else np.zeros(gt_xy.shape[0], dtype=np.bool_)
    status, match, dist = _greedy(
        np.ascontiguousarray(pred_sample, dtype=np.int64),
        np.ascontiguousarray(pred_xy[:, 0], dtype=np.float64),
        np.ascontiguousarray(pred_xy[:, 1], dtype=np.float64),
        np.ascontiguousarray(gt_xy[:, 0], dtype=np.float64),
        np.ascontiguousarray(gt_xy[:, 1], dtype=np.float64),
        np.ascontiguousarray(gt_fine, dtype=np.bool_),
        np.ascontiguousarray(lca, dtype=np.bool_),
        np.ascontiguousarray(gt_start, dtype=np.int64),
        np.ascontiguousarray(gt_end, dtype=np.int64),
        float(dist_th),
        gt_lca is not None,
        NORM_MODE,
    )
    return status, match, dist


def processing_order(score: NDArrayF64) -> NDArrayI64:
    """The devkit's prediction order: ``sorted((score, i))[::-1]``.

    Descending score; among equal scores the larger concatenated index comes first.
    """
    idx = np.arange(score.shape[0])
    return np.asarray(np.lexsort((idx, score))[::-1], dtype=np.int64)


#: Role of a GT box when matching one class (see :func:`match_class`).
OTHER, FINE, SIBLING, DISTANT = 0, 1, 2, 3


@njit(cache=True, nogil=True)
def _match_class(  # pragma: no cover - compiled
    pred_sample: NDArrayI64,
    pred_x: NDArrayF64,
    pred_y: NDArrayF64,
    gt_x: NDArrayF64,
    gt_y: NDArrayF64,
    role: npt.NDArray[np.int8],
    gt_start: NDArrayI64,
    gt_end: NDArrayI64,
    dist_ths: NDArrayF64,
    levels: NDArrayI64,
    mode: int,
    status: npt.NDArray[np.int8],
    match: npt.NDArray[np.int32],
    dist: NDArrayF64,
) -> None:
    n = pred_sample.shape[0]
    nk = dist_ths.shape[0]
    nl = levels.shape[0]
    taken = np.zeros((nk, gt_x.shape[0]), dtype=np.bool_)
    mk = np.empty(nk)
    bk = np.empty(nk, dtype=np.int64)
    for p in range(n):
        s = pred_sample[p]
        for k in range(nk):
            mk[k] = np.inf
            bk[k] = -1
        m1 = np.inf
        b1 = -1
        m2 = np.inf
        b2 = -1
        px = pred_x[p]
        py = pred_y[p]
        for g in range(gt_start[s], gt_end[s]):
            r = role[g]
            if r == OTHER:
                continue
            d = norm2(px - gt_x[g], py - gt_y[g], mode)
            if r == FINE:
                for k in range(nk):
                    if d < mk[k] and not taken[k, g]:
                        mk[k] = d
                        bk[k] = g
            else:
                if r == SIBLING and d < m1:
                    m1 = d
                    b1 = g
                if d < m2:
                    m2 = d
                    b2 = g
        for k in range(nk):
            if mk[k] < dist_ths[k]:
                taken[k, bk[k]] = True
                for li in range(nl):
                    status[li, k, p] = TP
                    match[li, k, p] = bk[k]
                dist[k, p] = mk[k]
                continue
            dist[k, p] = mk[k]
            for li in range(nl):
                lv = levels[li]
                status[li, k, p] = FP
                match[li, k, p] = -1
                if lv == 1 and m1 < mk[k] and m1 < dist_ths[k]:
                    status[li, k, p] = IGNORED
                    match[li, k, p] = b1
                elif lv >= 2 and m2 < mk[k] and m2 < dist_ths[k]:
                    status[li, k, p] = IGNORED
                    match[li, k, p] = b2


def match_class(
    pred_sample: NDArrayI64,
    pred_xy: NDArrayF64,
    gt_xy: NDArrayF64,
    role: npt.NDArray[np.int8],
    gt_start: NDArrayI64,
    gt_end: NDArrayI64,
    dist_ths: tuple[float, ...],
    levels: tuple[int, ...],
) -> tuple[npt.NDArray[np.int8], npt.NDArray[np.int32], NDArrayF64]:
    """Match one class's predictions at every threshold and LCA level in one pass.

    The same result as :func:`greedy_match` called once per (threshold, level): the greedy
    matching to GT of role ``FINE`` does not depend on the level (ignoring takes no GT), so it
    runs once per threshold, and the distances are computed once for all thresholds. At LCA 1
    the GT that can make a prediction ignored are those of role ``SIBLING``, at LCA 2 those of
    role ``SIBLING`` or ``DISTANT``.

    Args:
        pred_sample: (P,) sample index of each prediction, in processing order.
        pred_xy: (P, 2) prediction centres.
        gt_xy: (G, 2) GT centres, grouped by sample in list order.
        role: (G,) ``OTHER``, ``FINE``, ``SIBLING`` or ``DISTANT`` per GT.
        gt_start: (S,) first GT row of each sample.
        gt_end: (S,) one past the last GT row of each sample.
        dist_ths: the matching thresholds, metres.
        levels: the LCA levels.

    Returns:
        status (L, K, P) FP/TP/IGNORED, matched GT row (L, K, P) (-1 if none; for IGNORED the
        GT that made it ignored), and (K, P) distance to the nearest untaken fine GT (inf if
        none).
    """
    n = pred_sample.shape[0]
    status = np.empty((len(levels), len(dist_ths), n), dtype=np.int8)
    match = np.empty((len(levels), len(dist_ths), n), dtype=np.int32)
    dist = np.empty((len(dist_ths), n))
    _match_class(
        np.ascontiguousarray(pred_sample, dtype=np.int64),
        np.ascontiguousarray(pred_xy[:, 0], dtype=np.float64),
        np.ascontiguousarray(pred_xy[:, 1], dtype=np.float64),
        np.ascontiguousarray(gt_xy[:, 0], dtype=np.float64),
        np.ascontiguousarray(gt_xy[:, 1], dtype=np.float64),
        np.ascontiguousarray(role, dtype=np.int8),
        np.ascontiguousarray(gt_start, dtype=np.int64),
        np.ascontiguousarray(gt_end, dtype=np.int64),
        np.asarray(dist_ths, dtype=np.float64),
        np.asarray(levels, dtype=np.int64),
        NORM_MODE,
        status,
        match,
        dist,
    )
    return status, match, dist

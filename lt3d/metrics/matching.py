"""Greedy centre-distance matching, as nuscenes-devkit ``accumulate`` and the LT3D fork do it.

The matching loop is compiled with numba: it walks the predictions of one class in processing
order and, per prediction, the GT list of its sample. No Python object is made per box. The
distance is the devkit's ``np.linalg.norm`` of the 2-vector, with the same rounding as numpy's
on this machine (:mod:`lt3d.metrics.arith`).
"""

from __future__ import annotations

import numpy as np
from numba import njit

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

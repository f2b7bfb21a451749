"""Compiled (numba) passes over box arrays: row gathers and the prediction checks.

Each is one loop over the rows, where numpy would make a temporary array per operation.
The arithmetic is the same as the numpy expressions they replace (no fused multiply-add, same
operation order), so results are bit-identical.
"""

from __future__ import annotations

import numpy as np

from lt3d.io.submission import box_failures, box_passes
from lt3d.jit import njit
from lt3d.typing import NDArrayF64, NDArrayI64

#: The prediction checks of :func:`check_predictions`, in the order they are reported.
CHECKS = ("score", "translation", "size", "size_positive", "rotation", "rotation_norm",
          "velocity")


@njit(cache=True, nogil=True)
def _gather2(src: np.ndarray, idx: NDArrayI64, out: np.ndarray) -> None:  # pragma: no cover
    k = src.shape[1]
    for r in range(idx.shape[0]):
        s = idx[r]
        for j in range(k):
            out[r, j] = src[s, j]


@njit(cache=True, nogil=True)
def _gather1(src: np.ndarray, idx: NDArrayI64, out: np.ndarray) -> None:  # pragma: no cover
    for r in range(idx.shape[0]):
        out[r] = src[idx[r]]


def take_rows(a: np.ndarray, idx: NDArrayI64) -> np.ndarray:
    """``a[idx]`` for a 1-D or 2-D array (any strides), as a new C-contiguous array."""
    idx = np.ascontiguousarray(idx, dtype=np.int64)
    out = np.empty((idx.shape[0], *a.shape[1:]), dtype=a.dtype)
    if a.ndim == 2:
        _gather2(a, idx, out)
    else:
        _gather1(a, idx, out)
    return out


@njit(cache=True, nogil=True)
def _check(
    score: NDArrayF64,
    xyz: NDArrayF64,
    wlh: NDArrayF64,
    quat: NDArrayF64,
    vel: NDArrayF64,
    sample: NDArrayI64,
    ego_xyz: NDArrayF64,
    bad: NDArrayI64,
    ego: NDArrayF64,
) -> None:  # pragma: no cover - compiled
    n = score.shape[0]
    for c in range(bad.shape[0]):
        bad[c] = -1
    for i in range(n):
        if not box_passes(i, score, xyz, wlh, quat, vel):
            box_failures(i, score, xyz, wlh, quat, vel, bad)
        s = sample[i]
        dx = xyz[i, 0] - ego_xyz[s, 0]
        dy = xyz[i, 1] - ego_xyz[s, 1]
        ego[i] = np.sqrt(dx * dx + dy * dy)


def check_predictions(
    score: NDArrayF64,
    xyz: NDArrayF64,
    wlh: NDArrayF64,
    quat: NDArrayF64,
    vel: NDArrayF64,
    sample: NDArrayI64,
    ego_xyz: NDArrayF64,
) -> tuple[NDArrayI64, NDArrayF64]:
    """The checks of :data:`CHECKS` and the ego distances of predictions, in one pass.

    Returns the first failing row of each check (-1 if none) and the BEV distances to the ego
    of each box's sample (as :func:`lt3d.metrics.boxes.ego_distance`).
    """
    bad = np.empty(len(CHECKS), dtype=np.int64)
    ego = np.empty(score.shape[0])
    _check(score, xyz, wlh, quat, vel, np.ascontiguousarray(sample, dtype=np.int64),
           np.ascontiguousarray(ego_xyz, dtype=np.float64), bad, ego)
    return bad, ego


@njit(cache=True, nogil=True)
def gather_boxes(
    idx: NDArrayI64,
    i1: NDArrayI64, i2: NDArrayI64, i3: NDArrayI64, i4: NDArrayI64, i5: NDArrayI64,
    i6: NDArrayI64, f1: NDArrayF64, f2: NDArrayF64, v3: NDArrayF64, v3b: NDArrayF64,
    v4: NDArrayF64, v2: NDArrayF64,
    o1: NDArrayI64, o2: NDArrayI64, o3: NDArrayI64, o4: NDArrayI64, o5: NDArrayI64,
    o6: NDArrayI64, g1: NDArrayF64, g2: NDArrayF64, w3: NDArrayF64, w3b: NDArrayF64,
    w4: NDArrayF64, w2: NDArrayF64,
) -> None:  # pragma: no cover - compiled
    """Rows ``idx`` of the twelve box columns (``i*``, ``f*``, ``v*``) into ``o*``/``g*``/``w*``."""
    for r in range(idx.shape[0]):
        s = idx[r]
        o1[r] = i1[s]
        o2[r] = i2[s]
        o3[r] = i3[s]
        o4[r] = i4[s]
        o5[r] = i5[s]
        o6[r] = i6[s]
        g1[r] = f1[s]
        g2[r] = f2[s]
        for j in range(3):
            w3[r, j] = v3[s, j]
            w3b[r, j] = v3b[s, j]
        for j in range(4):
            w4[r, j] = v4[s, j]
        for j in range(2):
            w2[r, j] = v2[s, j]


@njit(cache=True, nogil=True)
def _bucket(cls: NDArrayI64, keep: np.ndarray, n_classes: int, out: NDArrayI64,
            rank: NDArrayI64, offsets: NDArrayI64) -> None:  # pragma: no cover - compiled
    counts = np.zeros(n_classes + 1, dtype=np.int64)
    for i in range(cls.shape[0]):
        if keep[i]:
            counts[cls[i] + 1] += 1
    for c in range(n_classes):
        counts[c + 1] += counts[c]
    for c in range(n_classes + 1):
        offsets[c] = counts[c]
    r = 0
    for i in range(cls.shape[0]):
        if keep[i]:
            c = cls[i]
            out[counts[c]] = i
            rank[counts[c]] = r
            counts[c] += 1
            r += 1


def rows_by_class(
    cls: NDArrayI64, keep: np.ndarray, n_classes: int
) -> tuple[NDArrayI64, NDArrayI64, NDArrayI64]:
    """Rows with ``keep`` set, grouped by class (ascending within a class).

    Returns the rows, their ranks among the kept rows (their rows in ``a[keep]``) and the class
    offsets: rows of class ``c`` are ``rows[offsets[c]:offsets[c + 1]]``. ``cls`` must be in
    ``[0, n_classes)`` where ``keep`` is set.
    """
    keep = np.ascontiguousarray(keep, dtype=np.bool_)
    m = int(np.count_nonzero(keep))
    out = np.empty(m, dtype=np.int64)
    rank = np.empty(m, dtype=np.int64)
    offsets = np.empty(n_classes + 1, dtype=np.int64)
    _bucket(np.ascontiguousarray(cls, dtype=np.int64), keep, n_classes, out, rank, offsets)
    return out, rank, offsets

"""One-pass compiled scans of Arrow columns: the cheap first look of ingestion's value checks.

Each scan answers whether a column *may* hold a value its check refuses; it never misses one
(it may flag a value the check then accepts, at a tolerance boundary). Only then does the check
run its SQL, which decides and names the record (:mod:`lt3d.io.ingest.load`).
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa

from lt3d.jit import njit

_VALUE = 0  # kinds of vector checks
_UNIT = 1
_POSITIVE = 2
_KINDS = {"finite": _VALUE, "unit": _UNIT, "positive": _POSITIVE}


@njit(cache=True, nogil=True)
def _vectors_suspect(
    off: np.ndarray, values: np.ndarray, valid: np.ndarray, n: int, kind: int, tol: float
) -> bool:  # pragma: no cover - compiled
    for r in range(off.shape[0] - 1):
        if valid.shape[0] and not valid[r]:
            continue  # a null list is no finding of this check
        s = off[r]
        if off[r + 1] - s != n:
            return True
        sq = 0.0
        for k in range(n):
            x = values[s + k]
            if not np.isfinite(x):
                return True
            if kind == _POSITIVE and x <= 0.0:
                return True
            sq += x * x
        if kind == _UNIT and abs(np.sqrt(sq) - 1.0) > tol:
            return True
    return False


def vectors_suspect(col: pa.Array, n: int, kind: str, tol: float) -> bool:
    """Whether a list<double> column may have a row the vector check refuses.

    Args:
        col: the column (one array).
        n: the length every (non-null) row must have.
        kind: ``finite``, ``unit`` (a quaternion whose norm is within ``tol`` of 1) or
            ``positive``; every kind also wants finite numbers.
        tol: for ``unit``: flag norms farther than this from 1 (give a little less than the
            check's tolerance: the SQL sums the squares in its own order).
    """
    if col.values.null_count:
        return True  # null elements: the SQL check decides
    off_type = np.int64 if pa.types.is_large_list(col.type) else np.int32
    off = np.frombuffer(col.buffers()[1], dtype=off_type)[col.offset : col.offset + len(col) + 1]
    values = np.asarray(col.values.to_numpy(zero_copy_only=False), dtype=np.float64)
    if col.null_count:
        valid = np.asarray(col.is_valid().to_numpy(zero_copy_only=False), dtype=np.bool_)
    else:
        valid = np.zeros(0, dtype=np.bool_)
    return bool(_vectors_suspect(off, values, valid, n, _KINDS[kind], tol))


@njit(cache=True, nogil=True)
def _paths_suspect(off: np.ndarray, data: np.ndarray) -> bool:  # pragma: no cover - compiled
    for r in range(off.shape[0] - 1):
        s, e = off[r], off[r + 1]
        if e == s or data[s] == 47:  # '' or '/...'
            return True
        for k in range(s, e):
            c = data[k]
            if c == 92 or c == 58:  # a backslash or ':'
                return True
            if c == 46 and k + 1 < e and data[k + 1] == 46:  # '..'
                return True
    return False


def paths_suspect(col: pa.Array) -> bool:
    r"""Whether a string column may hold a path the path check refuses.

    Flags ``''``, a leading ``/``, any ``\\``, ``:`` or ``..`` (what the check's patterns need);
    a null is no finding (the required-field check has refused it).
    """
    if col.null_count:
        col = col.drop_null()
    off_type = np.int64 if pa.types.is_large_string(col.type) else np.int32
    off = np.frombuffer(col.buffers()[1], dtype=off_type)[col.offset : col.offset + len(col) + 1]
    data = col.buffers()[2]
    raw = np.frombuffer(data, dtype=np.uint8) if data is not None else np.zeros(0, np.uint8)
    return bool(_paths_suspect(off, raw))

"""A streaming, columnar reader of nuScenes submission JSON.

A submission is one JSON object ``{"meta": {...}, "results": {sample_token: [box, ...]}}`` that
can be hundreds of MB. Parsing it into Python objects costs seconds and GBs; this reader instead

1. streams the file in blocks through a small compiled state machine (numba) that finds the
   ``results`` mapping, its keys, and each box object, and copies the box objects as one line
   each into an NDJSON buffer (newlines outside strings become spaces; the non-standard ``NaN``
   literal that Python's json writes becomes ``null``);
2. parses each NDJSON buffer with Arrow's multi-threaded JSON reader into columns.

Float parsing is Arrow's (correctly rounded), so values are bit-identical to Python's ``json``.
Anything the fast path cannot vouch for (malformed JSON, a type Arrow refuses) is re-read with
Python's ``json`` to give the exact error, or to convert the values the slow way.
"""

from __future__ import annotations

import io
import json
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.json as pj
from numba import njit

from lt3d.typing import NDArrayI64

BOX_SCHEMA = pa.schema(
    [
        ("translation", pa.list_(pa.float64())),
        ("size", pa.list_(pa.float64())),
        ("rotation", pa.list_(pa.float64())),
        ("velocity", pa.list_(pa.float64())),
        ("detection_name", pa.string()),
        ("detection_score", pa.float64()),
        ("attribute_name", pa.string()),
    ]
)

_BLOCK = 1 << 24  # 16 MiB of input per read
_FLUSH = 1 << 23  # parse the NDJSON buffer once it holds 8 MiB

# State vector indices.
_DEPTH, _INSTR, _ESC, _MODE, _RESNEXT, _SKIP, _NKEYS, _NBOX, _ERR, _KEYSTART, _META0, _META1 = (
    range(12)
)
# Modes.
_TOP, _RESULTS, _BOX = 0, 1, 2


class FastPathError(Exception):
    """The fast path cannot read this file; the caller falls back to Python's json."""


@njit(cache=True, nogil=True)
def _scan(
    buf: np.ndarray,
    n: int,
    base: int,
    st: np.ndarray,
    out: np.ndarray,
    out_len: int,
    box_key: np.ndarray,
    keys: np.ndarray,
    key_len: np.ndarray,
    word: np.ndarray,
) -> tuple[int, int]:
    """Consume ``buf[:n]``; return (bytes consumed, new out_len). Stops early to flush."""
    i = 0
    while i < n:
        mode = st[_MODE]
        if mode == _BOX and st[_SKIP] == 0:
            # Fast runs: copy plain bytes of a box until a byte that needs the state machine.
            if st[_INSTR] == 1:
                while i < n:
                    c = buf[i]
                    if c == 34 or c == 92 or st[_ESC] == 1:
                        break
                    out[out_len] = c
                    out_len += 1
                    i += 1
            else:
                while i < n:
                    c = buf[i]
                    if c == 32:
                        i += 1
                        continue
                    if (c == 34 or c == 123 or c == 125 or c == 91 or c == 93 or c == 78
                            or c == 10 or c == 13 or c == 9):
                        break
                    out[out_len] = c
                    out_len += 1
                    i += 1
            if i >= n:
                break
        c = buf[i]
        if st[_SKIP] > 0:
            st[_SKIP] -= 1
            i += 1
            continue
        if st[_INSTR] == 1:
            d = st[_DEPTH]
            if mode == _BOX:
                out[out_len] = c
                out_len += 1
            closing = c == 34 and st[_ESC] == 0
            if not closing:
                if mode == _RESULTS and d == 2:
                    if key_len[0] >= keys.shape[0]:
                        st[_ERR] = 5
                        return i, out_len
                    keys[key_len[0]] = c
                    key_len[0] += 1
                elif mode == _TOP and d == 1 and word[0] < 15:
                    word[1 + word[0]] = c
                    word[0] += 1
            if st[_ESC] == 1:
                st[_ESC] = 0
            elif c == 92:
                st[_ESC] = 1
            elif closing:
                st[_INSTR] = 0
                if mode == _RESULTS and d == 2:
                    st[_NKEYS] += 1
                    if st[_NKEYS] >= key_len.shape[0]:
                        st[_ERR] = 5
                        return i, out_len
                    key_len[st[_NKEYS]] = key_len[0]
                elif mode == _TOP and d == 1:
                    r = word[0] == 7
                    if r:
                        ref = (114, 101, 115, 117, 108, 116, 115)
                        for j in range(7):
                            if word[1 + j] != ref[j]:
                                r = False
                    m = word[0] == 4
                    if m:
                        refm = (109, 101, 116, 97)
                        for j in range(4):
                            if word[1 + j] != refm[j]:
                                m = False
                    st[_RESNEXT] = 1 if r else (2 if m else 0)
            i += 1
            continue
        if out_len > out.shape[0] - 16:
            st[_ERR] = 4
            return i, out_len
        if mode == _RESULTS and c != 32 and c != 10 and c != 13 and c != 9:
            d = st[_DEPTH]
            if d == 2 and not (c == 58 or c == 44 or c == 34 or c == 91 or c == 125):
                st[_ERR] = 3  # a sample's value is not a list
                return i, out_len
            if d == 3 and not (c == 44 or c == 123 or c == 93):
                st[_ERR] = 3  # a list element is not a box object
                return i, out_len
        # outside strings
        if c == 34:
            st[_INSTR] = 1
            if mode == _BOX:
                out[out_len] = c
                out_len += 1
            elif mode == _TOP and st[_DEPTH] == 1:
                word[0] = 0
        elif c == 123 or c == 91:  # { [
            d = st[_DEPTH]
            if mode == _TOP and d == 1 and st[_RESNEXT] == 1:
                if c == 91:
                    st[_ERR] = 2  # results is a list
                    return i, out_len
                mode = _RESULTS
                st[_MODE] = _RESULTS
            elif mode == _TOP and d == 1 and st[_RESNEXT] == 2 and st[_META0] < 0:
                st[_META0] = base + i
            elif mode == _RESULTS and d == 3 and c == 123:
                mode = _BOX
                st[_MODE] = _BOX
                box_key[st[_NBOX]] = st[_NKEYS] - 1
            if mode == _BOX:
                out[out_len] = c
                out_len += 1
            st[_DEPTH] = d + 1
        elif c == 125 or c == 93:  # } ]
            d = st[_DEPTH] - 1
            st[_DEPTH] = d
            if d < 0:
                st[_ERR] = 1
                return i, out_len
            if mode == _BOX:
                out[out_len] = c
                out_len += 1
                if d == 3:
                    out[out_len] = 10
                    out_len += 1
                    st[_NBOX] += 1
                    st[_MODE] = _RESULTS
                    if out_len > _FLUSH or st[_NBOX] >= box_key.shape[0]:
                        return i + 1, out_len
            elif mode == _RESULTS and d == 1:
                st[_MODE] = _TOP
                st[_RESNEXT] = 0
            elif mode == _TOP and d == 1 and st[_META0] >= 0 and st[_META1] < 0:
                st[_META1] = base + i + 1
        elif mode == _BOX:
            if c == 78:  # N(aN) -> null
                out[out_len] = 110
                out[out_len + 1] = 117
                out[out_len + 2] = 108
                out[out_len + 3] = 108
                out_len += 4
                st[_SKIP] = 2
            elif c == 10 or c == 13 or c == 9 or c == 32:
                pass
            else:
                out[out_len] = c
                out_len += 1
        elif c == 44 and mode == _TOP and st[_DEPTH] == 1:
            st[_RESNEXT] = 0
        i += 1
    return i, out_len


def _parse_ndjson(data: bytes) -> pa.Table:
    try:
        t = pj.read_json(
            io.BytesIO(data),
            read_options=pj.ReadOptions(block_size=1 << 23),
            parse_options=pj.ParseOptions(
                explicit_schema=BOX_SCHEMA, unexpected_field_behavior="ignore"
            ),
        )
    except (pa.ArrowInvalid, pa.ArrowTypeError) as exc:
        raise FastPathError(str(exc)) from None
    return t.select(BOX_SCHEMA.names)


@dataclass(frozen=True)
class RawSubmission:
    """Columns of a submission, in file order.

    Attributes:
        meta: the ``meta`` value (``None`` if absent).
        has_results: whether a ``results`` mapping was found.
        sample_keys: the ``results`` keys, in file order.
        box_sample: (N,) index into ``sample_keys`` of each box.
        boxes: the box columns (:data:`BOX_SCHEMA`), one row per box.
    """

    meta: Any
    has_results: bool
    sample_keys: list[str]
    box_sample: NDArrayI64
    boxes: pa.Table


def read_submission_columns(path: str | Path) -> RawSubmission:
    """Read a submission file into columns (see the module docstring).

    Raises:
        FastPathError: the file is not readable by the fast path (malformed JSON, ``results``
            not a mapping, values Arrow refuses). The caller re-reads it with Python's json.
        OSError: the file cannot be read.
    """
    path = Path(path)
    size = path.stat().st_size
    st = np.zeros(12, dtype=np.int64)
    st[_META0] = -1
    st[_META1] = -1
    out = np.empty(_FLUSH + _BLOCK * 2 + 64, dtype=np.uint8)
    box_cap = 1 << 16
    box_key = np.empty(box_cap, dtype=np.int64)
    keys = np.empty(min(max(1024, size), 1 << 26), dtype=np.uint8)
    key_len = np.zeros(min(max(1024, size // 6 + 2), 1 << 21), dtype=np.int64)
    word = np.zeros(16, dtype=np.int64)
    tables: list[pa.Table] = []
    sample_parts: list[NDArrayI64] = []
    base = 0
    out_len = 0

    pending: list[tuple[Future[pa.Table], NDArrayI64, int]] = []
    pool = ThreadPoolExecutor(max_workers=1)

    def flush() -> None:
        # Hand the NDJSON buffer to the parser thread; the scan goes on meanwhile.
        nonlocal out_len
        nb = int(st[_NBOX])
        if out_len == 0 and nb == 0:
            return
        data = out[:out_len].tobytes()
        pending.append((pool.submit(_parse_ndjson, data), box_key[:nb].copy(), nb))
        st[_NBOX] = 0
        out_len = 0

    with path.open("rb") as f:
        buf = np.empty(_BLOCK, dtype=np.uint8)
        while True:
            n = f.readinto(memoryview(buf))  # type: ignore[arg-type]
            if not n:
                break
            pos = 0
            while pos < n:
                used, out_len = _scan(
                    buf[pos:n],
                    n - pos,
                    base + pos,
                    st,
                    out,
                    out_len,
                    box_key,
                    keys,
                    key_len,
                    word,
                )
                if st[_ERR]:
                    raise FastPathError(f"structure error {int(st[_ERR])}")
                pos += used
                if pos < n:
                    flush()
            base += n
    flush()
    try:
        for fut, keys_of_boxes, nb in pending:
            t = fut.result()
            if t.num_rows != nb:
                raise FastPathError(f"expected {nb} boxes, parsed {t.num_rows}")
            tables.append(t)
            sample_parts.append(keys_of_boxes)
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
    if st[_DEPTH] != 0 or st[_INSTR] != 0:
        raise FastPathError("unbalanced JSON")
    nkeys = int(st[_NKEYS])
    raw = keys[: key_len[nkeys]].tobytes() if nkeys else b""
    sample_keys = []
    prev = 0
    for k in range(1, nkeys + 1):
        end = int(key_len[k])
        piece = raw[prev:end]
        sample_keys.append(
            piece.decode() if b"\\" not in piece else json.loads(b'"' + piece + b'"')
        )
        prev = end
    meta: Any = None
    if st[_META0] >= 0 and st[_META1] > st[_META0]:
        with path.open("rb") as f:
            f.seek(int(st[_META0]))
            try:
                meta = json.loads(f.read(int(st[_META1] - st[_META0])))
            except json.JSONDecodeError as exc:
                raise FastPathError(f"meta: {exc}") from None
    boxes = pa.concat_tables(tables) if tables else BOX_SCHEMA.empty_table()
    box_sample = np.concatenate(sample_parts) if sample_parts else np.zeros(0, dtype=np.int64)
    has_results = nkeys > 0 or _has_empty_results(path)
    return RawSubmission(meta, has_results, sample_keys, box_sample.astype(np.int64), boxes)


def _has_empty_results(path: Path) -> bool:
    """Whether a submission with no sample key still has a ``results`` mapping (slow, rare)."""
    raise FastPathError(f"{path}: no sample in results; re-read with json")

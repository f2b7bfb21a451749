"""A streaming, columnar reader of nuScenes submission JSON.

A submission is one JSON object ``{"meta": {...}, "results": {sample_token: [box, ...]}}`` that
can be hundreds of MB. Parsing it into Python objects costs seconds and GBs; this reader instead

1. streams the file in blocks through a small compiled state machine (numba) that finds the
   ``results`` mapping, its keys, and each box object, and copies the box objects as one compact
   line each (whitespace outside strings dropped; the non-standard ``NaN`` literal that Python's
   json writes becomes ``null``);
2. on two worker threads, transcodes those lines to CSV rows of fixed columns
   (:data:`CSV_COLUMNS`, another compiled pass) and parses them with Arrow's CSV reader.

Float parsing is Arrow's (correctly rounded), so values are bit-identical to Python's ``json``.
Anything the fast path cannot vouch for (malformed JSON, a missing field, a string score, a type
Arrow refuses) is re-read with Python's ``json`` to give the exact error or the devkit's value.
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
from numba import njit

from lt3d.typing import NDArrayI64

_BLOCK = 1 << 23  # 8 MiB of input per read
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
                    if (
                        c == 34
                        or c == 123
                        or c == 125
                        or c == 91
                        or c == 93
                        or c == 78
                        or c == 10
                        or c == 13
                        or c == 9
                    ):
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


# CSV columns the compact box lines are transcoded to (see :func:`_to_csv`).
CSV_COLUMNS = (
    "sample",
    "tx",
    "ty",
    "tz",
    "w",
    "l",
    "h",
    "qw",
    "qx",
    "qy",
    "qz",
    "vx",
    "vy",
    "score",
    "detection_name",
    "attribute_name",
)
_FIELD_NAMES = (
    "translation",
    "size",
    "rotation",
    "velocity",
    "detection_score",
    "detection_name",
    "attribute_name",
)
_FIELD_LEN = np.array([3, 3, 4, 2, 1, 0, 0], dtype=np.int64)
_FIELD_SLOT = np.array([0, 3, 6, 10, 12, 13, 14], dtype=np.int64)
_NAMES_BLOB = np.frombuffer("".join(_FIELD_NAMES).encode(), dtype=np.uint8).copy()
_NAMES_OFF = np.cumsum([0, *[len(n) for n in _FIELD_NAMES]]).astype(np.int64)


@njit(cache=True, nogil=True)
def _is_num(c: int) -> bool:  # pragma: no cover - compiled
    return (48 <= c <= 57) or c == 45 or c == 43 or c == 46 or c == 101 or c == 69


@njit(cache=True, nogil=True)
def _skip_value(b: np.ndarray, pos: int, n: int) -> int:  # pragma: no cover - compiled
    """Index after the JSON value starting at ``pos`` (compact input, no whitespace)."""
    depth = 0
    instr = False
    esc = False
    while pos < n:
        c = b[pos]
        if instr:
            if esc:
                esc = False
            elif c == 92:
                esc = True
            elif c == 34:
                instr = False
                if depth == 0:
                    return pos + 1
        elif c == 34:
            instr = True
        elif c == 91 or c == 123:
            depth += 1
        elif c == 93 or c == 125:
            if depth == 0:
                return pos
            depth -= 1
            if depth == 0:
                return pos + 1
        elif c == 44 and depth == 0:
            return pos
        pos += 1
    return -1


@njit(cache=True, nogil=True)
def _to_csv(
    b: np.ndarray,
    n: int,
    box_key: np.ndarray,
    out: np.ndarray,
    names_blob: np.ndarray,
    names_off: np.ndarray,
    field_len: np.ndarray,
    field_slot: np.ndarray,
) -> tuple[int, int]:
    """Compact box lines -> CSV rows (``CSV_COLUMNS``). Returns (bytes written, error code)."""
    pos = 0
    o = 0
    box = 0
    starts = np.empty(15, dtype=np.int64)
    ends = np.empty(15, dtype=np.int64)
    counts = np.empty(7, dtype=np.int64)
    while pos < n:
        if b[pos] != 123:
            return o, 10
        pos += 1
        for k in range(15):
            starts[k] = -1
        for k in range(7):
            counts[k] = 0
        while True:
            if pos >= n:
                return o, 11
            c = b[pos]
            if c == 125:
                pos += 1
                break
            if c == 44:
                pos += 1
                continue
            if c != 34:
                return o, 12
            ks = pos + 1
            ke = ks
            bs = False
            while ke < n and b[ke] != 34:
                if b[ke] == 92:
                    bs = True
                    ke += 1
                ke += 1
            pos = ke + 1
            if pos >= n or b[pos] != 58:
                return o, 13
            pos += 1
            fid = 7
            if not bs:
                klen = ke - ks
                for f in range(7):
                    if names_off[f + 1] - names_off[f] == klen:
                        same = True
                        for j in range(klen):
                            if b[ks + j] != names_blob[names_off[f] + j]:
                                same = False
                                break
                        if same:
                            fid = f
                            break
            if fid <= 3:
                if b[pos] != 91:
                    return o, 14
                pos += 1
                cnt = 0
                while True:
                    c = b[pos]
                    if c == 93:
                        pos += 1
                        break
                    if c == 44:
                        pos += 1
                        continue
                    ts = pos
                    while pos < n and b[pos] != 44 and b[pos] != 93:
                        c = b[pos]
                        if not _is_num(c) and not (
                            pos - ts < 4 and (c == 110 or c == 117 or c == 108)
                        ):
                            return o, 15
                        pos += 1
                    if cnt < field_len[fid]:
                        starts[field_slot[fid] + cnt] = ts
                        ends[field_slot[fid] + cnt] = pos
                    cnt += 1
                if cnt != field_len[fid]:
                    return o, 16
                counts[fid] = cnt
            elif fid == 4:
                ts = pos
                while pos < n and b[pos] != 44 and b[pos] != 125:
                    if not _is_num(b[pos]):
                        return o, 17  # a string, null or other: the exact reader decides
                    pos += 1
                starts[12] = ts
                ends[12] = pos
                counts[4] = 1
            elif fid == 5 or fid == 6:
                if b[pos] != 34:
                    return o, 18
                ts = pos + 1
                pos = ts
                while pos < n and b[pos] != 34:
                    if b[pos] == 92 or b[pos] == 44:
                        return o, 19
                    pos += 1
                starts[field_slot[fid]] = ts
                ends[field_slot[fid]] = pos
                pos += 1
                counts[fid] = 1
            else:
                pos = _skip_value(b, pos, n)
                if pos < 0:
                    return o, 20
        if pos < n and b[pos] == 10:
            pos += 1
        for f in range(6):
            if counts[f] == 0:
                return o, 21  # a field is missing: the exact reader decides
        # sample index
        v = box_key[box]
        if v == 0:
            out[o] = 48
            o += 1
        else:
            digits = 0
            t = v
            while t > 0:
                digits += 1
                t //= 10
            for j in range(digits - 1, -1, -1):
                out[o + j] = 48 + v % 10
                v //= 10
            o += digits
        for k in range(15):
            out[o] = 44
            o += 1
            if starts[k] >= 0:
                if not (k < 12 and b[starts[k]] == 110):  # null -> empty (NaN)
                    for j in range(starts[k], ends[k]):
                        out[o] = b[j]
                        o += 1
        out[o] = 10
        o += 1
        box += 1
    return o, 0


def _transcode_and_parse(lines: np.ndarray, box_key: np.ndarray) -> pa.Table:
    csv = np.empty(lines.shape[0] + box_key.shape[0] * 24 + 64, dtype=np.uint8)
    n_csv, err = _to_csv(
        lines, lines.shape[0], box_key, csv, _NAMES_BLOB, _NAMES_OFF, _FIELD_LEN, _FIELD_SLOT
    )
    if err:
        raise FastPathError(f"box layout the fast path does not take (code {err})")
    return _parse_csv(csv[:n_csv].tobytes())


def _parse_csv(data: bytes) -> pa.Table:
    import pyarrow.csv as pc_csv

    types = {c: pa.float64() for c in CSV_COLUMNS[1:14]}
    names = pa.dictionary(pa.int32(), pa.string())
    types.update({"sample": pa.int64(), "detection_name": names, "attribute_name": names})
    try:
        return pc_csv.read_csv(
            io.BytesIO(data),
            read_options=pc_csv.ReadOptions(column_names=list(CSV_COLUMNS), block_size=1 << 22),
            parse_options=pc_csv.ParseOptions(
                quote_char=False, escape_char=False, double_quote=False
            ),
            convert_options=pc_csv.ConvertOptions(
                column_types=types, null_values=[""], strings_can_be_null=False
            ),
        )
    except (pa.ArrowInvalid, pa.ArrowTypeError) as exc:
        raise FastPathError(str(exc)) from None


@dataclass(frozen=True)
class RawSubmission:
    """Columns of a submission, in file order.

    Attributes:
        meta: the ``meta`` value (``None`` if absent).
        has_results: whether a ``results`` mapping was found.
        sample_keys: the ``results`` keys, in file order.
        box_sample: (N,) index into ``sample_keys`` of each box.
        boxes: the box columns (:data:`CSV_COLUMNS`), one row per box.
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
    pool = ThreadPoolExecutor(max_workers=2)

    def flush() -> None:
        # Hand the compact box lines to the worker (CSV transcoding and Arrow parsing); the
        # scan goes on meanwhile (two workers). At most two buffers wait: bounded memory.
        nonlocal out_len
        nb = int(st[_NBOX])
        if out_len == 0 and nb == 0:
            return
        while len(pending) - len(tables) >= 2:
            fut, _, _ = pending[len(tables)]
            tables.append(fut.result())
        keys_of_boxes = box_key[:nb].copy()
        pending.append(
            (
                pool.submit(_transcode_and_parse, out[:out_len].copy(), keys_of_boxes),
                keys_of_boxes,
                nb,
            )
        )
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
        for i, (fut, keys_of_boxes, nb) in enumerate(pending):
            t = tables[i] if i < len(tables) else fut.result()
            if t.num_rows != nb:
                raise FastPathError(f"expected {nb} boxes, parsed {t.num_rows}")
            if i >= len(tables):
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
    boxes = pa.concat_tables(tables) if tables else _empty_csv_table()
    box_sample = np.concatenate(sample_parts) if sample_parts else np.zeros(0, dtype=np.int64)
    has_results = nkeys > 0 or _has_empty_results(path)
    return RawSubmission(meta, has_results, sample_keys, box_sample.astype(np.int64), boxes)


def _empty_csv_table() -> pa.Table:
    fields = [pa.field("sample", pa.int64())]
    fields += [pa.field(c, pa.float64()) for c in CSV_COLUMNS[1:14]]
    names = pa.dictionary(pa.int32(), pa.string())
    fields += [pa.field("detection_name", names), pa.field("attribute_name", names)]
    return pa.schema(fields).empty_table()


def _has_empty_results(path: Path) -> bool:
    """Whether a submission with no sample key still has a ``results`` mapping (slow, rare)."""
    raise FastPathError(f"{path}: no sample in results; re-read with json")

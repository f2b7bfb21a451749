"""A one-pass, columnar parser of nuScenes submission JSON (the fast path of the reader).

This module parses; the rules a submission must follow, and the exact reader that applies them
to the files this parser cannot vouch for, are :mod:`lt3d.io.submission`, the one reader that
evaluation and import use.

A submission is one JSON object ``{"meta": {...}, "results": {sample_token: [box, ...]}}`` that
can be hundreds of MB. Parsing it into Python objects costs seconds and GBs; this reader instead
maps the file and walks its bytes once with a compiled (numba) parser that validates the JSON
grammar and writes every box straight into preallocated arrays: the numbers parsed to doubles
(:mod:`lt3d.io.jsonparse.floatparse`: correctly rounded, the same double as Python's ``float()``),
the class and attribute names interned to small integer codes. No intermediate text, no Python
object per box.

Memory stays bounded: the parser pauses every few MiB at a box boundary, and the pages of the
mapping already consumed are released (``MADV_DONTNEED``); the output arrays are allocated for
an upper bound of the box count, but only the pages written become resident.

A large file (from 64 MiB) is parsed in segments, one thread each (the compiled parser releases
the GIL), up to the CPUs available: each segment after the first starts at what looks like a
sample key of ``results``, and is kept only if the segment before it, parsing the true document,
stops exactly there in that state; the join renumbers rows, keys and names as one run does.
Whatever the cuts, the arrays (and whether the file is refused) are those of one run from the
start (:func:`_read_arrays`).

Values as Python's ``json`` + ``float()`` see them: ``NaN``/``Infinity`` literals, integers
(``-0`` is ``0.0``); a ``null`` in a vector is NaN and counted (:attr:`SubmissionArrays.nulls`:
the reader's rules refuse it, naming the box). The rare boxes with a number the fast algorithm
cannot round with certainty (more than 19 significant digits, subnormals, overflow,
near-halfway cases) are re-read exactly: the box's own text with Python's ``json``, while its
pages are still mapped.

A box's own ``sample_token`` (optional) is compared with its ``results`` key as it is parsed; a
box whose ``sample_token`` differs (the devkit would match it against that other sample's GT) is
left to the exact reader, which refuses it naming the box.

Anything the fast path cannot vouch for (malformed JSON, a missing field, a string score, an
escaped or non-ASCII field name, an escaped top-level key, ``meta`` twice, a string outside
``meta`` that is not ASCII, a ``sample_token`` that is not the results key, ...) raises
:class:`FastPathError`; the caller re-reads the file with Python's ``json``, which gives the
exact error or the devkit's value.

The parser is a state machine with one compiled function per state (``_document``,
``_top_key``, ``_after_top_value``, ``_results_key``, ``_in_list``, ``_after_box``,
``_after_list``), called from the loop of ``_parse``; a box is parsed by ``_box``, its fields by
``_vector``, ``_name`` and ``_own_token``. They are inlined into ``_parse`` and take the
buffers' addresses, not arrays, so the split costs nothing. The fuzz tests check that whatever
this reader accepts, Python's ``json`` reads the same values from the file.
"""

from __future__ import annotations

import json
import mmap
import os
import re
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from lt3d.io.jsonparse.floatparse import (
    EXACT_NEEDED,
    INVALID,
    OK,
    load_i32,
    load_i64,
    load_u8,
    load_u64,
    parse_number,
    store_f64,
    store_i32,
    store_i64,
    table_addresses,
)
from lt3d.jit import njit
from lt3d.typing import NDArrayF64, NDArrayI32, NDArrayI64

#: Box columns of :attr:`RawSubmission.boxes` (the CSV layout of earlier versions).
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

_PAUSE = 1 << 24  # bytes of input between pauses (the pages behind are released)
_MIN_BOX_BYTES = 100  # no box object is shorter: the box count is at most size / this
_KEY_CAP = 1 << 14  # initial capacity of the key list (grown when full)
_EXACT_CAP = 1 << 10  # boxes with a number to convert exactly, between two pauses

# State vector indices.
(_STATE, _FIRST, _POS, _NBOX, _NKEYS, _META0, _META1, _NRES, _NFB, _ERRPOS, _NNAMES, _NNULL,
 _CAP_BOXES, _CAP_KEYS, _CAP_EXACT, _CAP_NAMES) = range(16)
_NSTATE = 16
# Parser states (the points where it can pause and resume).
_S_DOC, _S_TOP_KEY, _S_TOP_NEXT, _S_RES_KEY, _S_LIST, _S_LIST_NEXT, _S_RES_NEXT, _S_END = range(8)
# Return codes (negative: the fast path gives up, see _MESSAGES).
_DONE, _PAUSED, _FULL_BOXES, _FULL_KEYS, _FULL_EXACT = range(5)
# Field ids of a box; the numbers of a box are stored in this order (13 columns).
_F_TRANS, _F_SIZE, _F_ROT, _F_VEL, _F_SCORE, _F_NAME, _F_ATTR, _F_OTHER, _F_TOKEN = range(9)
_REQUIRED = (1 << _F_TRANS) | (1 << _F_SIZE) | (1 << _F_ROT) | (1 << _F_VEL)
_REQUIRED |= (1 << _F_SCORE) | (1 << _F_NAME)
_NCOL = 13
_MAX_NAMES = 64
_MAX_NAME_LEN = 64
_HASH_SIZE = 256


def _word(text: str, last: bool = False) -> np.uint64:
    """The first (or last) 8 bytes of ``text`` as a little-endian uint64 (zero-padded)."""
    b = text.encode()
    b = b[-8:] if last else b[:8]
    return np.uint64(int.from_bytes(b.ljust(8, b"\0"), "little"))


_W_TRANS, _W_TRANS_END = _word("translation"), _word("translation", True)
_W_SIZE = _word("size")
_W_ROT, _W_VEL = _word("rotation"), _word("velocity")
_W_DET, _W_SCORE_END, _W_NAME_END = (
    _word("detection"), _word("detection_score", True), _word("detection_name", True)
)
_W_ATTR, _W_ATTR_END = _word("attribute_name"), _word("attribute_name", True)
_W_TOKEN, _W_TOKEN_END = _word("sample_token"), _word("sample_token", True)
_W_INF = _word("Infinity")
_M32 = np.uint64(0xFFFFFFFF)
_X01 = np.uint64(0x0101010101010101)
_X20 = np.uint64(0x2020202020202020)
_X22 = np.uint64(0x2222222222222222)
_X5C = np.uint64(0x5C5C5C5C5C5C5C5C)
_X80 = np.uint64(0x8080808080808080)
_FNV_BASIS = 2166136261
_NULL = 2  # status of _number for a null (a vector element read as NaN)

_MESSAGES = {
    -1: "malformed JSON",
    -2: "results is not a mapping of sample tokens to box lists",
    -3: "a box is not an object",
    -4: "a box field name is escaped or not ASCII",
    -5: "a box field has a type or shape the fast path does not take",
    -6: "a box lacks a field (the exact reader applies the devkit's rule)",
    -7: "a box repeats a field",
    -8: "a name is escaped, not ASCII or too long, or there are too many distinct names",
    -9: "a string outside meta is not ASCII",
    -10: "nesting too deep",
    -11: "results appears twice",
    -12: "a box's sample_token is not its results key (or not a plain string)",
    -13: "meta appears twice",
    -14: "a top-level key is escaped (it could spell meta or results)",
}


class FastPathError(Exception):
    """The fast path cannot read this file; the caller falls back to Python's json."""


@njit(cache=True, nogil=True, inline="always")
def _b(a: int, i: int, n: int) -> int:  # pragma: no cover - compiled
    """The byte at ``a + i``, 0 past the end."""
    return load_u8(a, i) if i < n else 0


@njit(cache=True, nogil=True, inline="always")
def _ws(a: int, i: int, n: int) -> int:  # pragma: no cover - compiled
    while i < n:
        c = load_u8(a, i)
        if c == 32 or c == 10 or c == 13 or c == 9:
            i += 1
        else:
            break
    return i


@njit(cache=True, nogil=True)
def _string(a: int, i: int, n: int) -> tuple[int, int]:  # pragma: no cover - compiled
    """Scan the string whose quote is at ``a + i``: (index after it, flags); (-1, 0) if invalid.

    Flags: 1 it has (valid) escapes, 2 it has non-ASCII bytes.
    """
    i += 1
    flags = 0
    while True:
        # Eight bytes at a time while none is a quote, a backslash, a control or non-ASCII byte.
        while i + 8 <= n:
            v = load_u64(a, i)
            x1 = v ^ _X22
            x2 = v ^ _X5C
            hit = ((x1 - _X01) & ~x1) | ((x2 - _X01) & ~x2) | ((v - _X20) & ~v) | v
            if hit & _X80:
                break
            i += 8
        if i >= n:
            return -1, 0
        c = load_u8(a, i)
        if c == 34:
            return i + 1, flags
        if c == 92:
            flags |= 1
            e = _b(a, i + 1, n)
            if e == 117:  # \uXXXX
                if i + 6 > n:
                    return -1, 0
                for k in range(2, 6):
                    h = load_u8(a, i + k)
                    if not ((48 <= h <= 57) or (65 <= h <= 70) or (97 <= h <= 102)):
                        return -1, 0
                i += 6
                continue
            if not (
                e == 34 or e == 92 or e == 47 or e == 98 or e == 102 or e == 110 or e == 114
                or e == 116
            ):
                return -1, 0
            i += 2
            continue
        if c < 32:
            return -1, 0
        if c >= 128:
            flags |= 2
        i += 1


@njit(cache=True, nogil=True)
def _literal(a: int, i: int, n: int) -> tuple[int, float]:  # pragma: no cover - compiled
    """``NaN``, ``Infinity`` or ``-Infinity`` at ``a + i`` (Python's json extensions)."""
    if _b(a, i, n) == 78:
        if _b(a, i + 1, n) == 97 and _b(a, i + 2, n) == 78:
            return i + 3, np.nan
        return -1, 0.0
    neg = _b(a, i, n) == 45
    j = i + 1 if neg else i
    if j + 8 > n or load_u64(a, j) != _W_INF:
        return -1, 0.0
    return j + 8, (-np.inf if neg else np.inf)


@njit(cache=True, nogil=True)
def _number(
    a: int, i: int, n: int, tab: int, p10: int, null_ok: bool
) -> tuple[int, int, float]:  # pragma: no cover - compiled
    """A number, ``NaN``/``Infinity``/``-Infinity`` (and ``null`` as NaN if ``null_ok``).

    Returns (index after it, status, value); status as :func:`parse_number`, ``_NULL`` for a
    ``null`` (value NaN), or -5 for a value of another type.
    """
    c = _b(a, i, n)
    if c == 78 or c == 73 or (c == 45 and _b(a, i + 1, n) == 73):
        j, v = _literal(a, i, n)
        return j, (OK if j >= 0 else INVALID), v
    if c == 110:
        if (
            null_ok and _b(a, i + 1, n) == 117 and _b(a, i + 2, n) == 108
            and _b(a, i + 3, n) == 108
        ):
            return i + 4, _NULL, np.nan
        return i, -5, 0.0
    if not (c == 45 or 48 <= c <= 57):
        return i, -5, 0.0
    return parse_number(a, i, n, tab, p10)


@njit(cache=True, nogil=True)
def _skip_value(
    a: int, i: int, n: int, tab: int, p10: int, allow_utf8: bool
) -> int:  # pragma: no cover - compiled
    """Index after the (validated) JSON value at ``a + i``, or a negative error code."""
    depth = 0
    objects = 0  # bit d: the container at depth d is an object
    while True:
        # A value starts here.
        i = _ws(a, i, n)
        c = _b(a, i, n)
        opened = False
        if c == 123 or c == 91:
            j = _ws(a, i + 1, n)
            if _b(a, j, n) == (125 if c == 123 else 93):
                i = j + 1
            else:
                if depth >= 62:
                    return -10
                if c == 123:
                    objects |= 1 << depth
                else:
                    objects &= ~(1 << depth)
                depth += 1
                i = j
                opened = True
                if c == 123:
                    if _b(a, i, n) != 34:
                        return -1
                    i, fl = _string(a, i, n)
                    if i < 0:
                        return -1
                    if fl & 2 and not allow_utf8:
                        return -9
                    i = _ws(a, i, n)
                    if _b(a, i, n) != 58:
                        return -1
                    i += 1
        elif c == 34:
            i, fl = _string(a, i, n)
            if i < 0:
                return -1
            if fl & 2 and not allow_utf8:
                return -9
        elif c == 116:  # true
            if not (_b(a, i + 1, n) == 114 and _b(a, i + 2, n) == 117 and _b(a, i + 3, n) == 101):
                return -1
            i += 4
        elif c == 102:  # false
            if not (
                _b(a, i + 1, n) == 97 and _b(a, i + 2, n) == 108 and _b(a, i + 3, n) == 115
                and _b(a, i + 4, n) == 101
            ):
                return -1
            i += 5
        else:
            i, st, _ = _number(a, i, n, tab, p10, True)
            if st < 0:
                return -1
        if opened:
            continue
        # After a value: close containers, or go on to the next element.
        while True:
            if depth == 0:
                return i
            i = _ws(a, i, n)
            c = _b(a, i, n)
            is_obj = (objects >> (depth - 1)) & 1
            if c == 44:
                i += 1
                if is_obj:
                    i = _ws(a, i, n)
                    if _b(a, i, n) != 34:
                        return -1
                    i, fl = _string(a, i, n)
                    if i < 0:
                        return -1
                    if fl & 2 and not allow_utf8:
                        return -9
                    i = _ws(a, i, n)
                    if _b(a, i, n) != 58:
                        return -1
                    i += 1
                break
            if (is_obj and c == 125) or (not is_obj and c == 93):
                i += 1
                depth -= 1
                continue
            return -1


@njit(cache=True, nogil=True)
def _field_id(a: int, s: int, e: int, n: int) -> int:  # pragma: no cover - compiled
    """Which box field the key ``a[s:e]`` names (``_F_OTHER`` for any other key)."""
    ln = e - s
    if ln == 4:
        if s + 8 <= n and (load_u64(a, s) & _M32) == _W_SIZE:
            return _F_SIZE
        return _F_OTHER
    if ln < 8:
        return _F_OTHER
    first = load_u64(a, s)
    last = load_u64(a, e - 8)
    if ln == 11:
        return _F_TRANS if first == _W_TRANS and last == _W_TRANS_END else _F_OTHER
    if ln == 8:
        if first == _W_ROT:
            return _F_ROT
        return _F_VEL if first == _W_VEL else _F_OTHER
    if ln == 15:
        return _F_SCORE if first == _W_DET and last == _W_SCORE_END else _F_OTHER
    if ln == 12:
        return _F_TOKEN if first == _W_TOKEN and last == _W_TOKEN_END else _F_OTHER
    if ln == 14:
        if first == _W_DET and last == _W_NAME_END:
            return _F_NAME
        return _F_ATTR if first == _W_ATTR and last == _W_ATTR_END else _F_OTHER
    return _F_OTHER


@njit(cache=True, nogil=True)
def _hash(a: int, s: int, e: int) -> int:  # pragma: no cover - compiled
    h = _FNV_BASIS
    for k in range(s, e):
        h = ((h ^ load_u8(a, k)) * 16777619) & 0xFFFFFFFF
    return h


@njit(cache=True, nogil=True)
def _same(a: int, p: int, q: int, ln: int) -> bool:  # pragma: no cover - compiled
    for k in range(ln):
        if load_u8(a, p + k) != load_u8(a, q + k):
            return False
    return True


# -- the document state machine: one function per parser state -----------------------------------
# The compiled functions take the addresses of the buffers, not the arrays (numba would count
# references to every array handed to a function, which costs more than parsing a box). The
# state vector ``st`` (int64) holds the counters and the buffers' capacities; ``vals`` is
# (capacity, 13) float64, ``ints`` (capacity, 3) int32, ``keys`` and ``exact`` (capacity, 3)
# int64, ``names`` (capacity, 2) int64, ``htab`` (``_HASH_SIZE``,) int32, all C-contiguous.
#
# Each state function takes the state's input (``i`` at the next non-blank byte ``c``) and
# returns ``(i, state, first, code)``: where to go on, and ``_GO`` or a return code of
# :func:`_parse` (a pause point, a full buffer, ``_DONE`` or an error). On a pause or a full
# buffer, ``i`` and ``state`` are where the next call resumes.
_GO = 5


@njit(cache=True, nogil=True, inline="always")
def _get(p: int, k: int) -> int:  # pragma: no cover - compiled
    """Element ``k`` of the int64 buffer at ``p``."""
    return load_i64(p, 8 * k)


@njit(cache=True, nogil=True, inline="always")
def _put(p: int, k: int, v: int) -> None:  # pragma: no cover - compiled
    """Set element ``k`` of the int64 buffer at ``p``."""
    store_i64(p, 8 * k, v)


@njit(cache=True, nogil=True, inline="always")
def _vector(
    a: int, j: int, n: int, row: int, f: int, st: int, vals: int, tab: int, p10: int
) -> tuple[int, int, bool]:  # pragma: no cover - compiled
    """A box's ``translation``/``size``/``rotation``/``velocity`` list into ``vals[row]``.

    Returns (index after it, error code or 0, whether a number needs the exact method). A
    ``null`` is stored as NaN and counted in ``st[_NNULL]``.
    """
    base = 0 if f == _F_TRANS else 3 if f == _F_SIZE else 6 if f == _F_ROT else 10
    cnt = 4 if f == _F_ROT else (2 if f == _F_VEL else 3)
    if _b(a, j, n) != 91:
        return j, -5, False
    j = _ws(a, j + 1, n)
    needs_exact = False
    out = vals + 8 * (_NCOL * row + base)
    for k in range(cnt):
        if k > 0:
            if _b(a, j, n) != 44:
                return j, -5, False
            j = _ws(a, j + 1, n)
        j, s_, v = _number(a, j, n, tab, p10, True)
        if s_ < 0:
            return j, s_, False
        if s_ == EXACT_NEEDED:
            needs_exact = True
        elif s_ == _NULL:
            _put(st, _NNULL, _get(st, _NNULL) + 1)
        store_f64(out, 8 * k, v)
        j = _ws(a, j, n)
    if _b(a, j, n) != 93:
        return j, -5, False
    return j + 1, 0, needs_exact


@njit(cache=True, nogil=True, inline="always")
def _own_token(
    a: int, j: int, n: int, key_s: int, key_e: int
) -> tuple[int, int]:  # pragma: no cover - compiled
    """A box's own ``sample_token``: (index after it, 0 if it is the key ``a[key_s:key_e]``).

    The devkit matches a box against the GT of its sample_token. Compared as raw bytes; anything
    else (another value, another spelling, not a string) goes to the exact reader, which names
    the box.
    """
    if _b(a, j, n) != 34:
        return j, -12
    s0 = j + 1
    j, _fl = _string(a, j, n)
    if j < 0:
        return j, -1
    ln = j - 1 - s0
    if ln != key_e - key_s or not _same(a, key_s, s0, ln):
        return j, -12
    return j, 0


@njit(cache=True, nogil=True, inline="always")
def _name(
    a: int, j: int, n: int, st: int, names: int, htab: int
) -> tuple[int, int]:  # pragma: no cover - compiled
    """A ``detection_name``/``attribute_name`` string: (index after it, its name code or error).

    Names are interned: ``names`` holds (position, length) of each distinct name, found through
    the open-addressing table ``htab``.
    """
    if _b(a, j, n) != 34:
        return j, -5
    s0 = j + 1
    j, fl = _string(a, j, n)
    if j < 0:
        return j, -1
    if fl:
        return j, -8
    ln = j - 1 - s0
    h = _hash(a, s0, j - 1) & (_HASH_SIZE - 1)
    while True:
        cand = load_i32(htab, 4 * h)
        if cand < 0:
            nn = _get(st, _NNAMES)
            if nn < _get(st, _CAP_NAMES) and ln <= _MAX_NAME_LEN:
                _put(names, 2 * nn, s0)
                _put(names, 2 * nn + 1, ln)
                store_i32(htab, 4 * h, nn)
                _put(st, _NNAMES, nn + 1)
                return j, nn
            return j, -8
        if _get(names, 2 * cand + 1) == ln and _same(a, _get(names, 2 * cand), s0, ln):
            return j, cand
        h = (h + 1) & (_HASH_SIZE - 1)


@njit(cache=True, nogil=True, inline="always")
def _box(
    a: int, i: int, n: int, row: int, key_s: int, key_e: int, st: int, vals: int, ints: int,
    names: int, htab: int, tab: int, p10: int,
) -> tuple[int, int, bool]:  # pragma: no cover - compiled
    """The box object at ``a + i`` into row ``row``: (index after it, error or 0, needs exact)."""
    j = _ws(a, i + 1, n)
    seen = 0
    needs_exact = False
    codes = ints + 4 * 3 * row  # name code, attribute code, sample key
    store_i32(codes, 4, 0)  # attribute '' unless given
    if _b(a, j, n) == 125:
        return j, -6, False
    while True:
        if _b(a, j, n) != 34:
            return j, -1, False
        ks = j + 1
        j, fl = _string(a, j, n)
        if j < 0:
            return j, -1, False
        if fl:
            return j, -4, False
        f = _field_id(a, ks, j - 1, n)
        j = _ws(a, j, n)
        if _b(a, j, n) != 58:
            return j, -1, False
        j = _ws(a, j + 1, n)
        if f != _F_OTHER:
            if seen & (1 << f):
                return j, -7, False
            seen |= 1 << f
        err = 0
        if f <= _F_VEL:
            j, err, ex = _vector(a, j, n, row, f, st, vals, tab, p10)
            needs_exact |= ex
        elif f == _F_SCORE:
            j, s_, v = _number(a, j, n, tab, p10, False)
            if s_ < 0:
                err = s_
            else:
                store_f64(vals, 8 * (_NCOL * row + 12), v)
                needs_exact |= s_ == EXACT_NEEDED
        elif f == _F_TOKEN:
            j, err = _own_token(a, j, n, key_s, key_e)
        elif f == _F_NAME or f == _F_ATTR:
            j, code = _name(a, j, n, st, names, htab)
            if code < 0:
                err = code
            else:
                store_i32(codes, 0 if f == _F_NAME else 4, code)
        else:
            j = _skip_value(a, j, n, tab, p10, False)
            if j < 0:
                err = j
        if err:
            return j, err, False
        j = _ws(a, j, n)
        c = _b(a, j, n)
        if c == 125:
            j += 1
            break
        if c != 44:
            return j, -1, False
        j = _ws(a, j + 1, n)
    if (seen & _REQUIRED) != _REQUIRED:
        return j, -6, False
    return j, 0, needs_exact


@njit(cache=True, nogil=True, inline="always")
def _in_list(
    a: int, i: int, n: int, c: int, first: int, st: int, vals: int, ints: int, keys: int,
    exact: int, names: int, htab: int, tab: int, p10: int,
) -> tuple[int, int, int, int]:  # pragma: no cover - compiled
    """State ``_S_LIST``: a box of the current sample's list, or the end of an empty list."""
    if c == 93 and first == 1:
        return i + 1, _S_RES_NEXT, first, _GO
    if c != 123:
        return i, _S_LIST, first, (-3 if i < n else -1)
    row = _get(st, _NBOX)
    if row >= _get(st, _CAP_BOXES):
        return i, _S_LIST, first, _FULL_BOXES
    nfb = _get(st, _NFB)
    if nfb >= _get(st, _CAP_EXACT):
        return i, _S_LIST, first, _FULL_EXACT
    kk = _get(st, _NKEYS) - 1
    j, err, needs_exact = _box(a, i, n, row, _get(keys, 3 * kk), _get(keys, 3 * kk + 1), st,
                               vals, ints, names, htab, tab, p10)
    if err:
        return i, _S_LIST, first, err
    if needs_exact:
        _put(exact, 3 * nfb, row)
        _put(exact, 3 * nfb + 1, i)
        _put(exact, 3 * nfb + 2, j)
        _put(st, _NFB, nfb + 1)
    store_i32(ints, 4 * (3 * row + 2), kk)
    _put(st, _NBOX, row + 1)
    return j, _S_LIST_NEXT, first, _GO


@njit(cache=True, nogil=True, inline="always")
def _after_box(
    i: int, c: int, first: int, limit: int
) -> tuple[int, int, int, int]:  # pragma: no cover - compiled
    """State ``_S_LIST_NEXT``: after a box, a comma (maybe a pause point) or the list's end."""
    if c == 44:
        i += 1
        return i, _S_LIST, 0, (_PAUSED if i >= limit else _GO)
    if c == 93:
        return i + 1, _S_RES_NEXT, first, _GO
    return i, _S_LIST_NEXT, first, -1


@njit(cache=True, nogil=True, inline="always")
def _results_key(
    a: int, i: int, n: int, c: int, first: int, limit: int, st: int, keys: int
) -> tuple[int, int, int, int]:  # pragma: no cover - compiled
    """State ``_S_RES_KEY``: a sample token of ``results`` and the ``[`` of its list."""
    if c == 125 and first == 1:
        return i + 1, _S_TOP_NEXT, first, _GO
    if c != 34:
        return i, _S_RES_KEY, first, -1
    if i >= limit:
        return i, _S_RES_KEY, first, _PAUSED
    k = _get(st, _NKEYS)
    if k >= _get(st, _CAP_KEYS):
        return i, _S_RES_KEY, first, _FULL_KEYS
    j, fl = _string(a, i, n)
    if j < 0:
        return i, _S_RES_KEY, first, -1
    _put(keys, 3 * k, i + 1)
    _put(keys, 3 * k + 1, j - 1)
    _put(keys, 3 * k + 2, fl)
    _put(st, _NKEYS, k + 1)
    j = _ws(a, j, n)
    if _b(a, j, n) != 58:
        return j, _S_RES_KEY, first, -1
    j = _ws(a, j + 1, n)
    if _b(a, j, n) != 91:
        return j, _S_RES_KEY, first, (-2 if j < n else -1)
    return j + 1, _S_LIST, 1, _GO


@njit(cache=True, nogil=True, inline="always")
def _after_list(
    i: int, c: int, first: int
) -> tuple[int, int, int, int]:  # pragma: no cover - compiled
    """State ``_S_RES_NEXT``: after a sample's list, a comma or the end of ``results``."""
    if c == 44:
        return i + 1, _S_RES_KEY, 0, _GO
    if c == 125:
        return i + 1, _S_TOP_NEXT, first, _GO
    return i, _S_RES_NEXT, first, -1


@njit(cache=True, nogil=True, inline="always")
def _document(
    i: int, c: int, first: int
) -> tuple[int, int, int, int]:  # pragma: no cover - compiled
    """State ``_S_DOC``: the ``{`` that opens the document."""
    if c != 123:
        return i, _S_DOC, first, -1
    return i + 1, _S_TOP_KEY, 1, _GO


@njit(cache=True, nogil=True, inline="always")
def _top_key(
    a: int, i: int, n: int, c: int, first: int, st: int, tab: int, p10: int
) -> tuple[int, int, int, int]:  # pragma: no cover - compiled
    """State ``_S_TOP_KEY``: a key of the document and its value (``results`` is entered)."""
    if c == 125 and first == 1:
        return i + 1, _S_END, first, _GO
    if c != 34:
        return i, _S_TOP_KEY, first, -1
    ks = i + 1
    j, fl = _string(a, i, n)
    if j < 0:
        return i, _S_TOP_KEY, first, -1
    if fl:
        return i, _S_TOP_KEY, first, -14  # an escaped key could spell meta or results
    ke = j - 1
    j = _ws(a, j, n)
    if _b(a, j, n) != 58:
        return j, _S_TOP_KEY, first, -1
    j = _ws(a, j + 1, n)
    if ke - ks == 7 and _same_text_results(a, ks):
        if _get(st, _NRES) > 0:
            return j, _S_TOP_KEY, first, -11
        _put(st, _NRES, 1)
        if _b(a, j, n) != 123:
            return j, _S_TOP_KEY, first, -2
        return j + 1, _S_RES_KEY, 1, _GO
    is_meta = ke - ks == 4 and _same_text_meta(a, ks)
    if is_meta and _get(st, _META0) >= 0:
        return j, _S_TOP_KEY, first, -13
    e = _skip_value(a, j, n, tab, p10, is_meta)
    if e < 0:
        return j, _S_TOP_KEY, first, e
    if is_meta:
        _put(st, _META0, j)
        _put(st, _META1, e)
    return e, _S_TOP_NEXT, first, _GO


@njit(cache=True, nogil=True, inline="always")
def _after_top_value(
    i: int, c: int, first: int
) -> tuple[int, int, int, int]:  # pragma: no cover - compiled
    """State ``_S_TOP_NEXT``: after a value of the document, a comma or the document's end."""
    if c == 44:
        return i + 1, _S_TOP_KEY, 0, _GO
    if c == 125:
        return i + 1, _S_END, first, _GO
    return i, _S_TOP_NEXT, first, -1


@njit(cache=True, nogil=True)
def _parse(
    a: int,
    n: int,
    limit: int,
    st: int,
    vals: int,
    ints: int,
    keys: int,
    exact: int,
    names: int,
    htab: int,
    tab: int,
    p10: int,
) -> int:  # pragma: no cover - compiled
    """Run the document state machine from ``st`` until done, a pause point or an error.

    ``a``/``n``: address and length of the file's bytes; the other arguments are the buffers'
    addresses (see above). Outputs, by box row: ``vals`` (the 13 numbers), ``ints`` (name code,
    attribute code, sample key); by key: ``keys`` (start, end, flags of the key string);
    ``exact`` (row, start, end) of the boxes with a number to convert exactly; ``names``
    (position, length) of each distinct name, found through ``htab``.
    """
    i = _get(st, _POS)
    state = _get(st, _STATE)
    first = _get(st, _FIRST)
    code = _GO
    while code == _GO:
        i = _ws(a, i, n)
        c = _b(a, i, n)
        if state == _S_LIST:
            i, state, first, code = _in_list(a, i, n, c, first, st, vals, ints, keys, exact,
                                             names, htab, tab, p10)
        elif state == _S_LIST_NEXT:
            i, state, first, code = _after_box(i, c, first, limit)
        elif state == _S_RES_KEY:
            i, state, first, code = _results_key(a, i, n, c, first, limit, st, keys)
        elif state == _S_RES_NEXT:
            i, state, first, code = _after_list(i, c, first)
        elif state == _S_DOC:
            i, state, first, code = _document(i, c, first)
        elif state == _S_TOP_KEY:
            i, state, first, code = _top_key(a, i, n, c, first, st, tab, p10)
        elif state == _S_TOP_NEXT:
            i, state, first, code = _after_top_value(i, c, first)
        else:  # _S_END: only blanks may follow
            code = -1 if i < n else _DONE
    _put(st, _POS, i)
    _put(st, _STATE, state)
    _put(st, _FIRST, first)
    if code < 0:
        _put(st, _ERRPOS, i)
    return code


@njit(cache=True, nogil=True)
def _same_text_results(a: int, s: int) -> bool:  # pragma: no cover - compiled
    ref = (114, 101, 115, 117, 108, 116, 115)
    for k in range(7):
        if load_u8(a, s + k) != ref[k]:
            return False
    return True


@njit(cache=True, nogil=True)
def _same_text_meta(a: int, s: int) -> bool:  # pragma: no cover - compiled
    ref = (109, 101, 116, 97)
    for k in range(4):
        if load_u8(a, s + k) != ref[k]:
            return False
    return True


@dataclass(frozen=True)
class SubmissionArrays:
    """The boxes of a submission as arrays, in file order.

    The vectors are column views of one (N, 13) array (a row per box).

    Attributes:
        meta: the ``meta`` value (``None`` if absent).
        sample_keys: the ``results`` keys, in file order.
        box_sample: (N,) index into ``sample_keys`` of each box.
        xyz: (N, 3) ``translation``.
        wlh: (N, 3) ``size``.
        quat: (N, 4) ``rotation``.
        vel: (N, 2) ``velocity`` (NaN where ``NaN`` or ``null``).
        score: (N,) ``detection_score``.
        name: (N,) ``detection_name`` as an index into ``names``.
        attr: (N,) ``attribute_name`` as an index into ``names`` (a missing one is '').
        names: the distinct name strings (``names[0] == ''``).
        has_meta: whether the document has a ``meta`` key (``meta`` may be ``null``).
        nulls: how many vector elements were ``null`` (stored as NaN).
    """

    meta: Any
    sample_keys: list[str]
    box_sample: NDArrayI32
    xyz: NDArrayF64
    wlh: NDArrayF64
    quat: NDArrayF64
    vel: NDArrayF64
    score: NDArrayF64
    name: NDArrayI32
    attr: NDArrayI32
    names: list[str]
    has_meta: bool = False
    nulls: int = 0

    def __len__(self) -> int:
        return int(self.score.shape[0])

    @classmethod
    def from_rows(cls, meta: Any, sample_keys: list[str], vals: NDArrayF64, ints: NDArrayI32,
                  names: list[str], *, has_meta: bool, nulls: int) -> SubmissionArrays:
        """The arrays as views of the readers' row layout.

        ``vals`` (N, 13): translation, size, rotation, velocity, score; ``ints`` (N, 3): name
        index, attribute index, sample index.
        """
        return cls(meta=meta, sample_keys=sample_keys, box_sample=ints[:, 2], xyz=vals[:, 0:3],
                   wlh=vals[:, 3:6], quat=vals[:, 6:10], vel=vals[:, 10:12], score=vals[:, 12],
                   name=ints[:, 0], attr=ints[:, 1], names=names, has_meta=has_meta,
                   nulls=nulls)


def _grown(a: np.ndarray, used: int) -> np.ndarray:
    out = np.empty((a.shape[0] * 2, *a.shape[1:]), dtype=a.dtype)
    out[:used] = a[:used]
    return out


def _exact_values(box: Any) -> list[float]:
    """The 13 numbers of a box object parsed by Python's json, as the exact reader sees them."""
    out: list[float] = []
    try:
        for field, k in (("translation", 3), ("size", 3), ("rotation", 4), ("velocity", 2)):
            v = box[field]
            if not isinstance(v, list) or len(v) != k:
                raise FastPathError(f"{field}: {v!r:.60}")
            out += [float("nan") if x is None else float(x) for x in v]
        out.append(float(box["detection_score"]))
    except OverflowError:
        raise FastPathError("an integer too large for a float") from None
    return out


def _addresses(*arrays: np.ndarray) -> list[int]:
    """The buffers' addresses for :func:`_parse` (each C-contiguous; the caller keeps them)."""
    for arr in arrays:
        if not arr.flags.c_contiguous:  # pragma: no cover - all are allocated here
            raise ValueError("the parser's buffers must be C-contiguous")
    return [int(arr.ctypes.data) for arr in arrays]


class _Segment:
    """One run of the state machine from byte ``start``, with its own state and buffers.

    The whole file is one segment started in state ``_S_DOC``. A large file is also cut into
    segments that start at a sample key of ``results`` (state ``_S_RES_KEY``, after the comma)
    and run in threads (:func:`_read_arrays`): such a segment's box rows, keys and name codes
    are its own, renumbered when the segments are joined.
    """

    def __init__(self, start: int, state: int, first: int, box_rows: int) -> None:
        st = np.zeros(_NSTATE, dtype=np.int64)
        st[_POS], st[_STATE], st[_FIRST] = start, state, first
        st[_META0] = -1
        st[_META1] = -1
        st[_NNAMES] = 1
        if state == _S_RES_KEY:
            st[_NRES] = 1  # inside results: another results key is an error, as in one run
        self.st = st
        self.names = np.zeros((_MAX_NAMES, 2), dtype=np.int64)
        self.htab = np.full(_HASH_SIZE, -1, dtype=np.int32)
        self.htab[_FNV_BASIS & (_HASH_SIZE - 1)] = 0  # name code 0 is '' (a missing name)
        self.keys = np.empty((_KEY_CAP, 3), dtype=np.int64)
        self.exact = np.empty((_EXACT_CAP, 3), dtype=np.int64)
        # An upper bound of the box count (grown if not): only the pages written are resident.
        self.vals = np.empty((box_rows, _NCOL))
        self.ints = np.empty((box_rows, 3), dtype=np.int32)
        self.sample_keys: list[str] = []
        self.name_list: list[str] = []
        self.meta_text = b""
        self.n_exact = 0
        self.code = _PAUSED
        self.error = ""
        self.exc: BaseException | None = None  # what a run in a thread raised

    @property
    def pos(self) -> int:
        return int(self.st[_POS])

    def at_key(self, pos: int) -> bool:
        """Whether this run stopped right at the sample key that starts at ``pos``."""
        st = self.st
        return (self.code == _PAUSED and int(st[_POS]) == pos and int(st[_STATE]) == _S_RES_KEY
                and int(st[_FIRST]) == 0)

    def run_caught(self, mm: mmap.mmap, addr: int, n: int, stop: int, tab: int,
                   p10: int) -> None:
        """:meth:`run` in a thread: what it raises is kept in :attr:`exc` for the caller."""
        try:
            self.run(mm, addr, n, stop, tab, p10)
        except BaseException as exc:  # re-raised by the thread that joins
            self.exc = exc

    def run(self, mm: mmap.mmap, addr: int, n: int, stop: int, tab: int, p10: int) -> None:
        """Parse until the document's end, an error, or the first pause point at ``stop``.

        Every ``_PAUSE`` bytes it reads what refers back to the bytes (keys, names, the boxes
        to convert exactly, ``meta``) and releases the pages behind it. Sets :attr:`code`
        (``_DONE``, ``_PAUSED`` or a negative error code) and :attr:`error`.
        """
        st = self.st
        page = mmap.PAGESIZE
        released = (self.pos // page) * page
        while True:
            st[_CAP_BOXES] = self.vals.shape[0]
            st[_CAP_KEYS] = self.keys.shape[0]
            st[_CAP_EXACT] = self.exact.shape[0]
            st[_CAP_NAMES] = self.names.shape[0]
            a_st, a_vals, a_ints, a_keys, a_exact, a_names, a_htab = _addresses(
                st, self.vals, self.ints, self.keys, self.exact, self.names, self.htab)
            limit = min(int(st[_POS]) + _PAUSE, stop)
            code = _parse(addr, n, limit, a_st, a_vals, a_ints, a_keys, a_exact, a_names,
                          a_htab, tab, p10)
            if code < 0:
                self.code = code
                self.error = (f"{_MESSAGES.get(code, 'error')} (code {code}, "
                              f"byte {int(st[_ERRPOS])})")
                return
            # Read what refers back to the bytes while their pages are still mapped.
            for s, e, fl in self.keys[len(self.sample_keys) : int(st[_NKEYS])].tolist():
                piece = mm[s:e]
                try:
                    key = json.loads(b'"' + piece + b'"') if fl & 1 else piece.decode()
                except (UnicodeDecodeError, json.JSONDecodeError) as exc:
                    self.code, self.error = -1, f"sample key: {exc}"
                    return
                self.sample_keys.append(key)
            for s, ln in self.names[len(self.name_list) : int(st[_NNAMES])].tolist():
                self.name_list.append(mm[s : s + ln].decode())
            for row, s, e in self.exact[self.n_exact : int(st[_NFB])].tolist():
                try:
                    self.vals[row] = _exact_values(json.loads(mm[s:e]))
                except FastPathError as exc:
                    self.code, self.error = -5, str(exc)
                    return
            self.n_exact = int(st[_NFB])
            if st[_META0] >= 0 and not self.meta_text:
                self.meta_text = mm[int(st[_META0]) : int(st[_META1])]
            if code == _DONE:
                self.code = _DONE
                return
            if code == _FULL_BOXES:
                self.vals = _grown(self.vals, int(st[_NBOX]))
                self.ints = _grown(self.ints, int(st[_NBOX]))
            elif code == _FULL_KEYS:
                self.keys = _grown(self.keys, int(st[_NKEYS]))
            elif code == _FULL_EXACT:  # all read above: start the list again
                self.n_exact = 0
                st[_NFB] = 0
            done = (int(st[_POS]) // page) * page
            if done > released and hasattr(mmap, "MADV_DONTNEED"):
                mm.madvise(mmap.MADV_DONTNEED, released, done - released)
                released = done
            if code == _PAUSED and int(st[_POS]) >= stop:
                self.code = _PAUSED
                return


#: Files from this size on are parsed in several threads (one segment each).
_PARALLEL_MIN_BYTES = 64 << 20
#: At most this many segments (and threads); fewer where fewer CPUs are available.
_MAX_SEGMENTS = 4
#: Where a segment may start: the end of a sample's box list, a comma, the next key's quote.
_CUT = re.compile(rb"\}\s*\]\s*,\s*\"")
_CUT_WINDOW = 1 << 20  # bytes searched for a cut after each target position


def _segments_wanted(n: int) -> int:
    if n < _PARALLEL_MIN_BYTES:
        return 1
    try:
        cpus = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        cpus = os.cpu_count() or 1
    return max(1, min(_MAX_SEGMENTS, cpus, n // max(1, _PARALLEL_MIN_BYTES // 2)))


def _cuts(mm: mmap.mmap, n: int, k: int) -> list[int]:
    """Up to ``k - 1`` increasing byte positions where a segment may start.

    Each is the quote of what looks like a key of ``results`` right after a sample's list: only
    a guess (see :func:`_read_arrays`).
    """
    cuts: list[int] = []
    for j in range(1, k):
        lo = max(n * j // k, cuts[-1] + 1 if cuts else 0)
        m = _CUT.search(mm, lo, min(n, lo + _CUT_WINDOW))
        if m is not None:
            cuts.append(m.end() - 1)
    return cuts


def _read_arrays(path: Path) -> tuple[SubmissionArrays, bool]:
    """Parse the file; a large one in several threads, with the result of one run.

    A large file is cut at positions that look like the start of a sample key in ``results``
    (:func:`_cuts`); a segment from each cut runs in a thread while the first runs from the
    document's start. A guess is kept only if the segment before it, parsing the true document,
    stops exactly there, in the state "a sample key after a comma" (the state a run from the
    start has at that byte; nothing a segment parses depends on what came before, except the
    numbering of rows, keys and names, which the join renumbers in file order). At the first
    wrong guess the segment before it goes on alone to the end. So the arrays, and whether the
    file is refused, are those of one run from the start.
    """
    tab, p10 = table_addresses()
    with path.open("rb") as f:
        size = os.fstat(f.fileno()).st_size
        if size == 0:
            raise FastPathError("empty file")
        mm = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
    try:
        n = len(mm)
        if hasattr(mmap, "MADV_SEQUENTIAL"):
            mm.madvise(mmap.MADV_SEQUENTIAL)
        view = np.frombuffer(mm, dtype=np.uint8)
        addr = int(view.ctypes.data)
        try:
            cuts = _cuts(mm, n, _segments_wanted(n))
            stops = [*cuts, n + 1]
            head = _Segment(0, _S_DOC, 1, n // _MIN_BOX_BYTES + 16)
            rest = [_Segment(c, _S_RES_KEY, 0, (stop - c) // _MIN_BOX_BYTES + 16)
                    for c, stop in zip(cuts, stops[1:], strict=True)]
            threads = [threading.Thread(target=seg.run_caught, args=(mm, addr, n, stop, tab, p10),
                                        name=f"lt3d-json-{i + 1}", daemon=True)
                       for i, (seg, stop) in enumerate(zip(rest, stops[1:], strict=True))]
            for t in threads:
                t.start()
            try:
                head.run(mm, addr, n, stops[0], tab, p10)
            finally:
                for t in threads:  # the mapping stays open until every thread is done
                    t.join()
            chain = [head]
            for cut, seg in zip(cuts, rest, strict=True):
                if not chain[-1].at_key(cut):
                    break
                chain.append(seg)
            last = chain[-1]
            if last.code == _PAUSED:  # a wrong guess after it (or none): it goes on alone
                last.run(mm, addr, n, n + 1, tab, p10)
            for seg in chain:
                if seg.exc is not None:
                    raise seg.exc
                if seg.code < 0:
                    raise FastPathError(seg.error)
        finally:
            del view
        arrays, has_results = _joined(chain)
    finally:
        mm.close()
    return arrays, has_results


def _joined(chain: list[_Segment]) -> tuple[SubmissionArrays, bool]:
    """The arrays of consecutive segments, numbered as one run from the start numbers them."""
    head = chain[0]
    metas = [seg.meta_text for seg in chain if seg.st[_META0] >= 0]
    if len(metas) > 1:
        raise FastPathError(_MESSAGES[-13])
    meta: Any = None
    if metas:
        try:
            meta = json.loads(metas[0])
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise FastPathError(f"meta: {exc}") from None
    total = sum(int(seg.st[_NBOX]) for seg in chain)
    vals, ints = head.vals, head.ints
    while vals.shape[0] < total:  # pragma: no cover - the head has room for the whole file
        vals, ints = _grown(vals, int(head.st[_NBOX])), _grown(ints, int(head.st[_NBOX]))
    sample_keys = list(head.sample_keys)
    names = list(head.name_list)
    code_of = {name: code for code, name in enumerate(names)}
    row = int(head.st[_NBOX])
    for seg in chain[1:]:
        nb = int(seg.st[_NBOX])
        codes = np.array([code_of.setdefault(name, len(code_of)) for name in seg.name_list],
                         dtype=np.int32)
        if len(code_of) > _MAX_NAMES:
            raise FastPathError(_MESSAGES[-8])
        names = list(code_of)
        vals[row : row + nb] = seg.vals[:nb]
        part = seg.ints[:nb]
        ints[row : row + nb, 0] = codes[part[:, 0]]
        ints[row : row + nb, 1] = codes[part[:, 1]]
        ints[row : row + nb, 2] = part[:, 2] + len(sample_keys)
        sample_keys += seg.sample_keys
        row += nb
        seg.vals = np.empty((0, _NCOL))  # freed now, not when the chain goes
        seg.ints = np.empty((0, 3), dtype=np.int32)
    arrays = SubmissionArrays.from_rows(
        meta, sample_keys, vals[:total], ints[:total], names,
        has_meta=bool(metas), nulls=sum(int(seg.st[_NNULL]) for seg in chain),
    )
    return arrays, bool(head.st[_NRES] > 0)


def read_submission_arrays(path: str | Path) -> SubmissionArrays:
    """Read a submission file into arrays (see the module docstring).

    Raises:
        FastPathError: the file is not readable by the fast path (malformed JSON, ``results``
            missing, empty or not a mapping, an odd box). The caller re-reads it with json.
        OSError: the file cannot be read.
    """
    path = Path(path)
    arrays, has_results = _read_arrays(path)
    if not has_results or not arrays.sample_keys:
        raise FastPathError(f"{path}: no sample in results; re-read with json")
    return arrays


@dataclass(frozen=True)
class RawSubmission:
    """Columns of a submission, in file order.

    Attributes:
        meta: the ``meta`` value (``None`` if absent).
        has_results: whether a ``results`` mapping was found.
        sample_keys: the ``results`` keys, in file order.
        box_sample: (N,) index into ``sample_keys`` of each box.
        boxes: the box columns (:data:`CSV_COLUMNS`), one row per box; NaN numbers are null.
    """

    meta: Any
    has_results: bool
    sample_keys: list[str]
    box_sample: NDArrayI64
    boxes: pa.Table


def read_submission_columns(path: str | Path) -> RawSubmission:
    """Read a submission file into an Arrow table of :data:`CSV_COLUMNS`.

    Raises:
        FastPathError: as :func:`read_submission_arrays`.
        OSError: the file cannot be read.
    """
    a = read_submission_arrays(path)
    box_sample = a.box_sample.astype(np.int64)
    cols: dict[str, Any] = {"sample": pa.array(box_sample)}
    for arr, names in ((a.xyz, "tx ty tz"), (a.wlh, "w l h"), (a.quat, "qw qx qy qz"),
                       (a.vel, "vx vy")):
        for j, c in enumerate(names.split()):
            cols[c] = pa.array(np.ascontiguousarray(arr[:, j]), from_pandas=True)
    cols["score"] = pa.array(np.ascontiguousarray(a.score), from_pandas=True)
    dictionary = pa.array(a.names, pa.string())
    for c, codes in (("detection_name", a.name), ("attribute_name", a.attr)):
        cols[c] = pa.DictionaryArray.from_arrays(pa.array(np.ascontiguousarray(codes)), dictionary)
    return RawSubmission(a.meta, True, a.sample_keys, box_sample, pa.table(cols))

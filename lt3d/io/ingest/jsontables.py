r"""A one-pass, columnar reader of JSON table files (the fast path of ingestion's table loads).

A nuScenes table file is one JSON array of flat records (``[{"token": ..., ...}, ...]``), up to
GBs. :func:`read_table` maps the file and walks its bytes once with a compiled (numba) parser
that validates the JSON grammar and writes each wanted field straight into column buffers, which
become Arrow arrays without a copy: no Python object per record, no intermediate text. It runs
without the GIL, so two tables load at once on two threads. The pages of the mapping already
parsed are released as it goes (``MADV_DONTNEED``), so the file does not count in the resident
memory, and the column buffers grow by extrapolation from what was read so far.

Values are those that DuckDB's ``read_json(format='array', records='true', columns=...)``
gives for the same columns, which is the exact reader (:mod:`lt3d.io.ingest.nuscenes` falls
back to it): numbers correctly rounded (:mod:`lt3d.io.jsonparse.floatparse`; the rare numbers it
cannot round with certainty are converted by Python, as exactly), ``null`` or a missing field is
NULL, other fields are skipped (validated). The parser takes only what both read the same way;
anything else raises :class:`FastPathRefused` and the caller reads the file with DuckDB, which
gives the value or the error it always gave:

- the document is not ``[`` records ``]`` (JSON whitespace around), a record is not an object;
- malformed JSON anywhere (also in skipped fields), nesting deeper than 62;
- a field name with an escape or not ASCII, a wanted field twice in one record;
- a string with an escape (``\\``) or invalid UTF-8, a string that is not ASCII in a field not
  read (its UTF-8 is not checked); a record over 256 MiB;
- a value of another JSON type than its column's (``VARCHAR`` a string, ``DOUBLE`` a number
  or ``NaN``/``Infinity``, ``BIGINT`` an integer of at most 18 digits, ``BOOLEAN``
  ``true``/``false``, ``DOUBLE[]`` an array of numbers, ``VARCHAR[]`` an array of strings; each may
  be ``null``, an array element may not).

Column types are DuckDB type names: ``VARCHAR``, ``DOUBLE``, ``BIGINT``, ``BOOLEAN``,
``DOUBLE[]``, ``VARCHAR[]`` (a table with any other type is read by DuckDB).
"""

from __future__ import annotations

import mmap
import os
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pyarrow as pa
from llvmlite import ir
from numba import types
from numba.extending import intrinsic

from lt3d.io.jsonparse.fastjson import _number, _skip_value, _string, _ws
from lt3d.io.jsonparse.floatparse import (
    EXACT_NEEDED,
    OK,
    load_u8,
    load_u64,
    parse_number,
    table_addresses,
)
from lt3d.jit import njit

#: The column types the fast path reads.
KINDS = {"VARCHAR": 0, "DOUBLE": 1, "BIGINT": 2, "BOOLEAN": 3, "DOUBLE[]": 4, "VARCHAR[]": 5}
_K_STR, _K_F64, _K_I64, _K_BOOL, _K_F64S, _K_STRS = range(6)

# State vector indices.
_POS, _ROWS, _NEXACT, _PHASE, _ERRPOS, _REASON, _FULL, _NONASCII = range(8)
_NSTATE = 8
# Return codes.
_DONE, _PAUSED, _FULLCODE, _REFUSED = 0, 1, 2, -1
# What is full (st[_FULL]): the rows, or the data buffer of a kind.
_F_ROWS, _F_STR, _F_VALS, _F_TSTR, _F_TDAT, _F_EXACT = range(1, 7)

_PAUSE = 1 << 24  # bytes of input between pauses (the pages behind are released)
_MAX_OBJECT = 256 << 20  # DuckDB's maximum_object_size
_EXACT_CAP = 1 << 12
_INT32_OFFSETS = 2**31 - 1  # beyond, a column is large_string / large_list (64-bit offsets)

_REASONS = {
    1: "not a JSON array",
    2: "an element is not an object",
    3: "malformed JSON",
    4: "an escaped or non-ASCII field name",
    5: "a field twice in a record",
    6: "a string with an escape",
    7: "a value of another type than its column",
    8: "a record over 256 MiB",
    9: "something after the array",
    10: "an integer of more than 18 digits or with a fraction or exponent",
    11: "a null array element",
}


class FastPathRefused(Exception):
    """The fast path does not read this file; the caller reads it with DuckDB."""


if TYPE_CHECKING:  # what the compiled intrinsics below compute, for the type checker

    def _store_u64(addr: int, i: int, v: np.uint64) -> None:
        """Store the uint64 ``v`` at ``addr + i`` (unaligned)."""

    def _store_u8(addr: int, i: int, v: int) -> None:
        """Store the low byte of ``v`` at ``addr + i``."""

else:

    @intrinsic
    def _store_u64(typingctx, addr, i, v):  # pragma: no cover
        """Store the uint64 ``v`` at ``addr + i`` (unaligned)."""
        sig = types.void(types.int64, types.int64, types.uint64)

        def codegen(context, builder, signature, args):
            p = builder.inttoptr(builder.add(args[0], args[1]), ir.IntType(64).as_pointer())
            builder.store(args[2], p, align=1)
            return context.get_dummy_value()

        return sig, codegen

    @intrinsic
    def _store_u8(typingctx, addr, i, v):  # pragma: no cover
        """Store the low byte of ``v`` at ``addr + i``."""
        sig = types.void(types.int64, types.int64, types.int64)

        def codegen(context, builder, signature, args):
            p = builder.inttoptr(builder.add(args[0], args[1]), ir.IntType(8).as_pointer())
            builder.store(builder.trunc(args[2], ir.IntType(8)), p)
            return context.get_dummy_value()

        return sig, codegen


@njit(cache=True, nogil=True, inline="always")
def _copy(dst: int, src: int, ln: int, n: int) -> None:  # pragma: no cover - compiled
    """Copy ``ln`` bytes from ``src`` to ``dst`` 8 at a time (``dst`` has 8 bytes of slack).

    ``n`` is the address where the source's mapping ends: no load goes past it.
    """
    k = 0
    if src + ln + 8 <= n:
        while k < ln:
            _store_u64(dst, k, load_u64(src, k))
            k += 8
        return
    while k < ln:
        _store_u8(dst, k, load_u8(src, k))
        k += 1


@njit(cache=True, nogil=True, inline="always")
def _byte(a: int, i: int, n: int) -> int:  # pragma: no cover - compiled
    return load_u8(a, i) if i < n else 0


@njit(cache=True, nogil=True, inline="always")
def _is_null(a: int, i: int, n: int) -> bool:  # pragma: no cover - compiled
    return (
        i + 4 <= n and load_u8(a, i) == 110 and load_u8(a, i + 1) == 117
        and load_u8(a, i + 2) == 108 and load_u8(a, i + 3) == 108
    )


@njit(cache=True, nogil=True, inline="always")
def _is_field(a: int, s: int, ln: int, words: np.ndarray, f: int) -> bool:  # pragma: no cover
    """Whether the key ``a[s:s + ln]`` is field ``f`` (needs 32 bytes of input from ``s``).

    ``words[f]``: the name's length, then (mask, value) of its bytes 0-8, 8-16 and its last 8
    (each load masked to the name's bytes): three loads and compares, no loop.
    """
    return bool(
        np.int64(words[f, 0]) == ln
        and (load_u64(a, s) & words[f, 1]) == words[f, 2]
        and (load_u64(a, s + 8) & words[f, 3]) == words[f, 4]
        and (load_u64(a, s + int(words[f, 5])) & words[f, 6]) == words[f, 7]
    )


@njit(cache=True, nogil=True)
def _field(
    a: int, s: int, e: int, n: int, names: np.ndarray, name_off: np.ndarray, words: np.ndarray
) -> int:  # pragma: no cover - compiled
    """Which wanted field the key ``a[s:e]`` names (-1: none)."""
    ln = e - s
    if s + 32 > n or ln > 24:
        return _field_slow(a, s, e, names, name_off)
    for f in range(words.shape[0]):
        if _is_field(a, s, ln, words, f):
            return f
    return -1


def _name_words(encoded: list[bytes]) -> np.ndarray:
    """The rows of ``words`` for :func:`_is_field` (names of up to 24 bytes; longer: none)."""
    rows = []
    for e in encoded:
        ln = len(e)
        if ln > 24:
            rows.append([2**63, 0, 1, 0, 0, 0, 0, 0])  # never matches: _field_slow reads it
            continue
        pad = e + b"\0" * 32

        def part(lo: int, hi: int, pad: bytes = pad, ln: int = ln) -> tuple[int, int]:
            k = max(0, min(hi, ln) - lo)
            mask = (1 << (8 * k)) - 1
            return mask, int.from_bytes(pad[lo : lo + 8], "little") & mask

        last = max(0, ln - 8)
        rows.append([ln, *part(0, 8), *part(8, 16), last, *part(last, last + 8)])
    return np.array(rows, dtype=np.uint64).reshape(len(encoded), 8)


@njit(cache=True, nogil=True, inline="always")
def _num(a: int, i: int, n: int, c: int, tab: int, p10: int) -> tuple[int, int, float]:
    """The number at ``a + i`` (first byte ``c``).

    :func:`parse_number` for a plain number, :func:`_number` (``NaN``, ``Infinity``, another
    type) otherwise.
    """  # pragma: no cover
    if 48 <= c <= 57 or (c == 45 and 48 <= _byte(a, i + 1, n) <= 57):
        return parse_number(a, i, n, tab, p10)
    return _number(a, i, n, tab, p10, False)


@njit(cache=True, nogil=True)
def _field_slow(
    a: int, s: int, e: int, names: np.ndarray, name_off: np.ndarray
) -> int:  # pragma: no cover - compiled
    """:func:`_field` byte by byte (a short key in the last 8 bytes of the file)."""
    nf = name_off.shape[0] - 1
    ln = e - s
    for f in range(nf):
        s0 = name_off[f]
        if name_off[f + 1] - s0 != ln:
            continue
        same = True
        for k in range(ln):
            if load_u8(a, s + k) != names[s0 + k]:
                same = False
                break
        if same:
            return f
    return -1


@njit(cache=True, nogil=True, inline="always")
def _refuse(st: np.ndarray, i: int, reason: int) -> int:  # pragma: no cover - compiled
    st[_ERRPOS] = i
    st[_REASON] = reason
    return _REFUSED


@njit(cache=True, nogil=True)
def _parse(
    a: int, n: int, stop: int, tab: int, p10: int, st: np.ndarray,
    names: np.ndarray, name_off: np.ndarray, words: np.ndarray, kinds: np.ndarray,
    slots: np.ndarray, str_fields: np.ndarray, span: np.ndarray, filt: int,
    valid: np.ndarray, f64: np.ndarray, i64: np.ndarray, b8: np.ndarray,
    soff: np.ndarray, sdat: np.ndarray, loff: np.ndarray, lval: np.ndarray,
    toff: np.ndarray, tsoff: np.ndarray, tdat: np.ndarray, exact: np.ndarray,
) -> int:  # pragma: no cover - compiled
    """Parse records from ``st[_POS]`` until past ``stop`` (a pause), the end, or a refusal.

    A record is written whole or not at all: when a buffer is full the parser stops at the
    record's start (``_FULLCODE``, ``st[_FULL]`` says which) and the caller grows it.
    """
    nf = kinds.shape[0]
    i = st[_POS]
    row = st[_ROWS]
    ne = st[_NEXACT]
    cap = valid.shape[1]
    if st[_PHASE] == 2:
        return _DONE
    if st[_PHASE] == 0:
        i = _ws(a, 0, n)
        if _byte(a, i, n) != 91:
            return _refuse(st, i, 1)
        i = _ws(a, i + 1, n)
        if _byte(a, i, n) == 93:
            i = _ws(a, i + 1, n)
            if i != n:
                return _refuse(st, i, 9)
            st[_POS] = i
            st[_PHASE] = 2
            return _DONE
        st[_PHASE] = 1
    n_str = soff.shape[0]
    n_list = loff.shape[0]
    n_tl = toff.shape[0]
    scap = sdat.shape[1]
    vcap = lval.shape[1]
    tscap = tsoff.shape[1] - 1
    tdcap = tdat.shape[1]
    ecap = exact.shape[0]
    nonascii = st[_NONASCII]
    sdat_addr = sdat.ctypes.data
    tdat_addr = tdat.ctypes.data
    order = np.full(64, -1, dtype=np.int64)  # the field at each key position, last record
    while True:
        if i >= stop:
            st[_POS] = i
            st[_ROWS] = row
            st[_NEXACT] = ne
            st[_NONASCII] = nonascii
            return _PAUSED
        if _byte(a, i, n) != 123:
            return _refuse(st, i, 2)
        rec = i
        ne0 = ne
        if row >= cap:
            st[_FULL] = _F_ROWS
            break
        for s in range(n_list):
            loff[s, row + 1] = loff[s, row]
        for s in range(n_tl):
            toff[s, row + 1] = toff[s, row]
        seen = 0  # the wanted fields met in this record (a second one is refused)
        got = 0  # those with a value (not null): their validity, written with the row
        kpos = 0
        full = 0
        i = _ws(a, i + 1, n)
        c = _byte(a, i, n)
        if c == 125:
            i += 1
        else:
            while True:
                if c != 34:
                    return _refuse(st, i, 3)
                ks = i + 1
                j, fl = _string(a, i, n)
                if j < 0:
                    return _refuse(st, i, 3)
                if fl:
                    return _refuse(st, i, 4)  # escaped or not ASCII
                i = _ws(a, j, n)
                if _byte(a, i, n) != 58:
                    return _refuse(st, i, 3)
                i = _ws(a, i + 1, n)
                # Records repeat their fields' order: try the field of the last record first.
                f = int(order[kpos]) if kpos < 64 else -1
                if not (f >= 0 and ks + 32 <= n and _is_field(a, ks, j - 1 - ks, words, f)):
                    f = _field(a, ks, j - 1, n, names, name_off, words)
                    if kpos < 64:
                        order[kpos] = f
                kpos += 1
                if f < 0:
                    # (a string that is not ASCII: refused, its UTF-8 is not checked here)
                    i = _skip_value(a, i, n, tab, p10, False)
                    if i < 0:
                        return _refuse(st, rec, 3)
                else:
                    bit = 1 << f
                    if seen & bit:
                        return _refuse(st, i, 5)
                    seen |= bit
                    k = kinds[f]
                    s = slots[f]
                    c = _byte(a, i, n)
                    if c == 110:
                        if not _is_null(a, i, n):
                            return _refuse(st, i, 3)
                        i += 4
                    elif k == _K_STR:
                        if c != 34:
                            return _refuse(st, i, 7)
                        j, fl = _string(a, i, n)
                        if j < 0:
                            return _refuse(st, i, 3)
                        if fl & 1:
                            return _refuse(st, i, 6)
                        nonascii |= fl & 2
                        span[s, 0] = i + 1  # copied once the record is kept
                        span[s, 1] = j - i - 2
                        got |= bit
                        i = j
                    elif k == _K_F64:
                        j, status, v = _num(a, i, n, c, tab, p10)
                        if status == OK:
                            f64[s, row] = v
                        elif status == EXACT_NEEDED:
                            if ne >= ecap:
                                full = _F_EXACT
                                break
                            exact[ne, 0] = _K_F64
                            exact[ne, 1] = s
                            exact[ne, 2] = row
                            exact[ne, 3] = i
                            exact[ne, 4] = j
                            ne += 1
                        else:
                            return _refuse(st, i, 7)
                        got |= bit
                        i = j
                    elif k == _K_I64:
                        neg = c == 45
                        j = i + 1 if neg else i
                        d0 = j
                        v_int = 0
                        while j < n:
                            d = load_u8(a, j)
                            if d < 48 or d > 57:
                                break
                            v_int = v_int * 10 + (d - 48)
                            j += 1
                        nd = j - d0
                        if nd == 0:
                            return _refuse(st, i, 7)
                        if nd > 18 or (nd > 1 and load_u8(a, d0) == 48):
                            return _refuse(st, i, 10)
                        d = _byte(a, j, n)
                        if d == 46 or d == 101 or d == 69:
                            return _refuse(st, i, 10)
                        i64[s, row] = -v_int if neg else v_int
                        got |= bit
                        i = j
                    elif k == _K_BOOL:
                        if (
                            c == 116 and _byte(a, i + 1, n) == 114 and _byte(a, i + 2, n) == 117
                            and _byte(a, i + 3, n) == 101
                        ):
                            b8[s, row] = 1
                            i += 4
                        elif (
                            c == 102 and _byte(a, i + 1, n) == 97 and _byte(a, i + 2, n) == 108
                            and _byte(a, i + 3, n) == 115 and _byte(a, i + 4, n) == 101
                        ):
                            b8[s, row] = 0
                            i += 5
                        else:
                            return _refuse(st, i, 7)
                        got |= bit
                    elif k == _K_F64S:
                        if c != 91:
                            return _refuse(st, i, 7)
                        p = loff[s, row]
                        i = _ws(a, i + 1, n)
                        if _byte(a, i, n) == 93:
                            i += 1
                        else:
                            while True:
                                c = _byte(a, i, n)
                                if c == 110:
                                    return _refuse(st, i, 11)  # null (or not a number)
                                j, status, v = _num(a, i, n, c, tab, p10)
                                if p >= vcap:
                                    full = _F_VALS
                                    break
                                if status == OK:
                                    lval[s, p] = v
                                elif status == EXACT_NEEDED:
                                    if ne >= ecap:
                                        full = _F_EXACT
                                        break
                                    exact[ne, 0] = _K_F64S
                                    exact[ne, 1] = s
                                    exact[ne, 2] = p
                                    exact[ne, 3] = i
                                    exact[ne, 4] = j
                                    ne += 1
                                else:
                                    return _refuse(st, i, 7)
                                p += 1
                                i = _ws(a, j, n)
                                c = _byte(a, i, n)
                                if c == 44:
                                    i = _ws(a, i + 1, n)
                                    continue
                                if c == 93:
                                    i += 1
                                    break
                                return _refuse(st, i, 3)
                            if full:
                                break
                        loff[s, row + 1] = p
                        got |= bit
                    elif k == _K_STRS:
                        if c != 91:
                            return _refuse(st, i, 7)
                        q = toff[s, row]
                        i = _ws(a, i + 1, n)
                        if _byte(a, i, n) == 93:
                            i += 1
                        else:
                            while True:
                                c = _byte(a, i, n)
                                if c == 110:
                                    return _refuse(st, i, 11)  # null (or not a string)
                                if c != 34:
                                    return _refuse(st, i, 7)
                                j, fl = _string(a, i, n)
                                if j < 0:
                                    return _refuse(st, i, 3)
                                if fl & 1:
                                    return _refuse(st, i, 6)
                                nonascii |= fl & 2
                                if q >= tscap:
                                    full = _F_TSTR
                                    break
                                ln = j - i - 2
                                p = tsoff[s, q]
                                if p + ln + 8 > tdcap:
                                    full = _F_TDAT
                                    break
                                _copy(tdat_addr + s * tdcap + p, a + i + 1, ln, a + n)
                                q += 1
                                tsoff[s, q] = p + ln
                                i = _ws(a, j, n)
                                c = _byte(a, i, n)
                                if c == 44:
                                    i = _ws(a, i + 1, n)
                                    continue
                                if c == 93:
                                    i += 1
                                    break
                                return _refuse(st, i, 3)
                            if full:
                                break
                        toff[s, row + 1] = q
                        got |= bit
                i = _ws(a, i, n)
                c = _byte(a, i, n)
                if c == 44:
                    i = _ws(a, i + 1, n)
                    c = _byte(a, i, n)
                    continue
                if c == 125:
                    i += 1
                    break
                return _refuse(st, i, 3)
        if full:
            st[_FULL] = full
            break
        if i - rec > _MAX_OBJECT:
            return _refuse(st, rec, 8)
        if filt >= 0 and (got >> filt) & 1 and b8[slots[filt], row] == 0:
            ne = ne0  # a record the filter drops: its row is written over
        else:
            for s in range(n_str):
                p = soff[s, row]
                if (got >> str_fields[s]) & 1:
                    ln = span[s, 1]
                    if p + ln + 8 > scap:
                        full = _F_STR
                        break
                    _copy(sdat_addr + s * scap + p, a + span[s, 0], ln, a + n)
                    p += ln
                soff[s, row + 1] = p
            if full:
                st[_FULL] = full
                break
            for f in range(nf):
                valid[f, row] = (got >> f) & 1
            row += 1
        i = _ws(a, i, n)
        c = _byte(a, i, n)
        if c == 44:
            i = _ws(a, i + 1, n)
            continue
        if c == 93:
            i = _ws(a, i + 1, n)
            if i != n:
                return _refuse(st, i, 9)
            st[_POS] = i
            st[_ROWS] = row
            st[_NEXACT] = ne
            st[_NONASCII] = nonascii
            st[_PHASE] = 2
            return _DONE
        return _refuse(st, i, 3)
    # A buffer is full: resume at this record once the caller has grown it.
    st[_POS] = rec
    st[_ROWS] = row
    st[_NEXACT] = ne0
    st[_NONASCII] = nonascii
    return _FULLCODE


def _grow(arr: np.ndarray, cap: int, used: int, extra: int = 0) -> np.ndarray:
    """``arr`` (columns x capacity) with a capacity of ``cap`` (+ ``extra``), the used part kept."""
    out = np.empty((arr.shape[0], cap + extra), dtype=arr.dtype)
    out[:, : used + extra] = arr[:, : used + extra]
    return out


def _estimate(used: int, pos: int, size: int, cap: int) -> int:
    """A new capacity: the use extrapolated to the whole file (+10 %), at least twice ``cap``."""
    guess = int(used * (size / max(pos, 1)) * 1.1) + 1024
    return max(guess, 2 * cap)


def _validity(valid: np.ndarray, rows: int) -> tuple[pa.Buffer | None, int]:
    v = valid[:rows]
    nulls = rows - int(np.count_nonzero(v))
    if nulls == 0:
        return None, 0
    return pa.py_buffer(np.packbits(v, bitorder="little")), nulls


def _offsets(off: np.ndarray) -> tuple[pa.Buffer, bool]:
    """Arrow offsets (int32 when they fit, else int64) and whether they are 64-bit."""
    if int(off[-1]) <= _INT32_OFFSETS:
        return pa.py_buffer(off.astype(np.int32)), False
    return pa.py_buffer(np.ascontiguousarray(off)), True


def _strings(off: np.ndarray, data: np.ndarray, rows: int, validity: pa.Buffer | None,
             nulls: int) -> pa.Array:
    obuf, large = _offsets(off[: rows + 1])
    dbuf = pa.py_buffer(data[: int(off[rows])]) if rows else pa.py_buffer(b"")
    typ = pa.large_string() if large else pa.string()
    return pa.Array.from_buffers(typ, rows, [validity, obuf, dbuf], null_count=nulls)


def read_table(
    path: str | Path, columns: Mapping[str, str], *, keep_unless_false: str | None = None
) -> pa.Table:
    """Read the JSON table at ``path`` into an Arrow table of ``columns`` (name -> type).

    Args:
        path: a file holding one JSON array of records.
        columns: the fields to read and their DuckDB type names (see :data:`KINDS`).
        keep_unless_false: a ``BOOLEAN`` column: drop the records where it is ``false`` (as
            ``where col is distinct from false``); the dropped records are still validated.

    Returns:
        The table, one column per entry of ``columns``, in file order.

    Raises:
        FastPathRefused: the fast path does not read this file (see the module docstring); the
            caller reads it with DuckDB.
        OSError: the file cannot be read.
    """
    path = Path(path)
    names = list(columns)
    if len(names) > 62:
        raise FastPathRefused(f"{path}: more than 62 columns")
    kinds = np.array([KINDS[columns[c]] for c in names], dtype=np.int64)
    slots = np.zeros(len(names), dtype=np.int64)
    count = [0] * 6
    for f, k in enumerate(kinds.tolist()):
        slots[f] = count[k]
        count[k] += 1
    filt = names.index(keep_unless_false) if keep_unless_false is not None else -1
    if filt >= 0 and kinds[filt] != _K_BOOL:
        raise ValueError(f"keep_unless_false: {keep_unless_false!r} is not a BOOLEAN column")
    encoded = [c.encode() for c in names]
    name_bytes = np.frombuffer(b"".join(encoded) + b"\0", dtype=np.uint8)
    name_off = np.concatenate([[0], np.cumsum([len(e) for e in encoded])]).astype(np.int64)
    words = _name_words(encoded)
    str_fields = np.flatnonzero(kinds == _K_STR).astype(np.int64)

    with path.open("rb") as fh:
        size = os.fstat(fh.fileno()).st_size
        if size == 0:
            raise FastPathRefused(f"{path}: empty file")
        mm = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
    try:
        return _read(mm, path, size, names, kinds, slots, count, filt, name_bytes, name_off,
                     words, str_fields)
    finally:
        try:
            mm.close()
        except BufferError:  # a view lingers (numba's first compilation): closed when freed
            pass


def _read(
    mm: mmap.mmap, path: Path, size: int, names: list[str], kinds: np.ndarray, slots: np.ndarray,
    count: list[int], filt: int, name_bytes: np.ndarray, name_off: np.ndarray,
    words: np.ndarray, str_fields: np.ndarray,
) -> pa.Table:
    nf = len(names)
    rows_cap = 1024
    scap = vcap = tscap = tdcap = 1 << 16
    st = np.zeros(_NSTATE, dtype=np.int64)
    valid = np.empty((nf, rows_cap), dtype=np.uint8)
    f64 = np.empty((count[_K_F64], rows_cap))
    i64 = np.empty((count[_K_I64], rows_cap), dtype=np.int64)
    b8 = np.empty((count[_K_BOOL], rows_cap), dtype=np.uint8)
    soff = np.zeros((count[_K_STR], rows_cap + 1), dtype=np.int64)
    sdat = np.empty((count[_K_STR], scap), dtype=np.uint8)
    loff = np.zeros((count[_K_F64S], rows_cap + 1), dtype=np.int64)
    lval = np.empty((count[_K_F64S], vcap))
    toff = np.zeros((count[_K_STRS], rows_cap + 1), dtype=np.int64)
    tsoff = np.zeros((count[_K_STRS], tscap + 1), dtype=np.int64)
    tdat = np.empty((count[_K_STRS], tdcap), dtype=np.uint8)
    exact = np.empty((_EXACT_CAP, 5), dtype=np.int64)
    span = np.zeros((count[_K_STR], 2), dtype=np.int64)
    tab, p10 = table_addresses()
    view = np.frombuffer(mm, dtype=np.uint8)
    try:
        addr = int(view.ctypes.data)
        released = 0
        page = mmap.PAGESIZE
        while True:
            code = _parse(
                addr, size, int(st[_POS]) + _PAUSE, tab, p10, st, name_bytes, name_off, words,
                kinds, slots, str_fields, span, filt, valid, f64, i64, b8, soff, sdat, loff, lval,
                toff, tsoff, tdat, exact,
            )
            if code == _REFUSED:
                reason = _REASONS.get(int(st[_REASON]), "?")
                raise FastPathRefused(f"{path}: {reason} at byte {int(st[_ERRPOS])}")
            # Numbers to convert exactly, while their pages are still mapped.
            for kind, slot, idx, s, e in exact[: int(st[_NEXACT])].tolist():
                value = float(mm[s:e])
                if kind == _K_F64:
                    f64[slot, idx] = value
                else:
                    lval[slot, idx] = value
            st[_NEXACT] = 0
            if code == _DONE:
                break
            rows, pos = int(st[_ROWS]), int(st[_POS])
            if code == _FULLCODE:
                what = int(st[_FULL])
                if what == _F_ROWS:
                    rows_cap = _estimate(rows, pos, size, rows_cap)
                    valid = _grow(valid, rows_cap, rows)
                    f64 = _grow(f64, rows_cap, rows)
                    i64 = _grow(i64, rows_cap, rows)
                    b8 = _grow(b8, rows_cap, rows)
                    soff = _grow(soff, rows_cap, rows, 1)
                    loff = _grow(loff, rows_cap, rows, 1)
                    toff = _grow(toff, rows_cap, rows, 1)
                elif what == _F_STR:
                    used = int(soff[:, rows].max())
                    scap = _estimate(used, pos, size, scap)
                    sdat = _grow(sdat, scap, used)
                elif what == _F_VALS:
                    used = int(loff[:, rows].max())
                    vcap = _estimate(used, pos, size, vcap)
                    lval = _grow(lval, vcap, used)
                elif what == _F_TSTR:
                    used = int(toff[:, rows].max())
                    tscap = _estimate(used, pos, size, tscap)
                    tsoff = _grow(tsoff, tscap, used, 1)
                elif what == _F_TDAT:
                    used = int(tsoff[np.arange(tsoff.shape[0]), toff[:, rows]].max())
                    tdcap = _estimate(used, pos, size, tdcap)
                    tdat = _grow(tdat, tdcap, used)
                # _F_EXACT: the list was emptied above
            done = (pos // page) * page
            if done > released and hasattr(mmap, "MADV_DONTNEED"):
                mm.madvise(mmap.MADV_DONTNEED, released, done - released)
                released = done
    finally:
        del view
    return _to_arrow(st, names, kinds, slots, valid, f64, i64, b8, soff, sdat, loff, lval, toff,
                     tsoff, tdat, path)


def _to_arrow(
    st: np.ndarray, names: list[str], kinds: np.ndarray, slots: np.ndarray, valid: np.ndarray,
    f64: np.ndarray, i64: np.ndarray, b8: np.ndarray, soff: np.ndarray, sdat: np.ndarray,
    loff: np.ndarray, lval: np.ndarray, toff: np.ndarray, tsoff: np.ndarray, tdat: np.ndarray,
    path: Path,
) -> pa.Table:
    rows = int(st[_ROWS])
    arrays: list[pa.Array] = []
    for f in range(len(names)):
        k, s = int(kinds[f]), int(slots[f])
        vbuf, nulls = _validity(valid[f], rows)
        if k == _K_STR:
            arr = _strings(soff[s], sdat[s], rows, vbuf, nulls)
        elif k in (_K_F64, _K_I64):
            vals = (f64 if k == _K_F64 else i64)[s, :rows]
            if nulls:
                vals[valid[f, :rows] == 0] = 0
            typ = pa.float64() if k == _K_F64 else pa.int64()
            arr = pa.Array.from_buffers(typ, rows, [vbuf, pa.py_buffer(vals)], null_count=nulls)
        elif k == _K_BOOL:
            bits = np.packbits(b8[s, :rows] & valid[f, :rows], bitorder="little")
            arr = pa.Array.from_buffers(pa.bool_(), rows, [vbuf, pa.py_buffer(bits)],
                                        null_count=nulls)
        elif k == _K_F64S:
            obuf, large = _offsets(loff[s, : rows + 1])
            values = pa.array(lval[s, : int(loff[s, rows])])
            typ = pa.large_list(pa.float64()) if large else pa.list_(pa.float64())
            arr = pa.Array.from_buffers(typ, rows, [vbuf, obuf], null_count=nulls,
                                        children=[values])
        else:
            nstr = int(toff[s, rows])
            strings = _strings(tsoff[s], tdat[s], nstr, None, 0)
            obuf, large = _offsets(toff[s, : rows + 1])
            typ = pa.large_list(strings.type) if large else pa.list_(strings.type)
            arr = pa.Array.from_buffers(typ, rows, [vbuf, obuf], null_count=nulls,
                                        children=[strings])
        arrays.append(arr)
    table = pa.Table.from_arrays(arrays, names=names)
    if st[_NONASCII]:
        try:
            table.validate(full=True)  # UTF-8 of the strings
        except pa.ArrowInvalid as exc:
            raise FastPathRefused(f"{path}: {exc}") from None
    return table

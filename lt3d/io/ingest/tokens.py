"""Token -> row indexes over Arrow string columns, compiled (the joins of ingestion).

Every nuScenes table is keyed by a ``token`` string, and records refer to each other by token.
:class:`TokenIndex` hashes one table's tokens once (open addressing, a 32-bit fingerprint of each
key stored beside its row so that a probe compares bytes only on a likely hit) and answers
lookups of whole columns: the row of each probe, or -1. One index serves the uniqueness check,
the reference checks, the dangling-pointer counts and the joins of the output tables, where
DuckDB or ``pyarrow.compute.index_in`` would hash the same tokens again for each.

Strings are compared byte for byte, so the index is exact for any string (``''`` included); a
null probe finds nothing.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import pyarrow as pa
from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

from lt3d.io.jsonparse.floatparse import load_u8, load_u64
from lt3d.jit import njit
from lt3d.typing import NDArrayI32

_M1 = np.uint64(0x9E3779B97F4A7C15)
_M2 = np.uint64(0xBF58476D1CE4E5B9)
_M3 = np.uint64(0x94D049BB133111EB)
_U27 = np.uint64(27)
_U29 = np.uint64(29)
_U30 = np.uint64(30)
_U31 = np.uint64(31)
_U33 = np.uint64(33)
_U0 = np.uint64(0)
_U1 = np.uint64(1)
_U8 = np.uint64(8)


if TYPE_CHECKING:  # what the compiled intrinsic below does, for the type checker

    def _prefetch(addr: int) -> None:
        """Ask the CPU to fetch the cache line at ``addr`` (a hint: nothing is read or written)."""

else:

    @intrinsic
    def _prefetch(typingctx, addr):  # pragma: no cover
        """Ask the CPU to fetch the cache line at ``addr`` (a hint: nothing is read or written)."""
        sig = types.void(types.int64)

        def codegen(context, builder, signature, args):
            i8p = ir.IntType(8).as_pointer()
            i32 = ir.IntType(32)
            fn = cgutils.get_or_insert_function(
                builder.module, ir.FunctionType(ir.VoidType(), [i8p, i32, i32, i32]),
                "llvm.prefetch.p0i8",
            )
            p = builder.inttoptr(args[0], i8p)
            builder.call(fn, [p, ir.Constant(i32, 0), ir.Constant(i32, 3), ir.Constant(i32, 1)])
            return context.get_dummy_value()

        return sig, codegen


_GROUP = 16  # probes hashed (and their slots prefetched) before any is resolved


@njit(cache=True, nogil=True, inline="always")
def _hash(a: int, s: int, ln: int, end: int) -> np.uint64:  # pragma: no cover - compiled
    """A 64-bit hash of the bytes ``a[s:s + ln]`` (no byte is read at ``a + end`` or past it)."""
    h = np.uint64(ln) * _M1
    k = 0
    while k + 8 <= ln:
        h = (h ^ load_u64(a, s + k)) * _M2
        h ^= h >> _U29
        k += 8
    if k < ln:
        w = _U0
        if s + k + 8 <= end:
            w = load_u64(a, s + k) & ((_U1 << (_U8 * np.uint64(ln - k))) - _U1)
        else:
            for t in range(ln - k):
                w |= np.uint64(load_u8(a, s + k + t)) << (_U8 * np.uint64(t))
        h = (h ^ w) * _M2
        h ^= h >> _U29
    h ^= h >> _U30  # the splitmix64 finaliser
    h *= _M2
    h ^= h >> _U27
    h *= _M3
    return h ^ (h >> _U31)


@njit(cache=True, nogil=True, inline="always")
def _same(a: int, p: int, b: int, q: int, ln: int) -> bool:  # pragma: no cover - compiled
    for k in range(ln):
        if load_u8(a, p + k) != load_u8(b, q + k):
            return False
    return True


@njit(cache=True, nogil=True)
def _build(
    off: np.ndarray, a: int, end: int, valid: np.ndarray, table: np.ndarray
) -> int:  # pragma: no cover - compiled
    """Insert every valid key; return the first row whose key is already in (-1: none)."""
    mask = table.shape[0] - 1
    taddr = table.ctypes.data
    first_dup = -1
    n = off.shape[0] - 1
    hs = np.empty(_GROUP, dtype=np.uint64)
    for g in range(0, n, _GROUP):
        m = min(_GROUP, n - g)
        for t in range(m):
            r = g + t
            h = _hash(a, off[r], off[r + 1] - off[r], end)
            hs[t] = h
            _prefetch(taddr + 8 * int(h & np.uint64(mask)))
        for t in range(m):
            r = g + t
            if valid.shape[0] and not valid[r]:
                continue
            s = off[r]
            ln = off[r + 1] - s
            h = hs[t]
            fp = np.int64(h >> _U33)  # 31 bits: an entry (fp << 32 | row) is never negative
            slot = np.int64(h & np.uint64(mask))
            while True:
                e = table[slot]
                if e < 0:
                    table[slot] = (fp << 32) | r
                    break
                if (e >> 32) == fp:
                    q = e & 0xFFFFFFFF
                    qs = off[q]
                    if off[q + 1] - qs == ln and _same(a, s, a, qs, ln):
                        if first_dup < 0:
                            first_dup = r
                        break
                slot = (slot + 1) & mask
    return first_dup


@njit(cache=True, nogil=True)
def _lookup(
    off: np.ndarray, a: int, end: int, table: np.ndarray, poff: np.ndarray, pa_: int, pend: int,
    pvalid: np.ndarray, blank_is_null: bool, out: np.ndarray,
) -> int:  # pragma: no cover - compiled
    """The row of each probe in ``out`` (-1: not found or null); returns the count found."""
    mask = table.shape[0] - 1
    taddr = table.ctypes.data
    found = 0
    n = poff.shape[0] - 1
    hs = np.empty(_GROUP, dtype=np.uint64)
    for g in range(0, n, _GROUP):
        m = min(_GROUP, n - g)
        for t in range(m):
            r = g + t
            h = _hash(pa_, poff[r], poff[r + 1] - poff[r], pend)
            hs[t] = h
            _prefetch(taddr + 8 * int(h & np.uint64(mask)))
        for t in range(m):
            r = g + t
            out[r] = -1
            if pvalid.shape[0] and not pvalid[r]:
                continue
            s = poff[r]
            ln = poff[r + 1] - s
            if blank_is_null and ln == 0:
                continue
            h = hs[t]
            fp = np.int64(h >> _U33)
            slot = np.int64(h & np.uint64(mask))
            while True:
                e = table[slot]
                if e < 0:
                    break
                if (e >> 32) == fp:
                    q = e & 0xFFFFFFFF
                    qs = off[q]
                    if off[q + 1] - qs == ln and _same(pa_, s, a, qs, ln):
                        out[r] = q
                        found += 1
                        break
                slot = (slot + 1) & mask
    return found


def _table(size: int) -> np.ndarray:
    """An empty hash table (all -1)."""
    table = np.empty(size, dtype=np.int64)
    table.fill(-1)
    return table


def _parts(arr: pa.Array | pa.ChunkedArray) -> tuple[pa.Array, np.ndarray, np.ndarray, int]:
    """A string array's parts: the array (kept alive), its offsets, validity and data address.

    The offsets are int32 or int64 as stored (no copy); the validity is one bool per row, or
    empty when there is no null.
    """
    if isinstance(arr, pa.ChunkedArray):
        arr = arr.combine_chunks() if arr.num_chunks != 1 else arr.chunk(0)
    if not (pa.types.is_string(arr.type) or pa.types.is_large_string(arr.type)):
        raise TypeError(f"expected a string array, got {arr.type}")
    bufs = arr.buffers()
    dtype = np.int64 if pa.types.is_large_string(arr.type) else np.int32
    off = np.frombuffer(bufs[1], dtype=dtype)[arr.offset : arr.offset + len(arr) + 1]
    if arr.null_count:
        valid = np.asarray(arr.is_valid().to_numpy(zero_copy_only=False), dtype=np.bool_)
    else:
        valid = np.zeros(0, dtype=np.bool_)
    data = bufs[2]
    addr = data.address if data is not None and data.size else 0
    return arr, off, valid, int(addr)


class TokenIndex:
    """Rows of a string column by value (see the module docstring).

    Attributes:
        first_duplicate: the first row whose value an earlier row has too (-1: all distinct;
            nulls are not indexed).
    """

    def __init__(self, keys: pa.Array | pa.ChunkedArray) -> None:
        self._keys, self._off, valid, self._addr = _parts(keys)
        n = len(self._keys)
        if n >= 2**31:
            raise ValueError("TokenIndex: at most 2**31 - 1 rows")
        self._end = int(self._off[-1]) if n else 0
        size = 1 << max(4, int(2 * max(n, 1) - 1).bit_length())
        self._table = _table(size)
        self.first_duplicate = int(_build(self._off, self._addr, self._end, valid, self._table))

    def __len__(self) -> int:
        return len(self._keys)

    def lookup(self, probes: pa.Array | pa.ChunkedArray, *, blank_is_null: bool = False
               ) -> NDArrayI32:
        """The row of each probe's value (int32), -1 where none has it (and for null probes).

        ``blank_is_null``: an empty string finds nothing either (SQL ``nullif(x, '')``).
        """
        parr, poff, pvalid, paddr = _parts(probes)
        out = np.empty(len(parr), dtype=np.int32)
        pend = int(poff[-1]) if len(parr) else 0
        _lookup(self._off, self._addr, self._end, self._table, poff, paddr, pend, pvalid,
                blank_is_null, out)
        return out

"""Correctly rounded parsing of JSON numbers for compiled (numba) parsers.

:func:`parse_number` reads a JSON number from memory and returns the double nearest to it,
round-half-even: the same double as Python's ``float()`` of the text (``float(int(text))`` for
an integer token, which is how ``json`` + ``float()`` see it; so ``-0`` is ``+0.0``). The
decimal significand ``w`` (up to 19 digits, read eight at a time) and exponent ``q`` become a
double by

1. Clinger's fast path: ``w <= 2**53`` and ``|q| <= 22``: ``w`` and ``10**|q|`` are exact
   doubles, so one IEEE multiplication or division rounds once, correctly;
2. otherwise the Eisel-Lemire algorithm (D. Lemire, "Number Parsing at a Gigabyte per Second",
   Software: Practice and Experience 51(8), 2021, sections 5-8): ``w`` normalised times a
   128-bit truncated power of five, with the checks that prove the rounding is decided.

Where it is not decided (near-halfway cases, subnormals, overflow) or the significand has more
than 19 digits, :func:`parse_number` reports it and the caller converts that text with Python
(the exact method). Such numbers are rare: none in 10^6 random ``repr`` outputs.

The compiled functions take memory addresses, not arrays: numba reference-counts every array
passed to a compiled call, which costs more than parsing a number.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

from lt3d.jit import njit
from lt3d.typing import NDArrayF64, NDArrayI64

_SMALLEST_Q = -342
_LARGEST_Q = 308

#: Status of :func:`parse_number`.
OK, EXACT_NEEDED, INVALID = 0, 1, -1


def _power_of_five_table() -> np.ndarray:
    """(651, 2) uint64: high and low words of the truncated 128-bit normalised 5**q.

    For q < 0 the value is ``floor(2**b / 5**-q) + 1`` truncated to 128 bits: the table of the
    reference implementation (fast_float), which the algorithm's proof assumes.
    """
    rows = []
    for q in range(_SMALLEST_Q, _LARGEST_Q + 1):
        if q >= 0:
            v = 5**q
            if v.bit_length() < 128:  # shifted left until the top bit is bit 127
                v <<= 128 - v.bit_length()
        else:
            p5 = 5**-q
            z = p5.bit_length()
            b = 2 * z + 128 if q < -27 else z + 127
            v = (1 << b) // p5 + 1
        if v.bit_length() > 128:  # shifted right (truncated) until it fits 128 bits
            v >>= v.bit_length() - 128
        rows.append((v >> 64, v & ((1 << 64) - 1)))
    return np.ascontiguousarray(np.array(rows, dtype=np.uint64))


#: The tables, kept alive for the lifetime of the module (their addresses are passed around).
POW5_128 = _power_of_five_table()
POW10_EXACT = np.array([10.0**i for i in range(23)], dtype=np.float64)


def table_addresses() -> tuple[int, int]:
    """Addresses of :data:`POW5_128` and :data:`POW10_EXACT` for :func:`parse_number`."""
    return int(POW5_128.ctypes.data), int(POW10_EXACT.ctypes.data)


# -- LLVM intrinsics -----------------------------------------------------------------------------
if TYPE_CHECKING:  # what the compiled intrinsics below compute, for the type checker

    def load_u8(addr: int, i: int) -> int:
        """The byte at ``addr + i`` (as int64)."""

    def load_u64(addr: int, i: int) -> np.uint64:
        """The 8 bytes at ``addr + i`` as a little-endian uint64 (unaligned load)."""

    def load_f64(addr: int, i: int) -> float:
        """The double at ``addr + i``."""

    def mulhi(a: np.uint64, b: np.uint64) -> np.uint64:
        """High 64 bits of the 128-bit product of two uint64."""

    def clz64(a: np.uint64) -> np.uint64:
        """Leading zero bits of a non-zero uint64."""

    def bits_to_double(a: np.uint64) -> float:
        """Reinterpret the bits of a uint64 as a float64."""

    def load_i32(addr: int, i: int) -> int:
        """The int32 at ``addr + i`` (as int64)."""

    def store_i32(addr: int, i: int, v: int) -> None:
        """Store ``v`` as an int32 at ``addr + i``."""

    def load_i64(addr: int, i: int) -> int:
        """The int64 at ``addr + i``."""

    def store_i64(addr: int, i: int, v: int) -> None:
        """Store ``v`` as an int64 at ``addr + i``."""

    def store_f64(addr: int, i: int, v: float) -> None:
        """Store the double ``v`` at ``addr + i``."""

else:

    @intrinsic
    def load_u8(typingctx, addr, i):  # pragma: no cover
        """The byte at ``addr + i`` (as int64)."""
        sig = types.int64(types.int64, types.int64)

        def codegen(context, builder, signature, args):
            p = builder.inttoptr(builder.add(args[0], args[1]), ir.IntType(8).as_pointer())
            return builder.zext(builder.load(p), ir.IntType(64))

        return sig, codegen

    @intrinsic
    def load_u64(typingctx, addr, i):  # pragma: no cover
        """The 8 bytes at ``addr + i`` as a little-endian uint64 (unaligned load)."""
        sig = types.uint64(types.int64, types.int64)

        def codegen(context, builder, signature, args):
            p = builder.inttoptr(builder.add(args[0], args[1]), ir.IntType(64).as_pointer())
            return builder.load(p, align=1)

        return sig, codegen

    @intrinsic
    def load_f64(typingctx, addr, i):  # pragma: no cover
        """The double at ``addr + i``."""
        sig = types.float64(types.int64, types.int64)

        def codegen(context, builder, signature, args):
            p = builder.inttoptr(builder.add(args[0], args[1]), ir.DoubleType().as_pointer())
            return builder.load(p, align=1)

        return sig, codegen

    @intrinsic
    def mulhi(typingctx, a, b):  # pragma: no cover
        """High 64 bits of the 128-bit product of two uint64."""
        sig = types.uint64(types.uint64, types.uint64)

        def codegen(context, builder, signature, args):
            i128 = ir.IntType(128)
            p = builder.mul(builder.zext(args[0], i128), builder.zext(args[1], i128))
            return builder.trunc(builder.lshr(p, ir.Constant(i128, 64)), ir.IntType(64))

        return sig, codegen

    @intrinsic
    def clz64(typingctx, a):  # pragma: no cover
        """Leading zero bits of a non-zero uint64."""
        sig = types.uint64(types.uint64)

        def codegen(context, builder, signature, args):
            i64 = ir.IntType(64)
            i1 = ir.IntType(1)
            fn = cgutils.get_or_insert_function(
                builder.module, ir.FunctionType(i64, [i64, i1]), "llvm.ctlz.i64"
            )
            return builder.call(fn, [args[0], ir.Constant(i1, 1)])

        return sig, codegen

    @intrinsic
    def bits_to_double(typingctx, a):  # pragma: no cover
        """Reinterpret the bits of a uint64 as a float64."""
        sig = types.float64(types.uint64)

        def codegen(context, builder, signature, args):
            return builder.bitcast(args[0], ir.DoubleType())

        return sig, codegen

    def _loader(bits: int) -> object:
        def load(typingctx, addr, i):  # pragma: no cover
            sig = types.int64(types.int64, types.int64)

            def codegen(context, builder, signature, args):
                p = builder.inttoptr(builder.add(args[0], args[1]), ir.IntType(bits).as_pointer())
                v = builder.load(p)
                return builder.sext(v, ir.IntType(64)) if bits < 64 else v

            return sig, codegen

        return intrinsic(load)

    def _storer(kind: str) -> object:
        def store(typingctx, addr, i, v):  # pragma: no cover
            vt = types.float64 if kind == "f64" else types.int64
            sig = types.void(types.int64, types.int64, vt)

            def codegen(context, builder, signature, args):
                ty = {"f64": ir.DoubleType(), "i64": ir.IntType(64), "i32": ir.IntType(32)}[kind]
                p = builder.inttoptr(builder.add(args[0], args[1]), ty.as_pointer())
                v = builder.trunc(args[2], ty) if kind == "i32" else args[2]
                builder.store(v, p)
                return context.get_dummy_value()

            return sig, codegen

        return intrinsic(store)

    load_i32 = _loader(32)
    load_i64 = _loader(64)
    store_i32 = _storer("i32")
    store_i64 = _storer("i64")
    store_f64 = _storer("f64")


# -- conversion ----------------------------------------------------------------------------------
_U0 = np.uint64(0)
_U1 = np.uint64(1)
_U3 = np.uint64(3)
_U4 = np.uint64(4)
_U8 = np.uint64(8)
_U9 = np.uint64(9)
_U10 = np.uint64(10)
_U16 = np.uint64(16)
_U32 = np.uint64(32)
_U52 = np.uint64(52)
_U63 = np.uint64(63)
_U1E8 = np.uint64(100000000)
_M9 = np.uint64(0x1FF)
_ALL = np.uint64(0xFFFFFFFFFFFFFFFF)
_TWO53 = np.uint64(1 << 53)
_HIDDEN = np.uint64(1 << 52)
_FRAC = np.uint64((1 << 52) - 1)
_SIGN = np.uint64(1 << 63)
_F0 = np.uint64(0xF0F0F0F0F0F0F0F0)
_X06 = np.uint64(0x0606060606060606)
_X30 = np.uint64(0x3030303030303030)
_X33 = np.uint64(0x3333333333333333)
_MASK8 = np.uint64(0x000000FF000000FF)
_MUL1 = np.uint64(0x000F424000000064)
_MUL2 = np.uint64(0x0000271000000001)


@njit(cache=True, nogil=True)
def eisel_lemire(w: np.uint64, q: int, tab: int) -> tuple[bool, np.uint64]:  # pragma: no cover
    """Bits of the double nearest to ``w * 10**q`` (w > 0), or (False, 0) if not decided.

    ``tab``: the address of :data:`POW5_128`.
    """
    if q < _SMALLEST_Q or q > _LARGEST_Q:
        return False, _U0
    lz = clz64(w)
    wn = w << lz
    k = (q - _SMALLEST_Q) * 16
    t_hi = load_u64(tab, k)
    hi = mulhi(wn, t_hi)
    lo = wn * t_hi
    if (hi & _M9) == _M9:
        t_lo = load_u64(tab, k + 8)
        hi2 = mulhi(wn, t_lo)
        new_lo = lo + hi2
        if hi2 > new_lo:
            hi += _U1
        lo = new_lo
    if lo == _ALL and (q < -27 or q > 55):
        return False, _U0
    upper = hi >> _U63
    shift = upper + _U9
    mant = hi >> shift
    power2 = ((q * (152170 + 65536)) >> 16) + 63 + np.int64(upper) - np.int64(lz) + 1023
    if power2 <= 0:
        return False, _U0  # subnormal: the exact method decides
    if lo <= _U1 and q >= -4 and q <= 23 and (mant & _U3) == _U1 and (mant << shift) == hi:
        mant &= ~_U1
    mant += mant & _U1
    mant >>= _U1
    if mant >= (_HIDDEN << _U1):
        mant = _HIDDEN
        power2 += 1
    mant &= _FRAC
    if power2 >= 0x7FF:
        return False, _U0  # overflow: the exact method decides
    return True, mant | (np.uint64(power2) << _U52)


@njit(cache=True, nogil=True)
def decimal_to_double(
    w: np.uint64, q: int, neg: bool, tab: int, p10: int
) -> tuple[bool, float]:  # pragma: no cover - compiled
    """The double nearest to ``(-1)**neg * w * 10**q``; (False, nan) if not decided."""
    if w == _U0:
        return True, (-0.0 if neg else 0.0)
    if w <= _TWO53 and -22 <= q <= 22:
        v = float(w)
        if q >= 0:
            v = v * load_f64(p10, q * 8)
        else:
            v = v / load_f64(p10, -q * 8)
        return True, (-v if neg else v)
    ok, bits = eisel_lemire(w, q, tab)
    if not ok:
        return False, np.nan
    if neg:
        bits |= _SIGN
    return True, bits_to_double(bits)


@njit(cache=True, nogil=True, inline="always")
def _eight_digits(v: np.uint64) -> bool:  # pragma: no cover - compiled
    return bool(((v & _F0) | (((v + _X06) & _F0) >> _U4)) == _X33)


@njit(cache=True, nogil=True, inline="always")
def _parse_eight(v: np.uint64) -> np.uint64:  # pragma: no cover - compiled
    v = v - _X30
    v = (v * _U10) + (v >> _U8)
    return (((v & _MASK8) * _MUL1) + (((v >> _U16) & _MASK8) * _MUL2)) >> _U32


@njit(cache=True, nogil=True, inline="always")
def _digits(a: int, i: int, n: int, w: np.uint64) -> tuple[int, np.uint64]:  # pragma: no cover
    """Accumulate the decimal digits at ``a + i`` into ``w`` (wrapping); index after them."""
    while i + 8 <= n:
        v = load_u64(a, i)
        if not _eight_digits(v):
            break
        w = w * _U1E8 + _parse_eight(v)
        i += 8
    while i < n:
        c = load_u8(a, i)
        if c < 48 or c > 57:
            break
        w = w * _U10 + np.uint64(c - 48)
        i += 1
    return i, w


@njit(cache=True, nogil=True)
def parse_number(
    a: int, i: int, n: int, tab: int, p10: int
) -> tuple[int, int, float]:  # pragma: no cover - compiled
    """Parse the JSON number at ``a + i`` (bytes up to ``a + n``).

    Returns (index after it, status, value): status :data:`OK`, :data:`EXACT_NEEDED` (a valid
    number this function does not convert: use Python on the text) or :data:`INVALID` (not a
    JSON number).
    """
    neg = False
    if i < n and load_u8(a, i) == 45:
        neg = True
        i += 1
    s = i
    i, w = _digits(a, i, n, _U0)
    nint = i - s
    if nint == 0 or (nint > 1 and load_u8(a, s) == 48):
        return i, INVALID, np.nan
    nfrac = 0
    is_int = True
    if i < n and load_u8(a, i) == 46:
        is_int = False
        f0 = i + 1
        i, w = _digits(a, f0, n, w)
        nfrac = i - f0
        if nfrac == 0:
            return i, INVALID, np.nan
    e = 0
    if i < n and (load_u8(a, i) | 32) == 101:
        is_int = False
        i += 1
        eneg = False
        if i < n:
            c = load_u8(a, i)
            if c == 43 or c == 45:
                eneg = c == 45
                i += 1
        e0 = i
        while i < n:
            c = load_u8(a, i)
            if c < 48 or c > 57:
                break
            if e < 100000:
                e = e * 10 + (c - 48)
            i += 1
        if i == e0:
            return i, INVALID, np.nan
        if eneg:
            e = -e
    if nint + nfrac > 19:
        # Leading zeros do not count; more than 19 significant digits overflowed w.
        sig = nint + nfrac
        j = s
        while j < i:
            c = load_u8(a, j)
            if c == 48:
                sig -= 1
            elif c != 46:
                break
            j += 1
        if sig > 19:
            return i, EXACT_NEEDED, np.nan
    if is_int:
        if w == _U0:
            return i, OK, 0.0  # the JSON integer -0 is the int 0
        v = float(w)  # correctly rounded, as float(int)
        return i, OK, (-v if neg else v)
    ok, v = decimal_to_double(w, e - nfrac, neg, tab, p10)
    return i, (OK if ok else EXACT_NEEDED), v


@njit(cache=True, nogil=True)
def _parse_all(
    a: int, starts: NDArrayI64, ends: NDArrayI64, tab: int, p10: int, out: NDArrayF64,
    status: NDArrayI64,
) -> None:  # pragma: no cover - compiled
    for k in range(starts.shape[0]):
        end, st, v = parse_number(a, starts[k], ends[k], tab, p10)
        out[k] = v
        status[k] = st if end == ends[k] else INVALID


def parse_numbers(texts: list[str]) -> tuple[NDArrayF64, NDArrayI64]:
    """Parse JSON number texts with the compiled parser (for tests).

    Returns the values and the status of each (see :func:`parse_number`; :data:`INVALID` also
    when the text has trailing characters).
    """
    enc = [t.encode() for t in texts]
    data = np.frombuffer(b"".join(enc) + b"\0" * 8, dtype=np.uint8)
    lens = np.array([len(t) for t in enc], dtype=np.int64)
    ends = np.cumsum(lens)
    starts = ends - lens
    out = np.empty(len(texts))
    status = np.empty(len(texts), dtype=np.int64)
    tab, p10 = table_addresses()
    _parse_all(int(data.ctypes.data), starts, ends, tab, p10, out, status)
    return out, status

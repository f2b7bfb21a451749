"""The floating-point arithmetic of the reference's 2-vector norms, reproduced exactly.

The devkit computes centre distances and velocity errors as ``np.linalg.norm`` of a 2-vector,
which numpy evaluates as ``sqrt(x.dot(x))`` through BLAS ``ddot``. Whether that dot product uses
a fused multiply-add depends on the BLAS build and the CPU: on this project's machines it is
``sqrt(fma(y, y, x * x))``; elsewhere it is ``sqrt(x * x + y * y)``. lt3d probes numpy's own
``norm`` once at import and uses the same arithmetic (:data:`NORM_MODE`), so distances are equal
to the reference's to the last bit on the machine that runs both.
"""

from __future__ import annotations

import numpy as np
from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

from lt3d.jit import njit
from lt3d.typing import NDArrayF64


@intrinsic
def _fma(typingctx, a, b, c):  # type: ignore[no-untyped-def]  # pragma: no cover - compiled
    sig = types.float64(types.float64, types.float64, types.float64)

    def codegen(context, builder, signature, args):  # type: ignore[no-untyped-def]
        d = ir.DoubleType()
        fn = cgutils.get_or_insert_function(  # type: ignore[no-untyped-call]
            builder.module, ir.FunctionType(d, [d, d, d]), "llvm.fma.f64"
        )
        return builder.call(fn, args)

    return sig, codegen


@njit(cache=True, nogil=True)
def norm2(x: float, y: float, mode: int) -> float:  # pragma: no cover - compiled
    """Norm of (x, y): mode 0 plain, 1 ``sqrt(fma(y, y, x*x))``, 2 ``sqrt(fma(x, x, y*y))``."""
    if mode == 1:
        return float(np.sqrt(_fma(y, y, x * x)))  # type: ignore[call-arg]
    if mode == 2:
        return float(np.sqrt(_fma(x, x, y * y)))  # type: ignore[call-arg]
    return float(np.sqrt(x * x + y * y))


@njit(cache=True, nogil=True)
def _norm2_array(x: NDArrayF64, y: NDArrayF64, mode: int) -> NDArrayF64:  # pragma: no cover
    out = np.empty(x.shape[0])
    for i in range(x.shape[0]):
        out[i] = norm2(x[i], y[i], mode)
    return out


def norm2_array(x: NDArrayF64, y: NDArrayF64) -> NDArrayF64:
    """Element-wise norm of (x, y) with the reference's arithmetic (NaN propagates)."""
    return _norm2_array(
        np.ascontiguousarray(x, dtype=np.float64),
        np.ascontiguousarray(y, dtype=np.float64),
        NORM_MODE,
    )


def _probe() -> int:
    rng = np.random.default_rng(12345)
    v = rng.normal(0.0, 30.0, (256, 2))
    ref = np.array([np.linalg.norm(r) for r in v])
    for mode in (0, 1, 2):
        if np.array_equal(_norm2_array(v[:, 0].copy(), v[:, 1].copy(), mode), ref):
            return mode
    return 0


#: How ``np.linalg.norm`` of a 2-vector rounds on this machine (see the module docstring).
NORM_MODE: int = _probe()

"""Compiled loops of :mod:`lt3d.geometry.camera` (numba), one (box, camera) pair at a time.

The projection loop repeats the numpy arithmetic of
:func:`~lt3d.geometry.camera.project_corners_cam` operation for operation, so that its results
are the same bits: the 3 x 3 products are written as numpy's ``matmul`` evaluates them on the
machines it was checked on (``fma(x2, m2, fma(x1, m1, x0 * m0))``, then ``+ t``), every other
step is the same IEEE operation in the same order. :func:`lt3d.geometry.camera.project_box_pairs`
checks this once per process against numpy and uses numpy where it does not hold.
"""

from __future__ import annotations

from typing import Any

import llvmlite.ir as llvm_ir
import numpy as np
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

from lt3d.jit import njit
from lt3d.typing import NDArrayBool, NDArrayF64, NDArrayI64


@intrinsic
def _fma(typingctx: Any, a: Any, b: Any, c: Any) -> Any:
    """``a * b + c`` with one rounding (LLVM's ``llvm.fma.f64``)."""
    sig = types.float64(types.float64, types.float64, types.float64)

    def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
        fnty = llvm_ir.FunctionType(llvm_ir.DoubleType(), [llvm_ir.DoubleType()] * 3)
        fn = cgutils.get_or_insert_function(  # type: ignore[no-untyped-call]
            builder.module, fnty, "llvm.fma.f64"
        )
        return builder.call(fn, args)

    return sig, codegen


@njit(cache=True, nogil=True)
def _mat3(m: NDArrayF64, c: int, i: int, x: float, y: float, z: float) -> float:
    """Row ``i`` of matrix ``m[c]`` times ``(x, y, z)``, as numpy's matmul rounds it."""
    inner: float = _fma(y, m[c, i, 1], x * m[c, i, 0])  # type: ignore[call-arg]
    out: float = _fma(z, m[c, i, 2], inner)
    return out


@njit(cache=True, nogil=True)
def candidate_pairs_kernel(
    center: NDArrayF64,
    radius: NDArrayF64,
    cam_start: NDArrayI64,
    cam_count: NDArrayI64,
    rot: NDArrayF64,
    trans: NDArrayF64,
    k: NDArrayF64,
    width: NDArrayF64,
    height: NDArrayF64,
    depth: float,
    margin: float,
    out_box: NDArrayI64,
    out_cam: NDArrayI64,
) -> int:
    """Fill the pairs whose bounding sphere meets the frustum (with slack); return their count."""
    m = 0
    for i in range(center.shape[0]):
        x, y, z, r = center[i, 0], center[i, 1], center[i, 2], radius[i]
        for c in range(cam_start[i], cam_start[i] + cam_count[i]):
            px = rot[c, 0, 0] * x + rot[c, 0, 1] * y + rot[c, 0, 2] * z + trans[c, 0]
            py = rot[c, 1, 0] * x + rot[c, 1, 1] * y + rot[c, 1, 2] * z + trans[c, 1]
            pz = rot[c, 2, 0] * x + rot[c, 2, 1] * y + rot[c, 2, 2] * z + trans[c, 2]
            if pz + r < depth - margin:  # every corner behind the near plane / minimum depth
                continue
            # The four side planes through the optical centre: u < 0, u > W, v < 0, v > H (for
            # points in front of the camera, the sign of a linear form n . p).
            out = False
            for row, size in ((0, width[c]), (1, height[c])):
                a0, a1, a2 = k[c, row, 0], k[c, row, 1], k[c, row, 2]
                d = a0 * px + a1 * py + a2 * pz
                nrm = np.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
                if d + nrm * r < -margin * nrm:  # all of it at u (v) < 0
                    out = True
                    break
                b2 = a2 - size
                d = a0 * px + a1 * py + b2 * pz
                nrm = np.sqrt(a0 * a0 + a1 * a1 + b2 * b2)
                if d - nrm * r > margin * nrm:  # all of it at u > W (v > H)
                    out = True
                    break
            if out:
                continue
            out_box[m] = i
            out_cam[m] = c
            m += 1
    return m




@njit(cache=True, nogil=True)
def project_pairs_kernel(
    corners: NDArrayF64,
    box: NDArrayI64,
    cam: NDArrayI64,
    rot: NDArrayF64,
    trans: NDArrayF64,
    k: NDArrayF64,
    width: NDArrayF64,
    height: NDArrayF64,
    edges: NDArrayI64,
    clip: bool,
    depth: float,
    truncate: bool,
    out_xyxy: NDArrayF64,
    out_valid: NDArrayBool,
) -> None:
    """2D box of box ``box[p]`` (global corners) in camera ``cam[p]``, min/max rule, per pair."""
    cc = np.empty((8, 3))
    pts = np.empty((20, 3))
    for p in range(box.shape[0]):
        b, c = box[p], cam[p]
        for q in range(8):
            x, y, z = corners[b, q, 0], corners[b, q, 1], corners[b, q, 2]
            for i in range(3):
                cc[q, i] = _mat3(rot, c, i, x, y, z) + trans[c, i]
        n = 0
        if clip:
            for q in range(8):
                if cc[q, 2] >= depth:
                    pts[n, 0], pts[n, 1], pts[n, 2] = cc[q, 0], cc[q, 1], cc[q, 2]
                    n += 1
            for e in range(edges.shape[0]):
                i0, i1 = edges[e, 0], edges[e, 1]
                za, zb = cc[i0, 2], cc[i1, 2]
                if (za >= depth) != (zb >= depth):
                    t = (depth - za) / (zb - za)
                    pts[n, 0] = cc[i0, 0] + t * (cc[i1, 0] - cc[i0, 0])
                    pts[n, 1] = cc[i0, 1] + t * (cc[i1, 1] - cc[i0, 1])
                    pts[n, 2] = depth
                    n += 1
        else:
            for q in range(8):
                if cc[q, 2] > depth:
                    pts[n, 0], pts[n, 1], pts[n, 2] = cc[q, 0], cc[q, 1], cc[q, 2]
                    n += 1
        x1, y1, x2, y2 = np.inf, np.inf, -np.inf, -np.inf
        for j in range(n):
            x, y, z = pts[j, 0], pts[j, 1], pts[j, 2]
            w = _mat3(k, c, 2, x, y, z)
            u = _mat3(k, c, 0, x, y, z) / w
            v = _mat3(k, c, 1, x, y, z) / w
            if truncate:
                u, v = np.trunc(u), np.trunc(v)
            x1 = u if u < x1 else x1
            x2 = u if u > x2 else x2
            y1 = v if v < y1 else y1
            y2 = v if v > y2 else y2
        wc, hc = width[c], height[c]
        x1 = min(max(x1, 0.0), wc)
        x2 = min(max(x2, 0.0), wc)
        y1 = min(max(y1, 0.0), hc)
        y2 = min(max(y2, 0.0), hc)
        ok = n > 0 and x2 > x1 and y2 > y1
        out_valid[p] = ok
        if ok:
            out_xyxy[p, 0], out_xyxy[p, 1], out_xyxy[p, 2], out_xyxy[p, 3] = x1, y1, x2, y2
        else:
            out_xyxy[p, 0] = out_xyxy[p, 1] = out_xyxy[p, 2] = out_xyxy[p, 3] = np.nan


@njit(cache=True, nogil=True)
def corners_kernel(
    rot: NDArrayF64, size: NDArrayF64, center: NDArrayF64, signs: NDArrayF64, out: NDArrayF64
) -> None:
    """``einsum("nij,nkj->nki", rot, signs * (size / 2)) + center``, rounded as numpy's.

    The order of the sums is that of numpy's einsum on the machines it was checked on (the
    j = 0 and 2 products first).
    """
    for n in range(rot.shape[0]):
        for q in range(signs.shape[0]):
            l0 = signs[q, 0] * (size[n, 0] / 2)
            l1 = signs[q, 1] * (size[n, 1] / 2)
            l2 = signs[q, 2] * (size[n, 2] / 2)
            for i in range(3):
                out[n, q, i] = ((rot[n, i, 0] * l0 + rot[n, i, 2] * l2)
                                + rot[n, i, 1] * l1) + center[n, i]

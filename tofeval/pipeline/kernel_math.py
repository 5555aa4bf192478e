"""Scalar building blocks of the numba kernels (flood, spots): fused multiply-add, prefetch,
short vector copies, a vectorisable float64 ``atan2`` and the phase wrap.

``atan2`` has no library call, so that a loop calling it vectorises: octant reduction to
``t in [0, tan(pi/8)]`` with one division, and ``atan t = t + t^3 P(t^2)``, ``P`` a degree-10
polynomial (Chebyshev fit of the Taylor series, its own error < 1e-17 rad) evaluated by Estrin's
scheme with fused multiply-adds. Its total error is a few units in the last place: measured
< 1e-15 rad against ``numpy.arctan2`` over 10^7 phasors (tests/pipeline/test_flood_kernel.py),
i.e. < 3e-16 m of distance at 100 MHz.

numba's disk cache does not see a change here from a kernel that calls these (in another
module): clear ``__pycache__`` after editing them.
"""

from __future__ import annotations

import math

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic

from tofeval.camera import bistatic_t as _bistatic_t_py

TWO_PI = 2.0 * math.pi
HALF_PI = 0.5 * math.pi
QUARTER_PI = 0.25 * math.pi
TAN_PI_8 = math.sqrt(2.0) - 1.0
#: above this the octant reduction halves both components first (their sum would overflow)
_HUGE = 2.0**1022

# atan(t) = t + t^3 P(t^2) on 0 <= t <= tan(pi/8): Chebyshev fit (degree 10 in z = t^2) of
# the Taylor series (atan t - t) / t^3 = -1/3 + z/5 - z^2/7 + ...; max |error| of t^3 P 8e-18.
_P0 = -0.3333333333333333
_P1 = 0.1999999999999502
_P2 = -0.14285714284610704
_P3 = 0.11111111012533093
_P4 = -0.0909090450557536
_P5 = 0.07692182038862705
_P6 = -0.06664500336555067
_P7 = 0.05858085894190755
_P8 = -0.05085262191673112
_P9 = 0.0392297356127924
_P10 = -0.019178279436638367

@intrinsic
def fma(typingctx, a, b, c):
    """``a * b + c`` rounded once, float32 or float64 (LLVM's ``llvm.fma``: one instruction on
    x86-64 with FMA3)."""
    if not (isinstance(a, types.Float) and a == b == c):
        return None
    sig = a(a, b, c)

    def codegen(context, builder, signature, args):
        return builder.fma(*args)

    return sig, codegen


def _element_pointer(context, builder, aryty, ary, index):
    """LLVM pointer to element ``index`` of a 1-D numba array value: no handling of negative
    indices, no bounds check (the callers' indices are in range)."""
    a = context.make_array(aryty)(context, builder, ary)
    return cgutils.get_item_pointer(context, builder, aryty, a, [index],
                                    wraparound=False, boundscheck=False)  # fmt: skip


@intrinsic
def prefetch(typingctx, array, index):
    """Ask the CPU to bring ``array[index]`` (1-D) into its caches (LLVM's ``llvm.prefetch``: a
    hint, never a fault, whatever the index)."""
    sig = types.void(array, types.intp)

    def codegen(context, builder, signature, args):
        ptr = _element_pointer(context, builder, signature.args[0], args[0], args[1])
        i8p = ir.IntType(8).as_pointer()
        i32 = ir.IntType(32)
        fnty = ir.FunctionType(ir.VoidType(), [i8p, i32, i32, i32])
        fn = cgutils.get_or_insert_function(builder.module, fnty, "llvm.prefetch.p0")
        # read, high temporal locality, data cache
        builder.call(fn, [builder.bitcast(ptr, i8p), i32(0), i32(3), i32(1)])
        return context.get_dummy_value()

    return sig, codegen


@intrinsic
def load(typingctx, array, index):
    """``array[index]`` of a 1-D array without numba's handling of negative indices (a signed
    index costs a compare and a select per read; in a gather loop of four reads per pixel that
    was a third of its instructions). No bounds check: the index must be in range."""
    if not (isinstance(array, types.Array) and array.ndim == 1
            and isinstance(index, types.Integer)):  # fmt: skip
        return None
    sig = array.dtype(array, types.intp)

    def codegen(context, builder, signature, args):
        ptr = _element_pointer(context, builder, signature.args[0], args[0], args[1])
        return context.unpack_value(builder, signature.args[0].dtype, ptr)

    return sig, codegen


@intrinsic
def fetch_add(typingctx, array, index, value):
    """Add ``value`` to ``array[index]`` (1-D integers) atomically and return the value before
    (LLVM's ``atomicrmw add``, sequentially consistent): threads that share the array each get
    a different old value. No bounds check."""
    ok = (isinstance(array, types.Array) and array.ndim == 1
          and isinstance(array.dtype, types.Integer) and isinstance(index, types.Integer)
          and isinstance(value, types.Integer))  # fmt: skip
    if not ok:
        return None
    sig = array.dtype(array, types.intp, array.dtype)

    def codegen(context, builder, signature, args):
        ptr = _element_pointer(context, builder, signature.args[0], args[0], args[1])
        return builder.atomic_rmw("add", ptr, args[2], "seq_cst")

    return sig, codegen


def _vector_copy(width: int):
    """An intrinsic ``copy(src, i, dst, j)``: ``dst[j : j + width] = src[i : i + width]`` for
    1-D float32 or float64 arrays, as one unaligned vector load and store (converted in between
    when the dtypes differ; no bounds check: the caller's indices must be in range)."""

    @intrinsic
    def copy(typingctx, src, i, dst, j):
        ok = all(isinstance(a, types.Array) and a.ndim == 1
                 and a.dtype in (types.float32, types.float64) for a in (src, dst))  # fmt: skip
        if not ok:
            return None
        sig = types.void(src, types.intp, dst, types.intp)

        def codegen(context, builder, signature, args):
            ptrs = [_element_pointer(context, builder, signature.args[0], args[0], args[1]),
                    _element_pointer(context, builder, signature.args[2], args[2], args[3])]
            src_ty = context.get_value_type(signature.args[0].dtype)
            dst_ty = context.get_value_type(signature.args[2].dtype)
            src_vec = ir.VectorType(src_ty, width)
            dst_vec = ir.VectorType(dst_ty, width)
            value = builder.load(builder.bitcast(ptrs[0], src_vec.as_pointer()), align=1)
            if src_ty != dst_ty:
                wider = isinstance(dst_ty, ir.DoubleType)
                value = (builder.fpext if wider else builder.fptrunc)(value, dst_vec)
            builder.store(value, builder.bitcast(ptrs[1], dst_vec.as_pointer()), align=1)
            return context.get_dummy_value()

        return sig, codegen

    return copy


#: ``copy2(src, i, dst, j)`` / ``copy4``: two / four floats from ``src[i:]`` to ``dst[j:]`` in
#: one vector load and store (a table row into a block's array of structures: a gather of
#: 2 / 4 scalar loads and stores each becomes one of each)
copy2 = _vector_copy(2)
copy4 = _vector_copy(4)


@njit(cache=True, error_model="numpy")
def atan2(y: float, x: float) -> float:
    """``atan2(y, x)`` in ``[-pi, pi]`` without a library call (vectorisable); NaN in, NaN out.

    Signed zeros and infinities as in C99: ``atan2(+-0, -0) = +-pi``, ``atan2(+-inf, +-inf)``
    the odd multiples of pi/4.
    """
    return _atan2(y, x, True)


@njit(cache=True, error_model="numpy")
def atan2_moderate(y: float, x: float) -> float:
    """:func:`atan2` for arguments that are infinite, NaN or at most ``2^1022`` in magnitude
    (differences of float32 or 16-bit samples: at most 2 x 3.4e38), the same value bit for bit
    without the halving of huge arguments (a test per call fewer)."""
    return _atan2(y, x, False)


@njit(cache=True, error_model="numpy")
def _atan2(y: float, x: float, huge: bool) -> float:
    """:func:`atan2`; ``huge`` (a constant at every call): arguments above ``2^1022`` may occur."""
    ax = abs(x)
    ay = abs(y)
    swap = ay > ax
    mx = ay if swap else ax
    mn = ax if swap else ay
    if huge and mx > _HUGE:  # exact halving: mn + mx stays finite
        mx *= 0.5
        mn *= 0.5
    # atan(mn / mx), reduced to t <= tan(pi/8): t = (a - 1) / (a + 1) with a = mn / mx above
    big = mn > TAN_PI_8 * mx
    num = mn - mx if big else mn
    den = mn + mx if big else mx
    t = num / den
    if mx == 0.0:  # atan2(+-0, +-0)
        t = 0.0
    if mn == math.inf:  # both infinite: a = 1
        t = 0.0
        big = True
    z = t * t
    z2 = z * z
    z4 = z2 * z2
    a01 = fma(_P1, z, _P0)
    a23 = fma(_P3, z, _P2)
    a45 = fma(_P5, z, _P4)
    a67 = fma(_P7, z, _P6)
    a89 = fma(_P9, z, _P8)
    b0 = fma(a23, z2, a01)
    b1 = fma(a67, z2, a45)
    b2 = fma(_P10, z2, a89)
    p = fma(fma(b2, z4, b1), z4, b0)
    r = fma(t * z, p, t)
    if big:
        r = QUARTER_PI + r
    if swap:
        r = HALF_PI - r
    if math.copysign(1.0, x) < 0.0:
        r = math.pi - r
    if math.copysign(1.0, y) < 0.0:
        r = -r
    if x != x or y != y:
        r = math.nan
    return r


@njit(cache=True, error_model="numpy")
def wrap(x: float) -> float:
    """:func:`tofeval.pipeline.phasor.wrap_phase` of one value (the same operations)."""
    p = x - TWO_PI * np.floor(x * (1.0 / TWO_PI))
    if p < 0.0:
        p += TWO_PI
    if p >= TWO_PI:
        p = 0.0
    return p


def atan2_array(y, x):
    """:func:`atan2` on arrays (for tests and measurements): ``ndarray`` of float64."""
    y, x = np.broadcast_arrays(np.asarray(y, dtype=np.float64), np.asarray(x, dtype=np.float64))
    out = np.empty(y.shape)
    _atan2_array(y.ravel(), x.ravel(), out.reshape(-1))
    return out


@njit(cache=True, error_model="numpy")
def _atan2_array(y, x, out):
    for j in range(len(out)):
        out[j] = atan2(y[j], x[j])


__all__ = [
    "atan2", "atan2_array", "atan2_moderate", "copy2", "copy4", "fetch_add", "fma", "load",
    "prefetch", "wrap",
]


#: :func:`tofeval.camera.bistatic_t` compiled for the kernels (inlined: no call in their loops)
bistatic_t = njit(inline="always", cache=True)(_bistatic_t_py)

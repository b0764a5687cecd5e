"""Scalar building blocks inlined into the numba kernels: bfloat16 bit patterns,
element load / store that read and write float32 or bfloat16 (uint16) arrays alike, a
polynomial exp that vectorises, and small row helpers. Requires numba (kernels.py
imports this only where numba is installed)."""
from __future__ import annotations

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.extending import intrinsic, overload

CACHE = True   # numba caches next to the kernels' files, else in a user cache dir (NUMBA_CACHE_DIR wins)


@intrinsic
def _f32_of_bits(typingctx, x):
    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.FloatType())
    return types.float32(types.uint32), codegen


@intrinsic
def _bits_of_f32(typingctx, x):
    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.IntType(32))
    return types.uint32(types.float32), codegen


@njit(inline="always")
def _from_bf16(u):
    """float32 of a bfloat16 bit pattern (uint16)."""
    return _f32_of_bits(types.uint32(u) << types.uint32(16))


@njit(inline="always")
def _to_bf16(x):
    """x rounded to the nearest-even bfloat16, as its uint16 bit pattern."""
    b = _bits_of_f32(np.float32(x))
    return np.uint16((b + np.uint32(0x7FFF) + ((b >> np.uint32(16)) & np.uint32(1))) >> np.uint32(16))


def load(a, i, c):
    pass


def store(a, i, c, x):
    pass


def load1(a, c):
    pass


def store1(a, c, x):
    pass


# load / store: a[i, c] as float32 and a[i, c] = x, where uint16 arrays hold
# bfloat16 bit patterns (stores round to nearest even). load1 / store1: the same
# for row views x = a[i], which let LLVM vectorise the row loops (with 2-D
# indexing it re-derived addresses per element, 2x slower).
@overload(load, inline="always")
def _load(a, i, c):
    if a.dtype == types.uint16:
        return lambda a, i, c: _from_bf16(a[i, c])
    return lambda a, i, c: np.float32(a[i, c])


@overload(store, inline="always")
def _store(a, i, c, x):
    if a.dtype == types.uint16:
        def st(a, i, c, x):
            a[i, c] = _to_bf16(x)
        return st

    def st32(a, i, c, x):
        a[i, c] = x
    return st32


@overload(load1, inline="always")
def _load1(a, c):
    if a.dtype == types.uint16:
        return lambda a, c: _from_bf16(a[c])
    return lambda a, c: np.float32(a[c])


@overload(store1, inline="always")
def _store1(a, c, x):
    if a.dtype == types.uint16:
        def st(a, c, x):
            a[c] = _to_bf16(x)
        return st

    def st32(a, c, x):
        a[c] = x
    return st32


@njit(fastmath=True, inline="always", error_model="numpy")
def fast_exp(x):
    """exp(x) for x <= 0 without a libm call, so loops over it vectorise:
    2^t = 2^k 2^f, |f| <= 1/2, degree-6 polynomial (relative error ~1e-7)."""
    t = max(x, np.float32(-87.0)) * np.float32(1.4426950408889634)
    k = np.floor(t + np.float32(0.5))
    f = t - k
    p = np.float32(1.5353362e-4)
    p = p * f + np.float32(1.3398874e-3)
    p = p * f + np.float32(9.6180854e-3)
    p = p * f + np.float32(5.5503408e-2)
    p = p * f + np.float32(2.4022652e-1)
    p = p * f + np.float32(6.9314718e-1)
    p = p * f + np.float32(1.0)
    return p * _f32_of_bits(np.uint32((np.int32(k) + np.int32(127)) << np.int32(23)))


@njit(fastmath=True, cache=CACHE, nogil=True, error_model="numpy")
def max_degree(indptr):
    n = 0
    for i in range(len(indptr) - 1):
        n = max(n, indptr[i + 1] - indptr[i])
    return n


@njit(fastmath=True, inline="always", error_model="numpy")
def edge_span(indptr, i):
    """(first edge, edge count) of receiver i in a CSR graph."""
    return indptr[i], indptr[i + 1] - indptr[i]


@njit(fastmath=True, inline="always", error_model="numpy")
def zero_row(out, i, width):
    for c in range(width):
        store(out, i, c, 0.0)

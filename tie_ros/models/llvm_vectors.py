"""LLVM IR building blocks for the numba intrinsics of simd.py and simd_softmax.py:
float vector types, unaligned vector loads and stores into array data, splats and
constants, calls of LLVM's vector math intrinsics, and the tiling, folding and channel
loops of the heads-interleaved layout (see simd.py)."""
from __future__ import annotations

from llvmlite import ir
from numba import types
from numba.core import cgutils

FAST = ("fast",)
I64 = ir.IntType(64)


def vec_type(width: int) -> ir.VectorType:
    """<width x float>."""
    return ir.VectorType(ir.FloatType(), width)


def array_data(context, builder, aryty, ary):
    """The data pointer of a numba array argument."""
    return context.make_array(aryty)(context, builder, value=ary).data


def load_vec(builder, base, offset, width: int):
    """width floats from base[offset] (4-byte aligned)."""
    ptr = builder.bitcast(builder.gep(base, [offset]), vec_type(width).as_pointer())
    return builder.load(ptr, align=4)


def store_vec(builder, base, offset, v, width: int):
    """base[offset : offset + width] = v."""
    builder.store(v, builder.bitcast(builder.gep(base, [offset]), vec_type(width).as_pointer()), align=4)


def splat(builder, x, width: int):
    """A vector of width copies of the float x."""
    v = builder.insert_element(ir.Constant(vec_type(width), ir.Undefined), x, ir.Constant(ir.IntType(32), 0))
    return builder.shuffle_vector(v, v, ir.Constant(ir.VectorType(ir.IntType(32), width), [0] * width))


def const_vec(value: float, width: int):
    """A constant vector of width copies of value."""
    return ir.Constant(vec_type(width), [float(value)] * width)


def vcall(builder, name: str, width: int, *args):
    """llvm.<name>.v<width>f32(*args), fast-math."""
    fn = cgutils.get_or_insert_function(builder.module, ir.FunctionType(vec_type(width), [vec_type(width)] * len(args)),
                                        f"llvm.{name}.v{width}f32")
    return builder.call(fn, list(args), fastmath=FAST)


def packing(heads: int) -> int:
    """Channels per vector: 8 lanes where the head count divides 8."""
    return 8 // heads if heads < 8 and 8 % heads == 0 else 1


def tile(builder, v, heads: int, pack: int):
    """(h0 .. hH-1) -> (h0 .. hH-1) repeated pack times."""
    if pack == 1:
        return v
    mask = ir.Constant(ir.VectorType(ir.IntType(32), heads * pack), [i % heads for i in range(heads * pack)])
    return builder.shuffle_vector(v, v, mask)


def fold(builder, v, heads: int, pack: int, maximum: bool = False):
    """Sum (or lane-wise maximum) of the pack sub-vectors of H lanes."""
    out = None
    for k in range(pack):
        mask = ir.Constant(ir.VectorType(ir.IntType(32), heads), list(range(k * heads, (k + 1) * heads)))
        part = builder.shuffle_vector(v, v, mask) if pack > 1 else v
        if out is None:
            out = part
        elif maximum:
            out = vcall(builder, "maxnum", heads, out, part)
        else:
            out = builder.fadd(out, part, flags=FAST)
    return out


def channel_units(builder, d, heads: int, pack: int, body):
    """body(offset, width) over a token row of d channels x H heads: d // pack packed
    units of pack*H floats, then the d % pack leftover channels of H floats."""
    units = builder.udiv(d, ir.Constant(I64, pack))
    with cgutils.for_range(builder, units) as unit:
        body(builder.mul(unit.index, ir.Constant(I64, heads * pack)), heads * pack)
    if pack > 1:
        done = builder.mul(units, ir.Constant(I64, pack))
        with cgutils.for_range(builder, builder.sub(d, done)) as rest:
            body(builder.mul(builder.add(done, rest.index), ir.Constant(I64, heads)), heads)


def float32_arrays(*arrays) -> bool:
    """Whether every argument type is a C-contiguous float32 array (the intrinsics' precondition)."""
    return all(isinstance(a, types.Array) and a.dtype == types.float32 and a.layout == "C" for a in arrays)

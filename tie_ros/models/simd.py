"""Per-edge vector operations for the attention kernels, as numba intrinsics that
emit LLVM vector code directly.

Heads are stored interleaved, channel-major: channel c of head h of token j is at
[j, c, h], so one vector of W = number-of-heads lanes holds channel c of every
head. A per-edge dot product for all heads is then d vector multiply-adds with no
horizontal sums, and the weighted sum over a receiver's edges keeps one vector
accumulator per channel. (numba's own loop vectoriser turned the short per-head
loops of the plain kernels into scalar code.) The lane count comes from the
length of a tuple argument, so each head count compiles its own kernel. With fewer
than 8 heads, P = 8 / H neighbouring channels share one 8-lane vector (the layout
is unchanged: channels c .. c+P-1 of every head are contiguous), and the P partial
sums are folded at the end; leftover channels (d % P) run H lanes wide.
"""
from __future__ import annotations

from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

_FAST = ("fast",)
_I64 = ir.IntType(64)
_BLOCK = 4   # channels summed together in head_weighted_sum (independent FMA chains)


def _vector(width: int) -> ir.VectorType:
    return ir.VectorType(ir.FloatType(), width)


def _data(context, builder, aryty, ary):
    return context.make_array(aryty)(context, builder, value=ary).data


def _load(builder, base, offset, width: int):
    ptr = builder.bitcast(builder.gep(base, [offset]), _vector(width).as_pointer())
    return builder.load(ptr, align=4)


def _packing(heads: int) -> int:
    """Channels per vector: 8 lanes where the head count divides 8."""
    return 8 // heads if heads < 8 and 8 % heads == 0 else 1


def _tile(builder, v, heads: int, pack: int):
    """(h0 .. hH-1) -> (h0 .. hH-1) repeated pack times."""
    if pack == 1:
        return v
    mask = ir.Constant(ir.VectorType(ir.IntType(32), heads * pack), [i % heads for i in range(heads * pack)])
    return builder.shuffle_vector(v, v, mask)


def _fold(builder, v, heads: int, pack: int):
    """Sum of the pack sub-vectors of H lanes."""
    out = None
    for k in range(pack):
        mask = ir.Constant(ir.VectorType(ir.IntType(32), heads), list(range(k * heads, (k + 1) * heads)))
        part = builder.shuffle_vector(v, v, mask) if pack > 1 else v
        out = part if out is None else builder.fadd(out, part, flags=_FAST)
    return out


def _channel_units(builder, d, heads: int, pack: int, body):
    """body(offset, width) over a token row of d channels x H heads: d // pack packed
    units of pack*H floats, then the d % pack leftover channels of H floats."""
    units = builder.udiv(d, ir.Constant(_I64, pack))
    with cgutils.for_range(builder, units) as unit:
        body(builder.mul(unit.index, ir.Constant(_I64, heads * pack)), heads * pack)
    if pack > 1:
        done = builder.mul(units, ir.Constant(_I64, pack))
        with cgutils.for_range(builder, builder.sub(d, done)) as rest:
            body(builder.mul(builder.add(done, rest.index), ir.Constant(_I64, heads)), heads)


def _float32_arrays(*arrays) -> bool:
    return all(isinstance(a, types.Array) and a.dtype == types.float32 and a.layout == "C" for a in arrays)


def _dots_codegen(width: int, queries: int):
    """Codegen for out_k[oo + h * ostride] = sum_c query_k[qo + c W + h] * x[xo + c W + h]."""
    def codegen(context, builder, sig, args):
        tys = sig.args
        qs = [(_data(context, builder, tys[1 + 2 * k], args[1 + 2 * k]), args[2 + 2 * k]) for k in range(queries)]
        p = 1 + 2 * queries
        x, xo, d = _data(context, builder, tys[p], args[p]), args[p + 1], args[p + 2]
        outs = [_data(context, builder, tys[p + 3 + k], args[p + 3 + k]) for k in range(queries)]
        oo, ostride = args[p + 3 + queries], args[p + 4 + queries]
        pack = _packing(width)
        accs = {w: [cgutils.alloca_once_value(builder, ir.Constant(_vector(w), [0.0] * w)) for _ in range(queries)]
                for w in {width, width * pack}}

        def unit(offset, w):
            xv = _load(builder, x, builder.add(xo, offset), w)
            for (base, off), acc in zip(qs, accs[w]):
                prod = builder.fmul(_load(builder, base, builder.add(off, offset), w), xv, flags=_FAST)
                builder.store(builder.fadd(builder.load(acc), prod, flags=_FAST), acc)

        _channel_units(builder, d, width, pack, unit)
        for k, out in enumerate(outs):
            v = _fold(builder, builder.load(accs[width * pack][k]), width, pack)
            if pack > 1:
                v = builder.fadd(v, builder.load(accs[width][k]), flags=_FAST)
            for h in range(width):
                at = builder.add(oo, builder.mul(ir.Constant(_I64, h), ostride))
                builder.store(builder.extract_element(v, ir.Constant(ir.IntType(32), h)), builder.gep(out, [at]))
        return context.get_dummy_value()
    return codegen


@intrinsic
def head_dot(typingctx, lanes, a, ao, x, xo, d, out, oo, ostride):
    """out[oo + h*ostride] = a[ao:] . x[xo:] per head h (d channels, len(lanes) heads)."""
    if not (isinstance(lanes, types.UniTuple) and _float32_arrays(a, x, out)):
        return None
    return types.void(lanes, a, ao, x, xo, d, out, oo, ostride), _dots_codegen(lanes.count, 1)


@intrinsic
def head_dots(typingctx, lanes, a, ao, b, bo, x, xo, d, out_a, out_b, oo, ostride):
    """head_dot for two queries a and b against the same x, in one pass over x."""
    if not (isinstance(lanes, types.UniTuple) and _float32_arrays(a, b, x, out_a, out_b)):
        return None
    return types.void(lanes, a, ao, b, bo, x, xo, d, out_a, out_b, oo, ostride), _dots_codegen(lanes.count, 2)


@intrinsic
def head_weighted_sum(typingctx, lanes, w, x, senders, lo, n, d, acc):
    """acc[c W + h] = sum_{e < n} w[e W + h] * x[j_e d W + c W + h], j_e = senders[lo + e]:
    the attention-weighted sum of the senders' rows, every head at once."""
    if not (isinstance(lanes, types.UniTuple) and _float32_arrays(w, x, acc)
            and isinstance(senders, types.Array) and senders.dtype == types.int64):
        return None
    width = lanes.count

    def codegen(context, builder, sig, args):
        tys = sig.args
        wp, xp = _data(context, builder, tys[1], args[1]), _data(context, builder, tys[2], args[2])
        sp, lo, n, d = _data(context, builder, tys[3], args[3]), args[4], args[5], args[6]
        accp = _data(context, builder, tys[7], args[7])
        row = builder.mul(d, ir.Constant(_I64, width))
        pack = _packing(width)
        wide = width * pack
        totals = {w: [cgutils.alloca_once_value(builder, ir.Constant(_vector(w), [0.0] * w)) for _ in range(_BLOCK)]
                  for w in {width, wide}}

        def units(first, count, w):
            """count units of w floats from float offset `first`, over all edges: count
            independent accumulators."""
            cols = [builder.add(first, ir.Constant(_I64, b * w)) for b in range(count)]
            for t in totals[w][:count]:
                builder.store(ir.Constant(_vector(w), [0.0] * w), t)
            with cgutils.for_range(builder, n) as edge:
                j = builder.load(builder.gep(sp, [builder.add(lo, edge.index)]))
                wv = _load(builder, wp, builder.mul(edge.index, ir.Constant(_I64, width)), width)
                wv = _tile(builder, wv, width, w // width)
                base = builder.mul(j, row)
                for col, t in zip(cols, totals[w]):
                    xv = _load(builder, xp, builder.add(base, col), w)
                    builder.store(builder.fadd(builder.load(t), builder.fmul(wv, xv, flags=_FAST), flags=_FAST), t)
            for col, t in zip(cols, totals[w]):
                ptr = builder.bitcast(builder.gep(accp, [col]), _vector(w).as_pointer())
                builder.store(builder.load(t), ptr, align=4)

        full = builder.udiv(d, ir.Constant(_I64, pack))              # packed units in a row
        blocks = builder.udiv(full, ir.Constant(_I64, _BLOCK))
        with cgutils.for_range(builder, blocks) as blk:
            units(builder.mul(blk.index, ir.Constant(_I64, _BLOCK * wide)), _BLOCK, wide)
        with cgutils.for_range(builder, builder.sub(full, builder.mul(blocks, ir.Constant(_I64, _BLOCK)))) as rest:
            units(builder.mul(builder.add(builder.mul(blocks, ir.Constant(_I64, _BLOCK)), rest.index),
                              ir.Constant(_I64, wide)), 1, wide)
        if pack > 1:                                                  # leftover channels, H lanes
            done = builder.mul(full, ir.Constant(_I64, pack))
            with cgutils.for_range(builder, builder.sub(d, done)) as rest:
                units(builder.mul(builder.add(done, rest.index), ir.Constant(_I64, width)), 1, width)
        return context.get_dummy_value()
    return types.void(lanes, w, x, senders, lo, n, d, acc), codegen


@intrinsic
def row_max(typingctx, a, offset, n):
    """max(a[offset : offset + n]) of a float32 array (n >= 1), eight lanes at a time.
    (A max inside a numba loop keeps that loop scalar.)"""
    if not _float32_arrays(a):
        return None

    def codegen(context, builder, sig, args):
        base, off, n = _data(context, builder, sig.args[0], args[0]), args[1], args[2]
        vmax = cgutils.get_or_insert_function(builder.module, ir.FunctionType(_vector(8), [_vector(8)] * 2),
                                              "llvm.maxnum.v8f32")
        smax = cgutils.get_or_insert_function(builder.module, ir.FunctionType(ir.FloatType(), [ir.FloatType()] * 2),
                                              "llvm.maxnum.f32")
        first = builder.load(builder.gep(base, [off]))
        top = cgutils.alloca_once_value(builder, builder.insert_element(
            ir.Constant(_vector(8), ir.Undefined), first, ir.Constant(ir.IntType(32), 0)))
        builder.store(builder.shuffle_vector(builder.load(top), builder.load(top),
                                             ir.Constant(ir.VectorType(ir.IntType(32), 8), [0] * 8)), top)
        chunks = builder.udiv(n, ir.Constant(_I64, 8))
        with cgutils.for_range(builder, chunks) as loop:
            v = _load(builder, base, builder.add(off, builder.mul(loop.index, ir.Constant(_I64, 8))), 8)
            builder.store(builder.call(vmax, [builder.load(top), v]), top)
        v = builder.load(top)
        best = cgutils.alloca_once_value(builder, builder.extract_element(v, ir.Constant(ir.IntType(32), 0)))
        for k in range(1, 8):
            builder.store(builder.call(smax, [builder.load(best), builder.extract_element(
                v, ir.Constant(ir.IntType(32), k))]), best)
        done = builder.mul(chunks, ir.Constant(_I64, 8))
        with cgutils.for_range(builder, builder.sub(n, done)) as loop:
            x = builder.load(builder.gep(base, [builder.add(off, builder.add(done, loop.index))]))
            builder.store(builder.call(smax, [builder.load(best), x]), best)
        return builder.load(best)
    return types.float32(a, offset, n), codegen


@intrinsic
def head_dots3(typingctx, lanes, a, ao, b, bo, c, co, x, xo, d, out_a, out_b, out_c, oo, ostride):
    """head_dot for three queries a, b, c against the same x (the backward pass's q, r, g)."""
    if not (isinstance(lanes, types.UniTuple) and _float32_arrays(a, b, c, x, out_a, out_b, out_c)):
        return None
    sig = types.void(lanes, a, ao, b, bo, c, co, x, xo, d, out_a, out_b, out_c, oo, ostride)
    return sig, _dots_codegen(lanes.count, 3)


@intrinsic
def head_scatter_add(typingctx, lanes, coef, senders, lo, n, d, dst, src, io):
    """dst[j_e d W + c W + h] += coef[e W + h] * src[io + c W + h] for every edge e < n of a
    receiver (j_e = senders[lo + e]): a backward pass's scatter into the senders' rows."""
    if not (isinstance(lanes, types.UniTuple) and _float32_arrays(coef, dst, src)):
        return None
    width = lanes.count

    def codegen(context, builder, sig, args):
        tys = sig.args
        cp, sp = _data(context, builder, tys[1], args[1]), _data(context, builder, tys[2], args[2])
        lo, n, d = args[3], args[4], args[5]
        dp, xp, io = _data(context, builder, tys[6], args[6]), _data(context, builder, tys[7], args[7]), args[8]
        row = builder.mul(d, ir.Constant(_I64, width))
        pack = _packing(width)
        with cgutils.for_range(builder, n) as edge:
            j = builder.load(builder.gep(sp, [builder.add(lo, edge.index)]))
            cv = _load(builder, cp, builder.mul(edge.index, ir.Constant(_I64, width)), width)
            base = builder.mul(j, row)

            def unit(col, w):
                ptr = builder.bitcast(builder.gep(dp, [builder.add(base, col)]), _vector(w).as_pointer())
                add = builder.fmul(_tile(builder, cv, width, w // width), _load(builder, xp, builder.add(io, col), w),
                                   flags=_FAST)
                builder.store(builder.fadd(builder.load(ptr, align=4), add, flags=_FAST), ptr, align=4)
            _channel_units(builder, d, width, pack, unit)
        return context.get_dummy_value()
    return types.void(lanes, coef, senders, lo, n, d, dst, src, io), codegen


@intrinsic
def implicit_sender_grads(typingctx, lanes, cw, cn, ct, cm, senders, lo, n, d, ds, g, q, r, s, io):
    """The implicit attention's gradient into every sender row of a receiver i (offset io):
    ds_j += cw_e g_i + cn_e q_i + ct_e (s_j + r_i) + cm_e, all heads at once
    (coefficients per edge and head: (n, W) arrays)."""
    if not (isinstance(lanes, types.UniTuple) and _float32_arrays(cw, cn, ct, cm, ds, g, q, r, s)):
        return None
    width = lanes.count

    def codegen(context, builder, sig, args):
        tys = sig.args
        coefs = [_data(context, builder, tys[k], args[k]) for k in range(1, 5)]
        sp, lo, n, d = _data(context, builder, tys[5], args[5]), args[6], args[7], args[8]
        dsp, gp, qp, rp, ssp = (_data(context, builder, tys[k], args[k]) for k in range(9, 14))
        io = args[14]
        row = builder.mul(d, ir.Constant(_I64, width))
        pack = _packing(width)
        with cgutils.for_range(builder, n) as edge:
            j = builder.load(builder.gep(sp, [builder.add(lo, edge.index)]))
            at = builder.mul(edge.index, ir.Constant(_I64, width))
            per_edge = [_load(builder, c, at, width) for c in coefs]
            base = builder.mul(j, row)

            def unit(col, w):
                cwv, cnv, ctv, cmv = (_tile(builder, c, width, w // width) for c in per_edge)
                mine, theirs = builder.add(io, col), builder.add(base, col)
                total = builder.fadd(builder.fmul(cwv, _load(builder, gp, mine, w), flags=_FAST),
                                     builder.fmul(cnv, _load(builder, qp, mine, w), flags=_FAST), flags=_FAST)
                pair = builder.fadd(_load(builder, ssp, theirs, w), _load(builder, rp, mine, w), flags=_FAST)
                total = builder.fadd(total, builder.fmul(ctv, pair, flags=_FAST), flags=_FAST)
                total = builder.fadd(total, cmv, flags=_FAST)
                ptr = builder.bitcast(builder.gep(dsp, [theirs]), _vector(w).as_pointer())
                builder.store(builder.fadd(builder.load(ptr, align=4), total, flags=_FAST), ptr, align=4)
            _channel_units(builder, d, width, pack, unit)
        return context.get_dummy_value()
    return types.void(lanes, cw, cn, ct, cm, senders, lo, n, d, ds, g, q, r, s, io), codegen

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

The edge-major softmax passes (logits, normalisation, softmax, the implicit output)
are in simd_softmax.py, the IR building blocks both use in llvm_vectors.py.

numba's cache keys each kernel on its own file's stamp (kernels.py, block_glue.py,
attention_backward.py), not on the files of the intrinsics and helpers it inlines
(this one, simd_softmax.py, llvm_vectors.py, numba_scalars.py): after editing one of
those, clear .cache/numba (or touch the kernel files), else cached kernels keep the
old code.
"""
from __future__ import annotations

from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

from .llvm_vectors import (FAST, I64, array_data, channel_units, const_vec, float32_arrays, fold, load_vec, packing,
                           splat, store_vec, tile, vcall, vec_type)

_BLOCK = 4   # channels summed together in head_weighted_sum (independent FMA chains)


def _dots_codegen(width: int, queries: int):
    """Codegen for out_k[oo + h * ostride] = sum_c query_k[qo + c W + h] * x[xo + c W + h]."""
    def codegen(context, builder, sig, args):
        tys = sig.args
        qs = [(array_data(context, builder, tys[1 + 2 * k], args[1 + 2 * k]), args[2 + 2 * k]) for k in range(queries)]
        p = 1 + 2 * queries
        x, xo, d = array_data(context, builder, tys[p], args[p]), args[p + 1], args[p + 2]
        outs = [array_data(context, builder, tys[p + 3 + k], args[p + 3 + k]) for k in range(queries)]
        oo, ostride = args[p + 3 + queries], args[p + 4 + queries]
        pack = packing(width)
        accs = {w: [cgutils.alloca_once_value(builder, const_vec(0.0, w)) for _ in range(queries)]
                for w in {width, width * pack}}

        def unit(offset, w):
            xv = load_vec(builder, x, builder.add(xo, offset), w)
            for (base, off), acc in zip(qs, accs[w]):
                prod = builder.fmul(load_vec(builder, base, builder.add(off, offset), w), xv, flags=FAST)
                builder.store(builder.fadd(builder.load(acc), prod, flags=FAST), acc)

        channel_units(builder, d, width, pack, unit)
        for k, out in enumerate(outs):
            v = fold(builder, builder.load(accs[width * pack][k]), width, pack)
            if pack > 1:
                v = builder.fadd(v, builder.load(accs[width][k]), flags=FAST)
            for h in range(width):
                at = builder.add(oo, builder.mul(ir.Constant(I64, h), ostride))
                builder.store(builder.extract_element(v, ir.Constant(ir.IntType(32), h)), builder.gep(out, [at]))
        return context.get_dummy_value()
    return codegen


@intrinsic
def head_dot(typingctx, lanes, a, ao, x, xo, d, out, oo, ostride):
    """out[oo + h*ostride] = a[ao:] . x[xo:] per head h (d channels, len(lanes) heads)."""
    if not (isinstance(lanes, types.UniTuple) and float32_arrays(a, x, out)):
        return None
    return types.void(lanes, a, ao, x, xo, d, out, oo, ostride), _dots_codegen(lanes.count, 1)


def _pair_fold(builder, x, y, heads: int, blocks: int):
    """Two vectors of `blocks` blocks of H lanes -> one whose first half holds x's
    neighbouring block pairs summed, the second half y's (one level of a transposed fold)."""
    lanes = lambda vec, picks: [vec * blocks * heads + b * heads + h for b in picks for h in range(heads)]  # noqa: E731
    even, odd = range(0, blocks, 2), range(1, blocks, 2)
    mask = lambda picks: ir.Constant(ir.VectorType(ir.IntType(32), blocks * heads),  # noqa: E731
                                     lanes(0, picks) + lanes(1, picks))
    return builder.fadd(builder.shuffle_vector(x, y, mask(even)), builder.shuffle_vector(x, y, mask(odd)), flags=FAST)


@intrinsic
def edge_dots(typingctx, lanes, pack, units, q, r, io, s, senders, lo, n, qs, rs):
    """qs[e H + h] = q_i . s_j and rs[e H + h] = r_i . s_j per head h for the receiver's n
    edges e (j = senders[lo + e]); q_i, r_i are the rows at offset io, d = P U channels
    (P = len(pack) channels per vector, U = len(units) vectors per row). The receiver's
    rows stay in registers, and P edges' sums are folded together into one vector of
    their heads (log2 P shuffle levels instead of P - 1 per edge)."""
    if not (isinstance(lanes, types.UniTuple) and isinstance(pack, types.UniTuple) and isinstance(units, types.UniTuple)
            and float32_arrays(q, r, s, qs, rs) and isinstance(senders, types.Array)
            and senders.dtype == types.int64):
        return None
    H, P, U = lanes.count, pack.count, units.count
    W = H * P
    if P & (P - 1) or U == 0:
        return None

    def codegen(context, builder, sig, args):
        tys = sig.args
        qp, rp, io = (array_data(context, builder, tys[3], args[3]), array_data(context, builder, tys[4], args[4]),
                      args[5])
        sp, snd, lo, n = (array_data(context, builder, tys[6], args[6]), array_data(context, builder, tys[7], args[7]),
                          args[8], args[9])
        out_q, out_r = array_data(context, builder, tys[10], args[10]), array_data(context, builder, tys[11], args[11])
        at = lambda k: builder.add(io, ir.Constant(I64, k * W))  # noqa: E731
        qv = [load_vec(builder, qp, at(u), W) for u in range(U)]
        rv = [load_vec(builder, rp, at(u), W) for u in range(U)]
        row = ir.Constant(I64, U * W)

        def sums(e):
            """(q_i . s_j, r_i . s_j) partial vectors of edge e (W lanes)."""
            base = builder.mul(builder.load(builder.gep(snd, [builder.add(lo, e)])), row)
            aq = ar = None
            for u in range(U):
                sv = load_vec(builder, sp, builder.add(base, ir.Constant(I64, u * W)), W)
                pq, pr = builder.fmul(qv[u], sv, flags=FAST), builder.fmul(rv[u], sv, flags=FAST)
                aq = pq if aq is None else builder.fadd(aq, pq, flags=FAST)
                ar = pr if ar is None else builder.fadd(ar, pr, flags=FAST)
            return aq, ar

        groups = builder.udiv(n, ir.Constant(I64, P))
        with cgutils.for_range(builder, groups) as g:
            e0 = builder.mul(g.index, ir.Constant(I64, P))
            parts = [sums(builder.add(e0, ir.Constant(I64, k))) for k in range(P)]
            for which, out in ((0, out_q), (1, out_r)):
                level = [p[which] for p in parts]
                while len(level) > 1:
                    level = [_pair_fold(builder, level[k], level[k + 1], H, P) for k in range(0, len(level), 2)]
                store_vec(builder, out, builder.mul(e0, ir.Constant(I64, H)), level[0], W)
        with cgutils.for_range(builder, builder.sub(n, builder.mul(groups, ir.Constant(I64, P)))) as rest:
            e = builder.add(builder.mul(groups, ir.Constant(I64, P)), rest.index)
            for v, out in zip(sums(e), (out_q, out_r)):
                store_vec(builder, out, builder.mul(e, ir.Constant(I64, H)), fold(builder, v, H, P), H)
        return context.get_dummy_value()
    return types.void(lanes, pack, units, q, r, io, s, senders, lo, n, qs, rs), codegen


@intrinsic
def head_weighted_sum(typingctx, lanes, w, x, senders, lo, n, d, acc):
    """acc[c W + h] = sum_{e < n} w[e W + h] * x[j_e d W + c W + h], j_e = senders[lo + e]:
    the attention-weighted sum of the senders' rows, every head at once."""
    if not (isinstance(lanes, types.UniTuple) and float32_arrays(w, x, acc)
            and isinstance(senders, types.Array) and senders.dtype == types.int64):
        return None
    width = lanes.count

    def codegen(context, builder, sig, args):
        tys = sig.args
        wp, xp = array_data(context, builder, tys[1], args[1]), array_data(context, builder, tys[2], args[2])
        sp, lo, n, d = array_data(context, builder, tys[3], args[3]), args[4], args[5], args[6]
        accp = array_data(context, builder, tys[7], args[7])
        row = builder.mul(d, ir.Constant(I64, width))
        pack = packing(width)
        wide = width * pack
        totals = {w: [cgutils.alloca_once_value(builder, const_vec(0.0, w)) for _ in range(_BLOCK)]
                  for w in {width, wide}}

        def units(first, count, w):
            """count units of w floats from float offset `first`, over all edges: count
            independent accumulators."""
            cols = [builder.add(first, ir.Constant(I64, b * w)) for b in range(count)]
            for t in totals[w][:count]:
                builder.store(const_vec(0.0, w), t)
            with cgutils.for_range(builder, n) as edge:
                j = builder.load(builder.gep(sp, [builder.add(lo, edge.index)]))
                wv = load_vec(builder, wp, builder.mul(edge.index, ir.Constant(I64, width)), width)
                wv = tile(builder, wv, width, w // width)
                base = builder.mul(j, row)
                for col, t in zip(cols, totals[w]):
                    xv = load_vec(builder, xp, builder.add(base, col), w)
                    builder.store(builder.fadd(builder.load(t), builder.fmul(wv, xv, flags=FAST), flags=FAST), t)
            for col, t in zip(cols, totals[w]):
                store_vec(builder, accp, col, builder.load(t), w)

        full = builder.udiv(d, ir.Constant(I64, pack))              # packed units in a row
        blocks = builder.udiv(full, ir.Constant(I64, _BLOCK))
        with cgutils.for_range(builder, blocks) as blk:
            units(builder.mul(blk.index, ir.Constant(I64, _BLOCK * wide)), _BLOCK, wide)
        with cgutils.for_range(builder, builder.sub(full, builder.mul(blocks, ir.Constant(I64, _BLOCK)))) as rest:
            units(builder.mul(builder.add(builder.mul(blocks, ir.Constant(I64, _BLOCK)), rest.index),
                              ir.Constant(I64, wide)), 1, wide)
        if pack > 1:                                                  # leftover channels, H lanes
            done = builder.mul(full, ir.Constant(I64, pack))
            with cgutils.for_range(builder, builder.sub(d, done)) as rest:
                units(builder.mul(builder.add(done, rest.index), ir.Constant(I64, width)), 1, width)
        return context.get_dummy_value()
    return types.void(lanes, w, x, senders, lo, n, d, acc), codegen


@intrinsic
def row_max(typingctx, a, offset, n):
    """max(a[offset : offset + n]) of a float32 array (n >= 1), eight lanes at a time.
    (A max inside a numba loop keeps that loop scalar.)"""
    if not float32_arrays(a):
        return None

    def codegen(context, builder, sig, args):
        base, off, n = array_data(context, builder, sig.args[0], args[0]), args[1], args[2]
        smax = cgutils.get_or_insert_function(builder.module, ir.FunctionType(ir.FloatType(), [ir.FloatType()] * 2),
                                              "llvm.maxnum.f32")
        first = builder.load(builder.gep(base, [off]))
        top = cgutils.alloca_once_value(builder, splat(builder, first, 8))
        chunks = builder.udiv(n, ir.Constant(I64, 8))
        with cgutils.for_range(builder, chunks) as loop:
            v = load_vec(builder, base, builder.add(off, builder.mul(loop.index, ir.Constant(I64, 8))), 8)
            builder.store(vcall(builder, "maxnum", 8, builder.load(top), v), top)
        v = builder.load(top)
        best = cgutils.alloca_once_value(builder, builder.extract_element(v, ir.Constant(ir.IntType(32), 0)))
        for k in range(1, 8):
            builder.store(builder.call(smax, [builder.load(best), builder.extract_element(
                v, ir.Constant(ir.IntType(32), k))]), best)
        done = builder.mul(chunks, ir.Constant(I64, 8))
        with cgutils.for_range(builder, builder.sub(n, done)) as loop:
            x = builder.load(builder.gep(base, [builder.add(off, builder.add(done, loop.index))]))
            builder.store(builder.call(smax, [builder.load(best), x]), best)
        return builder.load(best)
    return types.float32(a, offset, n), codegen


@intrinsic
def head_dots3(typingctx, lanes, a, ao, b, bo, c, co, x, xo, d, out_a, out_b, out_c, oo, ostride):
    """head_dot for three queries a, b, c against the same x (the backward pass's q, r, g)."""
    if not (isinstance(lanes, types.UniTuple) and float32_arrays(a, b, c, x, out_a, out_b, out_c)):
        return None
    sig = types.void(lanes, a, ao, b, bo, c, co, x, xo, d, out_a, out_b, out_c, oo, ostride)
    return sig, _dots_codegen(lanes.count, 3)


@intrinsic
def head_scatter_add(typingctx, lanes, coef, senders, lo, n, d, dst, src, io):
    """dst[j_e d W + c W + h] += coef[e W + h] * src[io + c W + h] for every edge e < n of a
    receiver (j_e = senders[lo + e]): a backward pass's scatter into the senders' rows."""
    if not (isinstance(lanes, types.UniTuple) and float32_arrays(coef, dst, src)):
        return None
    width = lanes.count

    def codegen(context, builder, sig, args):
        tys = sig.args
        cp, sp = array_data(context, builder, tys[1], args[1]), array_data(context, builder, tys[2], args[2])
        lo, n, d = args[3], args[4], args[5]
        dp, xp, io = (array_data(context, builder, tys[6], args[6]), array_data(context, builder, tys[7], args[7]),
                      args[8])
        row = builder.mul(d, ir.Constant(I64, width))
        pack = packing(width)
        with cgutils.for_range(builder, n) as edge:
            j = builder.load(builder.gep(sp, [builder.add(lo, edge.index)]))
            cv = load_vec(builder, cp, builder.mul(edge.index, ir.Constant(I64, width)), width)
            base = builder.mul(j, row)

            def unit(col, w):
                ptr = builder.bitcast(builder.gep(dp, [builder.add(base, col)]), vec_type(w).as_pointer())
                add = builder.fmul(tile(builder, cv, width, w // width), load_vec(builder, xp, builder.add(io, col), w),
                                   flags=FAST)
                builder.store(builder.fadd(builder.load(ptr, align=4), add, flags=FAST), ptr, align=4)
            channel_units(builder, d, width, pack, unit)
        return context.get_dummy_value()
    return types.void(lanes, coef, senders, lo, n, d, dst, src, io), codegen


@intrinsic
def implicit_sender_grads(typingctx, lanes, cw, cn, ct, cm, senders, lo, n, d, ds, g, q, r, s, io):
    """The implicit attention's gradient into every sender row of a receiver i (offset io):
    ds_j += cw_e g_i + cn_e q_i + ct_e (s_j + r_i) + cm_e, all heads at once
    (coefficients per edge and head: (n, W) arrays)."""
    if not (isinstance(lanes, types.UniTuple) and float32_arrays(cw, cn, ct, cm, ds, g, q, r, s)):
        return None
    width = lanes.count

    def codegen(context, builder, sig, args):
        tys = sig.args
        coefs = [array_data(context, builder, tys[k], args[k]) for k in range(1, 5)]
        sp, lo, n, d = array_data(context, builder, tys[5], args[5]), args[6], args[7], args[8]
        dsp, gp, qp, rp, ssp = (array_data(context, builder, tys[k], args[k]) for k in range(9, 14))
        io = args[14]
        row = builder.mul(d, ir.Constant(I64, width))
        pack = packing(width)
        with cgutils.for_range(builder, n) as edge:
            j = builder.load(builder.gep(sp, [builder.add(lo, edge.index)]))
            at = builder.mul(edge.index, ir.Constant(I64, width))
            per_edge = [load_vec(builder, c, at, width) for c in coefs]
            base = builder.mul(j, row)

            def unit(col, w):
                cwv, cnv, ctv, cmv = (tile(builder, c, width, w // width) for c in per_edge)
                mine, theirs = builder.add(io, col), builder.add(base, col)
                total = builder.fadd(builder.fmul(cwv, load_vec(builder, gp, mine, w), flags=FAST),
                                     builder.fmul(cnv, load_vec(builder, qp, mine, w), flags=FAST), flags=FAST)
                pair = builder.fadd(load_vec(builder, ssp, theirs, w), load_vec(builder, rp, mine, w), flags=FAST)
                total = builder.fadd(total, builder.fmul(ctv, pair, flags=FAST), flags=FAST)
                total = builder.fadd(total, cmv, flags=FAST)
                ptr = builder.bitcast(builder.gep(dsp, [theirs]), vec_type(w).as_pointer())
                builder.store(builder.fadd(builder.load(ptr, align=4), total, flags=FAST), ptr, align=4)
            channel_units(builder, d, width, pack, unit)
        return context.get_dummy_value()
    return types.void(lanes, cw, cn, ct, cm, senders, lo, n, d, ds, g, q, r, s, io), codegen

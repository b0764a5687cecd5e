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

numba's cache keys the kernels in kernels.py on that file's own stamp, not on this
one: after editing this file, touch kernels.py (or clear .cache/numba), else cached
kernels keep the old intrinsics.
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


def _store_vec(builder, base, offset, v, width: int):
    builder.store(v, builder.bitcast(builder.gep(base, [offset]), _vector(width).as_pointer()), align=4)


def _splat(builder, x, width: int):
    v = builder.insert_element(ir.Constant(_vector(width), ir.Undefined), x, ir.Constant(ir.IntType(32), 0))
    return builder.shuffle_vector(v, v, ir.Constant(ir.VectorType(ir.IntType(32), width), [0] * width))


def _const(value: float, width: int):
    return ir.Constant(_vector(width), [float(value)] * width)


def _vcall(builder, name: str, width: int, *args):
    fn = cgutils.get_or_insert_function(builder.module, ir.FunctionType(_vector(width), [_vector(width)] * len(args)),
                                        f"llvm.{name}.v{width}f32")
    return builder.call(fn, list(args), fastmath=_FAST)


def packing(heads: int) -> int:
    """Channels per vector: 8 lanes where the head count divides 8."""
    return 8 // heads if heads < 8 and 8 % heads == 0 else 1


def _tile(builder, v, heads: int, pack: int):
    """(h0 .. hH-1) -> (h0 .. hH-1) repeated pack times."""
    if pack == 1:
        return v
    mask = ir.Constant(ir.VectorType(ir.IntType(32), heads * pack), [i % heads for i in range(heads * pack)])
    return builder.shuffle_vector(v, v, mask)


def _fold(builder, v, heads: int, pack: int, maximum: bool = False):
    """Sum (or lane-wise maximum) of the pack sub-vectors of H lanes."""
    out = None
    for k in range(pack):
        mask = ir.Constant(ir.VectorType(ir.IntType(32), heads), list(range(k * heads, (k + 1) * heads)))
        part = builder.shuffle_vector(v, v, mask) if pack > 1 else v
        if out is None:
            out = part
        elif maximum:
            out = _vcall(builder, "maxnum", heads, out, part)
        else:
            out = builder.fadd(out, part, flags=_FAST)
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
        pack = packing(width)
        accs = {w: [cgutils.alloca_once_value(builder, _const(0.0, w)) for _ in range(queries)]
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


def _pair_fold(builder, x, y, heads: int, blocks: int):
    """Two vectors of `blocks` blocks of H lanes -> one whose first half holds x's
    neighbouring block pairs summed, the second half y's (one level of a transposed fold)."""
    lanes = lambda vec, picks: [vec * blocks * heads + b * heads + h for b in picks for h in range(heads)]  # noqa: E731
    even, odd = range(0, blocks, 2), range(1, blocks, 2)
    mask = lambda picks: ir.Constant(ir.VectorType(ir.IntType(32), blocks * heads),  # noqa: E731
                                     lanes(0, picks) + lanes(1, picks))
    return builder.fadd(builder.shuffle_vector(x, y, mask(even)), builder.shuffle_vector(x, y, mask(odd)), flags=_FAST)


@intrinsic
def edge_dots(typingctx, lanes, pack, units, q, r, io, s, senders, lo, n, qs, rs):
    """qs[e H + h] = q_i . s_j and rs[e H + h] = r_i . s_j per head h for the receiver's n
    edges e (j = senders[lo + e]); q_i, r_i are the rows at offset io, d = P U channels
    (P = len(pack) channels per vector, U = len(units) vectors per row). The receiver's
    rows stay in registers, and P edges' sums are folded together into one vector of
    their heads (log2 P shuffle levels instead of P - 1 per edge)."""
    if not (isinstance(lanes, types.UniTuple) and isinstance(pack, types.UniTuple) and isinstance(units, types.UniTuple)
            and _float32_arrays(q, r, s, qs, rs) and isinstance(senders, types.Array)
            and senders.dtype == types.int64):
        return None
    H, P, U = lanes.count, pack.count, units.count
    W = H * P
    if P & (P - 1) or U == 0:
        return None

    def codegen(context, builder, sig, args):
        tys = sig.args
        qp, rp, io = _data(context, builder, tys[3], args[3]), _data(context, builder, tys[4], args[4]), args[5]
        sp, snd, lo, n = _data(context, builder, tys[6], args[6]), _data(context, builder, tys[7], args[7]), args[8], args[9]
        out_q, out_r = _data(context, builder, tys[10], args[10]), _data(context, builder, tys[11], args[11])
        at = lambda k: builder.add(io, ir.Constant(_I64, k * W))  # noqa: E731
        qv = [_load(builder, qp, at(u), W) for u in range(U)]
        rv = [_load(builder, rp, at(u), W) for u in range(U)]
        row = ir.Constant(_I64, U * W)

        def sums(e):
            """(q_i . s_j, r_i . s_j) partial vectors of edge e (W lanes)."""
            base = builder.mul(builder.load(builder.gep(snd, [builder.add(lo, e)])), row)
            aq = ar = None
            for u in range(U):
                sv = _load(builder, sp, builder.add(base, ir.Constant(_I64, u * W)), W)
                pq, pr = builder.fmul(qv[u], sv, flags=_FAST), builder.fmul(rv[u], sv, flags=_FAST)
                aq = pq if aq is None else builder.fadd(aq, pq, flags=_FAST)
                ar = pr if ar is None else builder.fadd(ar, pr, flags=_FAST)
            return aq, ar

        groups = builder.udiv(n, ir.Constant(_I64, P))
        with cgutils.for_range(builder, groups) as g:
            e0 = builder.mul(g.index, ir.Constant(_I64, P))
            parts = [sums(builder.add(e0, ir.Constant(_I64, k))) for k in range(P)]
            for which, out in ((0, out_q), (1, out_r)):
                level = [p[which] for p in parts]
                while len(level) > 1:
                    level = [_pair_fold(builder, level[k], level[k + 1], H, P) for k in range(0, len(level), 2)]
                _store_vec(builder, out, builder.mul(e0, ir.Constant(_I64, H)), level[0], W)
        with cgutils.for_range(builder, builder.sub(n, builder.mul(groups, ir.Constant(_I64, P)))) as rest:
            e = builder.add(builder.mul(groups, ir.Constant(_I64, P)), rest.index)
            for v, out in zip(sums(e), (out_q, out_r)):
                _store_vec(builder, out, builder.mul(e, ir.Constant(_I64, H)), _fold(builder, v, H, P), H)
        return context.get_dummy_value()
    return types.void(lanes, pack, units, q, r, io, s, senders, lo, n, qs, rs), codegen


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
        pack = packing(width)
        wide = width * pack
        totals = {w: [cgutils.alloca_once_value(builder, _const(0.0, w)) for _ in range(_BLOCK)]
                  for w in {width, wide}}

        def units(first, count, w):
            """count units of w floats from float offset `first`, over all edges: count
            independent accumulators."""
            cols = [builder.add(first, ir.Constant(_I64, b * w)) for b in range(count)]
            for t in totals[w][:count]:
                builder.store(_const(0.0, w), t)
            with cgutils.for_range(builder, n) as edge:
                j = builder.load(builder.gep(sp, [builder.add(lo, edge.index)]))
                wv = _load(builder, wp, builder.mul(edge.index, ir.Constant(_I64, width)), width)
                wv = _tile(builder, wv, width, w // width)
                base = builder.mul(j, row)
                for col, t in zip(cols, totals[w]):
                    xv = _load(builder, xp, builder.add(base, col), w)
                    builder.store(builder.fadd(builder.load(t), builder.fmul(wv, xv, flags=_FAST), flags=_FAST), t)
            for col, t in zip(cols, totals[w]):
                _store_vec(builder, accp, col, builder.load(t), w)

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
        smax = cgutils.get_or_insert_function(builder.module, ir.FunctionType(ir.FloatType(), [ir.FloatType()] * 2),
                                              "llvm.maxnum.f32")
        first = builder.load(builder.gep(base, [off]))
        top = cgutils.alloca_once_value(builder, _splat(builder, first, 8))
        chunks = builder.udiv(n, ir.Constant(_I64, 8))
        with cgutils.for_range(builder, chunks) as loop:
            v = _load(builder, base, builder.add(off, builder.mul(loop.index, ir.Constant(_I64, 8))), 8)
            builder.store(_vcall(builder, "maxnum", 8, builder.load(top), v), top)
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
        pack = packing(width)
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
        pack = packing(width)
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


# ---- per-edge softmax, edge-major: the (n, W) logit rows of a receiver's edges are
# processed one W-lane vector per edge, so the per-head loops over a receiver's few
# dozen edges (which LLVM left to their scalar remainder loops) become vector code and
# the senders' (M, W) statistics are read as one vector per edge.

_LOG2E = 1.4426950408889634
_EXP_POLY = (1.5353362e-4, 1.3398874e-3, 9.6180854e-3, 5.5503408e-2, 2.4022652e-1, 6.9314718e-1, 1.0)
# receiver-record rows (rec is a float32 array of at least 8 W): inputs, then outputs
REC_MEAN, REC_SQ, REC_QSUM, REC_QR, REC_MAX, REC_DEN, REC_WSUM, REC_WMU = range(8)


def _vexp(builder, x, width: int):
    """exp(x) for x <= 0 lane-wise: 2^k 2^f with a degree-6 polynomial (as kernels._exp)."""
    t = builder.fmul(_vcall(builder, "maxnum", width, x, _const(-87.0, width)), _const(_LOG2E, width), flags=_FAST)
    k = _vcall(builder, "floor", width, builder.fadd(t, _const(0.5, width), flags=_FAST))
    f = builder.fsub(t, k, flags=_FAST)
    p = _const(_EXP_POLY[0], width)
    for c in _EXP_POLY[1:]:
        p = builder.fadd(builder.fmul(p, f, flags=_FAST), _const(c, width), flags=_FAST)
    ints = ir.VectorType(ir.IntType(32), width)
    e = builder.add(builder.fptosi(k, ints), ir.Constant(ints, [127] * width))
    scale = builder.bitcast(builder.shl(e, ir.Constant(ints, [23] * width)), _vector(width))
    return builder.fmul(p, scale, flags=_FAST)


def _edge_pack(heads: int) -> int:
    """Edges per vector in the per-edge passes: 16 lanes where the head count divides 16
    (the (n, W) logit arrays hold consecutive edges' heads contiguously)."""
    return 16 // heads if heads < 16 and 16 % heads == 0 else 1


def _edge_loop(builder, n, width: int, pack: int, body):
    """body(e0, count) over a receiver's n edges, `pack` edges at a time, then the
    leftover edges one at a time (count 1)."""
    done = ir.Constant(_I64, 0)
    if pack > 1:
        chunks = builder.udiv(n, ir.Constant(_I64, pack))
        with cgutils.for_range(builder, chunks) as chunk:
            body(builder.mul(chunk.index, ir.Constant(_I64, pack)), pack)
        done = builder.mul(chunks, ir.Constant(_I64, pack))
    with cgutils.for_range(builder, builder.sub(n, done)) as rest:
        body(builder.add(done, rest.index), 1)


def _sender_rows(builder, base, senders, lo, e0, width: int, count: int):
    """The W-float rows base[j W : j W + W] of the senders of edges e0 .. e0 + count - 1,
    side by side in one vector of count W lanes (count a power of two)."""
    parts = []
    for k in range(count):
        j = builder.load(builder.gep(senders, [builder.add(lo, builder.add(e0, ir.Constant(_I64, k)))]))
        parts.append(_load(builder, base, builder.mul(j, ir.Constant(_I64, width)), width))
    while len(parts) > 1:
        w = 2 * parts[0].type.count
        mask = ir.Constant(ir.VectorType(ir.IntType(32), w), list(range(w)))
        parts = [builder.shuffle_vector(parts[k], parts[k + 1], mask) for k in range(0, len(parts), 2)]
    return parts[0]


@intrinsic
def edge_logits(typingctx, lanes, qs, rs, ms, ss, senders, lo, n, rec, mode, inv_d, eps, scale):
    """Logits of a receiver's n edges, in place, one vector of W heads per edge
    (qs, rs: (n, W) dot products q.s_j and r.s_j; ms, ss: the senders' (M, W) means and
    sums of squares; rec: the receiver's row sums).  mode 2 (TIE, normalised):
    logit = (q.s + q.r - q_sum mu) k scale with mu = mean_r + ms_j and
    k = 1 / sqrt(max((r.r + ss_j + 2 r.s) / d + eps - mu^2, eps)); rs <- k.
    mode 1 (implicit): logit = (q.s + q.r) scale, rs <- 1.  mode 0 (dot): logit = q.s scale.
    rec[REC_MAX] <- the per-head maximum logit. 16 / W edges share one vector where W
    divides 16 (the receiver's sums tiled across them)."""
    if not (isinstance(lanes, types.UniTuple) and _float32_arrays(qs, rs, ms, ss, rec)):
        return None
    width = lanes.count
    pack = _edge_pack(width)

    def codegen(context, builder, sig, args):
        tys = sig.args
        qp, rp, mp, sp, rcp = (_data(context, builder, tys[k], args[k]) for k in (1, 2, 3, 4, 8))
        snd, lo, n, mode = _data(context, builder, tys[5], args[5]), args[6], args[7], args[9]
        widths = {width, width * pack}
        row = lambda k: _load(builder, rcp, ir.Constant(_I64, k * width), width)  # noqa: E731
        rec_rows = (row(REC_MEAN), row(REC_SQ), row(REC_QSUM), row(REC_QR))
        c = {w: dict(zip(("mean", "sq", "qsum", "qr"), (_tile(builder, v, width, w // width) for v in rec_rows)),
                     inv_d=_splat(builder, args[10], w), eps=_splat(builder, args[11], w),
                     scale=_splat(builder, args[12], w), ones=_const(1.0, w)) for w in widths}
        top = {w: cgutils.alloca_once_value(builder, _const(-3.0e38, w)) for w in widths}
        W = ir.Constant(_I64, width)

        def loop(body):
            def step(e0, count):
                w, at = width * count, builder.mul(e0, W)
                logit = body(e0, at, count, w, c[w])
                _store_vec(builder, qp, at, logit, w)
                builder.store(_vcall(builder, "maxnum", w, builder.load(top[w]), logit), top[w])
            _edge_loop(builder, n, width, pack, step)

        def tie(e0, at, count, w, c):
            msj = _sender_rows(builder, mp, snd, lo, e0, width, count)
            ssj = _sender_rows(builder, sp, snd, lo, e0, width, count)
            qs_e, rs_e = _load(builder, qp, at, w), _load(builder, rp, at, w)
            mu = builder.fadd(c["mean"], msj, flags=_FAST)
            var = builder.fadd(builder.fadd(c["sq"], ssj, flags=_FAST), builder.fadd(rs_e, rs_e, flags=_FAST),
                               flags=_FAST)
            var = builder.fsub(builder.fadd(builder.fmul(var, c["inv_d"], flags=_FAST), c["eps"], flags=_FAST),
                               builder.fmul(mu, mu, flags=_FAST), flags=_FAST)
            k = builder.fdiv(c["ones"], _vcall(builder, "sqrt", w, _vcall(builder, "maxnum", w, var, c["eps"])),
                             flags=_FAST)
            _store_vec(builder, rp, at, k, w)
            num = builder.fsub(builder.fadd(qs_e, c["qr"], flags=_FAST), builder.fmul(c["qsum"], mu, flags=_FAST),
                               flags=_FAST)
            return builder.fmul(builder.fmul(num, k, flags=_FAST), c["scale"], flags=_FAST)

        def implicit(e0, at, count, w, c):
            _store_vec(builder, rp, at, c["ones"], w)
            return builder.fmul(builder.fadd(_load(builder, qp, at, w), c["qr"], flags=_FAST), c["scale"],
                                flags=_FAST)

        def dot(e0, at, count, w, c):
            return builder.fmul(_load(builder, qp, at, w), c["scale"], flags=_FAST)

        with builder.if_else(builder.icmp_signed("==", mode, ir.Constant(mode.type, 2))) as (is_tie, other):
            with is_tie:
                loop(tie)
            with other:
                with builder.if_else(builder.icmp_signed("==", mode, ir.Constant(mode.type, 1))) as (is_imp, is_dot):
                    with is_imp:
                        loop(implicit)
                    with is_dot:
                        loop(dot)
        best = builder.load(top[width])
        if pack > 1:
            best = _vcall(builder, "maxnum", width, best, _fold(builder, builder.load(top[width * pack]), width,
                                                                pack, maximum=True))
        _store_vec(builder, rcp, ir.Constant(_I64, REC_MAX * width), best, width)
        return context.get_dummy_value()
    return types.void(lanes, qs, rs, ms, ss, senders, lo, n, rec, mode, inv_d, eps, scale), codegen


@intrinsic
def edge_softmax(typingctx, lanes, lg, kk, ms, senders, lo, n, rec, weighted):
    """After edge_logits: lg[e] <- p_e k_e with p_e = exp(logit_e - max) (the softmax
    numerators times the edges' scale; normalised by the caller).  rec[REC_DEN] <- sum p,
    rec[REC_WSUM] <- sum p k, rec[REC_WMU] <- sum p k ms_j.  Not `weighted`: k = 1, no
    ms (dot attention; kk and ms are not read). Edges packed as in edge_logits."""
    if not (isinstance(lanes, types.UniTuple) and _float32_arrays(lg, kk, ms, rec)):
        return None
    width = lanes.count
    pack = _edge_pack(width)

    def codegen(context, builder, sig, args):
        tys = sig.args
        lp, kp, mp, rcp = (_data(context, builder, tys[k], args[k]) for k in (1, 2, 3, 7))
        snd, lo, n, weighted = _data(context, builder, tys[4], args[4]), args[5], args[6], args[8]
        W = ir.Constant(_I64, width)
        widths = {width, width * pack}
        top_h = _load(builder, rcp, ir.Constant(_I64, REC_MAX * width), width)
        top = {w: _tile(builder, top_h, width, w // width) for w in widths}
        sums = {w: [cgutils.alloca_once_value(builder, _const(0.0, w)) for _ in range(3)]   # den, wsum, wmu
                for w in widths}

        def add(w, slot, v):
            builder.store(builder.fadd(builder.load(sums[w][slot]), v, flags=_FAST), sums[w][slot])

        def loop(with_k):
            def step(e0, count):
                w, at = width * count, builder.mul(e0, W)
                p = _vexp(builder, builder.fsub(_load(builder, lp, at, w), top[w], flags=_FAST), w)
                add(w, 0, p)
                if with_k:
                    wgt = builder.fmul(p, _load(builder, kp, at, w), flags=_FAST)
                    add(w, 1, wgt)
                    add(w, 2, builder.fmul(wgt, _sender_rows(builder, mp, snd, lo, e0, width, count), flags=_FAST))
                else:
                    wgt = p
                _store_vec(builder, lp, at, wgt, w)
            _edge_loop(builder, n, width, pack, step)

        if weighted.type.width > 1:
            weighted = builder.icmp_unsigned("!=", weighted, ir.Constant(weighted.type, 0))
        with builder.if_else(weighted) as (yes, no):
            with yes:
                loop(True)
            with no:
                loop(False)
                for w in widths:
                    builder.store(builder.load(sums[w][0]), sums[w][1])
        for slot, k in enumerate((REC_DEN, REC_WSUM, REC_WMU)):
            v = builder.load(sums[width][slot])
            if pack > 1:
                v = builder.fadd(v, _fold(builder, builder.load(sums[width * pack][slot]), width, pack), flags=_FAST)
            _store_vec(builder, rcp, ir.Constant(_I64, k * width), v, width)
        return context.get_dummy_value()
    return types.void(lanes, lg, kk, ms, senders, lo, n, rec, weighted), codegen


@intrinsic
def receiver_sums(typingctx, lanes, q, r, io, d, rec, inv_d):
    """rec[REC_MEAN] <- mean_c r_i (times inv_d: pass 0 for no normalisation),
    rec[REC_SQ] <- sum r_i^2, rec[REC_QSUM] <- sum q_i, rec[REC_QR] <- q_i . r_i, per head
    (the receiver's row at offset io)."""
    if not (isinstance(lanes, types.UniTuple) and _float32_arrays(q, r, rec)):
        return None
    width = lanes.count

    def codegen(context, builder, sig, args):
        tys = sig.args
        qp, rp, io, d, rcp = (_data(context, builder, tys[1], args[1]), _data(context, builder, tys[2], args[2]),
                              args[3], args[4], _data(context, builder, tys[5], args[5]))
        sums = [cgutils.alloca_once_value(builder, _const(0.0, width)) for _ in range(4)]
        with cgutils.for_range(builder, d) as c:
            at = builder.add(io, builder.mul(c.index, ir.Constant(_I64, width)))
            x, y = _load(builder, rp, at, width), _load(builder, qp, at, width)
            for slot, v in zip(sums, (x, builder.fmul(x, x, flags=_FAST), y, builder.fmul(x, y, flags=_FAST))):
                builder.store(builder.fadd(builder.load(slot), v, flags=_FAST), slot)
        mean = builder.fmul(builder.load(sums[0]), _splat(builder, args[6], width), flags=_FAST)
        for k, v in zip((REC_MEAN, REC_SQ, REC_QSUM, REC_QR), [mean] + [builder.load(s) for s in sums[1:]]):
            _store_vec(builder, rcp, ir.Constant(_I64, k * width), v, width)
        return context.get_dummy_value()
    return types.void(lanes, q, r, io, d, rec, inv_d), codegen


@intrinsic
def implicit_output(typingctx, lanes, r, io, d, acc, rec):
    """acc <- (r_i - mean) wsum + acc / den - wmu per channel: the implicit attention's
    output sum_j w_j (r_i + s_j - mu_ij) from the weighted sum of the senders' rows
    (acc, unnormalised), with rec's per-head sums after edge_softmax."""
    if not (isinstance(lanes, types.UniTuple) and _float32_arrays(r, acc, rec)):
        return None
    width = lanes.count

    def codegen(context, builder, sig, args):
        tys = sig.args
        rp, io, d = _data(context, builder, tys[1], args[1]), args[2], args[3]
        ap, rcp = _data(context, builder, tys[4], args[4]), _data(context, builder, tys[5], args[5])
        row = lambda k: _load(builder, rcp, ir.Constant(_I64, k * width), width)  # noqa: E731
        ones = _const(1.0, width)
        inv = builder.fdiv(ones, row(REC_DEN), flags=_FAST)
        mean, wsum, wmu = row(REC_MEAN), builder.fmul(row(REC_WSUM), inv, flags=_FAST), \
            builder.fmul(row(REC_WMU), inv, flags=_FAST)
        with cgutils.for_range(builder, d) as c:
            off = builder.mul(c.index, ir.Constant(_I64, width))
            x = builder.fsub(_load(builder, rp, builder.add(io, off), width), mean, flags=_FAST)
            v = builder.fadd(builder.fmul(x, wsum, flags=_FAST),
                             builder.fmul(_load(builder, ap, off, width), inv, flags=_FAST), flags=_FAST)
            _store_vec(builder, ap, off, builder.fsub(v, wmu, flags=_FAST), width)
        return context.get_dummy_value()
    return types.void(lanes, r, io, d, acc, rec), codegen

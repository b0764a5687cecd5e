"""The per-edge softmax of the attention kernels, edge-major, as numba intrinsics
(see simd.py for the heads-interleaved layout): the receiver's row sums, the logits
with TIE's normalisation, the max-shifted softmax with a polynomial exp, and the
implicit attention's output from the weighted sum of the senders' rows."""
from __future__ import annotations

from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

from .llvm_vectors import (FAST, I64, array_data, const_vec, float32_arrays, fold, load_vec, splat, store_vec, tile,
                           vcall, vec_type)

# Edge-major: the (n, W) logit rows of a receiver's edges are
# processed one W-lane vector per edge, so the per-head loops over a receiver's few
# dozen edges (which LLVM left to their scalar remainder loops) become vector code and
# the senders' (M, W) statistics are read as one vector per edge.

_LOG2E = 1.4426950408889634
_EXP_POLY = (1.5353362e-4, 1.3398874e-3, 9.6180854e-3, 5.5503408e-2, 2.4022652e-1, 6.9314718e-1, 1.0)
# receiver-record rows (rec is a float32 array of at least 8 W): inputs, then outputs
REC_MEAN, REC_SQ, REC_QSUM, REC_QR, REC_MAX, REC_DEN, REC_WSUM, REC_WMU = range(8)


def _vexp(builder, x, width: int):
    """exp(x) for x <= 0 lane-wise: 2^k 2^f with a degree-6 polynomial (as numba_scalars.fast_exp)."""
    t = builder.fmul(vcall(builder, "maxnum", width, x, const_vec(-87.0, width)), const_vec(_LOG2E, width), flags=FAST)
    k = vcall(builder, "floor", width, builder.fadd(t, const_vec(0.5, width), flags=FAST))
    f = builder.fsub(t, k, flags=FAST)
    p = const_vec(_EXP_POLY[0], width)
    for c in _EXP_POLY[1:]:
        p = builder.fadd(builder.fmul(p, f, flags=FAST), const_vec(c, width), flags=FAST)
    ints = ir.VectorType(ir.IntType(32), width)
    e = builder.add(builder.fptosi(k, ints), ir.Constant(ints, [127] * width))
    scale = builder.bitcast(builder.shl(e, ir.Constant(ints, [23] * width)), vec_type(width))
    return builder.fmul(p, scale, flags=FAST)


def _edge_pack(heads: int) -> int:
    """Edges per vector in the per-edge passes: 16 lanes where the head count divides 16
    (the (n, W) logit arrays hold consecutive edges' heads contiguously)."""
    return 16 // heads if heads < 16 and 16 % heads == 0 else 1


def _edge_loop(builder, n, width: int, pack: int, body):
    """body(e0, count) over a receiver's n edges, `pack` edges at a time, then the
    leftover edges one at a time (count 1)."""
    done = ir.Constant(I64, 0)
    if pack > 1:
        chunks = builder.udiv(n, ir.Constant(I64, pack))
        with cgutils.for_range(builder, chunks) as chunk:
            body(builder.mul(chunk.index, ir.Constant(I64, pack)), pack)
        done = builder.mul(chunks, ir.Constant(I64, pack))
    with cgutils.for_range(builder, builder.sub(n, done)) as rest:
        body(builder.add(done, rest.index), 1)


def _sender_rows(builder, base, senders, lo, e0, width: int, count: int):
    """The W-float rows base[j W : j W + W] of the senders of edges e0 .. e0 + count - 1,
    side by side in one vector of count W lanes (count a power of two)."""
    parts = []
    for k in range(count):
        j = builder.load(builder.gep(senders, [builder.add(lo, builder.add(e0, ir.Constant(I64, k)))]))
        parts.append(load_vec(builder, base, builder.mul(j, ir.Constant(I64, width)), width))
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
    if not (isinstance(lanes, types.UniTuple) and float32_arrays(qs, rs, ms, ss, rec)):
        return None
    width = lanes.count
    pack = _edge_pack(width)

    def codegen(context, builder, sig, args):
        tys = sig.args
        qp, rp, mp, sp, rcp = (array_data(context, builder, tys[k], args[k]) for k in (1, 2, 3, 4, 8))
        snd, lo, n, mode = array_data(context, builder, tys[5], args[5]), args[6], args[7], args[9]
        widths = {width, width * pack}
        row = lambda k: load_vec(builder, rcp, ir.Constant(I64, k * width), width)  # noqa: E731
        rec_rows = (row(REC_MEAN), row(REC_SQ), row(REC_QSUM), row(REC_QR))
        c = {w: dict(zip(("mean", "sq", "qsum", "qr"), (tile(builder, v, width, w // width) for v in rec_rows)),
                     inv_d=splat(builder, args[10], w), eps=splat(builder, args[11], w),
                     scale=splat(builder, args[12], w), ones=const_vec(1.0, w)) for w in widths}
        top = {w: cgutils.alloca_once_value(builder, const_vec(-3.0e38, w)) for w in widths}
        W = ir.Constant(I64, width)

        def loop(body):
            def step(e0, count):
                w, at = width * count, builder.mul(e0, W)
                logit = body(e0, at, count, w, c[w])
                store_vec(builder, qp, at, logit, w)
                builder.store(vcall(builder, "maxnum", w, builder.load(top[w]), logit), top[w])
            _edge_loop(builder, n, width, pack, step)

        def tie(e0, at, count, w, c):
            msj = _sender_rows(builder, mp, snd, lo, e0, width, count)
            ssj = _sender_rows(builder, sp, snd, lo, e0, width, count)
            qs_e, rs_e = load_vec(builder, qp, at, w), load_vec(builder, rp, at, w)
            mu = builder.fadd(c["mean"], msj, flags=FAST)
            var = builder.fadd(builder.fadd(c["sq"], ssj, flags=FAST), builder.fadd(rs_e, rs_e, flags=FAST),
                               flags=FAST)
            var = builder.fsub(builder.fadd(builder.fmul(var, c["inv_d"], flags=FAST), c["eps"], flags=FAST),
                               builder.fmul(mu, mu, flags=FAST), flags=FAST)
            k = builder.fdiv(c["ones"], vcall(builder, "sqrt", w, vcall(builder, "maxnum", w, var, c["eps"])),
                             flags=FAST)
            store_vec(builder, rp, at, k, w)
            num = builder.fsub(builder.fadd(qs_e, c["qr"], flags=FAST), builder.fmul(c["qsum"], mu, flags=FAST),
                               flags=FAST)
            return builder.fmul(builder.fmul(num, k, flags=FAST), c["scale"], flags=FAST)

        def implicit(e0, at, count, w, c):
            store_vec(builder, rp, at, c["ones"], w)
            return builder.fmul(builder.fadd(load_vec(builder, qp, at, w), c["qr"], flags=FAST), c["scale"],
                                flags=FAST)

        def dot(e0, at, count, w, c):
            return builder.fmul(load_vec(builder, qp, at, w), c["scale"], flags=FAST)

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
            best = vcall(builder, "maxnum", width, best, fold(builder, builder.load(top[width * pack]), width,
                                                                pack, maximum=True))
        store_vec(builder, rcp, ir.Constant(I64, REC_MAX * width), best, width)
        return context.get_dummy_value()
    return types.void(lanes, qs, rs, ms, ss, senders, lo, n, rec, mode, inv_d, eps, scale), codegen


@intrinsic
def edge_softmax(typingctx, lanes, lg, kk, ms, senders, lo, n, rec, weighted):
    """After edge_logits: lg[e] <- p_e k_e with p_e = exp(logit_e - max) (the softmax
    numerators times the edges' scale; normalised by the caller).  rec[REC_DEN] <- sum p,
    rec[REC_WSUM] <- sum p k, rec[REC_WMU] <- sum p k ms_j.  Not `weighted`: k = 1, no
    ms (dot attention; kk and ms are not read). Edges packed as in edge_logits."""
    if not (isinstance(lanes, types.UniTuple) and float32_arrays(lg, kk, ms, rec)):
        return None
    width = lanes.count
    pack = _edge_pack(width)

    def codegen(context, builder, sig, args):
        tys = sig.args
        lp, kp, mp, rcp = (array_data(context, builder, tys[k], args[k]) for k in (1, 2, 3, 7))
        snd, lo, n, weighted = array_data(context, builder, tys[4], args[4]), args[5], args[6], args[8]
        W = ir.Constant(I64, width)
        widths = {width, width * pack}
        top_h = load_vec(builder, rcp, ir.Constant(I64, REC_MAX * width), width)
        top = {w: tile(builder, top_h, width, w // width) for w in widths}
        sums = {w: [cgutils.alloca_once_value(builder, const_vec(0.0, w)) for _ in range(3)]   # den, wsum, wmu
                for w in widths}

        def add(w, slot, v):
            builder.store(builder.fadd(builder.load(sums[w][slot]), v, flags=FAST), sums[w][slot])

        def loop(with_k):
            def step(e0, count):
                w, at = width * count, builder.mul(e0, W)
                p = _vexp(builder, builder.fsub(load_vec(builder, lp, at, w), top[w], flags=FAST), w)
                add(w, 0, p)
                if with_k:
                    wgt = builder.fmul(p, load_vec(builder, kp, at, w), flags=FAST)
                    add(w, 1, wgt)
                    add(w, 2, builder.fmul(wgt, _sender_rows(builder, mp, snd, lo, e0, width, count), flags=FAST))
                else:
                    wgt = p
                store_vec(builder, lp, at, wgt, w)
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
                v = builder.fadd(v, fold(builder, builder.load(sums[width * pack][slot]), width, pack), flags=FAST)
            store_vec(builder, rcp, ir.Constant(I64, k * width), v, width)
        return context.get_dummy_value()
    return types.void(lanes, lg, kk, ms, senders, lo, n, rec, weighted), codegen


@intrinsic
def receiver_sums(typingctx, lanes, q, r, io, d, rec, inv_d):
    """rec[REC_MEAN] <- mean_c r_i (times inv_d: pass 0 for no normalisation),
    rec[REC_SQ] <- sum r_i^2, rec[REC_QSUM] <- sum q_i, rec[REC_QR] <- q_i . r_i, per head
    (the receiver's row at offset io)."""
    if not (isinstance(lanes, types.UniTuple) and float32_arrays(q, r, rec)):
        return None
    width = lanes.count

    def codegen(context, builder, sig, args):
        tys = sig.args
        qp, rp, io, d, rcp = (array_data(context, builder, tys[1], args[1]),
                              array_data(context, builder, tys[2], args[2]), args[3], args[4],
                              array_data(context, builder, tys[5], args[5]))
        sums = [cgutils.alloca_once_value(builder, const_vec(0.0, width)) for _ in range(4)]
        with cgutils.for_range(builder, d) as c:
            at = builder.add(io, builder.mul(c.index, ir.Constant(I64, width)))
            x, y = load_vec(builder, rp, at, width), load_vec(builder, qp, at, width)
            for slot, v in zip(sums, (x, builder.fmul(x, x, flags=FAST), y, builder.fmul(x, y, flags=FAST))):
                builder.store(builder.fadd(builder.load(slot), v, flags=FAST), slot)
        mean = builder.fmul(builder.load(sums[0]), splat(builder, args[6], width), flags=FAST)
        for k, v in zip((REC_MEAN, REC_SQ, REC_QSUM, REC_QR), [mean] + [builder.load(s) for s in sums[1:]]):
            store_vec(builder, rcp, ir.Constant(I64, k * width), v, width)
        return context.get_dummy_value()
    return types.void(lanes, q, r, io, d, rec, inv_d), codegen


@intrinsic
def implicit_output(typingctx, lanes, r, io, d, acc, rec):
    """acc <- (r_i - mean) wsum + acc / den - wmu per channel: the implicit attention's
    output sum_j w_j (r_i + s_j - mu_ij) from the weighted sum of the senders' rows
    (acc, unnormalised), with rec's per-head sums after edge_softmax."""
    if not (isinstance(lanes, types.UniTuple) and float32_arrays(r, acc, rec)):
        return None
    width = lanes.count

    def codegen(context, builder, sig, args):
        tys = sig.args
        rp, io, d = array_data(context, builder, tys[1], args[1]), args[2], args[3]
        ap, rcp = array_data(context, builder, tys[4], args[4]), array_data(context, builder, tys[5], args[5])
        row = lambda k: load_vec(builder, rcp, ir.Constant(I64, k * width), width)  # noqa: E731
        ones = const_vec(1.0, width)
        inv = builder.fdiv(ones, row(REC_DEN), flags=FAST)
        mean, wsum, wmu = row(REC_MEAN), builder.fmul(row(REC_WSUM), inv, flags=FAST), \
            builder.fmul(row(REC_WMU), inv, flags=FAST)
        with cgutils.for_range(builder, d) as c:
            off = builder.mul(c.index, ir.Constant(I64, width))
            x = builder.fsub(load_vec(builder, rp, builder.add(io, off), width), mean, flags=FAST)
            v = builder.fadd(builder.fmul(x, wsum, flags=FAST),
                             builder.fmul(load_vec(builder, ap, off, width), inv, flags=FAST), flags=FAST)
            store_vec(builder, ap, off, builder.fsub(v, wmu, flags=FAST), width)
        return context.get_dummy_value()
    return types.void(lanes, r, io, d, acc, rec), codegen

"""numba kernels for attention over a CSR edge list, and the glue between a TIE
block's GEMMs (CPU).

Same algebra as common.implicit_attention / dot_attention: per receiver, every
edge's dot products with the neighbour's row, then the logits and a max-shifted
softmax (polynomial exp) one vector of all heads per edge, then the weighted sum:
no (E, H, d) gather, no tiny batched matmuls (which dominated the torch path's time
on this CPU). The vector code comes from the intrinsics in simd.py.
Inference runs these and the fused glue; training runs the attention kernels with
their hand-written backward (the rest through torch autograd). Kernels release the
GIL and run_rows splits the rows over plain Python threads (one slice per torch
thread), not numba's parallel pool, which spins between kernels and steals the
cores torch's GEMMs run on, and whose default layer is not safe to call from
several threads (the node steps and previews from different executor threads).
Inputs float32, contiguous; `indptr` (M+1) indexes `senders` by receiver.
"""
from __future__ import annotations

import math
import os

import numpy as np
import torch

try:
    import numba
    from numba import njit
except ImportError:  # the torch path still works, only slower
    numba = None

_CACHE = True   # numba caches next to this file, else in a user cache dir (NUMBA_CACHE_DIR wins)


def available() -> bool:
    return numba is not None and os.environ.get("TIE_ROS_NO_KERNELS", "") != "1"


if numba is not None:
    from llvmlite import ir
    from numba import types
    from numba.extending import intrinsic, overload

    from . import simd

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

    @njit(fastmath=True, cache=_CACHE, nogil=True, error_model="numpy")
    def _sender_stats(s, mean, sq, lanes, rows):
        """Per token and head of s (M, d, H): mean and sum of squares over the channels
        (simd.receiver_sums, one vector of heads per channel)."""
        n, d, H = s.shape
        rec = np.zeros((8, H), np.float32)
        inv_d = np.float32(1.0 / d)
        for j in range(rows[0], rows[1]):
            simd.receiver_sums(lanes, s, s, j * d * H, d, rec, inv_d)
            for h in range(H):
                mean[j, h] = rec[simd.REC_MEAN, h]
                sq[j, h] = rec[simd.REC_SQ, h]

    @njit(fastmath=True, inline="always", error_model="numpy")
    def _exp(x):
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

    @njit(fastmath=True, cache=_CACHE, nogil=True, error_model="numpy")
    def _max_degree(indptr):
        n = 0
        for i in range(len(indptr) - 1):
            n = max(n, indptr[i + 1] - indptr[i])
        return n

    @njit(fastmath=True, inline="always", error_model="numpy")
    def _zero_row(out, i, width):
        for c in range(width):
            store(out, i, c, 0.0)

    @njit(fastmath=True, inline="always", error_model="numpy")
    def _exp_shifted(lg, h, n):
        """lg[h, :n] <- exp(lg[h, :n] - max): softmax numerators of head h; -> 1 / their sum."""
        top = simd.row_max(lg, h * lg.shape[1], n)
        den = np.float32(0.0)
        for e in range(n):
            p = _exp(lg[h, e] - top)
            lg[h, e] = p
            den += p
        return np.float32(1.0) / den

    @njit(fastmath=True, cache=_CACHE, nogil=True, error_model="numpy")
    def _implicit_csr(q, r, s, ms, ss, indptr, senders, normalise, eps, out, lanes, pack, units, rows):
        """Per receiver: every edge's q.s_j and r.s_j for all heads (simd.edge_dots), the
        logits with the normalisation and the softmax one vector of heads per edge
        (simd.edge_logits, edge_softmax), then the weighted sum of the senders' rows.
        q, r, s (M, d, H) heads channel-major; ms, ss (M, H) sender means / sums of
        squares; out (M, d*H) in the same channel order."""
        M, d, H = q.shape
        inv_d = np.float32(1.0 / d)
        nmax = _max_degree(indptr)
        qs = np.empty((nmax, H), np.float32)    # edge-major: logits, then weights
        rs = np.empty((nmax, H), np.float32)    # r.s_j, then 1 / sigma
        acc = np.empty(d * H, np.float32)
        rec = np.zeros((8, H), np.float32)      # the receiver's per-head sums (simd.REC_*)
        mode = 2 if normalise else 1
        mean_scale = inv_d if normalise else np.float32(0.0)
        for i in range(rows[0], rows[1]):
            lo, hi = indptr[i], indptr[i + 1]
            n = hi - lo
            if n == 0:
                _zero_row(out, i, H * d)
                continue
            io = i * d * H
            simd.receiver_sums(lanes, q, r, io, d, rec, mean_scale)
            simd.edge_dots(lanes, pack, units, q, r, io, s, senders, lo, n, qs, rs)
            simd.edge_logits(lanes, qs, rs, ms, ss, senders, lo, n, rec, mode, inv_d, eps, np.float32(1.0 / math.sqrt(d)))
            simd.edge_softmax(lanes, qs, rs, ms, senders, lo, n, rec, normalise)
            simd.head_weighted_sum(lanes, qs, s, senders, lo, n, d, acc)
            # sum_j w_j (r_i + s_j - mu_ij) = (r_i - mr_i) sum w + sum w s_j - sum w ms_j
            simd.implicit_output(lanes, r, io, d, acc, rec)
            for c in range(d * H):
                store(out, i, c, acc[c])

    @njit(fastmath=True, cache=_CACHE, nogil=True, error_model="numpy")
    def _dot_csr(q, k, v, indptr, senders, out, extra, lanes, rows):
        """Vanilla attention, same layout and passes as _implicit_csr; rows with edges
        get + extra[i] (when extra has rows)."""
        M, d, H = q.shape
        nmax = _max_degree(indptr)
        lg = np.empty((nmax, H), np.float32)
        acc = np.empty(d * H, np.float32)
        rec = np.zeros((8, H), np.float32)
        unused = np.empty((1, H), np.float32)
        for i in range(rows[0], rows[1]):
            lo, hi = indptr[i], indptr[i + 1]
            n = hi - lo
            if n == 0:
                _zero_row(out, i, H * d)
                continue
            for e in range(n):
                simd.head_dot(lanes, q, i * d * H, k, senders[lo + e] * d * H, d, lg, e * H, 1)
            simd.edge_logits(lanes, lg, lg, unused, unused, senders, lo, n, rec, 0, np.float32(1.0),
                             np.float32(0.0), np.float32(1.0 / math.sqrt(d)))
            simd.edge_softmax(lanes, lg, lg, unused, senders, lo, n, rec, False)
            simd.head_weighted_sum(lanes, lg, v, senders, lo, n, d, acc)
            for c in range(d):
                for h in range(H):
                    x = acc[c * H + h] / rec[simd.REC_DEN, h]
                    if extra.shape[0]:
                        x += extra[i, c, h]
                    store(out, i, c * H + h, x)

    # ---- backward passes (training): recompute each receiver's logits, then the chain
    # rule per edge, heads as vector lanes as in the forward kernels; sender gradients
    # are scattered, so these run on one thread.

    @njit(fastmath=True, cache=_CACHE, nogil=True, error_model="numpy")
    def _implicit_csr_backward(q, r, s, ms, ss, indptr, senders, normalise, eps, g, dq, dr, ds, lanes):
        """Gradients of _implicit_csr's output (upstream g) into dq, dr, ds; all (M, d, H).
        With e_j = r_i + s_j - mu_j, w_j = a_j k_j (k = 1/sigma), out = sum_j w_j e_j."""
        M, d, H = q.shape
        c0 = np.float32(1.0 / math.sqrt(d))
        inv_d = np.float32(1.0 / d)
        two = np.float32(2.0)
        one = np.float32(1.0)
        zero = np.float32(0.0)
        nmax = _max_degree(indptr)
        per_head = np.empty((13, H, nmax), np.float32)   # per head, edges contiguous
        qs, rs, gs, msj, ssj = per_head[0], per_head[1], per_head[2], per_head[3], per_head[4]
        kk, nu, mu, vv = per_head[5], per_head[6], per_head[7], per_head[8]
        cw, cn, ct, cm = per_head[9], per_head[10], per_head[11], per_head[12]
        per_edge = np.empty((4, nmax, H), np.float32)    # the coefficients again, edge-major
        ew, en, et, em = per_edge[0], per_edge[1], per_edge[2], per_edge[3]
        stat = np.empty((6, H), np.float32)         # mr, rr, qsum, qr, gsum, gr of the receiver
        sums = np.empty((5, H), np.float32)         # W, sum dnum, sum dv, sum dm, sum dnum mu
        acc_n = np.empty(d * H, np.float32)
        acc_t = np.empty(d * H, np.float32)
        for i in range(M):
            lo, hi = indptr[i], indptr[i + 1]
            n = hi - lo
            if n == 0:
                continue
            io = i * d * H
            stat[:] = zero
            for c in range(d):
                for h in range(H):
                    x, y, z = r[i, c, h], q[i, c, h], g[i, c, h]
                    stat[0, h] += x
                    stat[1, h] += x * x
                    stat[2, h] += y
                    stat[3, h] += y * x
                    stat[4, h] += z
                    stat[5, h] += z * x
            for e in range(n):
                j = senders[lo + e]
                simd.head_dots3(lanes, q, io, r, io, g, io, s, j * d * H, d, qs, rs, gs, e, nmax)
                for h in range(H):
                    msj[h, e] = ms[j, h]
                    ssj[h, e] = ss[j, h]
            for h in range(H):
                mr, rr, qsum, qr, gsum, gr = stat[0, h], stat[1, h], stat[2, h], stat[3, h], stat[4, h], stat[5, h]
                m = mr * inv_d if normalise else zero
                for e in range(n):
                    if normalise:
                        u = m + msj[h, e]
                        v = (rr + ssj[h, e] + two * rs[h, e]) * inv_d + eps - u * u
                        k = one / np.sqrt(max(v, eps))
                        num = qs[h, e] + qr - qsum * u
                    else:
                        u = zero
                        v = zero
                        k = one
                        num = qs[h, e] + qr
                    mu[h, e], vv[h, e], kk[h, e], nu[h, e] = u, v, k, num
                    rs[h, e] = num * k * c0               # logit
                inv = _exp_shifted(rs, h, n)
                S = zero
                W = zero
                for e in range(n):
                    a = rs[h, e] * inv                    # a_j
                    dw = gr + gs[h, e] - mu[h, e] * gsum  # dL/dw_j = g.e_j
                    rs[h, e] = a
                    gs[h, e] = dw
                    S += a * dw * kk[h, e]
                    W += a * kk[h, e]
                sdn = zero
                sdv = zero
                sdm = zero
                smu = zero
                for e in range(n):
                    a, k, dw = rs[h, e], kk[h, e], gs[h, e]
                    dlg = a * (dw * k - S)
                    dnum = dlg * k * c0
                    if normalise:
                        dk = dw * a + dlg * nu[h, e] * c0
                        dv = -np.float32(0.5) * dk * k * k * k if vv[h, e] > eps else zero
                        dm = -a * k * gsum - dnum * qsum - two * mu[h, e] * dv
                    else:
                        dv = zero
                        dm = zero
                    cw[h, e] = a * k
                    cn[h, e] = dnum
                    ct[h, e] = two * dv * inv_d
                    cm[h, e] = dm * inv_d
                    sdn += dnum
                    sdv += dv
                    sdm += dm
                    smu += dnum * mu[h, e]
                for e in range(n):                        # edge-major copies for the vector passes
                    ew[e, h] = cw[h, e]
                    en[e, h] = cn[h, e]
                    et[e, h] = ct[h, e]
                    em[e, h] = cm[h, e]
                sums[0, h], sums[1, h], sums[2, h], sums[3, h], sums[4, h] = W, sdn, sdv, sdm, smu
            simd.head_weighted_sum(lanes, en, s, senders, lo, n, d, acc_n)   # sum_j dnum_j s_j
            simd.head_weighted_sum(lanes, et, s, senders, lo, n, d, acc_t)   # sum_j t_j s_j
            for c in range(d):
                for h in range(H):
                    x, y, z = r[i, c, h], q[i, c, h], g[i, c, h]
                    dq[i, c, h] += sums[1, h] * x + acc_n[c * H + h] - sums[4, h]
                    dr[i, c, h] += (acc_t[c * H + h] + sums[0, h] * z + sums[1, h] * y
                                    + two * sums[2, h] * inv_d * x + sums[3, h] * inv_d)
            simd.implicit_sender_grads(lanes, ew, en, et, em, senders, lo, n, d, ds, g, q, r, s, io)

    @njit(fastmath=True, cache=_CACHE, nogil=True, error_model="numpy")
    def _dot_csr_backward(q, k, v, indptr, senders, g, dq, dk, dv, lanes):
        """Gradients of _dot_csr (no extra term) into dq, dk, dv; all (M, d, H)."""
        M, d, H = q.shape
        c0 = np.float32(1.0 / math.sqrt(d))
        zero = np.float32(0.0)
        nmax = _max_degree(indptr)
        lg = np.empty((H, nmax), np.float32)
        da = np.empty((H, nmax), np.float32)
        ea = np.empty((nmax, H), np.float32)
        el = np.empty((nmax, H), np.float32)
        acc = np.empty(d * H, np.float32)
        for i in range(M):
            lo, hi = indptr[i], indptr[i + 1]
            n = hi - lo
            if n == 0:
                continue
            io = i * d * H
            for e in range(n):
                j = senders[lo + e]
                simd.head_dot(lanes, q, io, k, j * d * H, d, lg, e, nmax)
                simd.head_dot(lanes, g, io, v, j * d * H, d, da, e, nmax)
            for h in range(H):
                for e in range(n):
                    lg[h, e] *= c0
                inv = _exp_shifted(lg, h, n)
                S = zero
                for e in range(n):
                    lg[h, e] *= inv
                    S += lg[h, e] * da[h, e]
                for e in range(n):
                    da[h, e] = lg[h, e] * (da[h, e] - S) * c0   # d logit (with the 1/sqrt(d))
                for e in range(n):
                    ea[e, h] = lg[h, e]
                    el[e, h] = da[h, e]
            simd.head_weighted_sum(lanes, el, k, senders, lo, n, d, acc)
            for c in range(d):
                for h in range(H):
                    dq[i, c, h] += acc[c * H + h]
            simd.head_scatter_add(lanes, el, senders, lo, n, d, dk, q, io)
            simd.head_scatter_add(lanes, ea, senders, lo, n, d, dv, g, io)

    # ---- fused glue between the GEMMs of a TIE block (inference). GEMM operands and
    # results are float32 or bfloat16 (uint16) arrays; the residual stream stays float32.

    @njit(fastmath=True, inline="always", error_model="numpy")
    def _layernorm_row(x, gamma, beta, eps, out):
        """x (one row) = LayerNorm(x) in place, and out = the result in its dtype."""
        D = len(x)
        inv = np.float32(1.0 / D)
        mean = np.float32(0.0)
        for c in range(D):
            mean += x[c]
        mean *= inv
        var = np.float32(0.0)
        for c in range(D):
            t = x[c] - mean
            var += t * t
        k = np.float32(1.0) / np.sqrt(var * inv + eps)
        for c in range(D):
            y = (x[c] - mean) * k * gamma[c] + beta[c]
            x[c] = y
            store1(out, c, y)

    @njit(fastmath=True, cache=_CACHE, nogil=True, error_model="numpy")
    def rs_update(qrs, b_rs, m, r, s, q, rs_next, ln, eps, rows):
        """q = qrs[:, :D]; r += qrs[:, D:2D] + b_r + m[:M]; s += qrs[:, 2D:] + b_s + m[M:];
        optional LayerNorm of r and s (ln rows: gamma_r, beta_r, gamma_s, beta_s);
        rs_next = [r; s] in the GEMM dtype for the next block's W_m."""
        M, D = r.shape
        for i in range(rows[0], rows[1]):   # one loop per output array: each vectorises
            for c in range(D):
                q[i, c] = load(qrs, i, c)
            for c in range(D):
                r[i, c] += load(qrs, i, D + c) + b_rs[c] + load(m, i, c)
            for c in range(D):
                s[i, c] += load(qrs, i, 2 * D + c) + b_rs[D + c] + load(m, M + i, c)
            if ln.shape[0]:
                _layernorm_row(r[i], ln[0], ln[1], eps, rs_next[i])
                _layernorm_row(s[i], ln[2], ln[3], eps, rs_next[M + i])
            else:
                for c in range(D):
                    store(rs_next, i, c, r[i, c])
                for c in range(D):
                    store(rs_next, M + i, c, s[i, c])

    @njit(fastmath=True, cache=_CACHE, nogil=True, error_model="numpy")
    def kinematic_senders(s, rows, n_other, group, pos, b):
        """s[rows + t] = s[n_other + group[t]] + b @ pos[t]: a kinematic token's sender row
        from its group's row and its position term (shared_kinematics)."""
        D = s.shape[1]
        for t in range(len(group)):
            src = n_other + group[t]
            px, py, pz = pos[t, 0], pos[t, 1], pos[t, 2]
            for c in range(D):
                s[rows + t, c] = s[src, c] + b[c, 0] * px + b[c, 1] * py + b[c, 2] * pz

    @njit(fastmath=True, cache=_CACHE, nogil=True, error_model="numpy")
    def qkv_split(qkv, pkv, q, k, v, rows):
        """q, k, v (M, D) float32 from the (M, 3D) GEMM result; with pkv = [W_pk p, W_pv p]
        (translation-invariant mode) k -= W_pk p and v -= W_pv p."""
        M, D = q.shape
        for i in range(rows[0], rows[1]):
            for c in range(D):
                q[i, c] = load(qkv, i, c)
                k[i, c] = load(qkv, i, D + c)
                v[i, c] = load(qkv, i, 2 * D + c)
                if pkv.shape[1]:
                    k[i, c] -= pkv[i, c]
                    v[i, c] -= pkv[i, D + c]

    @njit(fastmath=True, cache=_CACHE, nogil=True, error_model="numpy")
    def residual_layernorm(v, y, bias, gamma, beta, eps, v_next, rows):
        """v = LayerNorm(v + y + bias) in place; v_next = v in the GEMM dtype."""
        M, D = v.shape
        for i in range(rows[0], rows[1]):
            vi, yi = v[i], y[i]
            for c in range(D):
                vi[c] += load1(yi, c) + bias[c]
            _layernorm_row(vi, gamma, beta, eps, v_next[i])

    @njit(fastmath=True, inline="always", error_model="numpy")
    def _set_row(out, out_g, src, start, bias, relu):
        """out = src[start : start + D] (+ bias, then ReLU, when relu) and out_g = the same
        in its dtype (one row each)."""
        for c in range(len(out)):
            x = src[start + c]
            if relu:
                x = max(x + bias[c], np.float32(0.0))
            out[c] = x
            store1(out_g, c, x)

    @njit(fastmath=True, cache=_CACHE, nogil=True, error_model="numpy")
    def input_rows(y, bias, v, vg, rs, rsg, used, rows):
        """The blocks' inputs from one GEMM y = [x, p] W_in^T of the `used` real rows
        (columns: v0 pre-activation, then r0, s0 when rs has rows): v = ReLU(y + bias),
        r = y[:, D:2D], s = y[:, 2D:], each also in the GEMM dtype (vg; rsg = [r; s]);
        padding rows are zeroed."""
        P, D = v.shape
        for i in range(rows[0], rows[1]):
            if i < used:
                _set_row(v[i], vg[i], y[i], 0, bias, True)
            else:
                _zero_row(v, i, D)
                _zero_row(vg, i, D)
            if rs.shape[0]:
                for k in range(2):
                    if i < used:
                        _set_row(rs[k * P + i], rsg[k * P + i], y[i], (k + 1) * D, bias, False)
                    else:
                        _zero_row(rs, k * P + i, D)
                        _zero_row(rsg, k * P + i, D)

    @njit(fastmath=True, cache=_CACHE, nogil=True, error_model="numpy")
    def bias_relu(h, bias, rows):
        """h = max(h + bias, 0) in place."""
        M, F = h.shape
        for i in range(rows[0], rows[1]):
            hi = h[i]
            for c in range(F):
                store1(hi, c, max(load1(hi, c) + bias[c], np.float32(0.0)))


class CsrGraph:
    """Receivers-sorted edge list as CSR (numpy views of the torch index tensors), with
    the receiver range cut into one slice per thread of about equal edge counts."""

    def __init__(self, receivers: torch.Tensor, senders: torch.Tensor, num_nodes: int, rows: int | None = None,
                 indptr: np.ndarray | None = None):
        """rows: the glue kernels' and receivers' row count when it is below num_nodes
        (senders-only rows at the end, see shared_kinematics). indptr: the CSR row
        pointers when the caller has them (receivers is then not read)."""
        if indptr is None:
            counts = torch.bincount(receivers, minlength=num_nodes)
            indptr = np.concatenate([[0], np.cumsum(counts.numpy())]).astype(np.int64)
        self.num_nodes = num_nodes
        self.indptr = indptr
        self.senders = senders.numpy().astype(np.int64, copy=False) if isinstance(senders, torch.Tensor) else senders
        self.threads = max(1, torch.get_num_threads())
        rows = num_nodes if rows is None else rows
        self.edge_slices = _slices(self.indptr[:rows + 1], self.threads)
        self.row_slices = _slices(np.arange(rows + 1), self.threads)
        self.sender_slices = _slices(np.arange(num_nodes + 1), self.threads)


def _slices(cumulative: np.ndarray, parts: int) -> list[np.ndarray]:
    """Row ranges [lo, hi) with about equal shares of cumulative[-1]."""
    if parts == 1:
        return [np.array([0, len(cumulative) - 1], np.int64)]
    cuts = np.searchsorted(cumulative, np.linspace(0, cumulative[-1], parts + 1)[1:-1])
    bounds = np.concatenate([[0], cuts, [len(cumulative) - 1]]).astype(np.int64)
    return [bounds[k:k + 2].copy() for k in range(parts) if bounds[k + 1] > bounds[k]]


_POOL: list = []


def run_rows(kernel, slices: list[np.ndarray], *args) -> None:
    """kernel(*args, rows) for every slice, the slices on threads of their own (the
    kernels release the GIL). Plain Python threads that wait on futures, not a
    spinning pool, so torch's GEMMs keep the cores between kernels."""
    if len(slices) == 1:
        kernel(*args, slices[0])
        return
    if not _POOL:
        from concurrent.futures import ThreadPoolExecutor
        _POOL.append(ThreadPoolExecutor(max_workers=7, thread_name_prefix="tie_kernels"))
    futures = [_POOL[0].submit(kernel, *args, rows) for rows in slices[1:]]
    kernel(*args, slices[0])
    for f in futures:
        f.result()


def as_array(t: torch.Tensor) -> np.ndarray:
    """numpy view of a CPU tensor; bfloat16 as its uint16 bit patterns."""
    if t.dtype == torch.bfloat16:
        return t.view(torch.int16).numpy().view(np.uint16)
    return t.numpy()


def heads_last(t: torch.Tensor) -> np.ndarray:
    """(M, H, d) tensor -> (M, d, H) float32 array, the kernels' channel-major head layout."""
    return np.ascontiguousarray(t.detach().float().numpy().transpose(0, 2, 1))


def head_interleave(heads: int, width: int) -> torch.Tensor:
    """Channel permutation from the models' head-major order (h*d + c) to the kernels'
    channel-major order (c*H + h): new channel n holds old channel perm[n]."""
    return torch.arange(width).view(heads, width // heads).t().reshape(-1)


def attention(kind: str, a: torch.Tensor, b: torch.Tensor, c: torch.Tensor, g: CsrGraph,
              eps: float = 1e-5) -> torch.Tensor:
    """kind 'tie' | 'implicit' | 'transformer'; (a, b, c) = (q, r, s) or (q, k, v), (M, H, d)."""
    return _attend(kind, (heads_last(a), heads_last(b), heads_last(c)), g, eps)


def _attend(kind: str, arrays, g: CsrGraph, eps: float) -> torch.Tensor:
    """attention() of (M, d, H) arrays -> (M, H, d) tensor."""
    M, d, H = arrays[0].shape
    out = np.empty((M, d * H), np.float32)
    attention_into(kind, *arrays, g, eps, out)
    return torch.from_numpy(out).view(M, d, H).transpose(1, 2).contiguous()


def edge_vectors(d: int, heads: int) -> tuple[tuple, tuple]:
    """(pack, units) for simd.edge_dots: the channels per vector of the other passes
    (simd.packing) when they divide d, else one; d / pack vectors per row."""
    pack = simd.packing(heads)
    pack = pack if d % pack == 0 else 1
    return (0,) * pack, (0,) * (d // pack)


def attention_into(kind: str, q, x, y, g: CsrGraph, eps: float, out: np.ndarray, extra=None) -> None:
    """numpy (M, d, H) float32 inputs (heads channel-major); writes (M, d*H) `out` in that
    channel order (float32, or uint16 = bfloat16). transformer: `extra` (M, d, H) is
    added to the rows that receive edges."""
    lanes = (0,) * q.shape[2]
    if kind == "transformer":
        extra = np.zeros((0, 1, 1), np.float32) if extra is None else np.ascontiguousarray(extra)
        run_rows(_dot_csr, g.edge_slices, q, x, y, g.indptr, g.senders, out, extra, lanes)
        return
    M, _, H = y.shape
    ms, ss = np.empty((M, H), np.float32), np.empty((M, H), np.float32)
    run_rows(_sender_stats, g.sender_slices, y, ms, ss, lanes)
    run_rows(_implicit_csr, g.edge_slices, q, x, y, ms, ss, g.indptr, g.senders, kind == "tie",
             np.float32(eps), out, lanes, *edge_vectors(q.shape[1], H))


def warm_up() -> None:
    """Compile (or load from numba's cache) every kernel signature the models use:
    each attention kind, float32 and bfloat16 GEMM operands, with and without a resting
    wall whose points share rows (shared_kinematics)."""
    from tie_ros.models import ModelConfig, SceneInput, build_model, make_batch
    rng = np.random.default_rng(0)
    scene = SceneInput(rng.uniform(0, 0.1, (20, 3)), rng.normal(0, 0.1, (3, 20, 3)), np.zeros(20, np.int64))
    wall = np.stack(np.meshgrid(np.linspace(0, 0.1, 6), np.linspace(0, 0.1, 6), [-0.01]), -1).reshape(-1, 3)
    walled = SceneInput(scene.positions, scene.velocity_history, scene.material, wall, np.zeros_like(wall))
    stats = {k: [0.0] * 3 for k in ("velocity_mean", "acceleration_mean", "position_mean")}
    stats.update({k: [1.0] * 3 for k in ("velocity_std", "acceleration_std", "position_std")})
    from tie_ros.constraints import SceneConstraints
    from tie_ros.episode import BoxShape
    box = SceneConstraints([BoxShape("floor", [0.1, 0.1, 0.01], [0, 0, -0.01, 0, 0, 0, 1.0])],
                           [BoxShape("finger", [0.01, 0.01, 0.01])], 0.005)
    pose, fingers = np.array([0, 0, 0, 0, 0, 0, 1.0]), np.array([[0, 0, 0.05, 0, 0, 0, 1.0]])
    box.project(scene.positions, scene.material, [0], pose, fingers)
    box.boundary_features(scene.positions, pose, fingers, 0.05)
    for attention in ("tie", "implicit", "transformer"):
        for bf16 in (False, True):
            cfg = ModelConfig(radius=0.05, hidden=32, heads=2, ffn=32, attention=attention, bf16=bf16)
            model = build_model(cfg, ["m"]).eval()
            with torch.inference_mode():
                for sc in (scene, walled):
                    model(make_batch([sc], cfg, stats, 1))


class _Attention(torch.autograd.Function):
    """Fused attention with a hand-written backward (the training path on the CPU)."""

    @staticmethod
    def forward(ctx, a, b, c, graph, kind, eps):
        ctx.arrays, ctx.graph, ctx.kind, ctx.eps = (heads_last(a), heads_last(b), heads_last(c)), graph, kind, eps
        return _attend(kind, ctx.arrays, graph, eps)

    @staticmethod
    def backward(ctx, grad):
        q, x, y = ctx.arrays
        g, lanes = ctx.graph, (0,) * q.shape[2]
        up = heads_last(grad)
        dq, dx, dy = np.zeros_like(q), np.zeros_like(x), np.zeros_like(y)
        if ctx.kind == "transformer":
            _dot_csr_backward(q, x, y, g.indptr, g.senders, up, dq, dx, dy, lanes)
        else:
            M, _, H = y.shape
            ms, ss = np.empty((M, H), np.float32), np.empty((M, H), np.float32)
            _sender_stats(y, ms, ss, lanes, np.array([0, M], np.int64))
            _implicit_csr_backward(q, x, y, ms, ss, g.indptr, g.senders, ctx.kind == "tie", np.float32(ctx.eps),
                                   up, dq, dx, dy, lanes)
        back = lambda t: torch.from_numpy(t).transpose(1, 2).contiguous()  # noqa: E731 - to (M, H, d)
        return back(dq), back(dx), back(dy), None, None, None


def attention_autograd(kind: str, a, b, c, g: CsrGraph, eps: float = 1e-5) -> torch.Tensor:
    """attention() that autograd can differentiate (q, r, s) / (q, k, v)."""
    return _Attention.apply(a, b, c, g, kind, eps)

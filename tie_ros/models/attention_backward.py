"""The attention kernels' backward passes (CPU training): per receiver the logits are
recomputed, then the chain rule per edge, heads as vector lanes as in the forward
kernels (kernels.py); sender gradients are scattered, so these run on one thread.
Requires numba (kernels.py imports this only where numba is installed)."""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from . import simd
from .numba_scalars import CACHE, edge_span, fast_exp, max_degree


@njit(fastmath=True, inline="always", error_model="numpy")
def _exp_shifted(lg, h, n):
    """lg[h, :n] <- exp(lg[h, :n] - max): softmax numerators of head h; -> 1 / their sum."""
    top = simd.row_max(lg, h * lg.shape[1], n)
    den = np.float32(0.0)
    for e in range(n):
        p = fast_exp(lg[h, e] - top)
        lg[h, e] = p
        den += p
    return np.float32(1.0) / den


@njit(fastmath=True, cache=CACHE, nogil=True, error_model="numpy")
def implicit_csr_backward(q, r, s, ms, ss, indptr, senders, normalise, eps, g, dq, dr, ds, lanes):
    """Gradients of kernels._implicit_csr's output (upstream g) into dq, dr, ds; all (M, d, H).
    With e_j = r_i + s_j - mu_j, w_j = a_j k_j (k = 1/sigma), out = sum_j w_j e_j."""
    M, d, H = q.shape
    c0 = np.float32(1.0 / math.sqrt(d))
    inv_d = np.float32(1.0 / d)
    two = np.float32(2.0)
    one = np.float32(1.0)
    zero = np.float32(0.0)
    nmax = max_degree(indptr)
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
        lo, n = edge_span(indptr, i)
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


@njit(fastmath=True, cache=CACHE, nogil=True, error_model="numpy")
def dot_csr_backward(q, k, v, indptr, senders, g, dq, dk, dv, lanes):
    """Gradients of kernels._dot_csr (no extra term) into dq, dk, dv; all (M, d, H)."""
    M, d, H = q.shape
    c0 = np.float32(1.0 / math.sqrt(d))
    zero = np.float32(0.0)
    acc = np.empty(d * H, np.float32)
    nmax = max_degree(indptr)
    lg = np.empty((H, nmax), np.float32)
    da = np.empty((H, nmax), np.float32)
    ea = np.empty((nmax, H), np.float32)
    el = np.empty((nmax, H), np.float32)
    for i in range(M):
        lo, n = edge_span(indptr, i)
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

"""The fused glue between the GEMMs of a TIE block (inference, numba): the blocks'
input rows, the q/k/v split, the r/s updates, residual + LayerNorm, bias + ReLU, and the
kinematic tokens' shared sender rows. GEMM operands and results are float32 or bfloat16
(uint16) arrays; the residual stream stays float32. Callers reach these through
kernels.py, which imports this only where numba is installed."""
from __future__ import annotations

import numpy as np
from numba import njit

from .numba_scalars import CACHE, load, load1, store, store1, zero_row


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


@njit(fastmath=True, cache=CACHE, nogil=True, error_model="numpy")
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


@njit(fastmath=True, cache=CACHE, nogil=True, error_model="numpy")
def kinematic_senders(s, rows, n_other, group, pos, b):
    """s[rows + t] = s[n_other + group[t]] + b @ pos[t]: a kinematic token's sender row
    from its group's row and its position term (shared_kinematics)."""
    D = s.shape[1]
    for t in range(len(group)):
        src = n_other + group[t]
        px, py, pz = pos[t, 0], pos[t, 1], pos[t, 2]
        for c in range(D):
            s[rows + t, c] = s[src, c] + b[c, 0] * px + b[c, 1] * py + b[c, 2] * pz


@njit(fastmath=True, cache=CACHE, nogil=True, error_model="numpy")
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


@njit(fastmath=True, cache=CACHE, nogil=True, error_model="numpy")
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


@njit(fastmath=True, cache=CACHE, nogil=True, error_model="numpy")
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
            zero_row(v, i, D)
            zero_row(vg, i, D)
        if rs.shape[0]:
            for k in range(2):
                if i < used:
                    _set_row(rs[k * P + i], rsg[k * P + i], y[i], (k + 1) * D, bias, False)
                else:
                    zero_row(rs, k * P + i, D)
                    zero_row(rsg, k * P + i, D)


@njit(fastmath=True, cache=CACHE, nogil=True, error_model="numpy")
def bias_relu(h, bias, rows):
    """h = max(h + bias, 0) in place."""
    M, F = h.shape
    for i in range(rows[0], rows[1]):
        hi = h[i]
        for c in range(F):
            store1(hi, c, max(load1(hi, c) + bias[c], np.float32(0.0)))

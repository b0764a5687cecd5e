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

This file holds the forward attention kernels and the Python side (CSR graph, row
slices, threads, autograd); the building blocks are in numba_scalars.py (bfloat16
load/store, exp), simd.py and simd_softmax.py (vector intrinsics), the backward kernels
in attention_backward.py, the GEMM glue in block_glue.py (re-exported here), and the
ahead-of-time compile in kernel_warm_up.py.
"""
from __future__ import annotations

import math
import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch

try:
    import numba
    from numba import njit
except ImportError:  # the torch path still works, only slower
    numba = None


def available() -> bool:
    return numba is not None and os.environ.get("TIE_ROS_NO_KERNELS", "") != "1"


if numba is not None:   # the kernels' modules need numba to import
    from . import simd, simd_softmax
    from .attention_backward import dot_csr_backward, implicit_csr_backward
    from .block_glue import (bias_relu, input_rows, kinematic_senders, qkv_split,  # noqa: F401 - called as kernels.X
                             residual_layernorm, rs_update)
    from .llvm_vectors import packing
    from .numba_scalars import CACHE, edge_span, max_degree, store, zero_row

    @njit(fastmath=True, cache=CACHE, nogil=True, error_model="numpy")
    def _sender_stats(s, mean, sq, lanes, rows):
        """Per token and head of s (M, d, H): mean and sum of squares over the channels
        (simd_softmax.receiver_sums, one vector of heads per channel)."""
        n, d, H = s.shape
        rec = np.zeros((8, H), np.float32)
        inv_d = np.float32(1.0 / d)
        for j in range(rows[0], rows[1]):
            simd_softmax.receiver_sums(lanes, s, s, j * d * H, d, rec, inv_d)
            for h in range(H):
                mean[j, h] = rec[simd_softmax.REC_MEAN, h]
                sq[j, h] = rec[simd_softmax.REC_SQ, h]

    @njit(fastmath=True, cache=CACHE, nogil=True, error_model="numpy")
    def _implicit_csr(q, r, s, ms, ss, indptr, senders, normalise, eps, out, lanes, pack, units, rows):
        """Per receiver: every edge's q.s_j and r.s_j for all heads (simd.edge_dots), the
        logits with the normalisation and the softmax one vector of heads per edge
        (simd_softmax.edge_logits, edge_softmax), then the weighted sum of the senders' rows.
        q, r, s (M, d, H) heads channel-major; ms, ss (M, H) sender means / sums of
        squares; out (M, d*H) in the same channel order."""
        M, d, H = q.shape
        inv_d = np.float32(1.0 / d)
        nmax = max_degree(indptr)
        qs = np.empty((nmax, H), np.float32)    # edge-major: logits, then weights
        rs = np.empty((nmax, H), np.float32)    # r.s_j, then 1 / sigma
        acc = np.empty(d * H, np.float32)
        rec = np.zeros((8, H), np.float32)      # the receiver's per-head sums (simd_softmax.REC_*)
        mode = 2 if normalise else 1
        mean_scale = inv_d if normalise else np.float32(0.0)
        for i in range(rows[0], rows[1]):
            lo, n = edge_span(indptr, i)
            if n == 0:
                zero_row(out, i, H * d)
                continue
            io = i * d * H
            simd_softmax.receiver_sums(lanes, q, r, io, d, rec, mean_scale)
            simd.edge_dots(lanes, pack, units, q, r, io, s, senders, lo, n, qs, rs)
            simd_softmax.edge_logits(lanes, qs, rs, ms, ss, senders, lo, n, rec, mode, inv_d, eps,
                                     np.float32(1.0 / math.sqrt(d)))
            simd_softmax.edge_softmax(lanes, qs, rs, ms, senders, lo, n, rec, normalise)
            simd.head_weighted_sum(lanes, qs, s, senders, lo, n, d, acc)
            # sum_j w_j (r_i + s_j - mu_ij) = (r_i - mr_i) sum w + sum w s_j - sum w ms_j
            simd_softmax.implicit_output(lanes, r, io, d, acc, rec)
            for c in range(d * H):
                store(out, i, c, acc[c])

    @njit(fastmath=True, cache=CACHE, nogil=True, error_model="numpy")
    def _dot_csr(q, k, v, indptr, senders, out, extra, lanes, rows):
        """Vanilla attention, same layout and passes as _implicit_csr; rows with edges
        get + extra[i] (when extra has rows)."""
        M, d, H = q.shape
        nmax = max_degree(indptr)
        lg = np.empty((nmax, H), np.float32)
        acc = np.empty(d * H, np.float32)
        rec = np.zeros((8, H), np.float32)
        unused = np.empty((1, H), np.float32)
        for i in range(rows[0], rows[1]):
            lo, n = edge_span(indptr, i)
            if n == 0:
                zero_row(out, i, H * d)
                continue
            for e in range(n):
                simd.head_dot(lanes, q, i * d * H, k, senders[lo + e] * d * H, d, lg, e * H, 1)
            simd_softmax.edge_logits(lanes, lg, lg, unused, unused, senders, lo, n, rec, 0, np.float32(1.0),
                             np.float32(0.0), np.float32(1.0 / math.sqrt(d)))
            simd_softmax.edge_softmax(lanes, lg, lg, unused, senders, lo, n, rec, False)
            simd.head_weighted_sum(lanes, lg, v, senders, lo, n, d, acc)
            for c in range(d):
                for h in range(H):
                    x = acc[c * H + h] / rec[simd_softmax.REC_DEN, h]
                    if extra.shape[0]:
                        x += extra[i, c, h]
                    store(out, i, c * H + h, x)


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
    (llvm_vectors.packing) when they divide d, else one; d / pack vectors per row."""
    pack = packing(heads)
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
            dot_csr_backward(q, x, y, g.indptr, g.senders, up, dq, dx, dy, lanes)
        else:
            M, _, H = y.shape
            ms, ss = np.empty((M, H), np.float32), np.empty((M, H), np.float32)
            _sender_stats(y, ms, ss, lanes, np.array([0, M], np.int64))
            implicit_csr_backward(q, x, y, ms, ss, g.indptr, g.senders, ctx.kind == "tie", np.float32(ctx.eps),
                                   up, dq, dx, dy, lanes)
        back = lambda t: torch.from_numpy(t).transpose(1, 2).contiguous()  # noqa: E731 - to (M, H, d)
        return back(dq), back(dx), back(dy), None, None, None


def attention_autograd(kind: str, a, b, c, g: CsrGraph, eps: float = 1e-5) -> torch.Tensor:
    """attention() that autograd can differentiate (q, r, s) / (q, k, v)."""
    return _Attention.apply(a, b, c, g, kind, eps)

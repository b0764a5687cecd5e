"""Shared pieces: MLPs, segment softmax, and the edge-list attention kernels.

Edge lists are (receivers, senders), receivers sorted. Per-node tensors are
(M, heads, d). No (E, d) edge tensor is built for the implicit-edge algebra except
one gather of the sender tokens s_j per block (needed for q_i.s_j, r_i.s_j and the
weighted sum of s_j).
"""
from __future__ import annotations

import math

import torch
from torch import nn

from . import kernels


def _version(t: torch.Tensor) -> int:
    try:
        return t._version
    except RuntimeError:  # inference tensors (made under inference_mode) have no counter
        return -1


def linear(mod: nn.Linear, x: torch.Tensor, bf16: bool = False) -> torch.Tensor:
    """mod(x); with bf16 and no autograd, runs in bfloat16 (AMX on this CPU) with a
    cached bf16 copy of the weights (refreshed when the weights change) and returns
    float32. With autograd on, bf16 is left to torch.autocast."""
    if not bf16 or torch.is_grad_enabled():
        return mod(x)
    w = mod.weight
    key = (_version(w), w.data_ptr(), None if mod.bias is None else _version(mod.bias))
    cache = getattr(mod, "_bf16_cache", None)
    if cache is None or cache[0] != key:
        with torch.no_grad():
            cache = (key, w.detach().to(torch.bfloat16),
                     None if mod.bias is None else mod.bias.detach().to(torch.bfloat16))
        object.__setattr__(mod, "_bf16_cache", cache)
    return torch.nn.functional.linear(x.to(torch.bfloat16), cache[1], cache[2]).float()


def mlp(sizes: list[int], layernorm: bool = False, act=nn.ReLU) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(act())
    if layernorm:
        layers.append(nn.LayerNorm(sizes[-1]))
    return nn.Sequential(*layers)


def segment_softmax(logits: torch.Tensor, receivers: torch.Tensor, num_nodes: int) -> torch.Tensor:
    """Softmax of (E, H) logits over the edges of each receiver."""
    idx = receivers.unsqueeze(1).expand_as(logits)
    with torch.no_grad():  # the shift is a constant per receiver: no gradient needed
        mx = torch.full((num_nodes, logits.shape[1]), -torch.inf, dtype=logits.dtype, device=logits.device)
        mx.scatter_reduce_(0, idx, logits, reduce="amax", include_self=True)
    ex = torch.exp(logits - mx[receivers])
    den = torch.zeros(num_nodes, logits.shape[1], dtype=logits.dtype, device=logits.device).index_add_(0, receivers, ex)
    return ex / den[receivers]


def _seg_sum(values: torch.Tensor, receivers: torch.Tensor, num_nodes: int) -> torch.Tensor:
    out = torch.zeros((num_nodes,) + values.shape[1:], dtype=values.dtype, device=values.device)
    return out.index_add_(0, receivers, values)


def implicit_attention(q, r, s, receivers, senders, normalise: bool = True, eps: float = 1e-5,
                       return_details: bool = False):
    """Implicit-edge attention (TIE). q, r: (M, H, d) indexed by `receivers`;
    s: (M', H, d) indexed by `senders` (usually the same node set).

    e_ij = r_i + s_j; with normalise (eq. 15-17):
      mu_ij = mean(r_i) + mean(s_j), sigma_ij^2 = (|r_i|^2 + |s_j|^2 + 2 r_i.s_j)/d - mu_ij^2 + eps,
      logit_ij = q_i.(e_ij - mu_ij) / sigma_ij / sqrt(d),
      out_i = sum_j a_ij (e_ij - mu_ij) / sigma_ij
            = r_i * sum_j w_ij + sum_j w_ij s_j - sum_j w_ij mu_ij,  w = a / sigma.
    Without normalise (eq. 13-14): logit = q_i.e_ij / sqrt(d), out_i = sum_j a_ij e_ij.
    Receivers without edges get 0.
    """
    M, H, d = r.shape
    scale = 1.0 / math.sqrt(d)
    s_j = s.index_select(0, senders)                          # (E, H, d)  the one gather
    q_i = q.index_select(0, receivers)
    qs = (q_i * s_j).sum(-1)                                   # (E, H)
    qr = (q * r).sum(-1)                                       # (M, H)
    if normalise:
        r_i = r.index_select(0, receivers)
        rs = (r_i * s_j).sum(-1)
        mr, ms = r.mean(-1), s.mean(-1)
        rr, ss = (r * r).sum(-1), (s * s).sum(-1)
        qsum = q.sum(-1)
        mu = mr[receivers] + ms[senders]
        var = (rr[receivers] + ss[senders] + 2 * rs) / d - mu * mu
        sigma = torch.sqrt(var.clamp_min(0) + eps)
        logits = (qr[receivers] + qs - mu * qsum[receivers]) / sigma * scale
        a = segment_softmax(logits, receivers, M)
        w = a / sigma
        wsum = _seg_sum(w, receivers, M)
        wmu = _seg_sum(w * mu, receivers, M)
        ws = _seg_sum(w.unsqueeze(-1) * s_j, receivers, M)
        out = r * wsum.unsqueeze(-1) + ws - wmu.unsqueeze(-1)
    else:
        logits = (qr[receivers] + qs) * scale
        a = segment_softmax(logits, receivers, M)
        asum = _seg_sum(a, receivers, M)
        out = r * asum.unsqueeze(-1) + _seg_sum(a.unsqueeze(-1) * s_j, receivers, M)
        mu = sigma = None
    if return_details:
        return out, dict(logits=logits, attention=a, mu=mu, sigma=sigma)
    return out


def dot_attention(q, k, v, receivers, senders):
    """Vanilla masked multi-head attention over an edge list. q: (M, H, d) indexed by
    receivers; k, v: (M', H, d) indexed by senders."""
    M, H, d = q.shape
    logits = (q.index_select(0, receivers) * k.index_select(0, senders)).sum(-1) / math.sqrt(d)
    a = segment_softmax(logits, receivers, M)
    return _seg_sum(a.unsqueeze(-1) * v.index_select(0, senders), receivers, M)


# ---- dense N x N references (the authors' formulation; tests and cost benchmark only)

def dense_implicit_attention(q, r, s, mask, normalise: bool = True, eps: float = 1e-5):
    """mask: (M, M) bool [receiver, sender]. Builds (H, M, M) score matrices."""
    M, H, d = r.shape
    qh, rh, sh = q.transpose(0, 1), r.transpose(0, 1), s.transpose(0, 1)   # (H, M, d)
    qs = qh @ sh.transpose(1, 2)                                            # (H, M, M)
    qr = (qh * rh).sum(-1)
    if normalise:
        rs = rh @ sh.transpose(1, 2)
        mu = rh.mean(-1)[:, :, None] + sh.mean(-1)[:, None, :]
        var = ((rh * rh).sum(-1)[:, :, None] + (sh * sh).sum(-1)[:, None, :] + 2 * rs) / d - mu * mu
        sigma = torch.sqrt(var.clamp_min(0) + eps)
        logits = (qr[:, :, None] + qs - mu * qh.sum(-1)[:, :, None]) / sigma / math.sqrt(d)
    else:
        logits = (qr[:, :, None] + qs) / math.sqrt(d)
    logits = logits.masked_fill(~mask, -torch.inf)
    a = torch.softmax(logits, -1).nan_to_num(0.0)
    if normalise:
        w = a / sigma
        out = rh * w.sum(-1, keepdim=True) + w @ sh - (w * mu).sum(-1, keepdim=True)
    else:
        out = rh * a.sum(-1, keepdim=True) + a @ sh
    return out.transpose(0, 1)


def dense_dot_attention(q, k, v, mask):
    M, H, d = q.shape
    logits = (q.transpose(0, 1) @ k.permute(1, 2, 0)) / math.sqrt(d)
    a = torch.softmax(logits.masked_fill(~mask, -torch.inf), -1).nan_to_num(0.0)
    return (a @ v.transpose(0, 1)).transpose(0, 1)


# ---- fast path: receivers of bounded degree in a padded (ELL) neighbour table

ELL_CHUNK_ROWS = 4096


class EllGraph:
    """Edges split into a padded table for `rows` (receivers of bounded degree, e.g.
    particles: ~30 neighbours) and a plain edge list for the other receivers (abstract
    tokens, whose degree is a whole material). Built once per forward from the sorted
    edge list; pads point at the row itself and are masked with -inf."""

    def __init__(self, receivers, senders, ell_nodes: torch.Tensor, num_nodes: int):
        in_ell = ell_nodes[receivers]
        r, s = receivers[in_ell], senders[in_ell]
        self.num_nodes = num_nodes
        self.rest_recv, self.rest_send = receivers[~in_ell], senders[~in_ell]
        self.rest_rows, self.rest_local = torch.unique_consecutive(self.rest_recv, return_inverse=True)
        if len(r) == 0:
            self.rows = r
            self.K = 0
            return
        rows, counts = torch.unique_consecutive(r, return_counts=True)
        R, K = len(rows), int(counts.max())
        row_of_edge = torch.repeat_interleave(torch.arange(R, device=r.device), counts)
        start = torch.cumsum(counts, 0) - counts
        slot = torch.arange(len(r), device=r.device) - start[row_of_edge]
        nbr = rows.unsqueeze(1).repeat(1, K)
        nbr[row_of_edge, slot] = s
        bias = torch.full((R, K), -torch.inf, device=r.device)
        bias[row_of_edge, slot] = 0.0
        self.rows, self.K, self.nbr, self.bias = rows, K, nbr.reshape(-1), bias
        # rows form one contiguous range (one scene): slice instead of gather
        self.row_range = (int(rows[0]), R) if int(rows[-1]) - int(rows[0]) + 1 == R else None

    def chunks(self, size: int):
        """Sub-tables of at most `size` rows (bounds the gathered table's memory)."""
        if len(self.rows) <= size:
            yield self
            return
        for a in range(0, len(self.rows), size):
            sub = object.__new__(EllGraph)
            sub.rows = self.rows[a:a + size]
            R = len(sub.rows)
            sub.K, sub.num_nodes = self.K, self.num_nodes
            sub.nbr = self.nbr[a * self.K:(a + R) * self.K]
            sub.bias = self.bias[a:a + R]
            sub.row_range = None if self.row_range is None else (self.row_range[0] + a, R)
            yield sub

    def take_rows(self, x: torch.Tensor) -> torch.Tensor:
        if self.row_range is not None:
            return x.narrow(0, *self.row_range)
        return x.index_select(0, self.rows)


def ell_implicit_attention(q, r, s, g: EllGraph, normalise: bool = True, eps: float = 1e-5):
    """Implicit-edge attention for the ELL rows. q, r, s: (M, H, d) -> (R, H, d).

    One gather per block of the sender table T_j = [s_j, 1, mean(s_j), |s_j|^2/d]
    (head-major). Everything per edge that is linear in T_j comes out of one batched
    matmul with a 3-row matrix per receiver and head:
      num_ij  = (q_i.s_j + q_i.r_i - sum(q_i) mu_ij) / sqrt(d)  = q_i.(e_ij - mu_ij)/sqrt(d)
      mu_ij   = mean(r_i) + mean(s_j)
      v_ij    = (|r_i|^2 + |s_j|^2 + 2 r_i.s_j)/d + eps
    then sigma^2 = max(v - mu^2, eps) (= clamp(var, 0) + eps), logits = num / sigma,
    a softmax over the padded neighbour axis, and a second matmul gives
    sum_j w_ij T_j = [sum w s_j, sum w, sum w mean(s_j)] with w = a / sigma:
      out_i = r_i sum w + sum w s_j - mean(r_i) sum w - sum w mean(s_j).
    No scatter; the only (E, .) tensors are the gathered table and (E, H) scalars."""
    M, H, d = r.shape
    R, K = len(g.rows), g.K
    scale = 1.0 / math.sqrt(d)
    sT = s.transpose(0, 1)                                            # (H, M, d) view
    ones = torch.ones(H, M, 1, dtype=s.dtype, device=s.device)
    if normalise:
        ext = torch.cat([sT, ones, sT.mean(-1, keepdim=True), (sT * sT).sum(-1, keepdim=True) / d], -1)
    else:
        ext = torch.cat([sT, ones], -1)
    X = ext.shape[-1]
    tab = ext.index_select(1, g.nbr).view(H, R, K, X)                  # the one gather
    qi, ri = g.take_rows(q).transpose(0, 1), g.take_rows(r).transpose(0, 1)   # (H, R, d)
    qr = (qi * ri).sum(-1, keepdim=True)
    if normalise:
        mr = ri.mean(-1, keepdim=True)
        rr = (ri * ri).sum(-1, keepdim=True)
        qsum = qi.sum(-1, keepdim=True)
        zero = torch.zeros_like(mr)
        one = torch.ones_like(mr)
        rows = torch.stack([
            torch.cat([qi * scale, (qr - qsum * mr) * scale, -qsum * scale, zero], -1),
            torch.cat([torch.zeros_like(qi), mr, one, zero], -1),
            torch.cat([ri * (2.0 / d), rr / d + eps, zero, one], -1),
        ], 2)                                                          # (H, R, 3, X)
        num, mu, v = torch.matmul(rows, tab.transpose(-1, -2)).unbind(2)   # (H, R, K) each
        inv = torch.rsqrt(torch.addcmul(v, mu, mu, value=-1.0).clamp_min(eps))
        w = torch.softmax(torch.addcmul(g.bias, num, inv), -1) * inv
        o = torch.matmul(w.unsqueeze(2), tab).squeeze(2)                # (H, R, X)
        W = o[..., d:d + 1]
        out = (ri - mr) * W + o[..., :d] - o[..., d + 1:d + 2]
    else:
        row = torch.cat([qi * scale, qr * scale], -1).unsqueeze(2)     # (H, R, 1, X)
        a = torch.softmax(torch.matmul(row, tab.transpose(-1, -2)).squeeze(2) + g.bias, -1)
        o = torch.matmul(a.unsqueeze(2), tab).squeeze(2)
        out = ri * o[..., d:d + 1] + o[..., :d]
    return out.transpose(0, 1)


def ell_dot_attention(q, k, v, g: EllGraph):
    """Vanilla attention for the ELL rows. q, k, v: (M, H, d) -> (R, H, d)."""
    M, H, d = q.shape
    R, K = len(g.rows), g.K
    tab = torch.cat([k, v], -1).transpose(0, 1).contiguous().index_select(1, g.nbr).view(H, R, K, 2 * d)
    qi = g.take_rows(q).transpose(0, 1).unsqueeze(2)                # (H, R, 1, d)
    lg = torch.matmul(qi, tab[..., :d].transpose(-1, -2)).squeeze(2) / math.sqrt(d)
    a = torch.softmax(lg + g.bias, -1)
    return torch.matmul(a.unsqueeze(2), tab[..., d:]).squeeze(2).transpose(0, 1)


def graph_attention(kind: str, a, b, c, g: EllGraph, eps: float = 1e-5):
    """Dispatch over the ELL rows and the remaining (abstract) receivers; rows that
    receive nothing get 0. kind: 'tie' | 'implicit' | 'transformer'; (a, b, c) are
    (q, r, s) or (q, k, v), each (M, H, d)."""
    if isinstance(g, kernels.CsrGraph):
        if torch.is_grad_enabled() and any(t.requires_grad for t in (a, b, c)):
            return kernels.attention_autograd(kind, a, b, c, g, eps)
        return kernels.attention(kind, a, b, c, g, eps)
    M, H, d = a.shape
    parts, idx = [], []
    if g.K:
        # without autograd, large scenes run in row chunks: memory O(chunk * K), not O(E)
        size = ELL_CHUNK_ROWS if not torch.is_grad_enabled() else len(g.rows)
        for sub in g.chunks(size):
            if kind == "transformer":
                parts.append(ell_dot_attention(a, b, c, sub))
            else:
                parts.append(ell_implicit_attention(a, b, c, sub, kind == "tie", eps))
            idx.append(sub.rows)
    if len(g.rest_recv):
        # few receivers (abstract tokens): receiver-side tensors compacted to those rows
        if kind == "transformer":
            o = dot_attention(a.index_select(0, g.rest_rows), b, c, g.rest_local, g.rest_send)
        else:
            o = implicit_attention(a.index_select(0, g.rest_rows), b.index_select(0, g.rest_rows), c,
                                   g.rest_local, g.rest_send, kind == "tie", eps)
        parts.append(o)
        idx.append(g.rest_rows)
    out = torch.zeros(M, H, d, dtype=a.dtype, device=a.device)
    if parts:
        out = out.index_copy(0, torch.cat(idx), torch.cat(parts))
    return out

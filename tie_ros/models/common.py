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
    """Implicit-edge attention (TIE). q, r, s: (M, H, d).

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
    """Vanilla masked multi-head attention over an edge list. q, k, v: (M, H, d)."""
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

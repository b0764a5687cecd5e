"""TIE / TIE+ and the vanilla-transformer ablation, over sparse edge lists.

Config A: attention="transformer"; B: "implicit"; C: "tie"; D (TIE+): C + abstract_particles.
Token x = [one-hot(type: materials + kinematic), state]; state = z-scored velocity
history (+ z-scored absolute position when not translation_invariant).
r0 = W_r0 x, s0 = W_s0 x (no bias), v0 = ReLU(Linear(x)); translation invariant mode
adds r0 += W_p p, s0 -= W_p p with p = (position - scene centroid) / R.
Block: r = W_r v + W_m r + r, s = W_s v + W_m s + s (W_m shared); attention with
q = W_q v; heads concatenated, shared affine, 128->128 projection;
v <- LN(v + attn); v <- LN(v + FFN(v)).  Head: MLP 128-128-128-3 on dynamic tokens.
"""
from __future__ import annotations

import contextlib
import re

import numpy as np

import torch
from torch import nn
from torch.nn import functional as F

from tie_ros.core.constraints import BOUNDARY_FEATURES

from . import fast_buffers, kernels
from .batch import ABSTRACT, KINEMATIC, StepBatch
from .common import (EllGraph, _version, dense_dot_attention, dense_implicit_attention,
                     graph_attention, linear, mlp)
from .config import ModelConfig
from .shared_kinematics import SharedKinematics


_NO_ROWS = np.zeros((0, 1), np.float32)   # kernels.input_rows without r, s


def padded_rows(n: int) -> int:
    """n rounded up to a multiple of 2^(floor(log2 n) - 4) (at least 32): <= 1/16 waste,
    sixteen shapes per octave."""
    step = max(32, 1 << max(0, n.bit_length() - 5))
    return -(-n // step) * step


def material_key(name: str) -> str:
    """ParameterDict key for a material name (no dots allowed in module keys)."""
    return "m_" + re.sub(r"[^0-9A-Za-z_]", "_", name)


class TIEBlock(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        D, Fh = cfg.hidden, cfg.ffn
        self.cfg = cfg
        self.heads = cfg.heads
        self.mode = cfg.attention
        if self.mode == "transformer":
            self.w_qkv = nn.Linear(D, 3 * D, bias=False)
            if cfg.translation_invariant:
                # k_j -= W_pk p_j with logit += q_i.W_pk p_i, v_j -= W_pv p_j with out += W_pv p_i:
                # relative positions in logits and values without edge tensors
                self.w_pk = nn.Linear(3, D, bias=False)
                self.w_pv = nn.Linear(3, D, bias=False)
        else:
            self.w_qrs = nn.Linear(D, 3 * D, bias=False)    # [W_q; W_r; W_s]
            self.b_rs = nn.Parameter(torch.zeros(2 * D))    # W_q has no bias
            self.w_m = nn.Linear(D, D, bias=False)          # shared by r and s
            if cfg.rs_layernorm:
                self.ln_r = nn.LayerNorm(D)
                self.ln_s = nn.LayerNorm(D)
        self.affine_w = nn.Parameter(torch.ones(D))
        self.affine_b = nn.Parameter(torch.zeros(D))
        self.proj = nn.Linear(D, D)
        self.ln1 = nn.LayerNorm(D)
        self.ln2 = nn.LayerNorm(D)
        self.ffn = nn.Sequential(nn.Linear(D, Fh), nn.ReLU(), nn.Linear(Fh, D))

    def forward(self, v, r, s, graph, has_edges, pos, mask=None, bf16: bool = False, rows=None):
        """rows (implicit modes): (token -> row of v, a token per row of v) when tokens with
        the same input row share one row of v (see TIE.shared_rows); r and s keep a row per
        token."""
        M, D = v.shape[0] if rows is None else r.shape[0], v.shape[1]
        lp = bf16
        H = self.heads
        d = D // H
        if self.mode == "transformer":
            q, k, val = linear(self.w_qkv, v, lp).float().chunk(3, -1)
            if self.cfg.translation_invariant:
                pk, pv = self.w_pk(pos).float(), self.w_pv(pos).float()
                k, val = k - pk, val - pv
            qh, kh, vh = q.reshape(M, H, d), k.reshape(M, H, d), val.reshape(M, H, d)
            if mask is None:
                att = graph_attention("transformer", qh, kh, vh, graph)
            else:
                att = dense_dot_attention(qh, kh, vh, mask)
            if self.cfg.translation_invariant:
                # sum_j a_ij (q_i.W_pk p_i) is a per-receiver constant in the logits: it
                # cancels in the softmax, so only the value correction remains
                att = att + has_edges[:, None, None] * pv.reshape(M, H, d)
        else:
            qrs = linear(self.w_qrs, v, lp).float()
            if rows is not None:
                qrs = qrs[rows[0]]
            q = qrs[:, :D]
            wr, ws = (qrs[:, D:] + self.b_rs).chunk(2, -1)
            m = linear(self.w_m, torch.cat([r, s], 0), lp).float()
            r = wr + m[:M] + r
            s = ws + m[M:] + s
            if self.cfg.rs_layernorm:
                r, s = self.ln_r(r), self.ln_s(s)
            qh = q.float().reshape(M, H, d)
            rh, sh = r.float().reshape(M, H, d), s.float().reshape(M, H, d)
            normalise = self.mode == "tie"
            if mask is None:
                att = graph_attention(self.mode, qh, rh, sh, graph, self.cfg.eps)
            else:
                att = dense_implicit_attention(qh, rh, sh, mask, normalise, self.cfg.eps)
        att = att.reshape(M, D)
        if rows is not None:
            att = att[rows[1]]
        att = torch.addcmul(self.affine_b, att, self.affine_w)
        v = self.ln1(v + linear(self.proj, att, lp).float())
        h = F.relu(linear(self.ffn[0], v, lp))
        v = self.ln2(v + linear(self.ffn[2], h, lp).float())
        return v, r, s

    # ---- fused CPU inference: GEMMs in torch, everything between them in numba

    def fast_params(self, bf16: bool) -> dict:
        """Weights for forward_fast, cached until a parameter changes: GEMM weights in
        the GEMM dtype, the per-channel affine folded into the output projection, and
        the q, r, s (q, k, v) channels permuted into the kernels' channel-major head
        order (kernels.head_interleave), so the GEMMs write that order directly."""
        params = self.__dict__.get("_fast_param_list")
        if params is None:   # collected once: walking the module tree every step cost 0.1 ms a block
            params = tuple(self.parameters())
            object.__setattr__(self, "_fast_param_list", params)
        key = (bf16,) + tuple(map(_version, params))
        cache = getattr(self, "_fast_cache", None)
        if cache is not None and cache[0] == key:
            return cache[1]
        dt = torch.bfloat16 if bf16 else torch.float32
        f32 = lambda t: t.detach().float().contiguous().numpy()  # noqa: E731
        D = self.cfg.hidden
        perm = kernels.head_interleave(self.heads, D)
        blocks = lambda w, k: torch.cat([part[perm] for part in w.split(D)]) if k else w  # noqa: E731
        with torch.no_grad():
            pw = self.proj.weight
            P = dict(w_proj=(pw * self.affine_w)[:, perm].to(dt), b_proj=f32(pw @ self.affine_b + self.proj.bias),
                     w1=self.ffn[0].weight.to(dt), b1=f32(self.ffn[0].bias),
                     w2=self.ffn[2].weight.to(dt), b2=f32(self.ffn[2].bias),
                     ln1=(f32(self.ln1.weight), f32(self.ln1.bias)), ln2=(f32(self.ln2.weight), f32(self.ln2.bias)))
            if self.mode == "transformer":
                P["w_qkv"] = blocks(self.w_qkv.weight, 1).to(dt)
                if self.cfg.translation_invariant:
                    P["w_pkv"] = torch.cat([self.w_pk.weight[perm], self.w_pv.weight[perm]]).float()
            else:
                P.update(w_qrs=blocks(self.w_qrs.weight, 1).to(dt), w_m=self.w_m.weight[perm][:, perm].to(dt),
                         b_rs=f32(blocks(self.b_rs, 1)),
                         ln_rs=(np.stack([f32(ln.weight[perm]) if k == 0 else f32(ln.bias[perm])
                                          for ln in (self.ln_r, self.ln_s) for k in (0, 1)])
                                if self.cfg.rs_layernorm else np.empty((0, D), np.float32)))
            P["transposed"] = {k: P[k].t() for k in ("w_qkv", "w_qrs", "w_m", "w_proj", "w1", "w2") if k in P}
            if "w_m" in P:
                P["w_m32"] = P["w_m"].float()    # the GEMM's (rounded) W_m, for kinematic_terms
        object.__setattr__(self, "_fast_cache", (key, P))
        return P

    def forward_fast(self, buf, graph, shared=None, kin_b=None):
        """Same block as forward() without autograd, on a forward's buffers
        (fast_buffers): v, r, s float32 updated in place (r and s in the kernels'
        channel-major head order), vg = v and rsg = [r; s] in the GEMM dtype (updated in
        place; no r, s for the transformer); shared: the kinematic groups
        (shared_kinematics) whose sender rows follow the rows of s, with kin_b this
        block's position term of those rows (TIE.kinematic_terms)."""
        P = self.fast_params(buf.dtype == torch.bfloat16)
        T, a = P["transposed"], buf.np
        M, D = buf.v.shape
        H = self.heads
        rows = graph.row_slices
        heads = lambda t: t.reshape(t.shape[0], -1, H)  # noqa: E731 - (rows, d, H) views
        if self.mode == "transformer":
            q, k, val = buf.q, buf.k, buf.val
            pkv = F.linear(buf.pos, P["w_pkv"]) if "w_pkv" in P else torch.zeros(M, 0)
            torch.mm(buf.vg, T["w_qkv"], out=buf.wide)
            kernels.run_rows(kernels.qkv_split, rows, a["wide"], pkv.numpy(), q, k, val)
            if shared is not None:
                k, val = shared.transformer_senders(k, val, P["w_pkv"])
            kernels.attention_into("transformer", heads(q), heads(k), heads(val), graph, 0.0, a["att"],
                                   heads(pkv[:, D:].numpy()) if pkv.shape[1] else None)
        else:
            torch.mm(buf.vg, T["w_qrs"], out=buf.wide)
            torch.mm(buf.rsg, T["w_m"], out=buf.m)
            rn, senders = a["r"], a["s"]
            kernels.run_rows(kernels.rs_update, rows, a["wide"], P["b_rs"], a["m"], rn, senders[:M], buf.q, a["rsg"],
                             P["ln_rs"], np.float32(1e-5))
            if shared is not None:
                shared.implicit_senders(senders, kin_b)
            kernels.attention_into(self.mode, heads(buf.q), heads(rn), heads(senders), graph, self.cfg.eps, a["att"])
        torch.mm(buf.att, T["w_proj"], out=buf.y)
        kernels.run_rows(kernels.residual_layernorm, rows, a["v"], a["y"], P["b_proj"], *P["ln1"],
                         np.float32(self.ln1.eps), a["vg"])
        torch.mm(buf.vg, T["w1"], out=buf.h)
        kernels.run_rows(kernels.bias_relu, rows, a["h"], P["b1"])
        torch.mm(buf.h, T["w2"], out=buf.y)
        kernels.run_rows(kernels.residual_layernorm, rows, a["v"], a["y"], P["b2"], *P["ln2"],
                         np.float32(self.ln2.eps), a["vg"])


class TIE(nn.Module):
    def __init__(self, cfg: ModelConfig, materials: list[str], bf16: bool = False):
        super().__init__()
        if cfg.kind != "tie":
            raise ValueError("TIE needs cfg.kind == 'tie'")
        self.cfg = cfg
        self.bf16 = bool(bf16)   # GEMMs in bfloat16 (run-time setting, not in cfg or the weights)
        self.materials = list(materials)
        self.num_materials = len(self.materials)
        D = cfg.hidden
        # [one-hot type, velocity history (, z-scored position)] (, boundary features)
        self.base_dim = self.num_materials + 1 + 3 * cfg.history + (0 if cfg.translation_invariant else 3)
        self.in_dim = self.base_dim + (BOUNDARY_FEATURES if cfg.boundary_features else 0)
        self.implicit = cfg.attention != "transformer"
        if self.implicit:
            self.w_r0 = nn.Linear(self.in_dim, D, bias=False)
            self.w_s0 = nn.Linear(self.in_dim, D, bias=False)
            if cfg.translation_invariant:
                self.w_p = nn.Linear(3, D, bias=False)
        self.v0 = nn.Linear(self.in_dim, D)
        self.blocks = nn.ModuleList(TIEBlock(cfg) for _ in range(cfg.blocks))
        self.head = mlp([D, D, D, 3])
        if cfg.abstract_particles:
            keys = [material_key(n) for n in self.materials]
            if len(set(keys)) != len(keys):
                raise ValueError(f"material names collide after sanitising: {self.materials}")
            self.abstract = nn.ParameterDict({k: nn.Parameter(torch.zeros(self.in_dim)) for k in keys})

    @staticmethod
    def use_kernels(recv: torch.Tensor) -> bool:
        """numba attention on the CPU (fused inference; training: hand-written backward);
        CUDA uses torch ops."""
        return kernels.available() and recv.device.type == "cpu"

    def _input_fast(self) -> dict:
        """The input stage as one float32 GEMM of [x, p], cached: w_in^T with output
        columns [v0 | r0 | s0] (r0, s0 in the kernels' head order, +W_p p and -W_p p
        folded in; only v0 for the transformer), v0's bias, and W_p (head order) for
        kinematic_terms."""
        prm = [self.v0.weight, self.v0.bias]
        if self.implicit:
            prm += [self.w_r0.weight, self.w_s0.weight] + ([self.w_p.weight] if self.cfg.translation_invariant else [])
        key = tuple(_version(p) for p in prm)
        cache = getattr(self, "_input_cache", None)
        if cache is None or cache[0] != key:
            perm = kernels.head_interleave(self.cfg.heads, self.cfg.hidden)
            with torch.no_grad():
                no_p = torch.zeros(self.cfg.hidden, 3)     # v0 (and r0, s0 without W_p) see no position
                w_p = prm[4][perm] if len(prm) > 4 else None
                rows = [torch.cat([prm[0], no_p], 1)]
                if self.implicit:
                    rows += [torch.cat([prm[2][perm], no_p if w_p is None else w_p], 1),
                             torch.cat([prm[3][perm], no_p if w_p is None else -w_p], 1)]
                cache = (key, dict(w_in_t=torch.cat(rows).t().contiguous(), w_p=w_p,
                                   b_v0=prm[1].detach().numpy().copy()))
            object.__setattr__(self, "_input_cache", cache)
        return cache[1]

    def _forward_fast(self, batch: StepBatch) -> torch.Tensor:
        """Inference through the fused blocks (CPU kernels); -> head output (num_dynamic, 3)."""
        recv, send = batch.receivers, batch.senders
        shared = (SharedKinematics.find(batch, self._abstract_rows()[:, :self.base_dim], self.num_materials,
                                        self.base_dim)
                  if self.cfg.translation_invariant and not self.cfg.rs_layernorm else None)
        if shared is not None and self.cfg.boundary_features:
            shared.append_columns(batch, self._abstract_rows()[:, self.base_dim:])
        if shared is None:
            x, pos = self.input_tokens(batch), batch.rel_positions
            M = x.shape[0]
            # GEMM rows padded to a few bucket sizes: oneDNN builds a bf16 GEMM per new
            # shape (~1 ms each), and the token count changes every step
            Mp = padded_rows(M)
            graph = kernels.CsrGraph(recv, send, M)
            out_rows = batch.dynamic
        else:   # kinematic tokens with one input row run once (shared_kinematics)
            x, M = shared.x_compact, shared.num_compact
            Mp = padded_rows(M)
            pos, indptr, send, nodes = shared.place(Mp, recv, send)
            graph = kernels.CsrGraph(None, send, nodes, rows=Mp, indptr=indptr)
            out_rows = shared.output_rows(batch.dynamic)
        buf = self._blocks_fast(x, pos, graph, M, Mp, shared)
        return self.head(buf.v[:M][out_rows]).float()

    def _abstract_rows(self) -> np.ndarray:
        """Each material's abstract token input row (materials, in_dim), float32, cached;
        no rows without abstract particles."""
        if not self.cfg.abstract_particles:
            return np.zeros((0, self.in_dim), np.float32)
        params = [self.abstract[material_key(m)] for m in self.materials]
        key = tuple(_version(p) for p in params)
        cache = getattr(self, "_abstract_cache", None)
        if cache is None or cache[0] != key:
            cache = (key, torch.stack(params).detach().float().numpy().copy())
            object.__setattr__(self, "_abstract_cache", cache)
        return cache[1]

    def _blocks_fast(self, x, pos, graph, M: int, Mp: int, shared):
        """-> this thread's reused forward buffers (fast_buffers) after the blocks, v and
        vg of the M real rows first; valid until its next forward."""
        dt = torch.bfloat16 if self.bf16 else torch.float32
        D = self.cfg.hidden
        K = 0 if shared is None else shared.num_kinematic
        buf = fast_buffers.buffers(Mp, K, D, self.cfg.ffn, dt, self.implicit)
        buf.begin(M, K)
        buf.pos[:M] = pos
        W = self._input_fast()
        y = torch.mm(torch.cat([x, pos], 1), W["w_in_t"])
        a = buf.np
        rs, rsg = (a["rs"], a["rsg"]) if self.implicit else (_NO_ROWS, a["vg"][:0])
        kernels.input_rows(y.numpy(), W["b_v0"], a["v"], a["vg"], rs, rsg, M, np.array([0, Mp], np.int64))
        # shared kinematic rows exist only with implicit edges (TIE._forward_fast)
        kin_b = self.kinematic_terms(dt == torch.bfloat16) if shared is not None and self.implicit else \
            [None] * len(self.blocks)
        for blk, b in zip(self.blocks, kin_b):
            blk.forward_fast(buf, graph, shared, b)
        return buf

    def kinematic_terms(self, bf16: bool) -> list[np.ndarray]:
        """Per block k, the position term B_k (D, 3) of a kinematic token's sender row
        after that block (s = s_group + B_k p, shared_kinematics): B_0 = -W_p and
        B_k = B_{k-1} + W_m^(k) B_{k-1}. Weights only, so cached until one changes."""
        Ps = [blk.fast_params(bf16) for blk in self.blocks]
        key = (bf16, _version(self.w_p.weight)) + tuple(blk._fast_cache[0] for blk in self.blocks)
        cache = getattr(self, "_kin_terms", None)
        if cache is None or cache[0] != key:
            b, terms = -self._input_fast()["w_p"].detach().float(), []
            for P in Ps:
                b = b + P["w_m32"] @ b
                terms.append(np.ascontiguousarray(b.numpy()))
            cache = (key, terms)
            object.__setattr__(self, "_kin_terms", cache)
        return cache[1]

    def input_tokens(self, batch: StepBatch) -> torch.Tensor:
        vh = batch.velocity_history                       # (H, M, 3)
        M, types = vh.shape[1], self.num_materials + 1
        x = torch.zeros(M, self.in_dim, device=vh.device)  # [one-hot type, history (, z-scored position)]
        x[torch.arange(M, device=vh.device), batch.token_type.clamp_max(self.num_materials)] = 1.0
        x[:, types:types + vh.shape[0] * 3] = vh.permute(1, 0, 2).reshape(M, -1)
        if not self.cfg.translation_invariant:
            x[:, types + vh.shape[0] * 3:self.base_dim] = batch.positions_z
        if self.cfg.boundary_features:
            x[:, self.base_dim:] = batch.boundary
        if self.cfg.abstract_particles:
            a_idx = torch.nonzero(batch.token_kind == ABSTRACT).flatten()
            if len(a_idx):
                mats = batch.token_type[a_idx].tolist()
                vals = torch.stack([self.abstract[material_key(self.materials[m])] for m in mats])
                x = x.index_put((a_idx,), vals)
        return x

    def forward(self, batch: StepBatch, dense: bool = False) -> torch.Tensor:
        """-> (num_dynamic, 3) normalised prediction. dense=True runs the authors'
        N x N masked formulation with the same weights (reference only)."""
        recv, send = batch.receivers, batch.senders
        M = batch.num_tokens
        mask = graph = None
        if not dense and self.use_kernels(recv):
            if not torch.is_grad_enabled():
                return self._forward_fast(batch)
            graph = kernels.CsrGraph(recv, send, M)
        elif not dense:
            graph = EllGraph(recv, send, batch.token_kind != ABSTRACT, M)
        else:
            mask = torch.zeros(M, M, dtype=torch.bool, device=recv.device)
            mask[recv, send] = True
        has_edges = torch.zeros(M, device=recv.device).index_fill_(0, recv, 1.0)
        # bf16: pre-cast weights without autograd (inference), autocast with autograd
        auto = self.bf16 and torch.is_grad_enabled()
        ctx = torch.autocast("cpu", dtype=torch.bfloat16) if auto else contextlib.nullcontext()
        with ctx:
            x = self.input_tokens(batch)
            pos = batch.rel_positions
            rows = self.shared_rows(x, batch) if self.implicit and mask is None and self.share_kinematic_rows \
                else None
            v = F.relu(self.v0(x if rows is None else x[rows[1]]))
            r = s = None
            if self.implicit:
                r, s = self.w_r0(x).float(), self.w_s0(x).float()
                if self.cfg.translation_invariant:
                    wp = self.w_p(pos).float()
                    r, s = r + wp, s - wp
            for blk in self.blocks:
                v, r, s = blk(v, r, s, graph, has_edges, pos, mask, self.bf16, rows)
            dynamic = torch.nonzero(batch.dynamic).flatten()
            out = self.head(v[dynamic if rows is None else rows[0][dynamic]])
        return out.float()

    share_kinematic_rows = True   # False: a row of v per token (the reference the tests compare with)

    @staticmethod
    def shared_rows(x: torch.Tensor, batch: StepBatch):
        """(token -> row, a token per row) that gives kinematic tokens with equal input rows
        one row of v, or None when none repeat. They receive no edges, so their v is a
        function of that row alone through every block (their r and s, which carry the
        position term, stay per token): the GEMMs, norms and FFN of v then run once per
        distinct wall or gripper motion instead of once per surface sample (43-50 % of a
        training batch's tokens). Exact: each row is what every token that shares it gets."""
        kinematic = torch.nonzero(batch.token_kind == KINEMATIC).flatten()
        if len(kinematic) < 2:
            return None
        # equal rows by their bytes (numpy's sort of whole rows: 11x faster than
        # torch.unique(dim=0) on 2,100 rows; rows equal only in value, 0.0 and -0.0, stay apart)
        rows = np.ascontiguousarray(x[kinematic].detach().float().cpu().numpy())
        _, first, inverse = np.unique(rows.view(np.dtype((np.void, rows.strides[0]))).ravel(),
                                      return_index=True, return_inverse=True)
        if len(first) == len(kinematic):
            return None
        own = torch.nonzero(batch.token_kind != KINEMATIC).flatten()
        token_row = torch.empty(x.shape[0], dtype=torch.long, device=x.device)
        token_row[own] = torch.arange(len(own), device=x.device)
        token_row[kinematic] = len(own) + torch.from_numpy(inverse.reshape(-1)).to(x.device)
        return token_row, torch.cat([own, kinematic[torch.from_numpy(first).to(x.device)]])

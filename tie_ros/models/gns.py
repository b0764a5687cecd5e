"""GNS baseline (encode-process-decode, explicit edge latents).

Nodes: z-scored velocity history + 16-d material/kinematic embedding (+ z-scored
absolute position when not translation_invariant). Edges: (p_i - p_j)/R and its
norm. Each step: e_ij <- e_ij + MLP_e([e_ij, v_i, v_j]); v_i <- v_i + MLP_v([v_i, sum_j e_ij])
(residuals on nodes AND edges; edge latents are updated every step). MLPs: 2 hidden
layers + LayerNorm (decoder without). The first edge-MLP layer is applied as
W_e e + (W_i v)[i] + (W_j v)[j], identical to the concatenation but cheaper.
"""
from __future__ import annotations

import contextlib

import torch
from torch import nn

from tie_ros.core.constraints import BOUNDARY_FEATURES

from .batch import StepBatch
from .common import mlp


class EdgeUpdate(nn.Module):
    def __init__(self, L: int, layers: int):
        super().__init__()
        self.w_e = nn.Linear(L, L)
        self.w_i = nn.Linear(L, L, bias=False)
        self.w_j = nn.Linear(L, L, bias=False)
        self.rest = nn.Sequential(nn.ReLU(), *mlp([L] * (layers + 1), layernorm=True))

    def forward(self, e, v, recv, send):
        h = self.w_e(e) + self.w_i(v).index_select(0, recv) + self.w_j(v).index_select(0, send)
        return self.rest(h)


class GNS(nn.Module):
    def __init__(self, cfg: ModelConfig, materials: list[str], bf16: bool = False):
        super().__init__()
        self.cfg = cfg
        self.bf16 = bool(bf16)   # bfloat16 autocast (run-time setting, not in cfg or the weights)
        self.materials = list(materials)
        self.num_materials = len(self.materials)
        L, n = cfg.gns_latent, cfg.gns_mlp_layers
        self.embed = nn.Embedding(self.num_materials + 1, cfg.gns_material_embedding)
        node_in = 3 * cfg.history + cfg.gns_material_embedding + (0 if cfg.translation_invariant else 3) \
            + (BOUNDARY_FEATURES if cfg.boundary_features else 0)
        self.node_enc = mlp([node_in] + [L] * (n + 1), layernorm=True)
        self.edge_enc = mlp([4] + [L] * (n + 1), layernorm=True)
        self.edge_mlps = nn.ModuleList(EdgeUpdate(L, n) for _ in range(cfg.gns_steps))
        self.node_mlps = nn.ModuleList(mlp([2 * L] + [L] * (n + 1), layernorm=True) for _ in range(cfg.gns_steps))
        self.decoder = mlp([L] * (n + 1) + [3])

    def forward(self, batch: StepBatch, dense: bool = False) -> torch.Tensor:
        recv, send = batch.receivers, batch.senders
        vh = batch.velocity_history
        M = vh.shape[1]
        ctx = torch.autocast("cpu", dtype=torch.bfloat16) if self.bf16 else contextlib.nullcontext()
        with ctx:
            parts = [vh.permute(1, 0, 2).reshape(M, -1), self.embed(batch.token_type.clamp_max(self.num_materials))]
            if not self.cfg.translation_invariant:
                parts.append(batch.positions_z)
            if self.cfg.boundary_features:
                parts.append(batch.boundary)
            v = self.node_enc(torch.cat(parts, 1))
            disp = batch.rel_positions.index_select(0, recv) - batch.rel_positions.index_select(0, send)
            e = self.edge_enc(torch.cat([disp, disp.norm(dim=1, keepdim=True)], 1))
            for em, nm in zip(self.edge_mlps, self.node_mlps):
                e = e + em(e, v, recv, send)
                agg = torch.zeros(M, e.shape[1], dtype=e.dtype, device=e.device).index_add_(0, recv, e)
                v = v + nm(torch.cat([v, agg], 1))
            out = self.decoder(v[batch.dynamic])
        return out.float()


from .config import ModelConfig  # noqa: E402  (type hints)

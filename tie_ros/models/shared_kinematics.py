"""Kinematic tokens that share one trajectory through the TIE blocks (fused inference).

Kinematic tokens receive no edges, so in translation-invariant mode a kinematic token's
v after every block depends only on its input row x (type one-hot and velocity
history; no position), and what other tokens read from it is linear in its position:
implicit edges read s_l = S_l(x) + B_l p, with B_0 = -W_p and B_{l+1} = (I + W_m,l) B_l
(the r, s updates are linear in r, s); the transformer reads k = W_k v - W_pk p and
v = W_v v - W_pv p. Resting walls, or a gripper that only translates, are many tokens
with one x: the blocks run once per distinct x and every token's sender row is rebuilt
from it, so a kinematic object costs per distinct motion, not per surface sample.
Exact up to float rounding.

Row layout of the fused path's buffers: [0, n_other) the other tokens in batch order,
then one row per group (its position term zero), padding up to `rows`, then the
kinematic tokens' rebuilt sender rows at [rows, rows + K).
"""
from __future__ import annotations

import numpy as np
import torch

from . import kernels

MIN_SHARED = 16   # below this many kinematic tokens sharing rows, grouping does not pay


def unique_rows(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(distinct rows in lexicographic order, index of each row's distinct row): what
    torch.unique(dim=0, return_inverse=True) gives, at a twentieth of its time here.
    Columns equal in every row (a kinematic token's type one-hot) are left out of the
    sort: they cannot change the order."""
    if len(a) == 0:
        return a[:0], np.zeros(0, np.int64)
    keys = a[:, np.flatnonzero((a != a[0]).any(axis=0))]
    if keys.shape[1] == 0:
        return a[:1].copy(), np.zeros(len(a), np.int64)
    order = np.lexsort(keys.T[::-1])
    ranked = keys[order]
    first = np.empty(len(a), bool)
    first[0] = True
    np.any(ranked[1:] != ranked[:-1], axis=1, out=first[1:])
    inverse = np.empty(len(a), np.int64)
    inverse[order] = np.cumsum(first) - 1
    return a[order[first]], inverse


class SharedKinematics:
    def __init__(self, x: torch.Tensor, kind: np.ndarray, kinematic_kind: int):
        is_kin = kind == kinematic_kind
        self.kinematic, self.other = np.flatnonzero(is_kin), np.flatnonzero(~is_kin)   # token indices
        self.n_other = len(self.other)
        xn = x.detach().numpy()
        unique, self.group = unique_rows(xn[self.kinematic])
        self.x_compact = torch.from_numpy(np.concatenate([xn[self.other], unique]))
        self.rows = 0          # set by place()
        self.pos_kin = None    # (K, 3) float32 positions of the kinematic tokens, set by place()

    @classmethod
    def find(cls, x, kind, kinematic_kind: int):
        """The grouping, or None when it would save fewer than MIN_SHARED rows."""
        kind = kind.numpy() if isinstance(kind, torch.Tensor) else np.asarray(kind)
        k = int(np.count_nonzero(kind == kinematic_kind))
        if k < MIN_SHARED:
            return None
        plan = cls(x, kind, kinematic_kind)
        return plan if k - len(plan.x_compact) + plan.n_other >= MIN_SHARED else None

    @property
    def num_kinematic(self) -> int:
        return len(self.kinematic)

    @property
    def num_compact(self) -> int:
        return len(self.x_compact)

    def place(self, rows: int, pos: torch.Tensor, receivers, senders):
        """Fix the padded compact row count; -> (compact positions, CSR row pointers and
        senders re-indexed into the buffer layout, node count). Receivers are never
        kinematic, and the other tokens keep their order, so the receivers stay sorted."""
        self.rows = rows
        pos = pos.numpy()
        self.pos_kin = pos[self.kinematic]            # a gather: contiguous
        new = np.empty(len(pos), np.int64)
        new[self.other] = np.arange(self.n_other)
        new[self.kinematic] = rows + np.arange(len(self.kinematic))
        pos_c = np.zeros((self.num_compact, 3), np.float32)
        pos_c[:self.n_other] = pos[self.other]
        nodes = rows + len(self.kinematic)
        indptr, send = kernels.remap_csr(receivers.numpy(), senders.numpy(), new, nodes)
        return torch.from_numpy(pos_c), indptr, send, nodes

    def output_rows(self, token_mask: torch.Tensor):
        """Compact rows of the tokens in `token_mask` (never kinematic ones), in batch
        order: a slice when they are the first rows (one scene's particles), else indices."""
        rank = np.full(len(token_mask), -1, np.int64)
        rank[self.other] = np.arange(self.n_other)
        rows = rank[token_mask.numpy()]
        if len(rows) and rows[0] == 0 and rows[-1] == len(rows) - 1:   # increasing: then contiguous
            return slice(0, len(rows))
        return torch.from_numpy(rows)

    def _rows_of(self, compact: np.ndarray) -> np.ndarray:
        return compact[self.n_other + self.group]

    def implicit_senders(self, s: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Fill the kinematic tokens' sender rows of this block in place: s is
        (rows + K, D), its first `rows` the compact rows (updated by the block), and row
        rows + t becomes s_group(t) + B p_t, B (D, 3) the block's position term
        (TIE.kinematic_terms)."""
        kernels.kinematic_senders(s, self.rows, self.n_other, self.group, self.pos_kin, b)
        return s

    def transformer_senders(self, k: np.ndarray, v: np.ndarray, w_pkv: torch.Tensor):
        """(rows + K, D) keys and values: the groups' rows minus W_pk p, W_pv p (groups exist
        only in translation-invariant mode, which has W_pk, W_pv)."""
        D = k.shape[1]
        pkv = (torch.from_numpy(self.pos_kin) @ w_pkv.T).numpy()
        outs = []
        for a, shift in ((k, pkv[:, :D]), (v, pkv[:, D:])):
            out = np.empty((self.rows + len(self.kinematic), D), np.float32)
            out[:self.rows] = a
            out[self.rows:] = self._rows_of(a) - shift
            outs.append(out)
        return outs

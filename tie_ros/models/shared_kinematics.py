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
from .batch import ABSTRACT, KINEMATIC

try:
    from numba import njit
except ImportError:   # the fused path (which needs numba) is then off altogether
    njit = None

MIN_SHARED = 16   # below this many kinematic tokens sharing rows, grouping does not pay


class SharedKinematics:
    """The compact token rows of one batch and how the kinematic tokens map onto them
    (built by find, from the batch, in one numba pass: the input rows of TIE.input_tokens
    for the other tokens and one per distinct kinematic row)."""

    def __init__(self, x_compact: np.ndarray, pos_compact: np.ndarray, pos_kin: np.ndarray, group: np.ndarray,
                 new_index: np.ndarray, n_other: int):
        self.x_compact = torch.from_numpy(x_compact)
        self._pos_compact = pos_compact
        self.pos_kin = pos_kin        # (K, 3) float32 positions of the kinematic tokens
        self.group = group            # (K,) each kinematic token's group, in lexicographic order of the rows
        self._new = new_index         # token -> compact row, or -(t + 1) for kinematic token t
        self.n_other = n_other
        self.rows = 0                 # set by place()

    @classmethod
    def find(cls, batch, abstract_rows: np.ndarray, num_materials: int, in_dim: int):
        """The grouping of a translation-invariant model's tokens (abstract_rows: each
        material's abstract token input, (materials, in_dim)), or None when it would save
        fewer than MIN_SHARED rows."""
        if njit is None:
            return None
        out = _compact_tokens(batch.velocity_history.numpy(), batch.token_type.numpy(), batch.token_kind.numpy(),
                              batch.rel_positions.numpy(), abstract_rows, num_materials, in_dim, MIN_SHARED)
        return None if out is None else cls(*out)

    def append_columns(self, batch, abstract_extra: np.ndarray) -> None:
        """Widen the compact rows by the boundary-feature columns: each particle's own values,
        each abstract token its material's learned ones, zero for the kinematic groups."""
        extra = np.zeros((self.x_compact.shape[0], batch.boundary.shape[1]), np.float32)
        own = self._new >= 0
        extra[self._new[own]] = batch.boundary.numpy()[own]
        abstract = np.flatnonzero(batch.token_kind.numpy() == ABSTRACT)
        if len(abstract):
            extra[self._new[abstract]] = abstract_extra[batch.token_type.numpy()[abstract]]
        self.x_compact = torch.cat([self.x_compact, torch.from_numpy(extra)], 1)

    @property
    def num_kinematic(self) -> int:
        return len(self.group)

    @property
    def num_compact(self) -> int:
        return len(self._pos_compact)

    def place(self, rows: int, receivers, senders):
        """Fix the padded compact row count; -> (compact positions, CSR row pointers and
        senders re-indexed into the buffer layout, node count). Receivers are never
        kinematic, and the other tokens keep their order, so the receivers stay sorted."""
        self.rows = rows
        nodes = rows + self.num_kinematic
        indptr, send = _remap_edges(receivers.numpy(), senders.numpy(), self._new, rows, nodes)
        return torch.from_numpy(self._pos_compact), indptr, send, nodes

    def output_rows(self, token_mask: torch.Tensor):
        """Compact rows of the tokens in `token_mask` (never kinematic ones), in batch
        order: a slice when they are the first rows (one scene's particles), else indices."""
        rows = self._new[token_mask.numpy()]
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
            out = np.empty((self.rows + self.num_kinematic, D), np.float32)
            out[:self.rows] = a
            out[self.rows:] = self._rows_of(a) - shift
            outs.append(out)
        return outs


if njit is not None:
    @njit(cache=True, nogil=True)
    def _row_less(keys, a, b):
        for c in range(keys.shape[1]):
            if keys[a, c] != keys[b, c]:
                return keys[a, c] < keys[b, c]
        return False

    @njit(cache=True, nogil=True)
    def lexicographic_order(keys):
        """Row indices of keys (n, c) in lexicographic order of the rows, ties in index
        order (a stable bottom-up merge sort)."""
        n = len(keys)
        order, spare = np.arange(n), np.empty(n, np.int64)
        width = 1
        while width < n:
            for lo in range(0, n, 2 * width):
                mid, hi = min(lo + width, n), min(lo + 2 * width, n)
                i, j = lo, mid
                for k in range(lo, hi):
                    if j < hi and (i >= mid or _row_less(keys, order[j], order[i])):
                        spare[k] = order[j]
                        j += 1
                    else:
                        spare[k] = order[i]
                        i += 1
            order, spare = spare, order
            width *= 2
        return order

    @njit(cache=True, nogil=True)
    def _compact_tokens(vel, ttype, tkind, rel, abstract_rows, num_materials, in_dim, min_shared):
        """TIE.input_tokens of a translation-invariant model for the non-kinematic tokens,
        one row per distinct kinematic row (their one-hot is the same: the history decides),
        positions, and the token -> compact row map; None when fewer than min_shared rows
        would be saved."""
        H, M = vel.shape[0], vel.shape[1]
        K = 0
        for i in range(M):
            K += tkind[i] == KINEMATIC
        if K < min_shared:
            return None
        kin = np.empty(K, np.int64)
        keys = np.empty((K, 3 * H), np.float32)
        t = 0
        for i in range(M):
            if tkind[i] == KINEMATIC:
                kin[t] = i
                for h in range(H):
                    for c in range(3):
                        keys[t, 3 * h + c] = vel[h, i, c]
                t += 1
        order = lexicographic_order(keys)
        group, first = np.empty(K, np.int64), np.empty(K, np.int64)
        G = 0
        for a in range(K):
            if a == 0 or _row_less(keys, order[a - 1], order[a]):
                first[G] = order[a]
                G += 1
            group[order[a]] = G - 1
        if K - G < min_shared:
            return None
        n_other = M - K
        types = num_materials + 1
        x = np.zeros((n_other + G, in_dim), np.float32)
        pos = np.zeros((n_other + G, 3), np.float32)
        pos_kin = np.empty((K, 3), np.float32)
        new = np.empty(M, np.int64)
        r = 0
        for i in range(M):
            if tkind[i] == KINEMATIC:
                continue
            if tkind[i] == ABSTRACT:
                x[r] = abstract_rows[ttype[i]]
            else:
                x[r, min(ttype[i], num_materials)] = 1.0
                for h in range(H):
                    for c in range(3):
                        x[r, types + 3 * h + c] = vel[h, i, c]
            pos[r] = rel[i]
            new[i] = r
            r += 1
        for t in range(K):
            new[kin[t]] = -(t + 1)
            pos_kin[t] = rel[kin[t]]
        for g in range(G):
            x[n_other + g, num_materials] = 1.0
            x[n_other + g, types:types + 3 * H] = keys[first[g]]
        return x, pos, pos_kin, group, new, n_other

    @njit(cache=True, nogil=True)
    def _remap_edges(receivers, senders, new, rows, num_nodes):
        """(indptr over num_nodes, senders) of a receiver-sorted edge list renumbered into
        the buffer layout: token i -> new[i], kinematic token t (new = -(t + 1)) -> rows + t."""
        indptr = np.zeros(num_nodes + 1, np.int64)
        out = np.empty(len(senders), np.int64)
        for e in range(len(receivers)):
            indptr[new[receivers[e]] + 1] += 1
            j = new[senders[e]]
            out[e] = j if j >= 0 else rows - j - 1
        for i in range(num_nodes):
            indptr[i + 1] += indptr[i]
        return indptr, out

"""Radius neighbour lists from a KD-tree (scipy cKDTree).

Convention: an edge (receiver i, sender j) exists when |p_i - p_j| <= radius
(cKDTree's closed ball). Outputs are int64 torch tensors sorted by receiver, then
sender. Measured on the 2-core CPU (see bench_models): tree build 0.13 ms + query_pairs
0.66 ms + sort 0.4 ms at 1k particles (~28 neighbours); a dense torch cdist is
1.3 ms at 1k and O(N^2), so the KD-tree is kept.
"""
from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import cKDTree


def _np(x) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    return np.ascontiguousarray(np.asarray(x, dtype=np.float64).reshape(-1, 3))


def _sorted(recv: np.ndarray, send: np.ndarray):
    if len(recv) == 0:
        order = np.zeros(0, dtype=np.int64)
    else:  # one int64 key (unique per edge) sorts ~6x faster than lexsort
        order = np.argsort(recv * (int(send.max()) + 1) + send)
    return (torch.from_numpy(np.ascontiguousarray(recv[order], dtype=np.int64)),
            torch.from_numpy(np.ascontiguousarray(send[order], dtype=np.int64)))


def _nearest_k(tree: cKDTree, query: np.ndarray, radius: float, k: int):
    """For each query point, up to k nearest tree points within radius -> (q_idx, t_idx)."""
    if k <= 0 or len(query) == 0:
        e = np.zeros(0, dtype=np.int64)
        return e, e
    dist, idx = tree.query(query, k=k, distance_upper_bound=radius * (1 + 1e-12))
    dist = dist.reshape(len(query), k)
    idx = idx.reshape(len(query), k)
    ok = np.isfinite(dist) & (dist <= radius)
    q = np.repeat(np.arange(len(query)), k).reshape(len(query), k)
    return q[ok].astype(np.int64), idx[ok].astype(np.int64)


def radius_graph(positions, radius: float, max_neighbours: int | None = None,
                 self_loops: bool = True):
    """Neighbour list of one point set -> (receivers, senders) LongTensors, sorted by
    receiver. With max_neighbours, each receiver keeps its nearest max_neighbours
    senders (the self loop counts as one when self_loops)."""
    pos = _np(positions)
    n = len(pos)
    if n == 0:
        e = torch.zeros(0, dtype=torch.long)
        return e, e.clone()
    tree = cKDTree(pos)
    if max_neighbours is None:
        pairs = tree.query_pairs(radius, output_type="ndarray").astype(np.int64)
        recv = np.concatenate([pairs[:, 0], pairs[:, 1]])
        send = np.concatenate([pairs[:, 1], pairs[:, 0]])
        if self_loops:
            ar = np.arange(n, dtype=np.int64)
            recv = np.concatenate([recv, ar])
            send = np.concatenate([send, ar])
    else:
        # the point itself is always its own nearest (distance 0)
        recv, send = _nearest_k(tree, pos, radius, max_neighbours + (0 if self_loops else 1))
        if not self_loops:
            keep = recv != send
            recv, send = recv[keep], send[keep]
            # drop any beyond max_neighbours (can happen with duplicate points)
            if len(recv):
                rank = np.arange(len(recv)) - np.searchsorted(recv, recv)
                keep = rank < max_neighbours
                recv, send = recv[keep], send[keep]
    return _sorted(recv, send)


def radius_graph_bipartite(receiver_positions, sender_positions, radius: float,
                           max_neighbours: int | None = None):
    """Edges from a sender set to a receiver set (e.g. kinematic points -> particles):
    (receivers into receiver_positions, senders into sender_positions), sorted."""
    rp, sp = _np(receiver_positions), _np(sender_positions)
    if len(rp) == 0 or len(sp) == 0:
        e = torch.zeros(0, dtype=torch.long)
        return e, e.clone()
    st = cKDTree(sp)
    if max_neighbours is None:
        m = cKDTree(rp).sparse_distance_matrix(st, radius, output_type="ndarray")
        recv, send = m["i"].astype(np.int64), m["j"].astype(np.int64)
        # sparse_distance_matrix drops exact-zero distances; add coincident points back
        d0, i0 = st.query(rp, k=1, distance_upper_bound=1e-12)   # bounded: cheap
        z = np.nonzero(d0 == 0)[0]
        if len(z):
            recv = np.concatenate([recv, z])
            send = np.concatenate([send, i0[z].astype(np.int64)])
            key = np.unique(np.stack([recv, send], 1), axis=0)
            recv, send = key[:, 0], key[:, 1]
    else:
        recv, send = _nearest_k(st, rp, radius, max_neighbours)
    return _sorted(recv, send)


def radius_graph_batched(positions, scene, radius: float, max_neighbours: int | None = None,
                         self_loops: bool = True):
    """Neighbour lists over concatenated scenes: `scene` (M,) gives each point's scene
    index; points of different scenes are never connected. Indices are global."""
    pos = _np(positions)
    scene = np.asarray(scene.cpu().numpy() if isinstance(scene, torch.Tensor) else scene).reshape(-1)
    recvs, sends = [], []
    for b in np.unique(scene):
        idx = np.nonzero(scene == b)[0]
        r, s = radius_graph(pos[idx], radius, max_neighbours, self_loops)
        recvs.append(idx[r.numpy()])
        sends.append(idx[s.numpy()])
    if not recvs:
        e = torch.zeros(0, dtype=torch.long)
        return e, e.clone()
    return _sorted(np.concatenate(recvs), np.concatenate(sends))


def dense_mask(positions, radius: float, scene=None, self_loops: bool = True) -> torch.Tensor:
    """Brute-force (M, M) bool mask [receiver, sender]; reference for tests only."""
    p = torch.as_tensor(_np(positions))
    d = torch.cdist(p, p)
    mask = d <= radius
    if scene is not None:
        s = torch.as_tensor(np.asarray(scene)).reshape(-1)
        mask &= s[:, None] == s[None, :]
    if not self_loops:
        mask.fill_diagonal_(False)
    return mask


def edges_to_mask(receivers, senders, num_nodes: int) -> torch.Tensor:
    mask = torch.zeros(num_nodes, num_nodes, dtype=torch.bool)
    mask[receivers, senders] = True
    return mask

"""Radius neighbour lists: a uniform grid of cells of side R/2 (numba), else a KD-tree
(scipy cKDTree).

Convention: an edge (receiver i, sender j) exists when |p_i - p_j| <= radius (a
closed ball). Outputs are int64 torch tensors sorted by receiver, then sender. The
grid search visits the 5^3 cells around each receiver (fewer candidates than 3^3
cells of side R) and writes each receiver's senders already sorted, so no global sort
is needed. RiceGrip block of 1000 particles
(~30 neighbours, 619 gripper points near it): 0.71 ms vs 1.19 ms for cKDTree build +
query_pairs + sort, 0.45 vs 1.08 ms for the particle <- gripper edges. The KD-tree
serves max_neighbours, non-finite inputs and point sets too sparse for a grid (more
cells than GRID_CELLS_PER_POINT per point).
"""
from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import cKDTree

try:
    from numba import njit
except ImportError:   # the KD-tree path still works
    njit = None

GRID_CELLS_PER_POINT = 8


def _grid_shape(send: np.ndarray, radius: float):
    """(origin, cells per axis) of the grid over `send`, or None when a grid does not fit."""
    lo, shape, cells = _bounds(send, 2.0 / radius)
    if not cells <= GRID_CELLS_PER_POINT * len(send) + 4096:
        return None
    return lo, shape.astype(np.int64)


if njit is not None:
    @njit(cache=True, nogil=True)
    def _bounds(points, inv_cell):
        """(lowest corner, cells per axis, their product) of a grid of cells of side
        1 / inv_cell over points (n >= 1, finite), in floats: a huge extent must not
        overflow an integer before the caller rejects it."""
        lo, hi = points[0].copy(), points[0].copy()
        for j in range(1, len(points)):
            for c in range(3):
                lo[c] = min(lo[c], points[j, c])
                hi[c] = max(hi[c], points[j, c])
        shape = np.floor((hi - lo) * inv_cell) + 1.0
        return lo, shape, shape[0] * shape[1] * shape[2]

    @njit(cache=True, nogil=True)
    def _grid_csr(recv, send, radius, lo, shape, skip_self):
        """CSR (indptr, senders) of senders within `radius` of each receiver; each row sorted.
        Cells have side radius / 2, so a receiver checks the 5^3 cells around its own
        (fewer candidate points than 3^3 cells of side radius)."""
        nx, ny, nz = shape[0], shape[1], shape[2]
        inv = 2.0 / radius
        r2 = radius * radius
        cell_of = np.empty(len(send), np.int64)
        start = np.zeros(nx * ny * nz + 1, np.int64)
        for j in range(len(send)):
            ix = min(int((send[j, 0] - lo[0]) * inv), nx - 1)
            iy = min(int((send[j, 1] - lo[1]) * inv), ny - 1)
            iz = min(int((send[j, 2] - lo[2]) * inv), nz - 1)
            cell_of[j] = (ix * ny + iy) * nz + iz
            start[cell_of[j] + 1] += 1
        for c in range(nx * ny * nz):
            start[c + 1] += start[c]
        members = np.empty(len(send), np.int64)       # senders by cell, ascending within a cell
        xyz = np.empty((len(send), 3), np.float64)    # their positions in that order
        fill = start[:-1].copy()
        for j in range(len(send)):
            m = fill[cell_of[j]]
            members[m] = j
            xyz[m] = send[j]
            fill[cell_of[j]] += 1
        indptr = np.zeros(len(recv) + 1, np.int64)
        out = np.empty(max(64, 32 * len(recv)), np.int64)
        k = 0
        for i in range(len(recv)):
            px, py, pz = recv[i, 0], recv[i, 1], recv[i, 2]
            cx = int(np.floor((px - lo[0]) * inv))
            cy = int(np.floor((py - lo[1]) * inv))
            cz = int(np.floor((pz - lo[2]) * inv))
            row = k
            for ix in range(max(cx - 2, 0), min(cx + 3, nx)):
                for iy in range(max(cy - 2, 0), min(cy + 3, ny)):
                    zlo, zhi = max(cz - 2, 0), min(cz + 3, nz)
                    if zlo >= zhi:
                        continue
                    c0 = (ix * ny + iy) * nz
                    a, b = start[c0 + zlo], start[c0 + zhi]   # the z-run of cells, contiguous
                    if k + (b - a) > len(out):
                        grown = np.empty(2 * len(out) + (b - a), np.int64)
                        grown[:k] = out[:k]
                        out = grown
                    for m in range(a, b):     # branch-free: about 1 candidate in 4 is kept
                        dx, dy, dz = xyz[m, 0] - px, xyz[m, 1] - py, xyz[m, 2] - pz
                        j = members[m]
                        out[k] = j
                        k += (dx * dx + dy * dy + dz * dz <= r2) and not (skip_self and j == i)
            for a in range(row + 1, k):                # insertion sort of the row (about 30 senders)
                x = out[a]
                b = a - 1
                while b >= row and out[b] > x:
                    out[b + 1] = out[b]
                    b -= 1
                out[b + 1] = x
            indptr[i + 1] = k
        return indptr, out[:k].copy()


    @njit(cache=True, nogil=True)
    def _transpose_csr(indptr, cols, num_cols, keep):
        """Edges (row, col) of a CSR, row in `keep` (bool per row), as a CSR over the
        columns whose entries are the kept rows' ranks among the kept rows, each column's
        list ascending (rows are visited in order)."""
        rank = np.cumsum(keep) - 1
        out_ptr = np.zeros(num_cols + 1, np.int64)
        for k in range(len(cols)):
            out_ptr[cols[k] + 1] += 1
        for c in range(num_cols):
            out_ptr[c + 1] += out_ptr[c]
        fill = out_ptr[:-1].copy()
        out = np.empty(len(cols), np.int64)
        for row in range(len(indptr) - 1):
            if keep[row]:
                for k in range(indptr[row], indptr[row + 1]):
                    out[fill[cols[k]]] = rank[row]
                    fill[cols[k]] += 1
        return out_ptr, out


def grid_neighbours(recv: np.ndarray, send: np.ndarray, radius: float, skip_self: bool = False):
    """(indptr, senders) CSR from the grid, or None where the KD-tree must do it."""
    if njit is None or len(send) == 0 or not (np.isfinite(send).all() and np.isfinite(recv).all()):
        return None
    if len(recv) and np.abs(recv).max() / radius > 1e12:   # cell indices would not fit an integer
        return None
    grid = _grid_shape(send, radius)
    if grid is None:
        return None
    return _grid_csr(recv, send, float(radius), grid[0], grid[1], skip_self)


def near_points(indptr: np.ndarray, senders: np.ndarray, now: np.ndarray, nxt: np.ndarray, dt: float,
                num_senders: int):
    """From a grid_neighbours CSR of point -> particles (so numba is there): the points
    with a particle within reach, their velocity (nxt - now) / dt, and the edges
    reversed, (particle receivers, sender points numbered among the near ones), sorted
    as radius_graph_bipartite lists them."""
    return _near_points(indptr, senders, now, nxt, float(dt), num_senders)


if njit is not None:
    @njit(cache=True, nogil=True)
    def _near_points(indptr, senders, now, nxt, dt, num_senders):
        keep = np.empty(len(indptr) - 1, np.bool_)
        K = 0
        for i in range(len(indptr) - 1):
            keep[i] = indptr[i + 1] > indptr[i]
            K += keep[i]
        pos, vel = np.empty((K, 3)), np.empty((K, 3))
        k = 0
        for i in range(len(keep)):
            if keep[i]:
                for c in range(3):
                    pos[k, c] = now[i, c]
                    vel[k, c] = (nxt[i, c] - now[i, c]) / dt
                k += 1
        out_ptr, cols = _transpose_csr(indptr, senders, num_senders, keep)
        rows = np.empty(len(cols), np.int64)
        for r in range(num_senders):
            rows[out_ptr[r]:out_ptr[r + 1]] = r
        return pos, vel, rows, cols


def _from_csr(indptr: np.ndarray, senders: np.ndarray):
    recv = np.repeat(np.arange(len(indptr) - 1, dtype=np.int64), np.diff(indptr))
    return torch.from_numpy(recv), torch.from_numpy(senders)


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
    if max_neighbours is None:
        csr = grid_neighbours(pos, pos, radius, skip_self=not self_loops)
        if csr is not None:
            return _from_csr(*csr)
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
    if max_neighbours is None:
        csr = grid_neighbours(rp, sp, radius)
        if csr is not None:
            return _from_csr(*csr)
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

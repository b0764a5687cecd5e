"""Collation of scenes into one token batch (no padding) and (de)normalisation.

Token order per scene: N dynamic particles, then the K' kinematic points that lie
within R of some particle, then (TIE+ only) one abstract token per material present.
Scenes are concatenated. Edges (receiver <- sender), sorted by receiver:
  dynamic <- dynamic (|dp| <= R, self loops), dynamic <- kinematic (|dp| <= R),
  abstract_k <- every particle of material k, and every particle of material k <- abstract_k.
Kinematic tokens receive nothing (their outputs are ignored); abstract tokens never
attend to themselves or to kinematic tokens.
"""
from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
import torch

from tie_ros.core.constraints import BOUNDARY_FEATURES
from tie_ros.core.neighbours import radius_graph, radius_graph_bipartite
from .config import ModelConfig

try:
    from numba import njit
except ImportError:   # make_batch sorts the edge list with numpy instead
    njit = None

DYNAMIC, KINEMATIC, ABSTRACT = 0, 1, 2


@dataclass
class SceneInput:
    positions: np.ndarray         # (N, 3) metres
    velocity_history: np.ndarray  # (H, N, 3) m/s, oldest first; last = current v_t
    material: np.ndarray          # (N,) int index into the model's material list
    kin_positions: np.ndarray | None = None   # (K, 3)
    kin_velocities: np.ndarray | None = None  # (K, 3)
    # (radius, receivers, senders): the particle <- kinematic edges within radius as
    # radius_graph_bipartite(positions, kin_positions) lists them, when the caller's
    # search already found them (rollout.kinematic_near); used only if radius is the
    # model's and the model has no max_neighbours cap
    kin_edges: tuple[float, np.ndarray, np.ndarray] | None = None
    # (N, 4) constraints.boundary_features of the particles; needed when the model has
    # boundary_features on, ignored otherwise
    boundary: np.ndarray | None = None


@dataclass
class StepBatch:
    positions: torch.Tensor         # (M, 3) metres (abstract token: material centroid)
    rel_positions: torch.Tensor     # (M, 3) (p - dynamic centroid of its scene) / R
    positions_z: torch.Tensor       # (M, 3) z-scored with position_mean/std
    velocity_history: torch.Tensor  # (H, M, 3) z-scored (kinematic: given velocity repeated)
    token_type: torch.Tensor        # (M,) material index; num_materials for kinematic;
                                    # abstract tokens: the material they stand for
    token_kind: torch.Tensor        # (M,) 0 dynamic, 1 kinematic, 2 abstract
    scene: torch.Tensor             # (M,) scene index
    dynamic: torch.Tensor           # (M,) bool
    receivers: torch.Tensor         # (E,) sorted
    senders: torch.Tensor           # (E,)
    current_velocity: torch.Tensor  # (num_dynamic, 3) m/s, unnormalised v_t
    num_scenes: int = 1
    boundary: torch.Tensor | None = None   # (M, 4) boundary features (zero for non-particle tokens)

    @property
    def num_tokens(self) -> int:
        return int(self.token_type.shape[0])

    def to(self, device) -> "StepBatch":
        kw = {f.name: getattr(self, f.name) for f in fields(self)}
        for k, v in kw.items():
            if isinstance(v, torch.Tensor):
                kw[k] = v.to(device)
        return StepBatch(**kw)


def _stat(stats: dict, key: str) -> np.ndarray:
    return np.asarray(stats[key], dtype=np.float64).reshape(3)


def _scene_edges_sorted(r_dd, s_dd, r_dk, s_dk, slot, N: int, A: int, first_abstract: int):
    """One scene's edge list in (receiver, sender) order, by numpy: the concatenated
    groups sorted by one int64 key (unique per edge)."""
    recv, send = [r_dd, r_dk], [s_dd, s_dk]
    if A:
        parts = np.arange(N)
        recv += [first_abstract + slot, parts]      # abstract <- particles, particles <- abstract
        send += [parts, first_abstract + slot]
    recv, send = np.concatenate(recv), np.concatenate(send)
    order = np.argsort(recv * (first_abstract + A + 1) + send, kind="stable")
    return recv[order], send[order]


if njit is not None:
    @njit(cache=True, nogil=True)
    def _merge_scene_edges(r_dd, s_dd, r_dk, s_dk, slot, N, A, first_abstract):
        """_scene_edges_sorted without a sort: the inputs are sorted by (receiver, sender)
        and the groups' sender ranges are ordered (particles < kinematic < abstract), so
        a particle's row is its dynamic senders, then its kinematic ones, then its
        abstract token; abstract rows list their particles in index order."""
        E = len(r_dd) + len(r_dk) + (2 * N if A else 0)
        recv, send = np.empty(E, np.int64), np.empty(E, np.int64)
        a = b = k = 0
        for i in range(N):
            while a < len(r_dd) and r_dd[a] == i:
                recv[k], send[k] = i, s_dd[a]
                a += 1
                k += 1
            while b < len(r_dk) and r_dk[b] == i:
                recv[k], send[k] = i, s_dk[b]
                b += 1
                k += 1
            if A:
                recv[k], send[k] = i, first_abstract + slot[i]
                k += 1
        if A:
            start = np.zeros(A + 1, np.int64)
            for i in range(N):
                start[slot[i] + 1] += 1
            for t in range(A):
                start[t + 1] += start[t]
            for i in range(N):
                j = k + start[slot[i]]
                recv[j], send[j] = first_abstract + slot[i], i
                start[slot[i]] += 1
        return recv, send


def _scene_tokens_numpy(p, vh, mat, kp, kv, r_dd, s_dd, r_dk, s_dk, num_materials: int, abstract: bool,
                        vm, inv_vs, R: float):
    """One scene's token arrays (positions, (p - centroid) / R, z-scored velocity
    history, type, kind) and its sorted edge list: kinematic points are kept only where
    an edge uses them; abstract tokens, one per material present, sit at its centroid."""
    N, H = len(p), len(vh)
    used = np.zeros(len(kp), bool)
    used[s_dk] = True
    used = np.flatnonzero(used)
    remap = np.full(len(kp), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    kp, kv = kp[used], kv[used]
    K = len(kp)
    tpos = [p, kp]
    ttype = [mat, np.full(K, num_materials, dtype=np.int64)]
    tkind = [np.zeros(N, np.int64), np.ones(K, np.int64)]
    A, slot = 0, np.zeros(N, np.int64)
    if abstract and N:
        counts = np.bincount(mat, minlength=num_materials)
        present = np.flatnonzero(counts)
        A = len(present)
        slot = np.searchsorted(present, mat)       # abstract slot of each particle
        cent = np.stack([np.bincount(slot, weights=p[:, c], minlength=A) for c in range(3)], 1)
        tpos.append(cent / counts[present, None])
        ttype.append(present.astype(np.int64))
        tkind.append(np.full(A, ABSTRACT, np.int64))
    r, s = _scene_edges_sorted(r_dd, s_dd, r_dk, N + remap[s_dk], slot, N, A, N + K)
    tpos = np.concatenate(tpos)
    M = len(tpos)
    centre = p.sum(0) / N if N else np.zeros(3)
    vel = np.empty((H, M, 3))
    vel[:, :N] = vh
    vel[:, N:N + K] = kv[None]
    vel[:, N + K:] = 0.0
    vel[:, :N + K] = (vel[:, :N + K] - vm) * inv_vs
    return tpos, (tpos - centre) / R, vel, np.concatenate(ttype), np.concatenate(tkind), r, s


if njit is not None:
    @njit(cache=True, nogil=True)
    def _scene_tokens(p, vh, mat, kp, kv, r_dd, s_dd, r_dk, s_dk, num_materials, abstract, vm, inv_vs, R):
        """_scene_tokens_numpy in one pass (the same arithmetic, in the same order)."""
        N, H, K0 = len(p), vh.shape[0], len(kp)
        remap = np.full(K0, -1, np.int64)
        for e in range(len(s_dk)):
            remap[s_dk[e]] = 0
        K = 0
        for j in range(K0):
            if remap[j] == 0:
                remap[j] = K
                K += 1
        slot = np.zeros(N, np.int64)
        A = 0
        present = np.empty(num_materials, np.int64)
        counts = np.zeros(num_materials, np.int64)
        if abstract and N:
            for i in range(N):
                counts[mat[i]] += 1
            index = np.full(num_materials, -1, np.int64)
            for m in range(num_materials):
                if counts[m]:
                    index[m] = A
                    present[A] = m
                    A += 1
            for i in range(N):
                slot[i] = index[mat[i]]
        M = N + K + A
        tpos = np.zeros((M, 3))
        ttype = np.empty(M, np.int64)
        tkind = np.empty(M, np.int64)
        centre = np.zeros(3)
        for i in range(N):
            for c in range(3):
                tpos[i, c] = p[i, c]
                centre[c] += p[i, c]
            ttype[i], tkind[i] = mat[i], DYNAMIC
        if N:
            centre /= N
        for j in range(K0):
            if remap[j] >= 0:
                t = N + remap[j]
                tpos[t] = kp[j]
                ttype[t], tkind[t] = num_materials, KINEMATIC
        if A:
            for i in range(N):
                for c in range(3):
                    tpos[N + K + slot[i], c] += p[i, c]
        for a in range(A):
            for c in range(3):
                tpos[N + K + a, c] /= counts[present[a]]
            ttype[N + K + a], tkind[N + K + a] = present[a], ABSTRACT
        rel = np.empty((M, 3))
        for i in range(M):
            for c in range(3):
                rel[i, c] = (tpos[i, c] - centre[c]) / R
        vel = np.zeros((H, M, 3))
        for h in range(H):
            for i in range(N):
                for c in range(3):
                    vel[h, i, c] = (vh[h, i, c] - vm[c]) * inv_vs[c]
            for j in range(K0):
                if remap[j] >= 0:
                    for c in range(3):
                        vel[h, N + remap[j], c] = (kv[j, c] - vm[c]) * inv_vs[c]
        s_kin = np.empty(len(s_dk), np.int64)
        for e in range(len(s_dk)):
            s_kin[e] = N + remap[s_dk[e]]
        r, s = _merge_scene_edges(r_dd, s_dd, r_dk, s_kin, slot, N, A, N + K)
        return tpos, rel, vel, ttype, tkind, r, s

    scene_tokens = _scene_tokens
else:
    scene_tokens = _scene_tokens_numpy


def make_batch(scenes: list[SceneInput], cfg: ModelConfig, stats: dict,
               num_materials: int) -> StepBatch:
    """Normalise, build the radius graph and abstract tokens for a list of scenes."""
    if cfg.radius is None:
        raise ValueError("the model config has no interaction radius: set ModelConfig.radius "
                         "(train takes the dataset's)")
    R = float(cfg.radius)
    H = cfg.history
    vm, vs = _stat(stats, "velocity_mean"), _stat(stats, "velocity_std")
    pm, ps = _stat(stats, "position_mean"), _stat(stats, "position_std")
    pos_l, rel_l, vh_l, type_l, kind_l, scene_l, recv_l, send_l, cur_l, bnd_l = ([] for _ in range(10))
    offset = 0
    for b, sc in enumerate(scenes):
        p = np.asarray(sc.positions, dtype=np.float64).reshape(-1, 3)
        N = len(p)
        vh = np.asarray(sc.velocity_history, dtype=np.float64).reshape(-1, N, 3)
        if vh.shape[0] < H:
            raise ValueError(f"scene {b}: velocity_history has {vh.shape[0]} frames, model needs {H}")
        vh = vh[-H:]
        mat = np.asarray(sc.material, dtype=np.int64).reshape(N)
        if N and (mat.min() < 0 or mat.max() >= num_materials):
            raise ValueError(f"scene {b}: material index out of range [0, {num_materials})")
        r_dd, s_dd = radius_graph(p, R, cfg.max_neighbours, self_loops=True)
        # kinematic points within R of a particle
        kp = np.zeros((0, 3)) if sc.kin_positions is None else np.asarray(sc.kin_positions, np.float64).reshape(-1, 3)
        kv = np.zeros((0, 3)) if sc.kin_velocities is None else np.asarray(sc.kin_velocities, np.float64).reshape(-1, 3)
        if len(kp) != len(kv):
            raise ValueError(f"scene {b}: kin_positions and kin_velocities differ in length")
        if sc.kin_edges is not None and sc.kin_edges[0] == R and cfg.max_neighbours is None:
            r_dk, s_dk = (np.asarray(a, dtype=np.int64) for a in sc.kin_edges[1:])
        else:
            r_dk, s_dk = (t.numpy() for t in radius_graph_bipartite(p, kp, R, cfg.max_neighbours))
        tpos, rel, vel, ttype, tkind, r, s = scene_tokens(p, vh, mat, kp, kv, r_dd.numpy(), s_dd.numpy(), r_dk, s_dk,
                                                          num_materials, cfg.uses_abstract, vm, 1.0 / vs, R)
        M = len(tpos)
        if cfg.boundary_features:
            if sc.boundary is None or np.shape(sc.boundary) != (N, BOUNDARY_FEATURES):
                raise ValueError(f"scene {b}: the model takes boundary features: SceneInput.boundary must be "
                                 f"({N}, {BOUNDARY_FEATURES})")
            features = np.zeros((M, BOUNDARY_FEATURES))
            features[:N] = sc.boundary   # particles come first in a scene's tokens
            bnd_l.append(features)
        pos_l.append(tpos)
        rel_l.append(rel)
        vh_l.append(vel)
        type_l.append(ttype)
        kind_l.append(tkind)
        scene_l.append(np.full(M, b, np.int64))
        recv_l.append(r + offset if offset else r)    # scenes follow each other: the whole list stays sorted
        send_l.append(s + offset if offset else s)
        cur_l.append(vh[-1])
        offset += M
    one = (lambda parts, axis=0: parts[0]) if len(scenes) == 1 else np.concatenate  # noqa: E731
    recv, send = one(recv_l), one(send_l)
    kind = one(kind_l)
    pos = one(pos_l)
    f32 = lambda a: torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))
    i64 = lambda a: torch.from_numpy(np.ascontiguousarray(a, dtype=np.int64))
    return StepBatch(
        positions=f32(pos),
        rel_positions=f32(one(rel_l)),
        positions_z=f32((pos - pm) / ps),
        velocity_history=f32(one(vh_l, axis=1)),
        token_type=i64(one(type_l)),
        token_kind=i64(kind),
        scene=i64(one(scene_l)),
        dynamic=torch.from_numpy(kind == DYNAMIC),
        receivers=i64(recv),
        senders=i64(send),
        current_velocity=f32(one(cur_l)),
        num_scenes=len(scenes),
        boundary=f32(one(bnd_l)) if cfg.boundary_features else None,
    )


def _t(stats, key, like: torch.Tensor) -> torch.Tensor:
    return torch.as_tensor(np.asarray(stats[key], dtype=np.float32).reshape(3), device=like.device)


def normalise_target(next_velocity: torch.Tensor, current_velocity: torch.Tensor,
                     stats: dict, cfg: ModelConfig) -> torch.Tensor:
    """Training target for the dynamic particles (num_dynamic, 3)."""
    if cfg.target == "velocity":
        return (next_velocity - _t(stats, "velocity_mean", next_velocity)) / _t(stats, "velocity_std", next_velocity)
    acc = next_velocity - current_velocity
    return (acc - _t(stats, "acceleration_mean", acc)) / _t(stats, "acceleration_std", acc)


def denormalise(pred: torch.Tensor, stats: dict, cfg: ModelConfig,
                current_velocity: torch.Tensor | None = None) -> torch.Tensor:
    """Model output (num_dynamic, 3) -> next velocities v_{t+1} in m/s. The
    acceleration target needs current_velocity (StepBatch.current_velocity)."""
    if cfg.target == "velocity":
        return pred * _t(stats, "velocity_std", pred) + _t(stats, "velocity_mean", pred)
    if current_velocity is None:
        raise ValueError("target 'acceleration' needs current_velocity to denormalise")
    return current_velocity + pred * _t(stats, "acceleration_std", pred) + _t(stats, "acceleration_mean", pred)

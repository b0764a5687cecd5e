import dataclasses

import numpy as np
import torch

from tie_ros.core.neighbours import (dense_mask, edges_to_mask, radius_graph, radius_graph_batched,
                                radius_graph_bipartite)


def _pts(n, seed=0, scale=1.0):
    return np.random.default_rng(seed).random((n, 3)) * scale


def unit_stats() -> dict:
    """make_batch's normalisation left as the identity."""
    stats = {k: [0.0] * 3 for k in ("velocity_mean", "acceleration_mean", "position_mean")}
    return {**stats, **{k: [1.0] * 3 for k in ("velocity_std", "acceleration_std", "position_std")}}


def test_radius_graph_matches_brute_force_and_sorted():
    p = _pts(300)
    for self_loops in (True, False):
        r, s = radius_graph(p, 0.15, self_loops=self_loops)
        assert r.dtype == torch.long and s.dtype == torch.long
        assert torch.all(r[1:] >= r[:-1])
        m = edges_to_mask(r, s, len(p))
        assert torch.equal(m, dense_mask(p, 0.15, self_loops=self_loops))
        assert len(r) == int(m.sum())  # no duplicates


def test_radius_graph_torch_input_and_empty():
    r, s = radius_graph(torch.zeros(0, 3), 0.1)
    assert len(r) == 0 and len(s) == 0
    r, s = radius_graph(torch.tensor([[0.0, 0, 0], [0.05, 0, 0], [1, 1, 1]]), 0.1)
    assert sorted(zip(r.tolist(), s.tolist())) == [(0, 0), (0, 1), (1, 0), (1, 1), (2, 2)]


def test_max_neighbours_keeps_nearest():
    p = _pts(200, 1)
    k = 5
    r, s = radius_graph(p, 0.3, max_neighbours=k)
    counts = torch.bincount(r, minlength=len(p))
    full = dense_mask(p, 0.3)
    assert torch.all(counts == torch.minimum(full.sum(1), torch.tensor(k)))
    d = np.linalg.norm(p[:, None] - p[None], axis=-1)
    for i in range(0, 200, 37):
        kept = s[r == i].numpy()
        assert i in kept
        inside = np.sort(d[i][full[i].numpy()])
        assert np.all(d[i, kept] <= inside[min(k, len(inside)) - 1] + 1e-12)
    r2, s2 = radius_graph(p, 0.3, max_neighbours=k, self_loops=False)
    assert not torch.any(r2 == s2)
    assert torch.all(torch.bincount(r2, minlength=len(p)) <= k)


def test_batched_never_connects_scenes():
    p = np.concatenate([_pts(100, 2), _pts(80, 3)])  # overlapping in space
    scene = np.array([0] * 100 + [1] * 80)
    r, s = radius_graph_batched(p, scene, 0.2)
    assert torch.all(torch.as_tensor(scene)[r] == torch.as_tensor(scene)[s])
    assert torch.all(r[1:] >= r[:-1])
    assert torch.equal(edges_to_mask(r, s, len(p)), dense_mask(p, 0.2, scene=scene))


def test_bipartite():
    a, b = _pts(50, 4), _pts(70, 5)
    b[0] = a[3]  # coincident point kept
    r, s = radius_graph_bipartite(a, b, 0.2)
    d = np.linalg.norm(a[:, None] - b[None], axis=-1) <= 0.2
    m = np.zeros_like(d)
    m[r.numpy(), s.numpy()] = True
    assert np.array_equal(m, d) and len(r) == d.sum()
    assert torch.all(r[1:] >= r[:-1])


def test_grid_search_equals_kd_tree(monkeypatch):
    """The cell-grid search gives exactly the KD-tree's sorted edge lists: duplicate
    points, receivers outside the senders' box, exact-radius distances."""
    import tie_ros.core.neighbours as nb
    rng = np.random.default_rng(7)
    p = rng.random((400, 3)) * [1.0, 0.5, 0.3]
    p[10] = p[11]                               # a duplicate point
    p[20] = p[21] + [0.125, 0, 0]               # exactly at the radius (binary-exact offset)
    recv_far = np.concatenate([p[:50] - 0.6, p[:50], p[:50] + [0, 0, 2.0]])   # receivers outside the senders' box
    cases = [("self", lambda: nb.radius_graph(p, 0.125)),
             ("no self", lambda: nb.radius_graph(p, 0.125, self_loops=False)),
             ("bipartite", lambda: nb.radius_graph_bipartite(recv_far, p[100:], 0.125))]
    assert nb.grid_neighbours(p, p, 0.125) is not None
    for name, run in cases:
        grid = run()
        monkeypatch.setattr(nb, "grid_neighbours", lambda *a, **k: None)   # the KD-tree path
        tree = run()
        monkeypatch.undo()
        assert all(torch.equal(a, b) for a, b in zip(grid, tree)), name
    # a grid with far more cells than points, and non-finite input, go to the KD-tree
    assert nb.grid_neighbours(np.array([[0.0, 0, 0], [100.0, 100, 100]]), np.array([[0.0, 0, 0], [100.0, 100, 100]]),
                              0.01) is None
    assert nb.grid_neighbours(np.array([[np.nan, 0, 0]]), p, 0.1) is None


def test_kinematic_near_edges_equal_the_bipartite_search():
    """The particle <- kinematic edges kinematic_near hands make_batch (so it skips its own
    search) are exactly radius_graph_bipartite's over the tokens it kept."""
    from tie_ros.core.episode import BoxShape
    from tie_ros.models import ModelConfig, SceneInput, make_batch
    from tie_ros.sim.rollout import KinematicGeometry, TwinState, kinematic_near
    rng = np.random.default_rng(4)
    geometry = KinematicGeometry.from_shapes([BoxShape("floor", [0.3, 0.3, 0.01])],
                                             [BoxShape("finger", [0.02, 0.02, 0.05])], 0.02)
    positions = rng.uniform([-0.2, -0.2, 0.0], [0.2, 0.2, 0.15], (400, 3))
    identity = np.array([0.0, 0, 0, 0, 0, 0, 1])
    gripper = np.array([[0.05, 0.0, 0.08, 0, 0, 0, 1]])
    state = TwinState(positions, rng.normal(0, 0.1, (2, 400, 3)), np.zeros(400, np.int64), identity, gripper)
    moved = gripper.copy()
    moved[0, 0] += 0.01
    kin_pos, kin_vel, edges = kinematic_near(geometry, state, identity, moved, 0.01, 0.04)
    assert edges is not None and edges[0] == 0.04 and len(kin_pos) > 0
    ref_r, ref_s = radius_graph_bipartite(positions, kin_pos, 0.04)
    assert np.array_equal(edges[1], ref_r.numpy()) and np.array_equal(edges[2], ref_s.numpy())
    assert np.array_equal(np.unique(edges[2]), np.arange(len(kin_pos)))   # every kept token has an edge
    now, nxt = geometry.points(identity, gripper), geometry.points(identity, moved)
    near = (((now[:, None] - positions[None]) ** 2).sum(2) <= 0.04 ** 2).any(1)   # brute force
    assert np.array_equal(kin_pos, now[near]) and np.array_equal(kin_vel, (nxt[near] - now[near]) / 0.01)
    cfg = ModelConfig(radius=0.04, hidden=32, heads=4, ffn=32, history=2)
    stats = unit_stats()
    scene = SceneInput(positions, state.velocity_history, state.material, kin_pos, kin_vel)
    given = make_batch([dataclasses.replace(scene, kin_edges=edges)], cfg, stats, 1)
    searched = make_batch([scene], cfg, stats, 1)
    assert torch.equal(given.receivers, searched.receivers) and torch.equal(given.senders, searched.senders)


def test_the_gns_configs_cap_a_cluster_and_leave_a_settled_scene_unchanged():
    """GNS's cost goes with its edges: the configs keep 64 neighbours per particle, which a
    clustered early rollout exceeds and a settled lattice (R = 1.8 spacings) does not."""
    import yaml
    from pathlib import Path
    from tie_ros.core.configs import from_dict
    from tie_ros.models import ModelConfig, SceneInput, make_batch
    config_dir = Path(__file__).resolve().parents[1] / "config" / "models"
    stats = unit_stats()
    s = 0.025
    grid = np.stack(np.meshgrid(*[np.arange(10) * s] * 3, indexing="ij"), -1).reshape(-1, 3)
    floor = np.stack(np.meshgrid(np.arange(-2, 12) * s, np.arange(-2, 12) * s, [-s]), -1).reshape(-1, 3)

    def in_degrees(positions, cfg):
        scene = SceneInput(positions, np.zeros((cfg.history, len(positions), 3)), np.zeros(len(positions), np.int64),
                           floor, np.zeros_like(floor))
        batch = make_batch([scene], cfg, stats, 1)
        kinematic = batch.senders >= len(positions)
        return [np.bincount(batch.receivers[k].numpy(), minlength=len(positions)) for k in (~kinematic, kinematic)]

    for name in ("gns_tiny", "gns_small", "gns"):
        model = yaml.safe_load((config_dir / f"{name}.yaml").read_text())["model"]
        cfg = from_dict(ModelConfig, {**model, "radius": 1.8 * s})
        assert cfg.max_neighbours == 64, name
        uncapped = dataclasses.replace(cfg, max_neighbours=None)
        for capped, full in zip(in_degrees(grid, cfg), in_degrees(grid, uncapped)):
            assert np.array_equal(capped, full)       # settled: every neighbour kept
        cluster = grid * 0.4                          # water packed 15x denser
        particles, kinematic = in_degrees(cluster, cfg)
        assert particles.max() == 64 and in_degrees(cluster, uncapped)[0].max() > 200
        assert kinematic.max() <= 64

import math

import numpy as np
import pytest
import torch

from tie_ros.models import (ABSTRACT, KINEMATIC, ModelConfig, SceneInput, build_model,
                            count_parameters, denormalise, make_batch, normalise_target)
from tie_ros.models.common import implicit_attention, segment_softmax
from tie_ros.core.neighbours import dense_mask

torch.set_num_threads(1)  # small tensors; robust when the CPU is shared
S = 0.05          # particle spacing
R = 2 * S
MATERIALS = ["water", "cube"]
STATS = {"velocity_mean": [0.01, -0.02, 0.0], "velocity_std": [0.2, 0.3, 0.25],
         "acceleration_mean": [0.0, 0.0, -0.003], "acceleration_std": [0.01, 0.01, 0.02],
         "position_mean": [0.1, 0.1, 0.1], "position_std": [0.1, 0.12, 0.08]}
SMALL = dict(hidden=32, heads=4, blocks=2, ffn=64, radius=R)
VARIANTS = {
    "A": dict(attention="transformer", abstract_particles=False),
    "B": dict(attention="implicit", abstract_particles=False),
    "C": dict(attention="tie", abstract_particles=False),
    "D": dict(attention="tie", abstract_particles=True),
}


def scene(n=4, seed=0, kin=True, offset=(0.0, 0.0, 0.0), materials=(0, 1)):
    rng = np.random.default_rng(seed)
    g = np.stack(np.meshgrid(*[np.arange(n)] * 3, indexing="ij"), -1).reshape(-1, 3) * S
    p = g + rng.normal(0, 0.1 * S, g.shape) + np.asarray(offset)
    N = len(p)
    mat = np.where(g[:, 2] > (n / 2 - 0.5) * S, materials[-1], materials[0])
    vh = rng.normal(0, 0.2, (3, N, 3))
    kp = kv = None
    if kin:  # a floor plate just below the particles
        xs = np.arange(-1, n + 1) * S
        kp = np.stack(np.meshgrid(xs, xs, [-1.2 * S], indexing="ij"), -1).reshape(-1, 3) + np.asarray(offset)
        kv = np.tile([0.0, 0.0, 0.05], (len(kp), 1))
    return SceneInput(p, vh, mat, kp, kv)


def make(variant="D", small=True, seed=0, **over):
    cfg = ModelConfig(**{**(SMALL if small else dict(radius=R)), **VARIANTS.get(variant, {}), **over})
    torch.manual_seed(seed)
    model = build_model(cfg, MATERIALS)
    # non-trivial abstract tokens (they start at zero like the authors')
    if getattr(model, "abstract", None) is not None:
        with torch.no_grad():
            for p in model.abstract.values():
                p.normal_()
    return cfg, model


# ------------------------------------------------------------------ implicit edges

def test_implicit_edges_equal_explicit_pairs():
    torch.manual_seed(0)
    M, H, d = 12, 3, 8
    q, r, s = (torch.randn(M, H, d, dtype=torch.float64) for _ in range(3))
    mask = torch.rand(M, M) < 0.4
    mask.fill_diagonal_(True)
    mask[5] = False  # a receiver without edges
    recv, send = mask.nonzero(as_tuple=True)
    e = r[recv] + s[send]                                  # explicit (E, H, d) edge tensor
    for normalise in (True, False):
        out, det = implicit_attention(q, r, s, recv, send, normalise=normalise, eps=1e-5, return_details=True)
        if normalise:
            mu = e.mean(-1)
            sigma = torch.sqrt(e.var(-1, unbiased=False) + 1e-5)
            torch.testing.assert_close(det["mu"], mu)
            torch.testing.assert_close(det["sigma"], sigma)
            en = (e - mu[..., None]) / sigma[..., None]
        else:
            en = e
        logits = (q[recv] * en).sum(-1) / math.sqrt(d)
        torch.testing.assert_close(det["logits"], logits)
        a = torch.zeros(M, M, H, dtype=torch.float64)
        for k in range(len(recv)):
            a[recv[k], send[k]] = logits[k]
        ref = torch.zeros(M, H, d, dtype=torch.float64)
        for i in range(M):
            js = torch.nonzero(mask[i]).flatten()
            if len(js) == 0:
                continue
            ai = torch.softmax(a[i, js], 0)                # (n_i, H)
            ei = en[(recv == i)]
            ref[i] = (ai[..., None] * ei).sum(0)
        torch.testing.assert_close(out, ref)
        assert torch.all(out[5] == 0)


def test_segment_softmax_sums_to_one():
    recv = torch.tensor([0, 0, 0, 2, 2, 3])
    lg = torch.randn(6, 2) * 50
    a = segment_softmax(lg, recv, 4)
    sums = torch.zeros(4, 2).index_add_(0, recv, a)
    torch.testing.assert_close(sums[[0, 2, 3]], torch.ones(3, 2))


# ------------------------------------------------------------------ batch / graph

def test_abstract_and_kinematic_connectivity():
    cfg = ModelConfig(**SMALL)
    sc = scene(kin=True)
    b = make_batch([sc], cfg, STATS, len(MATERIALS))
    N = len(sc.positions)
    kind = b.token_kind
    kin_idx = torch.nonzero(kind == KINEMATIC).flatten()
    abs_idx = torch.nonzero(kind == ABSTRACT).flatten()
    assert len(abs_idx) == 2 and len(kin_idx) > 0
    edges = set(zip(b.receivers.tolist(), b.senders.tolist()))
    pos = b.positions.double()
    # dynamic <- dynamic exactly within R (self loops included)
    dm = dense_mask(pos[:N].numpy(), R)
    dd = {(i, j) for (i, j) in edges if i < N and j < N}
    assert dd == {tuple(x) for x in dm.nonzero().tolist()}
    # kinematic: only senders to dynamic receivers within R; every kept one is used; no receiving
    for (i, j) in edges:
        if j in set(kin_idx.tolist()):
            assert i < N and (pos[i] - pos[j]).norm() <= R + 1e-6
    assert not any(i in set(kin_idx.tolist()) for (i, j) in edges)
    assert set(kin_idx.tolist()) == {j for (i, j) in edges if j >= N and kind[j] == KINEMATIC}
    # abstract token k <-> exactly the particles of material k; no self loop, no kinematic
    mat = torch.as_tensor(sc.material)
    for a in abs_idx.tolist():
        k = int(b.token_type[a])
        members = set(torch.nonzero(mat == k).flatten().tolist())
        assert {j for (i, j) in edges if i == a} == members
        assert {i for (i, j) in edges if j == a} == members
        assert (a, a) not in edges
        np.testing.assert_allclose(b.positions[a].numpy(), sc.positions[sc.material == k].mean(0), atol=1e-6)
    # sorted by receiver, dynamic outputs first
    assert torch.all(b.receivers[1:] >= b.receivers[:-1])
    assert b.dynamic.sum() == N and torch.all(b.dynamic[:N])


def test_scene_tokens_in_numba_equal_the_numpy_reference(monkeypatch):
    """make_batch's one-pass numba assembly of a scene (tokens, z-scoring, centroids, the
    merge of the sorted edge groups) gives exactly what the numpy reference does (edge
    groups concatenated and sorted by (receiver, sender)), field by field; kinematic
    points no particle reaches are dropped, with and without abstract tokens."""
    import tie_ros.models.batch as batch_module
    far = scene(n=5, seed=1)
    far.kin_positions = np.concatenate([far.kin_positions, [[5.0, 5.0, 5.0]], far.kin_positions[:3] - [0, 0, 1.0]])
    far.kin_velocities = np.concatenate([far.kin_velocities, np.ones((4, 3))])
    scenes = [far, scene(n=3, seed=2, kin=False), scene(n=4, seed=3, materials=(1, 1))]
    for cfg in (ModelConfig(**SMALL), ModelConfig(**SMALL, abstract_particles=False)):
        fast = make_batch(scenes, cfg, STATS, len(MATERIALS))
        key = fast.receivers * fast.num_tokens + fast.senders
        assert torch.all(key[1:] > key[:-1])           # sorted by receiver, then sender; no duplicates
        given = sum(len(sc.kin_positions) for sc in scenes if sc.kin_positions is not None)
        assert 0 < (fast.token_kind == KINEMATIC).sum() <= given - 4      # the far points are dropped
        with monkeypatch.context() as m:
            m.setattr(batch_module, "scene_tokens", batch_module._scene_tokens_numpy)
            ref = make_batch(scenes, cfg, STATS, len(MATERIALS))
        for name, value in vars(ref).items():
            if isinstance(value, torch.Tensor):
                assert torch.equal(getattr(fast, name), value), name
        one = make_batch(scenes[:1], cfg, STATS, len(MATERIALS))     # one scene: no concatenation
        assert torch.equal(one.receivers, fast.receivers[:len(one.receivers)])


def test_batched_scenes_do_not_interact():
    cfg, model = make("D")
    s1, s2 = scene(seed=1), scene(seed=2)  # same region of space
    b = make_batch([s1, s2], cfg, STATS, 2)
    assert torch.all(b.scene[b.receivers] == b.scene[b.senders])
    with torch.no_grad():
        both = model(b)
        one = model(make_batch([s2], cfg, STATS, 2))
    torch.testing.assert_close(both[len(s1.positions):], one, atol=1e-5, rtol=1e-5)


# ------------------------------------------------------------------ equivalences

@pytest.mark.parametrize("variant", ["A", "B", "C", "D"])
def test_sparse_equals_dense_reference(variant):
    cfg, model = make(variant)
    b = make_batch([scene()], cfg, STATS, 2)
    with torch.no_grad():
        torch.testing.assert_close(model(b), model(b, dense=True), atol=2e-5, rtol=1e-4)


def test_paper_mode_sparse_equals_dense_and_inputs():
    cfg = ModelConfig.paper(**SMALL)
    assert cfg.history == 1 and cfg.target == "velocity" and not cfg.translation_invariant
    model = build_model(cfg, MATERIALS)
    assert model.in_dim == len(MATERIALS) + 1 + 3 + 3
    b = make_batch([scene()], cfg, STATS, 2)
    with torch.no_grad():
        torch.testing.assert_close(model(b), model(b, dense=True), atol=2e-5, rtol=1e-4)


@pytest.mark.parametrize("variant", ["C", "A", "gns"])
def test_far_particles_have_exactly_zero_influence(variant):
    kw = dict(kind="gns") if variant == "gns" else {}
    cfg, model = make(variant if variant != "gns" else "C", **kw)
    near = scene(seed=3)
    far = scene(seed=4, offset=(10 * R, 0, 0))  # another cluster, > blocks*R away
    sc = SceneInput(np.concatenate([near.positions, far.positions]),
                    np.concatenate([near.velocity_history, far.velocity_history], 1),
                    np.concatenate([near.material, far.material]),
                    near.kin_positions, near.kin_velocities)
    b = make_batch([sc], cfg, STATS, 2)
    N1 = len(near.positions)
    vh = b.velocity_history.clone().requires_grad_(True)
    pos = b.rel_positions.clone().requires_grad_(True)
    b.velocity_history, b.rel_positions = vh, pos
    out = model(b)
    out[:N1].sum().backward()
    far_tokens = torch.arange(N1, 2 * N1)
    assert torch.all(vh.grad[:, far_tokens] == 0) and torch.all(pos.grad[far_tokens] == 0)
    assert vh.grad[:, :N1].abs().sum() > 0


@pytest.mark.parametrize("variant", ["D", "gns"])
def test_permutation_equivariance(variant):
    kw = dict(kind="gns") if variant == "gns" else {}
    cfg, model = make("D" if variant != "gns" else "C", **kw)
    sc = scene(seed=5)
    perm = np.random.default_rng(0).permutation(len(sc.positions))
    sp = SceneInput(sc.positions[perm], sc.velocity_history[:, perm], sc.material[perm],
                    sc.kin_positions[::-1].copy(), sc.kin_velocities[::-1].copy())
    with torch.no_grad():
        o = model(make_batch([sc], cfg, STATS, 2))
        op = model(make_batch([sp], cfg, STATS, 2))
    torch.testing.assert_close(op, o[perm], atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("variant", ["A", "B", "C", "D", "gns"])
def test_translation_invariance(variant):
    kw = dict(kind="gns") if variant == "gns" else {}
    cfg, model = make(variant if variant != "gns" else "C", small=False, **kw)
    assert cfg.translation_invariant
    b = make_batch([scene(seed=6)], cfg, STATS, 2)
    with torch.no_grad():
        o = model(b)
        b.rel_positions = b.rel_positions + torch.tensor([3.0, -2.0, 5.0])  # model-level shift (units of R)
        o2 = model(b)
        assert (o - o2).abs().max() < 1e-4
        # end to end: a scene shifted by metres gives the same output (centred per scene)
        o3 = model(make_batch([scene(seed=6, offset=(4.0, -8.0, 2.0))], cfg, STATS, 2))
        assert (o - o3).abs().max() < 1e-4


def test_paper_mode_is_not_translation_invariant():
    cfg = ModelConfig.paper(**SMALL)
    torch.manual_seed(0)
    model = build_model(cfg, MATERIALS)
    with torch.no_grad():
        o = model(make_batch([scene(seed=6)], cfg, STATS, 2))
        o3 = model(make_batch([scene(seed=6, offset=(0.5, 0, 0))], cfg, STATS, 2))
    assert (o - o3).abs().max() > 1e-3


# ------------------------------------------------------------------ training paths

@pytest.mark.parametrize("variant", ["A", "B", "C", "D", "gns", "paper"])
def test_every_parameter_gets_gradient(variant):
    if variant == "paper":
        cfg = ModelConfig.paper(**SMALL)
        torch.manual_seed(0)
        model = build_model(cfg, MATERIALS)
    else:
        kw = dict(kind="gns") if variant == "gns" else {}
        cfg, model = make(variant if variant != "gns" else "C", **kw)
    b = make_batch([scene(seed=7)], cfg, STATS, 2)
    out = model(b)
    (out * torch.randn_like(out)).sum().backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or not torch.any(p.grad != 0)]
    assert not missing, missing


@pytest.mark.parametrize("variant", ["D", "gns"])
def test_tiny_overfit(variant):
    kw = dict(kind="gns") if variant == "gns" else {}
    cfg, model = make("D" if variant != "gns" else "C", **kw)
    b = make_batch([scene(n=3, seed=8)], cfg, STATS, 2)
    target = torch.randn(int(b.dynamic.sum()), 3, generator=torch.Generator().manual_seed(0))
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    first = None
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny tensors: one thread avoids spin-waiting on a busy CPU
    try:
        for _ in range(300):
            loss = torch.nn.functional.mse_loss(model(b), target)
            first = first if first is not None else loss.item()
            if loss.item() < first / 20:
                break
            opt.zero_grad()
            loss.backward()
            opt.step()
    finally:
        torch.set_num_threads(threads)
    assert loss.item() < first / 10, (first, loss.item())


def test_subset_of_materials_and_checkpoint_reload():
    cfg, model = make("D")
    sc = scene(seed=9, materials=(1, 1))  # only "cube"
    b = make_batch([sc], cfg, STATS, 2)
    assert int((b.token_kind == ABSTRACT).sum()) == 1
    with torch.no_grad():
        o = model(b)
    assert o.shape == (len(sc.positions), 3) and torch.isfinite(o).all()
    # reload from a checkpoint (config dict + state dict), other particle count
    ckpt = {"config": cfg.to_dict(), "materials": MATERIALS, "state": model.state_dict()}
    m2 = build_model(ModelConfig.from_dict(ckpt["config"]), ckpt["materials"])
    m2.load_state_dict(ckpt["state"])
    assert "abstract.m_cube" in ckpt["state"]
    with torch.no_grad():
        torch.testing.assert_close(m2(b), o)
        assert m2(make_batch([scene(n=5, seed=1, materials=(1, 1))], cfg, STATS, 2)).shape == (125, 3)


def test_no_kinematic_tokens_and_no_abstract_for_gns():
    cfg, model = make("C", kind="gns")
    b = make_batch([scene(kin=False)], cfg, STATS, 2)
    assert not torch.any(b.token_kind == ABSTRACT) and not torch.any(b.token_kind == KINEMATIC)
    assert model(b).shape == (64, 3)


def test_config_validation_and_sizes():
    with pytest.raises(ValueError):
        ModelConfig(attention="nope")
    with pytest.raises(ValueError):
        ModelConfig(rs_layernorm=True)  # needs translation_invariant=False
    with pytest.raises(ValueError):
        ModelConfig.from_dict({"hiddn": 3})
    tie = build_model(ModelConfig(radius=R), MATERIALS)
    gns = build_model(ModelConfig(kind="gns", radius=R), MATERIALS)
    assert 0.55e6 < count_parameters(tie) < 0.8e6
    assert 0.55e6 < count_parameters(gns) < 0.8e6


def test_targets_roundtrip():
    v = torch.randn(10, 3)
    vn = torch.randn(10, 3)
    for target in ("velocity", "acceleration"):
        cfg = ModelConfig(target=target, radius=R)
        t = normalise_target(vn, v, STATS, cfg)
        torch.testing.assert_close(denormalise(t, STATS, cfg, v), vn)
    with pytest.raises(ValueError):
        denormalise(t, STATS, ModelConfig(target="acceleration", radius=R))


def test_bf16_close_to_fp32():
    cfg, model = make("D", small=False)
    b = make_batch([scene(seed=10)], cfg, STATS, 2)
    with torch.no_grad():
        o = model(b)
        model.bf16 = True    # a run-time setting of the built model (build_model(..., bf16=True))
        o16 = model(b)
    assert (o - o16).abs().max() < 0.1 * o.abs().max() + 1e-2


def test_ell_path_equals_generic_edge_list():
    from tie_ros.models.common import EllGraph, dot_attention, graph_attention
    cfg = ModelConfig(**SMALL)
    b = make_batch([scene(seed=11), scene(seed=12)], cfg, STATS, 2)
    M = b.num_tokens
    g = EllGraph(b.receivers, b.senders, b.token_kind != ABSTRACT, M)
    assert g.K > 0 and len(g.rest_rows) == 4 and g.row_range is None  # 2 scenes x 2 abstract
    torch.manual_seed(0)
    q, r, s = (torch.randn(M, 4, 8, dtype=torch.float64) for _ in range(3))
    for kind in ("tie", "implicit"):
        ref = implicit_attention(q, r, s, b.receivers, b.senders, kind == "tie")
        torch.testing.assert_close(graph_attention(kind, q, r, s, g), ref)
    torch.testing.assert_close(graph_attention("transformer", q, r, s, g),
                               dot_attention(q, r, s, b.receivers, b.senders))


def test_ell_row_chunks_equal_one_table(monkeypatch):
    from tie_ros.models import common
    cfg, model = make("D")
    b = make_batch([scene(seed=13), scene(seed=14)], cfg, STATS, 2)
    with torch.no_grad():
        ref = model(b)
        monkeypatch.setattr(common, "ELL_CHUNK_ROWS", 7)
        torch.testing.assert_close(model(b), ref)


@pytest.mark.parametrize("bag", ["box_bath", "fluid_shake"])
def test_training_shares_one_row_of_v_per_distinct_kinematic_row(bag, monkeypatch):
    """Walls and grippers receive no edges, so their v depends on their input row alone:
    the training forward runs it once per distinct row. Same loss, gradients to rounding,
    on the bundled bags' real batches, and fewer rows than tokens."""
    from pathlib import Path

    from tie_ros.models.tie import TIE
    from tie_ros.tools.bench_busy import BagTraining
    from tie_ros.tools.train_samples import batch_loss
    repo = Path(__file__).resolve().parents[1]
    data = BagTraining.from_files(str(repo / "config" / "models" / "tie_plus_small.yaml"), str(repo / "bags" / bag))
    torch.manual_seed(0)
    model = data.model()
    seen = []
    shared_rows = TIE.shared_rows
    monkeypatch.setattr(TIE, "shared_rows", staticmethod(lambda x, b: seen.append((x.shape[0], b)) or
                                                        shared_rows(x, b)))
    results = []
    for share in (False, True):
        monkeypatch.setattr(TIE, "share_kinematic_rows", share)
        model.zero_grad()
        loss = batch_loss(model, data.sampler, [3, 30, 60, 90], data.stats, data.model_config,
                          len(data.episode.materials), "cpu", np.random.default_rng(0))
        loss.backward()
        results.append((loss.item(), torch.cat([p.grad.flatten() for p in model.parameters() if p.grad is not None])))
    (loss_each, grad_each), (loss_shared, grad_shared) = results
    assert loss_shared == pytest.approx(loss_each, rel=1e-6)
    assert float((grad_shared - grad_each).norm() / grad_each.norm()) < 1e-5
    (tokens, batch), = seen                      # called in the shared run only
    token_row, first = shared_rows(model.input_tokens(batch), batch)
    assert len(first) < 0.8 * tokens and token_row.max() == len(first) - 1
    kinematic = batch.token_kind == KINEMATIC
    assert bool((batch.token_kind[first[token_row]] == batch.token_kind).all())
    x = model.input_tokens(batch)
    assert torch.equal(x[first[token_row]][kinematic], x[kinematic])   # each token's row is its own input

"""The fused numba inference path equals the torch path (which the model tests check
against the brute-force and dense references)."""
import numpy as np
import pytest
import torch

from tie_ros.models import ModelConfig, SceneInput, build_model, kernels, make_batch
from tie_ros.models.common import dot_attention, implicit_attention

pytestmark = pytest.mark.skipif(not kernels.available(), reason="numba not installed")

STATS = {"velocity_mean": [0.0] * 3, "velocity_std": [0.3] * 3,
         "acceleration_mean": [0.0] * 3, "acceleration_std": [0.01] * 3,
         "position_mean": [0.3] * 3, "position_std": [0.2] * 3}


def random_graph(M=300, receivers_upto=250, E=4000, seed=0):
    g = torch.Generator().manual_seed(seed)
    recv = torch.sort(torch.randint(0, receivers_upto, (E,), generator=g)).values
    send = torch.randint(0, M, (E,), generator=g)
    return recv, send


@pytest.mark.parametrize("threads", [1, 3])
@pytest.mark.parametrize("kind", ["tie", "implicit", "transformer"])
@pytest.mark.parametrize("heads", [(4, 16), (8, 16), (2, 5), (3, 7)])   # (H, d): packed, wide, leftover, odd
def test_attention_kernel_equals_torch(kind, threads, heads, monkeypatch):
    monkeypatch.setattr(torch, "get_num_threads", lambda: threads)
    M, (H, d) = 300, heads
    recv, send = random_graph(M)
    gen = torch.Generator().manual_seed(1)
    q, r, s = (torch.randn(M, H, d, generator=gen) * 2 for _ in range(3))
    graph = kernels.CsrGraph(recv, send, M)
    assert len(graph.edge_slices) == threads
    if kind == "transformer":
        ref = dot_attention(q, r, s, recv, send)
    else:
        ref = implicit_attention(q, r, s, recv, send, normalise=kind == "tie")
    out = kernels.attention(kind, q, r, s, graph)
    assert torch.allclose(out, ref, atol=1e-5, rtol=1e-5)
    # receivers without edges (250..299) get exactly zero
    assert torch.all(out[250:] == 0)


def test_bfloat16_store_rounds_to_nearest_even():
    M, H, d = 64, 2, 16
    recv, send = random_graph(M, 64, 500)
    q, r, s = (torch.randn(M, H, d) for _ in range(3))
    graph = kernels.CsrGraph(recv, send, M)
    ref = kernels.attention("tie", q, r, s, graph).transpose(1, 2).reshape(M, H * d)   # channel-major
    out = torch.empty(M, H * d, dtype=torch.bfloat16)
    kernels.attention_into("tie", *map(kernels.heads_last, (q, r, s)), graph, 1e-5, kernels.as_array(out))
    assert torch.equal(out, ref.to(torch.bfloat16))


def scene(n=200, seed=0):
    rng = np.random.default_rng(seed)
    p = rng.uniform(0, 0.2, (n, 3))
    wall = np.stack(np.meshgrid(np.linspace(0, 0.2, 8), np.linspace(0, 0.2, 8), [-0.01]), -1).reshape(-1, 3)
    boundary = rng.uniform(-1, 1, (n, 4)) * (rng.random((n, 1)) < 0.3)   # used by boundary_features models
    return SceneInput(p, rng.normal(0, 0.3, (3, n, 3)), rng.integers(0, 2, n), wall, np.zeros_like(wall),
                      boundary=boundary)


CONFIGS = {
    "D": ModelConfig(radius=0.05, hidden=64, heads=4, ffn=96),
    "C": ModelConfig(radius=0.05, hidden=64, heads=4, ffn=96, abstract_particles=False),
    "B": ModelConfig(radius=0.05, hidden=64, heads=4, ffn=96, attention="implicit"),
    "A": ModelConfig(radius=0.05, hidden=64, heads=4, ffn=96, attention="transformer"),
    "A-absolute": ModelConfig(radius=0.05, hidden=64, heads=4, ffn=96, attention="transformer",
                              translation_invariant=False),
    "A-bf16": ModelConfig(radius=0.05, hidden=64, heads=4, ffn=96, attention="transformer"),
    "paper": ModelConfig.paper(radius=0.05, hidden=64, heads=4, ffn=96),
    "D-bf16": ModelConfig(radius=0.05, hidden=64, heads=4, ffn=96),
    "D-boundary": ModelConfig(radius=0.05, hidden=64, heads=4, ffn=96, boundary_features=True),
    "A-boundary": ModelConfig(radius=0.05, hidden=64, heads=4, ffn=96, attention="transformer",
                              boundary_features=True),
    "paper-boundary": ModelConfig.paper(radius=0.05, hidden=64, heads=4, ffn=96, boundary_features=True),
}


BF16 = {"A-bf16", "D-bf16"}   # built with bf16=True: GEMMs in bfloat16 (a run-time setting, not in the config)


def perturbed_model(cfg, bf16: bool = False):
    """A model of cfg moved off its (partly zero) init, so every term matters."""
    torch.manual_seed(0)
    model = build_model(cfg, ["a", "b"], bf16=bf16)
    with torch.no_grad():
        for prm in model.parameters():
            prm.add_(torch.randn_like(prm) * 0.1)
    return model


@pytest.mark.parametrize("name", list(CONFIGS))
def test_fused_model_equals_torch_path(name, monkeypatch):
    cfg = CONFIGS[name]
    model = perturbed_model(cfg, name in BF16).eval()
    batch = make_batch([scene(), scene(150, 1)], cfg, STATS, 2)
    with torch.inference_mode():
        fused = model(batch)
        monkeypatch.setenv("TIE_ROS_NO_KERNELS", "1")
        ref = model(batch)
    # bf16: both paths round the GEMM operands, at slightly different points
    tol = 3e-2 if name in BF16 else 2e-5
    assert torch.allclose(fused, ref, atol=tol * ref.abs().max(), rtol=0), (fused - ref).abs().max()


@pytest.mark.parametrize("kind", ["tie", "implicit", "transformer"])
@pytest.mark.parametrize("heads", [(2, 16), (8, 16), (4, 5)])
def test_attention_backward_equals_autograd_of_torch_ops(kind, heads):
    M, (H, d) = 80, heads
    recv, send = random_graph(M, 70, 900, seed=3)
    graph = kernels.CsrGraph(recv, send, M)
    gen = torch.Generator().manual_seed(4)
    ins = [(torch.randn(M, H, d, generator=gen) * 1.5).requires_grad_() for _ in range(3)]
    upstream = torch.randn(M, H, d, generator=gen)
    grads = torch.autograd.grad((kernels.attention_autograd(kind, *ins, graph) * upstream).sum(), ins)
    ref_in = [t.detach().clone().requires_grad_() for t in ins]
    ref = (dot_attention(*ref_in, recv, send) if kind == "transformer"
           else implicit_attention(*ref_in, recv, send, normalise=kind == "tie"))
    ref_grads = torch.autograd.grad((ref * upstream).sum(), ref_in)
    for got, want in zip(grads, ref_grads):
        assert torch.allclose(got, want, atol=1e-5 * want.abs().max(), rtol=0)


@pytest.mark.parametrize("name", ["D", "A", "paper", "D-boundary"])
def test_training_gradients_equal_torch_path(name, monkeypatch):
    cfg = CONFIGS[name]
    model = perturbed_model(cfg, name in BF16)
    batch = make_batch([scene(), scene(120, 2)], cfg, STATS, 2)
    assert model.use_kernels(batch.receivers)

    def grads():
        model.zero_grad()
        model(batch).pow(2).mean().backward()
        return {k: p.grad.clone() for k, p in model.named_parameters()}
    fused = grads()
    monkeypatch.setenv("TIE_ROS_NO_KERNELS", "1")
    ref = grads()
    for k in ref:
        assert torch.allclose(fused[k], ref[k], atol=1e-4 * (ref[k].abs().max() + 1e-6), rtol=0), k


@pytest.mark.parametrize("name", ["D", "A", "D-bf16"])
def test_kinematic_tokens_with_one_input_row_run_once(name, monkeypatch):
    """Resting walls share one trajectory through the blocks (shared_kinematics): the
    fused path with the sharing equals it without, and it really groups them."""
    from tie_ros.models import shared_kinematics
    from tie_ros.models.batch import KINEMATIC
    cfg = CONFIGS[name]
    model = perturbed_model(cfg, name in BF16).eval()
    batch = make_batch([scene(), scene(150, 1)], cfg, STATS, 2)
    plan = shared_kinematics.SharedKinematics.find(batch, model._abstract_rows(), model.num_materials, model.in_dim)
    assert plan is not None and plan.num_compact - plan.n_other == 1      # every wall point: one group
    with torch.inference_mode():
        shared = model(batch)
        monkeypatch.setattr(shared_kinematics, "MIN_SHARED", 10 ** 9)
        alone = model(batch)
    tol = 2e-2 if name in BF16 else 1e-5
    assert torch.allclose(shared, alone, atol=tol * alone.abs().max(), rtol=0), (shared - alone).abs().max()


def test_gemm_rows_are_padded_to_few_shapes():
    from tie_ros.models.tie import padded_rows
    sizes = {padded_rows(n) for n in range(1025, 2049)}
    assert len(sizes) == 16 and all(padded_rows(n) >= n for n in range(1, 5000))
    assert max(padded_rows(n) / n for n in range(512, 5000)) <= 1 + 1 / 16


@pytest.mark.parametrize("name", ["D", "A", "D-bf16"])
def test_reused_forward_buffers_leave_no_trace(name):
    """The fused forward keeps its buffers between calls (fast_buffers): a batch gives
    the same output bit for bit after a larger batch of the same padded shape (stale
    padding rows) and while another thread runs forwards (buffers per thread)."""
    import threading
    from tie_ros.models import fast_buffers
    cfg = CONFIGS[name]
    model = perturbed_model(cfg, name in BF16).eval()
    small, large = make_batch([scene(150, 1)], cfg, STATS, 2), make_batch([scene(156, 1)], cfg, STATS, 2)
    with torch.inference_mode():
        first = model(small)
        buffers = fast_buffers._LOCAL.buffers
        model(large)
        assert fast_buffers._LOCAL.buffers is buffers          # the same padded shape: reused
        assert torch.equal(model(small), first)
    results, errors = [], []

    def other_thread():
        try:
            with torch.inference_mode():
                results.extend(model(large) for _ in range(5))
        except Exception as err:  # noqa: BLE001 - reported by the assert below
            errors.append(err)
    worker = threading.Thread(target=other_thread)
    with torch.inference_mode():
        worker.start()
        here = [model(small) for _ in range(5)]
        worker.join()
        alone = model(large)
    assert not errors and all(torch.equal(out, first) for out in here)
    assert all(torch.equal(out, alone) for out in results)


def test_kinematic_groups_equal_torch_unique_of_the_input_rows():
    """SharedKinematics.find builds the compact rows in one numba pass: the other tokens'
    rows are input_tokens' and the groups are torch.unique of the kinematic rows (rows,
    order and inverse), here with several distinct motions and a constant column."""
    from tie_ros.models.batch import KINEMATIC
    from tie_ros.models.shared_kinematics import SharedKinematics, lexicographic_order
    cfg = CONFIGS["D"]
    model = perturbed_model(cfg).eval()
    sc = scene(150, 1)
    gen = np.random.default_rng(5)
    sc.kin_velocities = gen.integers(0, 3, sc.kin_velocities.shape) * 0.01   # nine motions, z constant
    sc.kin_velocities[:, 2] = 0.0
    batch = make_batch([scene(), sc], cfg, STATS, 2)
    x = model.input_tokens(batch).detach()
    kind = batch.token_kind.numpy()
    plan = SharedKinematics.find(batch, model._abstract_rows(), model.num_materials, model.in_dim)
    ref, ref_inverse = torch.unique(x[kind == KINEMATIC], dim=0, return_inverse=True)
    assert 1 < len(ref) < (kind == KINEMATIC).sum()
    assert torch.equal(plan.x_compact[:plan.n_other], x[kind != KINEMATIC])
    assert torch.equal(plan.x_compact[plan.n_other:], ref)
    assert np.array_equal(plan.group, ref_inverse.numpy())
    keys = np.array([[1, 2], [0, 5], [1, 2], [0, 5], [0, 1]], np.float32)
    assert list(lexicographic_order(keys)) == [4, 1, 3, 0, 2]                   # stable: ties in index order
    assert len(lexicographic_order(np.zeros((0, 2), np.float32))) == 0

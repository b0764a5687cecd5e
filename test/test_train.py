"""The trainer end to end on a small real dataset (real bags -> bag2data -> train)."""
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import make_dataset
from tie_ros.sim import checkpoint
from tie_ros.sim.checkpoint import Checkpoint, cpu_model
from tie_ros.core import symmetry
from tie_ros.data.dataset import load_dataset
from tie_ros.tools import train, train_dist, train_samples
from tie_ros.core.configs import ConfigError
from tie_ros.models import normalise_target

REPO = Path(__file__).resolve().parents[1]
TINY = ["model.hidden=16", "model.heads=2", "model.blocks=1", "model.ffn=32", "batch_size=2",
        "steps_per_epoch=3", "valid_samples=8", "threads=1", "valid_rollouts=1", "valid_rollout_steps=3"]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("train"))


def run_train(data, out, *extra):
    cfg = train.load_config(None, str(data), [f"out={out}", *TINY, *extra])
    return cfg, train.train(cfg)


def test_train_writes_self_contained_checkpoints(dataset, tmp_path):
    _, result = run_train(dataset, tmp_path / "run", "epochs=2")
    assert result["epochs"] == 2 and result["steps"] == 6
    raw = torch.load(tmp_path / "run" / "best.pt", weights_only=True)   # the file: a plain dict
    for key in ("model_config", "train_config", "state_dict", "stats", "materials", "domain", "dt",
                "radius", "spacing", "data_summary", "metrics", "tie_ros_version", "physics",
                "optimizer", "scheduler", "epoch", "step", "best_valid", "best_rollout", "train_seconds"):
        assert key in raw, key
    assert "bf16" not in raw["model_config"]       # precision is a run-time option, not stored
    ckpt = Checkpoint.load(tmp_path / "run" / "best.pt")
    assert ckpt.material_names == ["dough", "water"]   # the dataset's order
    assert ckpt.model_config.hidden == 16 and ckpt.train_config["batch_size"] == 2
    assert sorted(ckpt.training) == ["best_rollout", "best_valid", "cpu", "epoch", "optimizer", "scheduler", "step",
                                     "train_cpu_seconds", "train_seconds", "validation_cpu_seconds"]
    assert ckpt.training["cpu"] == cpu_model() and cpu_model()   # a CPU-time budget depends on the CPU
    ckpt.build_model()  # rebuilt from the file alone
    assert any("abstract" in k for k in ckpt.state_dict)
    log = (tmp_path / "run" / "train_log.csv").read_text().splitlines()
    assert log[0].startswith("epoch,") and len(log) == 3
    assert log[0] == ",".join(train.LOG_COLUMNS)
    rows = [dict(zip(train.LOG_COLUMNS, row.split(","))) for row in log[1:]]
    rollout_errors = [float(row["valid_rollout_m3se"]) for row in rows]
    cpu = [float(row["train_cpu_seconds"]) for row in rows]
    assert 0 < cpu[0] < cpu[1] <= float(rows[1]["seconds"]) * 2.5   # training steps only, one thread or a few
    assert all(0 < e < math.inf for e in rollout_errors), rollout_errors   # a random model drifts: never 0
    ranked = Checkpoint.load(tmp_path / "run" / "best_rollout.pt")  # checkpoints ranked by validation rollouts too
    assert ranked.metrics["valid_rollout_m3se"] == pytest.approx(min(rollout_errors), rel=1e-5)


def assert_equal_weights(path_a, path_b):
    a, b = (Checkpoint.load(p).state_dict for p in (path_a, path_b))
    assert a and sorted(a) == sorted(b)
    for key in a:
        assert torch.equal(a[key], b[key]), key


def test_same_seed_same_weights(dataset, tmp_path):
    run_train(dataset, tmp_path / "a", "epochs=1")
    run_train(dataset, tmp_path / "b", "epochs=1")
    assert_equal_weights(tmp_path / "a" / "last.pt", tmp_path / "b" / "last.pt")


def assert_same_tensors(a, b, what):
    """Equal nested dicts/lists of tensors and numbers (float tolerance on tensors)."""
    if isinstance(a, dict):
        assert sorted(a) == sorted(b), what
        for key in a:
            assert_same_tensors(a[key], b[key], f"{what}.{key}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), what
        for k, (x, y) in enumerate(zip(a, b)):
            assert_same_tensors(x, y, f"{what}[{k}]")
    elif isinstance(a, torch.Tensor):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-9, msg=lambda m: f"{what}: {m}")
    else:
        assert a == b or (a != a and b != b), f"{what}: {a} != {b}"   # NaN equals NaN here


def test_resume_equals_an_uninterrupted_run(dataset, tmp_path):
    """Two epochs in one go, or one epoch and then a resume from last.pt for the second:
    the same weights, optimiser and scheduler state, and the same best.pt. The last.pt
    resumed from is rewritten in the layout written before checkpoint.Checkpoint (the
    run-time flag bf16 in model_config): runs in progress resume from such files."""
    extra = ("pushforward_steps=2",)       # the noise and pushforward draws must resume too
    run_train(dataset, tmp_path / "whole", "epochs=2", *extra)
    run_train(dataset, tmp_path / "split", "epochs=1", *extra)
    old = torch.load(tmp_path / "split" / "last.pt", weights_only=True)
    assert {"optimizer", "scheduler", "epoch", "step", "best_valid", "best_rollout", "train_seconds"} <= set(old)
    old["model_config"]["bf16"] = False
    torch.save(old, tmp_path / "split" / "last.pt")
    _, result = run_train(dataset, tmp_path / "split", "epochs=2", *extra,
                          f"resume={tmp_path / 'split' / 'last.pt'}")
    assert result["epochs"] == 2 and result["steps"] == 6
    for name in ("last.pt", "best.pt"):
        whole, split = (Checkpoint.load(tmp_path / run / name) for run in ("whole", "split"))
        assert whole.training["epoch"] == split.training["epoch"] and whole.training["step"] == split.training["step"]
        assert_same_tensors(whole.state_dict, split.state_dict, f"{name}:state_dict")
        for key in ("optimizer", "scheduler", "best_valid", "best_rollout"):
            assert_same_tensors(whole.training[key], split.training[key], f"{name}:{key}")
    log = (tmp_path / "split" / "train_log.csv").read_text().splitlines()
    assert [row.split(",")[1] for row in log[1:]] == ["3", "6"]   # one log, both epochs
    assert all(len(row.split(",")) == len(train.LOG_COLUMNS) for row in log)
    # a log begun without the CPU column (before it existed) keeps its columns on a resume
    old = tmp_path / "old_log"
    old.mkdir()
    (old / "last.pt").write_bytes((tmp_path / "split" / "last.pt").read_bytes())
    (old / "train_log.csv").write_text(",".join(train.LOG_COLUMNS[:-1]) + "\n")
    run_train(dataset, old, "epochs=3", *extra, f"resume={old / 'last.pt'}")
    assert [len(r.split(",")) for r in (old / "train_log.csv").read_text().splitlines()] == [7, 7]
    # the bests carry over: with stored bests no loss can beat, a resumed epoch leaves
    # best.pt and best_rollout.pt as they were
    last = Checkpoint.load(tmp_path / "split" / "last.pt")
    last.training.update(best_valid=0.0, best_rollout=0.0)
    last.save(tmp_path / "unbeatable.pt")
    run_train(dataset, tmp_path / "split", "epochs=3", *extra, f"resume={tmp_path / 'unbeatable.pt'}")
    assert Checkpoint.load(tmp_path / "split" / "last.pt").training["epoch"] == 3
    for name in ("best.pt", "best_rollout.pt"):
        assert Checkpoint.load(tmp_path / "split" / name).training["epoch"] <= 2, name


def test_unknown_key_and_bad_checkpoint_are_one_line_errors(dataset, tmp_path):
    with pytest.raises(ConfigError, match="unknown config key 'epochz'"):
        train.load_config(None, str(dataset), ["epochz=3"])
    with pytest.raises(ConfigError, match="model.hiden"):
        train.load_config(None, str(dataset), ["model.hiden=3"])
    broken = tmp_path / "broken.pt"
    broken.write_bytes(b"not a checkpoint")
    with pytest.raises(checkpoint.CheckpointError, match="not readable"):
        Checkpoint.load(broken)
    with pytest.raises(checkpoint.CheckpointError, match="not found"):
        Checkpoint.load(tmp_path / "missing.pt")
    result = subprocess.run([sys.executable, "-m", "tie_ros.tools.train", "--data", str(dataset), "bogus=1"],
                            capture_output=True, text=True, cwd=REPO)
    assert result.returncode == 2 and "unknown config key 'bogus'" in result.stderr
    assert "Traceback" not in result.stderr
    if not torch.cuda.is_available():   # a GPU this machine lacks: one line, before any work
        result = subprocess.run([sys.executable, "-m", "tie_ros.tools.train", "--data", str(dataset), "device=cuda"],
                                capture_output=True, text=True, cwd=REPO)
        assert result.returncode == 2 and "Traceback" not in result.stderr
        assert result.stderr.strip().splitlines() == [
            "train: device cuda requested but torch.cuda.is_available() is False (no CUDA build or GPU here); use cpu"]


def test_ddp_two_gloo_processes(dataset, tmp_path):
    """Two gloo ranks end with the same weights (gradients averaged every step) after
    training on disjoint samples (train_dist.CHECK_ENV makes each rank write what it did)."""
    torchrun = Path(sys.executable).parent / "torchrun"
    check = tmp_path / "check"
    env = {**os.environ, "OMP_NUM_THREADS": "1", train_dist.CHECK_ENV: str(check)}
    result = subprocess.run(   # --standalone: the rendezvous takes a free port itself
        [str(torchrun), "--standalone", "--nproc-per-node", "2",
         "-m", "tie_ros.tools.train", "--data", str(dataset), f"out={tmp_path / 'ddp'}", "epochs=1", *TINY],
        capture_output=True, text=True, cwd=REPO, env=env, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    ckpt = Checkpoint.load(tmp_path / "ddp" / "last.pt")
    assert ckpt.metrics["step"] == 3
    ranks = [torch.load(check / f"rank{k}.pt", weights_only=True) for k in (0, 1)]
    for key, value in ckpt.state_dict.items():
        assert torch.equal(ranks[0]["state_dict"][key], value), key
        assert torch.equal(ranks[1]["state_dict"][key], value), key
    seen = [[k for step in r["samples"] for k in step] for r in ranks]
    assert [len(r["samples"]) for r in ranks] == [3, 3] and [len(s) for s in seen] == [6, 6], seen
    assert len(set(seen[0])) == 6 and not set(seen[0]) & set(seen[1]), seen
    # a CPU budget and a snapshot on each rank's own clock: the ranks stop together (else DDP hangs)
    result = subprocess.run(
        [str(torchrun), "--standalone", "--nproc-per-node", "2", "-m", "tie_ros.tools.train", "--data", str(dataset),
         f"out={tmp_path / 'ddp_budget'}", *TINY, "epochs=1000", "max_minutes=0.02", "budget_clock=cpu",
         "snapshot_minutes=0.01"], capture_output=True, text=True, cwd=REPO, env=env, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    budget = Checkpoint.load(tmp_path / "ddp_budget" / "last.pt").training
    assert budget["train_cpu_seconds"] - budget["validation_cpu_seconds"] >= 1.2
    assert (tmp_path / "ddp_budget" / "best_rollout_0.01min.pt").is_file()
    # the unrolled loss runs the model itself on each rank and averages the gradients by hand
    result = subprocess.run(
        [str(torchrun), "--standalone", "--nproc-per-node", "2", "-m", "tie_ros.tools.train", "--data", str(dataset),
         f"out={tmp_path / 'ddp_unroll'}", "epochs=1", "unroll_steps=2", *TINY],
        capture_output=True, text=True, cwd=REPO, env={**env, train_dist.CHECK_ENV: str(tmp_path / "check_u")},
        timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    ranks = [torch.load(tmp_path / "check_u" / f"rank{k}.pt", weights_only=True) for k in (0, 1)]
    ckpt = Checkpoint.load(tmp_path / "ddp_unroll" / "last.pt")
    assert ckpt.metrics["step"] == 3
    for key, value in ckpt.state_dict.items():
        assert torch.equal(ranks[0]["state_dict"][key], value) and torch.equal(ranks[1]["state_dict"][key], value), key


def test_targets_are_normalised_to_unit_scale(dataset):
    """The acceleration target (velocity change per frame) must be normalised with
    statistics in the same units: on the training frames its std is about 1."""
    from tie_ros.data.dataset import load_dataset
    data = load_dataset(dataset)
    cfg = train.load_config(None, str(dataset), TINY)
    stats = train.model_stats(data.stats, data.info["dt"])
    sampler = train.FrameSampler(data, data.split("train"), cfg.model, 0.05, 0.0)
    targets = []
    for k in range(len(sampler)):
        scene, next_velocity = sampler.sample(k, None)
        targets.append(normalise_target(torch.as_tensor(next_velocity), torch.as_tensor(scene.velocity_history[-1]),
                                        stats, cfg.model).numpy())
    std = np.concatenate(targets).std(axis=0)
    assert np.all((std > 0.5) & (std < 2.0)), std


def test_pushforward_trains_from_the_models_own_state(dataset, tmp_path):
    """Pushed samples start from the model's rollout of the earlier frames (not the true
    state) and their target steers back onto the true next frame."""
    from tie_ros.data.dataset import load_dataset
    from tie_ros.models import build_model
    data = load_dataset(dataset)
    cfg = train.load_config(None, str(dataset), TINY)
    stats = train.model_stats(data.stats, data.info["dt"])
    model_config = cfg.model.__class__(**{**cfg.model.to_dict(), "radius": 0.05})
    sampler = train.FrameSampler(data, data.split("train"), model_config, 0.05, 0.0,
                                 pushforward_steps=2, pushforward_share=1.0)
    torch.manual_seed(0)
    model = build_model(model_config, [m.name for m in data.materials])
    with torch.no_grad():   # off the zero init, so the model's steps differ from the truth
        for prm in model.parameters():
            prm.add_(torch.randn_like(prm) * 0.3)
    push = train.Pusher(train_samples.episode_simulators(model, sampler, stats, model_config, data.materials,
                                                        train.PhysicsConfig(), "cpu"), sampler)
    k = next(k for k, (i, t) in enumerate(sampler.index) if t >= 2)
    i, t = sampler.index[k]
    episode = sampler.episodes[i]
    true_scene, _ = sampler.sample(k, None)                     # no rng: never pushed
    scene, next_velocity = sampler.sample(k, np.random.default_rng(0), push)
    assert np.allclose(true_scene.positions, episode.positions[t])
    assert not np.allclose(scene.positions, episode.positions[t])
    assert np.allclose(scene.positions + next_velocity * episode.dt, episode.positions[t + 1])
    # and the trainer runs with it, deterministically
    run_train(dataset, tmp_path / "a", "epochs=1", "pushforward_steps=2")
    run_train(dataset, tmp_path / "b", "epochs=1", "pushforward_steps=2")
    assert_equal_weights(tmp_path / "a" / "last.pt", tmp_path / "b" / "last.pt")
    with pytest.raises(ConfigError, match="pushforward"):
        train.train(train.load_config(None, str(dataset), [f"out={tmp_path / 'c'}", *TINY, "pushforward_share=2"]))


def test_cosine_schedule_warms_up_decays_to_min_lr_and_resumes(dataset, tmp_path):
    assert train.cosine_factor(0, 4, 12, 0.01) == pytest.approx(0.01)
    assert train.cosine_factor(4, 4, 12, 0.01) == pytest.approx(1.0)
    assert train.cosine_factor(8, 4, 12, 0.01) == pytest.approx(0.505)        # halfway down the cosine
    assert train.cosine_factor(12, 4, 12, 0.01) == pytest.approx(0.01) == train.cosine_factor(20, 4, 12, 0.01)
    options = ["schedule=cosine", "warmup_steps=2", "max_steps=6", "min_lr=1e-5", "lr=1e-3", "epochs=2"]
    run_train(dataset, tmp_path / "whole", *options)
    run_train(dataset, tmp_path / "half", *options[:-1], "epochs=1")
    run_train(dataset, tmp_path / "half", *options, f"resume={tmp_path / 'half' / 'last.pt'}")
    lrs = [line.split(",")[5] for line in (tmp_path / "whole" / "train_log.csv").read_text().splitlines()[1:]]
    assert [float(x) for x in lrs] == pytest.approx([1e-3 * train.cosine_factor(3, 2, 6, 0.01), 1e-5], rel=1e-2)
    a = Checkpoint.load(tmp_path / "whole" / "last.pt")
    b = Checkpoint.load(tmp_path / "half" / "last.pt")
    assert a.training["scheduler"] == b.training["scheduler"] and a.training["step"] == b.training["step"] == 6
    assert all(torch.allclose(a.state_dict[k], b.state_dict[k], atol=1e-6) for k in a.state_dict)
    with pytest.raises(ConfigError, match="set max_steps"):
        run_train(dataset, tmp_path / "x", "schedule=cosine")
    with pytest.raises(ConfigError, match="plateau or cosine"):
        run_train(dataset, tmp_path / "y", "schedule=linear")


def test_cpu_budget_counts_this_process_and_resumes(dataset, tmp_path):
    """budget_clock=cpu: max_minutes counts the run's own CPU time in training steps (what a
    busy machine cannot take away; validation not charged), carried over a resume; an
    unknown clock is a one-line error."""
    budget = 0.02    # minutes: 1.2 CPU seconds, a few epochs of TINY
    _, result = run_train(dataset, tmp_path / "run", "epochs=1000", f"max_minutes={budget}", "budget_clock=cpu")
    first = Checkpoint.load(tmp_path / "run" / "last.pt").training
    assert 1 < result["epochs"] < 1000 and first["validation_cpu_seconds"] > 0
    assert first["train_cpu_seconds"] - first["validation_cpu_seconds"] >= 60 * budget
    _, more = run_train(dataset, tmp_path / "run", "epochs=1000", f"max_minutes={2 * budget}", "budget_clock=cpu",
                        f"resume={tmp_path / 'run' / 'last.pt'}")
    second = Checkpoint.load(tmp_path / "run" / "last.pt").training
    trained = second["train_cpu_seconds"] - second["validation_cpu_seconds"]
    assert more["epochs"] > result["epochs"] and 120 * budget <= trained < 240 * budget
    assert second["validation_cpu_seconds"] > first["validation_cpu_seconds"]
    assert second["train_seconds"] > first["train_seconds"]
    # the smaller budget's selection, kept on the way: what a run of that budget selected
    _, snapped = run_train(dataset, tmp_path / "snap", "epochs=1000", f"max_minutes={2 * budget}", "budget_clock=cpu",
                           f"snapshot_minutes={budget}")
    kept = Checkpoint.load(tmp_path / "snap" / f"best_rollout_{budget:g}min.pt")
    assert kept.training["train_cpu_seconds"] - kept.training["validation_cpu_seconds"] < 120 * budget  # by then
    assert kept.training["step"] < snapped["steps"]
    with pytest.raises(ConfigError, match="valid_rollouts"):
        run_train(dataset, tmp_path / "nosnap", "snapshot_minutes=1", "valid_rollouts=0")
    with pytest.raises(ConfigError, match="wall or cpu"):
        run_train(dataset, tmp_path / "bad", "budget_clock=sundial")


def test_weight_average_is_validated_saved_and_resumed(dataset, tmp_path):
    """ema_decay: the checkpoints hold the average (not the trained weights, which last.pt
    keeps for resuming); a resume continues both exactly."""
    run_train(dataset, tmp_path / "whole", "epochs=2", "ema_decay=0.9")
    run_train(dataset, tmp_path / "split", "epochs=1", "ema_decay=0.9")
    run_train(dataset, tmp_path / "split", "epochs=2", "ema_decay=0.9", f"resume={tmp_path / 'split' / 'last.pt'}")
    whole, split = (Checkpoint.load(tmp_path / run / "last.pt") for run in ("whole", "split"))
    assert_same_tensors(whole.state_dict, split.state_dict, "state_dict")
    for key in ("trained_state_dict", "optimizer"):
        assert_same_tensors(whole.training[key], split.training[key], key)
    averaged, trained = whole.state_dict, whole.training["trained_state_dict"]
    assert any(not torch.equal(averaged[k], trained[k]) for k in averaged)
    with pytest.raises(ConfigError, match="ema_decay"):
        run_train(dataset, tmp_path / "bad", "ema_decay=1.0")
    run_train(dataset, tmp_path / "plain", "epochs=1")
    with pytest.raises(ConfigError, match="without ema_decay"):
        run_train(dataset, tmp_path / "plain", "epochs=2", "ema_decay=0.9", f"resume={tmp_path / 'plain' / 'last.pt'}")


def sorted_rows(x):
    x = np.round(np.asarray(x, dtype=np.float64), 9)
    return x[np.lexsort(x.T[::-1])]


def test_an_augmented_sample_is_the_mapped_scene(dataset):
    """augment=dihedral: a sample drawn under a symmetry map is the original sample with
    every position, velocity, kinematic surface sample, boundary feature and target mapped
    (grippers and walls included); validation samples (no rng) are never mapped."""
    ds = load_dataset(dataset)
    cfg = train.load_config(None, str(dataset), [*TINY, "model.boundary_features=true"])
    names = ds.split("train")
    plain = train_samples.FrameSampler(ds, names, cfg.model, 0.06, 0.0)
    mapped = train_samples.FrameSampler(ds, names, cfg.model, 0.06, 0.0, augment="dihedral")
    k = 3
    base, base_target = plain.sample(k, None)
    seen = set()
    for seed in range(40):
        j = int(np.random.default_rng(seed).integers(8))   # the sampler's first draw picks the map
        scene, target = mapped.sample(k, np.random.default_rng(seed))
        a = symmetry.AUGMENTS["dihedral"][j]
        seen.add(j)
        np.testing.assert_allclose(scene.positions, symmetry.map_points(a, base.positions), atol=1e-12)
        np.testing.assert_allclose(scene.velocity_history, symmetry.map_points(a, base.velocity_history), atol=1e-12)
        np.testing.assert_allclose(target, symmetry.map_points(a, base_target), atol=1e-9)
        np.testing.assert_allclose(sorted_rows(scene.kin_positions), sorted_rows(symmetry.map_points(a, base.kin_positions)),
                                   atol=1e-8)
        np.testing.assert_allclose(scene.boundary[:, :3], symmetry.map_points(a, base.boundary[:, :3]), atol=1e-9)
        np.testing.assert_allclose(scene.boundary[:, 3], base.boundary[:, 3], atol=1e-9)
    assert seen == set(range(8)) and len(base.kin_positions) > 0 and (base.boundary[:, 3] > 0).any()
    again, _ = mapped.sample(k, None)
    np.testing.assert_array_equal(again.positions, base.positions)
    _, result = run_train(dataset, dataset.parent / "augmented", "epochs=1", "augment=mirror")
    assert result["steps"] == 3
    with pytest.raises(ConfigError, match="augment must be one of"):
        run_train(dataset, dataset.parent / "bad_augment", "augment=rotate")


def unroll_setup(dataset, physics):
    """A tiny model off its zero init, the training sampler without noise and its simulators."""
    from tie_ros.models import build_model
    data = load_dataset(dataset)
    cfg = train.load_config(None, str(dataset), TINY)
    stats = train.model_stats(data.stats, data.info["dt"])
    model_config = cfg.model.__class__(**{**cfg.model.to_dict(), "radius": 0.05})
    sampler = train.FrameSampler(data, data.split("train"), model_config, 0.05, 0.0)
    torch.manual_seed(0)
    model = build_model(model_config, [m.name for m in data.materials])
    with torch.no_grad():
        for prm in model.parameters():
            prm.add_(torch.randn_like(prm) * 0.3)
    sims = train_samples.episode_simulators(model, sampler, stats, model_config, data.materials, physics, "cpu")
    return data, stats, model_config, sampler, model, sims


def test_unrolled_loss_is_the_rollouts_error_and_its_gradient(dataset):
    """Step 1 of the unrolled loss is the one-step loss; step k is the error of the k-th
    step of the simulator's own rollout; and its gradient (through the earlier steps'
    predictions) is the derivative of that error (central differences)."""
    data, stats, cfg, sampler, model, sims = unroll_setup(dataset, train.PhysicsConfig())
    chunk = [k for k, (i, t) in enumerate(sampler.index) if t == 2][:2]
    n_mat = len(data.materials)
    one = train_samples.batch_loss(model, sampler, chunk, stats, cfg, n_mat, "cpu", None)
    losses = train_samples.unrolled_loss(model, sampler, chunk, stats, cfg, n_mat, "cpu", None, sims, 3)
    losses = losses.detach()
    assert losses.shape == (3,) and float(losses[0]) == pytest.approx(float(one.detach()), rel=1e-5)
    # step k: the simulator's rollout (the inference path, constraints on) after k - 1 steps
    scale = np.asarray(stats["acceleration_std"])
    for step in (2, 3):
        errors = []
        for k in chunk:
            i, t = sampler.index[k]
            episode, sim = sampler.episodes[i], sims[i]
            state = train_samples.state_from_episode(episode, t, len(sampler.start(k, None)[3].velocity_history))
            sim.set_rest_shapes(state)
            for s in range(1, step):
                state = sim.step(state, episode.container_poses[t + s], episode.gripper_poses[t + s])
            v = sim.predict_velocities(state, episode.container_poses[t + step], episode.gripper_poses[t + step])
            errors.append(((state.positions + v * sim.dt - episode.positions[t + step]) / (sim.dt * scale)) ** 2)
        assert float(losses[step - 1]) == pytest.approx(np.concatenate(errors).mean(), rel=1e-4)
    # the gradient reaches the earlier steps: with the constraints off the loss is smooth,
    # and a directional derivative matches its central difference
    data, stats, cfg, sampler, model, sims = unroll_setup(dataset, train.PhysicsConfig(constraints="none"))
    direction = [torch.randn_like(p) for p in model.parameters()]
    loss = train_samples.unrolled_loss(model, sampler, chunk, stats, cfg, n_mat, "cpu", None, sims, 3)[2]
    model.zero_grad()
    loss.backward()
    analytic = sum(float((p.grad * d).sum()) for p, d in zip(model.parameters(), direction))
    eps = 1e-3

    def shifted(sign):
        with torch.no_grad():
            for p, d in zip(model.parameters(), direction):
                p.add_(sign * eps * d)
            value = float(train_samples.unrolled_loss(model, sampler, chunk, stats, cfg, n_mat, "cpu", None,
                                                      sims, 3)[2])
            for p, d in zip(model.parameters(), direction):
                p.sub_(sign * eps * d)
        return value
    numeric = (shifted(1) - shifted(-1)) / (2 * eps)
    assert analytic == pytest.approx(numeric, rel=2e-2), (analytic, numeric)


def test_unroll_steps_trains_and_is_checked(dataset, tmp_path):
    cfg, result = run_train(dataset, tmp_path / "u", "epochs=1", "unroll_steps=3", "pushforward_steps=1")
    assert Checkpoint.load(tmp_path / "u" / "last.pt").train_config["unroll_steps"] == 3
    for bad, message in (("unroll_steps=0", "unroll_steps must be in"),
                         ("augment=mirror", "set augment=none")):
        with pytest.raises(ConfigError, match=message):
            train.train(train.load_config(None, str(dataset), [f"out={tmp_path / 'x'}", *TINY, "unroll_steps=2",
                                                               bad]))


def test_learning_curves_of_runs_with_and_without_the_cpu_column(dataset, tmp_path):
    from conftest import assert_picture
    from tie_ros.tools import curves
    run_train(dataset, tmp_path / "new", "epochs=2")
    old = tmp_path / "old"
    old.mkdir()
    lines = (tmp_path / "new" / "train_log.csv").read_text().splitlines()
    (old / "train_log.csv").write_text("\n".join(",".join(line.split(",")[:-1]) for line in lines) + "\n")
    assert curves.main([str(tmp_path / "new"), str(old), "--out", str(tmp_path / "curves.png")]) == 0
    assert_picture(tmp_path / "curves.png")
    kept = tmp_path / "kept"          # as scripts/train_comparison.sh keeps a run: no last.pt or best.pt
    kept.mkdir()
    checkpoint.export(tmp_path / "new" / "best_rollout.pt", kept / "best_rollout.pt")
    assert curves.batch_size(kept) == 2 == curves.batch_size(tmp_path / "new")   # samples = steps x this

"""The trainer end to end on a small real dataset (real bags -> bag2data -> train)."""
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import make_dataset
from tie_ros import checkpoint, train
from tie_ros.configs import ConfigError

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
    payload = checkpoint.load(tmp_path / "run" / "best.pt")
    for key in ("model_config", "train_config", "state_dict", "stats", "materials", "domain", "dt",
                "radius", "spacing", "data_summary", "metrics", "tie_ros_version"):
        assert key in payload, key
    assert [m["name"] for m in payload["materials"]] == ["water", "dough"] or len(payload["materials"]) == 2
    model, cfg = checkpoint.build(payload)  # rebuilt from the file alone
    assert cfg.hidden == 16
    assert any(k.startswith("abstract") or "abstract" in k for k in payload["state_dict"])
    log = (tmp_path / "run" / "train_log.csv").read_text().splitlines()
    assert log[0].startswith("epoch,") and len(log) == 3
    assert log[0].endswith("valid_rollout_m3se") and float(log[1].split(",")[-1]) >= 0
    ranked = checkpoint.load(tmp_path / "run" / "best_rollout.pt")  # checkpoints ranked by validation rollouts too
    assert ranked["metrics"]["valid_rollout_m3se"] >= 0


def test_same_seed_same_weights(dataset, tmp_path):
    run_train(dataset, tmp_path / "a", "epochs=1")
    run_train(dataset, tmp_path / "b", "epochs=1")
    a = checkpoint.load(tmp_path / "a" / "last.pt")["state_dict"]
    b = checkpoint.load(tmp_path / "b" / "last.pt")["state_dict"]
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_resume_continues_from_last(dataset, tmp_path):
    run_train(dataset, tmp_path / "run", "epochs=1")
    _, result = run_train(dataset, tmp_path / "run", "epochs=2", f"resume={tmp_path / 'run' / 'last.pt'}")
    assert result["epochs"] == 2 and result["steps"] == 6


def test_unknown_key_and_bad_checkpoint_are_one_line_errors(dataset, tmp_path):
    with pytest.raises(ConfigError, match="unknown config key 'epochz'"):
        train.load_config(None, str(dataset), ["epochz=3"])
    with pytest.raises(ConfigError, match="model.hiden"):
        train.load_config(None, str(dataset), ["model.hiden=3"])
    broken = tmp_path / "broken.pt"
    broken.write_bytes(b"not a checkpoint")
    with pytest.raises(checkpoint.CheckpointError, match="not readable"):
        checkpoint.load(broken)
    with pytest.raises(checkpoint.CheckpointError, match="not found"):
        checkpoint.load(tmp_path / "missing.pt")
    result = subprocess.run([sys.executable, "-m", "tie_ros.train", "--data", str(dataset), "bogus=1"],
                            capture_output=True, text=True, cwd=REPO)
    assert result.returncode == 2 and "unknown config key 'bogus'" in result.stderr
    assert "Traceback" not in result.stderr


def test_ddp_two_gloo_processes(dataset, tmp_path):
    torchrun = Path(sys.executable).parent / "torchrun"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    result = subprocess.run(
        [str(torchrun), "--nproc-per-node", "2", "--master-port", str(29500 + os.getpid() % 1000),
         "-m", "tie_ros.train", "--data", str(dataset), f"out={tmp_path / 'ddp'}", "epochs=1", *TINY],
        capture_output=True, text=True, cwd=REPO, env=env, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    payload = checkpoint.load(tmp_path / "ddp" / "last.pt")
    assert payload["metrics"]["step"] == 3


def test_targets_are_normalised_to_unit_scale(dataset):
    """The acceleration target (velocity change per frame) must be normalised with
    statistics in the same units: on the training frames its std is about 1."""
    from tie_ros.dataset import load_dataset
    data = load_dataset(dataset)
    cfg = train.load_config(None, str(dataset), TINY)
    stats = train.model_stats(data.stats, data.info["dt"])
    sampler = train.FrameSampler(data, data.split("train"), cfg.model, 0.05, 0.0)
    targets = []
    for k in range(len(sampler)):
        scene, next_velocity = sampler.sample(k, None)
        targets.append(train.normalise_target(torch.as_tensor(next_velocity), torch.as_tensor(scene.velocity_history[-1]),
                                              stats, cfg.model).numpy())
    std = np.concatenate(targets).std(axis=0)
    assert np.all((std > 0.5) & (std < 2.0)), std


def test_pushforward_trains_from_the_models_own_state(dataset, tmp_path):
    """Pushed samples start from the model's rollout of the earlier frames (not the true
    state) and their target steers back onto the true next frame."""
    from tie_ros.dataset import load_dataset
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
    push = train.Pusher(model, sampler, stats, model_config, data.materials, train.PhysicsConfig(), "cpu")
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
    a = checkpoint.load(tmp_path / "a" / "last.pt")["state_dict"]
    b = checkpoint.load(tmp_path / "b" / "last.pt")["state_dict"]
    assert all(torch.equal(a[x], b[x]) for x in a)
    with pytest.raises(ConfigError, match="pushforward"):
        train.train(train.load_config(None, str(dataset), [f"out={tmp_path / 'c'}", *TINY, "pushforward_share=2"]))

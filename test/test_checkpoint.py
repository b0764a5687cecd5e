"""The typed checkpoint (sim.checkpoint.Checkpoint) and the run-time options kept out
of it (RuntimeOptions): files in the layout written before the type (precision in the
model config, physics None, resume state at the top level) and the shipped ones load,
a loaded checkpoint saves back to the same file dict, and the options never reach the
file."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from ros_helpers import small_scene
from tie_ros.models import ModelConfig, build_model
from tie_ros.sim import checkpoint
from tie_ros.sim.checkpoint import Checkpoint, CheckpointError, RuntimeOptions
from tie_ros.sim.rollout import PhysicsConfig, rollout

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def scene():
    return small_scene(particles=60)


def tiny_model(scene, **overrides):
    torch.manual_seed(0)
    cfg = ModelConfig(**{"radius": 0.05, "hidden": 32, "heads": 4, "blocks": 2, "ffn": 64, **overrides})
    model = build_model(cfg, [m.name for m in scene.materials])
    with torch.no_grad():   # off the zero init, so the predictions depend on every weight
        for prm in model.parameters():
            prm.add_(torch.randn_like(prm) * 0.1)
    return cfg, model


def scene_stats():
    stats = {k: [0.0, 0.0, 0.0] for k in ("position_mean", "velocity_mean", "acceleration_mean")}
    stats.update({k: [0.1, 0.1, 0.1] for k in ("position_std", "velocity_std")})
    stats["acceleration_std"] = [0.01, 0.01, 0.01]
    return stats


def old_layout(cfg, model, scene, bf16: bool, **extra) -> dict:
    """A file dict exactly as checkpoint.save wrote it before Checkpoint existed:
    ModelConfig's run-time flag "bf16" stored in model_config, physics None when not
    given, train's resume state as top-level keys."""
    return {
        "format": "tie_ros.checkpoint", "format_version": 1, "tie_ros_version": "0.1.0",
        "model_config": {**dataclasses.asdict(cfg), "bf16": bf16},
        "physics": None, "train_config": None,
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "materials": [{"name": m.name, "kind": m.kind} for m in scene.materials],
        "domain": scene.domain, "dt": float(scene.dt), "radius": float(cfg.radius), "spacing": float(scene.spacing),
        "stats": scene_stats(), "data_summary": {}, "metrics": {}, **extra}


def predictions(sim, scene, steps: int = 3) -> np.ndarray:
    positions, _ = rollout(sim, scene, steps=steps)
    return positions


def test_a_file_in_the_old_layout_loads_and_runs_as_its_model(scene, tmp_path):
    cfg, model = tiny_model(scene)
    resume = {"optimizer": {"state": {}, "param_groups": [{"lr": 1e-3, "params": [0, 1]}]},
              "scheduler": {"last_epoch": 2}, "epoch": 2, "step": 6, "best_valid": 0.5, "best_rollout": 0.25,
              "train_seconds": 12.5}
    path = tmp_path / "old.pt"
    torch.save(old_layout(cfg, model, scene, bf16=True, **resume), path)
    ckpt = Checkpoint.load(path)
    assert ckpt.model_config == cfg and not hasattr(ckpt.model_config, "bf16")   # the legacy key is dropped
    assert ckpt.physics == PhysicsConfig()                                      # None: the defaults
    assert ckpt.material_names == [m.name for m in scene.materials] and ckpt.path == str(path)
    assert ckpt.name == "old" and ckpt.domain == scene.domain and ckpt.dt == pytest.approx(scene.dt)
    assert ckpt.training == resume and ckpt.train_config is None
    assert ckpt.parameters == sum(p.numel() for p in model.parameters())
    # the stored bf16 flag does not decide the precision: the options do
    assert ckpt.build_model().bf16 is False
    assert ckpt.build_model(RuntimeOptions(precision="bf16")).bf16 is True
    from tie_ros.sim.rollout import Simulator
    direct = Simulator.create(model.eval(), cfg, scene_stats(), scene.materials, scene.container_walls,
                              scene.gripper_shapes, dt=scene.dt, spacing=scene.spacing)
    np.testing.assert_array_equal(predictions(ckpt.simulator(scene.container_walls, scene.gripper_shapes), scene),
                                  predictions(direct, scene))
    # saved again: the same dict less the legacy flag, physics written out
    ckpt.save(tmp_path / "new.pt")
    again = torch.load(tmp_path / "new.pt", weights_only=True)
    old = torch.load(path, weights_only=True)
    assert sorted(again) == sorted(old)
    assert again["model_config"] == {k: v for k, v in old["model_config"].items() if k != "bf16"}
    assert again["physics"] == dataclasses.asdict(PhysicsConfig())
    for key in set(old) - {"model_config", "physics", "state_dict"}:
        assert again[key] == old[key], key
    assert all(torch.equal(again["state_dict"][k], v) for k, v in old["state_dict"].items())


def test_an_old_file_without_a_radius_in_its_model_config_takes_the_stored_one(scene, tmp_path):
    cfg, model = tiny_model(scene)
    payload = old_layout(cfg, model, scene, bf16=False)
    payload["model_config"]["radius"] = None          # written by a tie_ros that left it to the payload
    torch.save(payload, tmp_path / "r.pt")
    ckpt = Checkpoint.load(tmp_path / "r.pt")
    assert ckpt.model_config.radius == ckpt.radius == cfg.radius
    assert ckpt.simulator(scene.container_walls, scene.gripper_shapes).radius == cfg.radius


@pytest.mark.parametrize("name", checkpoint.shipped_names())
def test_shipped_checkpoints_load_and_save_back_to_the_same_file_dict(name, tmp_path):
    raw = torch.load(checkpoint.resolve(name), map_location="cpu", weights_only=True)
    ckpt = Checkpoint.load(name)
    assert ckpt.name == name and ckpt.materials and ckpt.stats == raw["stats"]
    assert dataclasses.asdict(ckpt.model_config) == {k: v for k, v in raw["model_config"].items() if k != "bf16"}
    assert (ckpt.dt, ckpt.radius, ckpt.spacing, ckpt.domain) == (raw["dt"], raw["radius"], raw["spacing"],
                                                                 raw["domain"])
    assert ckpt.metrics == raw["metrics"] and ckpt.data_summary == raw["data_summary"]
    assert ckpt.train_config == raw["train_config"] and ckpt.tie_ros_version == raw["tie_ros_version"]
    assert set(ckpt.training) == set(raw) - set(checkpoint.STORED)
    copy = ckpt.save(tmp_path / f"{name}.pt")
    again = torch.load(copy, weights_only=True)
    assert sorted(again) == sorted(raw)
    for key in set(raw) - {"model_config", "physics", "state_dict"}:
        assert again[key] == raw[key], key
    assert again["physics"] == dataclasses.asdict(ckpt.physics)
    assert all(torch.equal(again["state_dict"][k], v) for k, v in raw["state_dict"].items())
    reloaded = Checkpoint.load(copy)
    assert dataclasses.replace(reloaded, path="").to_payload().keys() == ckpt.to_payload().keys()
    assert reloaded.model_config == ckpt.model_config and reloaded.physics == ckpt.physics


def test_runtime_options_are_checked_resolved_and_never_stored(scene, tmp_path):
    with pytest.raises(ValueError, match="precision must be one of auto, fp32, bf16"):
        RuntimeOptions(precision="fp16")
    assert RuntimeOptions().precision == "fp32" and not RuntimeOptions().bf16
    assert RuntimeOptions(precision="bf16").bf16
    auto = RuntimeOptions(precision="auto").resolved()
    assert auto.precision == checkpoint.resolve_precision("auto") and auto.bf16 is checkpoint.native_bf16()
    assert checkpoint.resolve_precision("auto", "cuda") == "fp32"      # bf16 GEMMs only where a CPU has them
    options = RuntimeOptions(device="cpu", precision="bf16", threads=3)
    assert RuntimeOptions.from_json(options.to_json()) == options
    before = torch.get_num_threads()
    try:
        RuntimeOptions(threads=2).apply_threads()
        assert torch.get_num_threads() == 2
        RuntimeOptions().apply_threads()                   # 0: leaves torch's setting
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)
    cfg, model = tiny_model(scene)
    assert "bf16" not in {f.name for f in dataclasses.fields(ModelConfig)}
    model.bf16 = True                                       # a run-time attribute of the built model
    path = Checkpoint.of_model(model, cfg, materials=scene.materials, stats=scene_stats(), dt=scene.dt,
                               radius=cfg.radius, spacing=scene.spacing).save(tmp_path / "m.pt")
    raw = torch.load(path, weights_only=True)
    assert "bf16" not in raw["model_config"] and not any("bf16" in str(k) for k in raw)


def test_the_one_factory_takes_the_options(scene, tmp_path):
    cfg, model = tiny_model(scene)
    ckpt = Checkpoint.of_model(model, cfg, materials=scene.materials, stats=scene_stats(), dt=scene.dt,
                               radius=cfg.radius, spacing=scene.spacing,
                               physics=PhysicsConfig(constraints="none"))
    fp32 = ckpt.simulator(scene.container_walls, scene.gripper_shapes)
    bf16 = ckpt.simulator(scene.container_walls, scene.gripper_shapes, RuntimeOptions(precision="bf16"))
    assert fp32.model.bf16 is False and bf16.model.bf16 is True and fp32.physics.constraints == "none"
    assert ckpt.simulator([], [], constraints="project").physics.constraints == "project"
    a, b = predictions(fp32, scene), predictions(bf16, scene)
    assert not np.array_equal(a, b) and np.abs(a - b).max() < 0.5 * scene.spacing


def test_save_is_atomic_and_load_keeps_the_one_line_errors(scene, tmp_path):
    cfg, model = tiny_model(scene)
    ckpt = Checkpoint.of_model(model, cfg, materials=scene.materials, stats=scene_stats(), dt=scene.dt,
                               radius=cfg.radius, spacing=scene.spacing)
    path = ckpt.save(tmp_path / "sub" / "a.pt")
    assert [p.name for p in path.parent.iterdir()] == ["a.pt"]          # no temporary file left
    with pytest.raises(CheckpointError, match="checkpoint file not found"):
        Checkpoint.load(tmp_path / "missing.pt")
    payload = torch.load(path, weights_only=True)
    del payload["dt"]
    torch.save(payload, tmp_path / "no_dt.pt")
    with pytest.raises(CheckpointError, match=r"no_dt.pt lacks dt"):
        Checkpoint.load(tmp_path / "no_dt.pt")


def test_export_leaves_out_what_only_resuming_needs(scene, tmp_path):
    cfg, model = tiny_model(scene)
    resume = {"optimizer": {"state": {}, "param_groups": []}, "scheduler": {}, "epoch": 3, "step": 9,
              "best_valid": 0.1, "best_rollout": 0.2, "train_seconds": 42.0,
              "trained_state_dict": model.state_dict()}     # a weight-averaged run's raw weights
    torch.save(old_layout(cfg, model, scene, bf16=False, metrics={"step": 9}, **resume), tmp_path / "last.pt")
    shipped = Checkpoint.load(checkpoint.export(tmp_path / "last.pt", tmp_path / "out" / "shipped.pt"))
    assert shipped.training == {"epoch": 3, "step": 9, "best_rollout": 0.2}
    assert shipped.metrics == {"step": 9, "train_seconds": 42.0}
    assert shipped.model_config == cfg
    raw = torch.load(tmp_path / "out" / "shipped.pt", weights_only=True)
    assert "trained_state_dict" not in raw and "optimizer" not in raw


def test_a_device_this_machine_lacks_is_one_line_naming_it():
    assert checkpoint.device_problem("cpu") is None
    assert checkpoint.device_problem("tpu") == "device must be cpu, cuda or cuda:N, got 'tpu'"
    if torch.cuda.is_available():
        assert checkpoint.device_problem("cuda") is None
        assert "CUDA device(s)" in checkpoint.device_problem(f"cuda:{torch.cuda.device_count()}")
    else:
        for device in ("cuda", "cuda:1"):
            problem = checkpoint.device_problem(device)
            assert problem.startswith(f"device {device} requested but torch.cuda.is_available() is False")
            with pytest.raises(ValueError, match="is_available"):
                RuntimeOptions(device=device)

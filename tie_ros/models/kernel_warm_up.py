"""Compile the numba kernels once, ahead of the first step (make setup runs this for the
installed copy, so the node's first step does not wait for numba):

    python -c "from tie_ros.models import kernel_warm_up; kernel_warm_up.warm_up()"
"""
from __future__ import annotations

import numpy as np
import torch

from tie_ros.core.constraints import SceneConstraints
from tie_ros.core.episode import BoxShape
from tie_ros.models import ModelConfig, SceneInput, build_model, make_batch


def warm_up() -> None:
    """Compile (or load from numba's cache) every kernel signature the models use:
    each attention kind, float32 and bfloat16 GEMM operands, with and without a resting
    wall whose points share rows (shared_kinematics), and the constraint passes."""
    rng = np.random.default_rng(0)
    scene = SceneInput(rng.uniform(0, 0.1, (20, 3)), rng.normal(0, 0.1, (3, 20, 3)), np.zeros(20, np.int64))
    wall = np.stack(np.meshgrid(np.linspace(0, 0.1, 6), np.linspace(0, 0.1, 6), [-0.01]), -1).reshape(-1, 3)
    walled = SceneInput(scene.positions, scene.velocity_history, scene.material, wall, np.zeros_like(wall))
    stats = {k: [0.0] * 3 for k in ("velocity_mean", "acceleration_mean", "position_mean")}
    stats.update({k: [1.0] * 3 for k in ("velocity_std", "acceleration_std", "position_std")})
    box = SceneConstraints([BoxShape("floor", [0.1, 0.1, 0.01], [0, 0, -0.01, 0, 0, 0, 1.0])],
                           [BoxShape("finger", [0.01, 0.01, 0.01])], 0.005)
    pose, fingers = np.array([0, 0, 0, 0, 0, 0, 1.0]), np.array([[0, 0, 0.05, 0, 0, 0, 1.0]])
    box.project(scene.positions, scene.material, [0], pose, fingers)
    box.boundary_features(scene.positions, pose, fingers, 0.05)
    for attention in ("tie", "implicit", "transformer"):
        for bf16 in (False, True):
            cfg = ModelConfig(radius=0.05, hidden=32, heads=2, ffn=32, attention=attention)
            model = build_model(cfg, ["m"], bf16=bf16).eval()
            with torch.inference_mode():
                for sc in (scene, walled):
                    model(make_batch([sc], cfg, stats, 1))

"""Boundary features reach the models: TIE+ (fused inference, torch training path) and GNS."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from tie_ros.models import ModelConfig, SceneInput, build_model, make_batch

STATS = {"velocity_mean": [0.0] * 3, "velocity_std": [0.3] * 3, "acceleration_mean": [0.0] * 3,
         "acceleration_std": [0.01] * 3, "position_mean": [0.0] * 3, "position_std": [0.2] * 3}


def scene(boundary):
    rng = np.random.default_rng(0)
    n = 60
    wall = np.stack(np.meshgrid(np.linspace(0, 0.2, 8), np.linspace(0, 0.2, 8), [-0.01]), -1).reshape(-1, 3)
    return SceneInput(rng.uniform(0, 0.2, (n, 3)), rng.normal(0, 0.3, (3, n, 3)), np.zeros(n, np.int64),
                      wall, np.zeros_like(wall), boundary=boundary)


def model(cfg):
    torch.manual_seed(0)
    m = build_model(cfg, ["water"])
    with torch.no_grad():
        for p in m.parameters():
            p.add_(torch.randn_like(p) * 0.1)
    return m


@pytest.mark.parametrize("kind", ["tie", "gns"])
def test_a_particles_boundary_features_change_its_prediction(kind):
    cfg = ModelConfig(kind=kind, radius=0.05, hidden=32, heads=2, ffn=32, gns_latent=32, boundary_features=True)
    m = model(cfg).eval()
    features = np.zeros((60, 4))
    moved = features.copy()
    moved[0] = [0.0, 0.0, 0.3, 0.7]   # particle 0 is 0.3 R above a floor
    with torch.inference_mode():
        a = m(make_batch([scene(features)], cfg, STATS, 1))
        b = m(make_batch([scene(moved)], cfg, STATS, 1))
    assert not torch.allclose(a[0], b[0])


def test_gradients_reach_the_boundary_columns():
    cfg = ModelConfig(radius=0.05, hidden=32, heads=2, ffn=32, boundary_features=True)
    m = model(cfg)
    features = np.zeros((60, 4))
    features[:10, 3] = 0.5
    m(make_batch([scene(features)], cfg, STATS, 1)).pow(2).mean().backward()
    assert m.v0.weight.grad[:, -4:].abs().sum() > 0 and m.in_dim == m.base_dim + 4


def test_a_scene_without_the_features_is_a_clear_error():
    cfg = ModelConfig(radius=0.05, hidden=32, heads=2, ffn=32, boundary_features=True)
    with pytest.raises(ValueError, match="boundary features"):
        make_batch([scene(None)], cfg, STATS, 1)
    with pytest.raises(ValueError, match="no interaction radius"):
        make_batch([scene(None)], ModelConfig(hidden=32, heads=2, ffn=32), STATS, 1)

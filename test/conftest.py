"""Shared fixtures: a small synthetic Episode factory."""
from __future__ import annotations

import numpy as np
import pytest

from tie_ros.episode import BoxShape, Episode, Material


def make_episode(frames: int = 6, particles: int = 40, grippers: int = 2, seed: int = 0,
                 dt: float = 1.0 / 60.0, start_time: float = 1.0, domain: str = "RiceGrip") -> Episode:
    """A deterministic synthetic episode: 2 materials, `grippers` grippers, 2 walls."""
    rng = np.random.default_rng(seed)
    pos0 = rng.uniform(-0.1, 0.1, size=(particles, 3)).astype(np.float32)
    vel = rng.normal(0.0, 0.05, size=(frames, particles, 3)).astype(np.float32)
    positions = (pos0[None] + np.cumsum(vel, axis=0) * dt).astype(np.float32)
    material = (np.arange(particles) % 2).astype(np.int32)
    t = np.arange(frames)
    container = np.zeros((frames, 7))
    container[:, 0] = 0.01 * np.sin(t)
    container[:, 6] = 1.0
    gp = np.zeros((frames, grippers, 7))
    for g in range(grippers):
        gp[:, g, 0] = 0.05 * (g + 1) + 0.001 * t
        gp[:, g, 2] = 0.1
        gp[:, g, 5] = np.sin(0.01 * t)
        gp[:, g, 6] = np.cos(0.01 * t)
    return Episode(
        domain=domain,
        dt=dt,
        materials=[Material("dough", "plastic"), Material("water", "fluid")],
        particle_material=material,
        positions=positions,
        velocities=vel,
        container_poses=container,
        container_walls=[BoxShape("floor", [0.5, 0.5, 0.01], [0.0, 0.0, -0.01, 0.0, 0.0, 0.0, 1.0]),
                         BoxShape("wall_x", [0.01, 0.5, 0.2])],
        gripper_poses=gp,
        gripper_shapes=[BoxShape(f"finger_{g}", [0.01, 0.02, 0.05]) for g in range(grippers)],
        spacing=0.025,
        start_time=start_time,
        meta={"seed": seed, "simulator": "synthetic", "params": {"stiffness": 1.5}},
    )


@pytest.fixture
def episode_factory():
    return make_episode


@pytest.fixture
def episode():
    return make_episode()

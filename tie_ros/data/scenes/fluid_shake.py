"""FluidShake: a block of water in an open-top box shaken along a random smooth
horizontal (x-y) trajectory.

The container frame sits at the inner floor centre and only translates. Its
offset from the start is, per axis, sum_i A_i (1 - cos(2 pi f_i t)): it starts at
rest at the origin and stays smooth. The water block (dims randomised so the
count falls in count_range) starts at a random place on the floor and collapses.
"""
from __future__ import annotations

import numpy as np

from tie_ros.core.episode import Material
from tie_ros.data.scenes.common import Setup, lattice, sample_dims, uniform, water_in_box

MATERIALS = [Material("water", "fluid")]


def build(cfg, rng: np.random.Generator) -> Setup:
    s = float(cfg.spacing)
    dims = sample_dims(rng, cfg.block_dims_min, cfg.block_dims_max, cfg.count_range)
    hx, hy = uniform(rng, cfg.box_half_x_range), uniform(rng, cfg.box_half_y_range)
    size = np.array(dims, float) * s
    if size[0] > 2 * hx or size[1] > 2 * hy:
        raise ValueError(f"water block {size[:2]} does not fit the box {2 * hx, 2 * hy}")
    corner = np.array([rng.uniform(-hx, hx - size[0]), rng.uniform(-hy, hy - size[1]), 0.0])
    pos = lattice(dims, s) + corner
    if cfg.jitter > 0:
        pos = pos + rng.uniform(-0.5, 0.5, pos.shape) * cfg.jitter * s
        pos[:, 0] = np.clip(pos[:, 0], -hx, hx)
        pos[:, 1] = np.clip(pos[:, 1], -hy, hy)
        pos[:, 2] = np.maximum(pos[:, 2], 0.0)
    amp = rng.uniform(*cfg.amplitude_range, size=(2, cfg.modes)) * rng.choice([-1.0, 1.0], size=(2, cfg.modes))
    omega = 2 * np.pi * rng.uniform(*cfg.frequency_range, size=(2, cfg.modes))

    def container_pose(t: float) -> np.ndarray:
        xy = (amp * (1.0 - np.cos(omega * t))).sum(axis=1)
        return np.array([xy[0], xy[1], 0.0, 0.0, 0.0, 0.0, 1.0])

    params = {
        "block_dims": dims,
        "num_particles": int(np.prod(dims)),
        "block_corner": corner.tolist(),
        "box_half_extents": [hx, hy],
        "box_height": float(cfg.box_height),
        "amplitudes": amp.tolist(),
        "angular_frequencies": omega.tolist(),
    }
    return water_in_box(pos, cfg, hx, hy, params, container_pose=container_pose)

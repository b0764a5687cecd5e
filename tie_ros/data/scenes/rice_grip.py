"""RiceGrip: an elasto-plastic block ("dough") on a static floor, squeezed by two
box fingers that close, hold and open along a random horizontal axis.

Plasticity: the dough is newton MPM material with a finite Young's modulus and a
von Mises-like deviatoric yield stress (model.mpm.yield_stress, friction 0);
strain beyond yield is plastic, so the block keeps part of the squeeze after
the fingers open. Stiffness (young_modulus) and plasticity (yield_stress) are
randomised per episode, as in DPI-Net's RiceGrip.

Gripper pose = finger box centre; both fingers share yaw theta about z. Their
separation follows a smooth (cosine-eased) open -> closed -> hold -> open profile.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from tie_ros.core.episode import BoxShape, Material
from tie_ros.data.scenes.common import Setup, lattice, sample_dims, uniform, yaw_quat

MATERIALS = [Material("dough", "plastic")]


def _ease(u: float) -> float:
    u = min(max(u, 0.0), 1.0)
    return 0.5 - 0.5 * np.cos(np.pi * u)


def build(cfg, rng: np.random.Generator) -> Setup:
    s = float(cfg.spacing)
    dims = sample_dims(rng, cfg.block_dims_min, cfg.block_dims_max, cfg.count_range)
    size = np.array(dims, float) * s
    pos = lattice(dims, s) - np.array([0.5 * size[0], 0.5 * size[1], 0.0])
    if cfg.jitter > 0:
        pos = pos + rng.uniform(-0.5, 0.5, pos.shape) * cfg.jitter * s
        pos[:, 2] = np.maximum(pos[:, 2], 0.5 * s)
    young = uniform(rng, cfg.young_modulus_range)
    yield_stress = uniform(rng, cfg.yield_stress_range)
    dough = dataclasses.replace(cfg.dough, young_modulus=young, yield_stress=yield_stress)

    theta = uniform(rng, cfg.yaw_range)
    axis = np.array([np.cos(theta), np.sin(theta), 0.0])
    across = np.array([-np.sin(theta), np.cos(theta), 0.0])
    # block extent along the grip axis (the block is axis-aligned, the grip yawed)
    width = abs(axis[0]) * size[0] + abs(axis[1]) * size[1]
    centre = np.array([0.0, 0.0, 0.0]) + uniform(rng, cfg.centre_offset_range) * across
    ghx, ghy, ghz = (float(v) for v in cfg.gripper_half_extents)
    zc = float(cfg.gripper_clearance) + ghz
    gap_open = width + 2.0 * float(cfg.start_gap_margin)
    gap_closed = uniform(rng, cfg.closed_fraction_range) * width
    t_total = (cfg.num_frames - 1) * cfg.dt
    t_close = uniform(rng, cfg.close_end_range) * t_total
    t_hold = uniform(rng, cfg.hold_end_range) * t_total
    t_open = uniform(rng, cfg.open_end_range) * t_total
    q = yaw_quat(theta)

    def gap(t: float) -> float:
        if t <= t_close:
            return gap_open + (gap_closed - gap_open) * _ease(t / t_close)
        if t <= t_hold:
            return gap_closed
        return gap_closed + (gap_open - gap_closed) * _ease((t - t_hold) / (t_open - t_hold))

    def gripper_pose(t: float) -> np.ndarray:
        d = 0.5 * gap(t) + ghx
        out = np.zeros((2, 7))
        for i, side in enumerate((-1.0, 1.0)):
            out[i, :3] = centre + side * d * axis + np.array([0.0, 0.0, zc])
            out[i, 3:] = q
        return out

    fx, fy = (float(v) for v in cfg.floor_half_extents)
    t = float(cfg.wall_thickness)
    walls = [BoxShape("floor", [fx, fy, 0.5 * t], [0.0, 0.0, -0.5 * t, 0.0, 0.0, 0.0, 1.0])]
    grippers = [BoxShape("gripper_0", [ghx, ghy, ghz]), BoxShape("gripper_1", [ghx, ghy, ghz])]
    params = {
        "block_dims": dims,
        "num_particles": int(np.prod(dims)),
        "young_modulus": young,
        "yield_stress": yield_stress,
        "grip_yaw": theta,
        "grip_centre": centre.tolist(),
        "gap_open": float(gap_open),
        "gap_closed": float(gap_closed),
        "block_width_along_grip": float(width),
        "t_close_end": t_close,
        "t_hold_end": t_hold,
        "t_open_end": t_open,
    }
    return Setup(
        positions=pos,
        labels=np.zeros(len(pos), np.int32),
        materials=list(MATERIALS),
        mpm_materials=[dough],
        container_walls=walls,
        gripper_shapes=grippers,
        gripper_pose=gripper_pose,
        params=params,
        wall_friction=float(cfg.wall_friction),
        gripper_friction=float(cfg.gripper_friction),
    )

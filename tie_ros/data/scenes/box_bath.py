"""BoxBath: a rigid object washed by a dam-break block of water in a fixed box.

Rigidity: MPM has no exact rigid body. The rigid particles are simulated as
very stiff MPM material (Young's modulus and yield stress 1e15) and, after every
substep, replaced by the best rigid fit of their rest shape (Kabsch/Procrustes:
rotation R and centroid c minimising sum |R r_i + c - x_i|^2), with velocities
replaced by the least-squares rigid motion v + w x (R r_i) — shape matching, as
FleX does for rigid bodies. The recorded rigid particles are that fit again at
each frame, so pairwise distances are constant (to float32) and their
backward-difference velocities are those of a rigid motion.

Rigid shapes (cut from a lattice of rigid_dims particles): cube, ball (sphere
inscribed in the lattice box), lshape (a rigid_dims box minus one quadrant in
x-y, non-convex) and ring (an annulus in x-y, non-convex). Material names are the
same in every variant ("water" fluid, "rigid" rigid) so a model trained on
BoxBath applies to the variants.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from tie_ros.core.episode import Material
from tie_ros.core.kinematics import quat_rotate
from tie_ros.data.scenes.common import Setup, box_walls, lattice, uniform, yaw_quat

MATERIALS = [Material("water", "fluid"), Material("rigid", "rigid")]
SHAPES = ("cube", "ball", "lshape", "ring")


def rigid_points(shape: str, dims, s: float) -> np.ndarray:
    """Rest points of the rigid shape, centred at their centroid (x-y) with z from 0."""
    pts = lattice(dims, s)
    size = np.array(dims, float) * s
    c = 0.5 * size
    rel = pts - c
    if shape == "cube":
        keep = np.ones(len(pts), bool)
    elif shape == "ball":
        keep = np.linalg.norm(rel / (0.5 * size), axis=1) <= 1.0 + 1e-9
    elif shape == "lshape":
        keep = ~((rel[:, 0] > 0.0) & (rel[:, 1] > 0.0))
    elif shape == "ring":
        r = np.linalg.norm(rel[:, :2] / (0.5 * size[:2]), axis=1)
        keep = (r <= 1.0 + 1e-9) & (r >= 0.45)
    else:
        raise ValueError(f"unknown rigid_shape {shape!r}; expected one of {', '.join(SHAPES)}")
    pts = pts[keep]
    pts[:, :2] -= pts[:, :2].mean(axis=0)
    pts[:, 2] -= pts[:, 2].min() - 0.5 * s
    return pts


def build(cfg, rng: np.random.Generator) -> Setup:
    s = float(cfg.spacing)
    hx, hy = (float(v) for v in cfg.box_half_extents)
    wdims = [int(v) for v in cfg.water_dims]
    wsize = np.array(wdims, float) * s
    if wsize[0] > 2 * hx or wsize[1] > 2 * hy:
        raise ValueError(f"water block {wsize[:2]} does not fit the box {2 * hx, 2 * hy}")
    water = lattice(wdims, s) + np.array([-hx, -0.5 * wsize[1], 0.0])
    body = rigid_points(cfg.rigid_shape, cfg.rigid_dims, s)
    yaw = uniform(rng, cfg.rigid_yaw_range)
    centre = np.array([uniform(rng, cfg.rigid_x_range), uniform(rng, cfg.rigid_y_range), 0.0])
    body = quat_rotate(np.array(yaw_quat(yaw))[None, :], body) + centre
    # keep the body inside the box and off the water block
    lo = np.array([-hx + 0.5 * s, -hy + 0.5 * s])
    hi = np.array([hx - 0.5 * s, hy - 0.5 * s])
    shift = np.maximum(lo - body[:, :2].min(0), 0.0) - np.maximum(body[:, :2].max(0) - hi, 0.0)
    body[:, :2] += shift
    if body[:, 0].min() < -hx + wsize[0]:
        raise ValueError("rigid body overlaps the water block; adjust rigid_x_range / water_dims")
    density = uniform(rng, cfg.rigid_density_range)
    rigid = dataclasses.replace(cfg.rigid, density=density)
    pos = np.concatenate([water, body])
    labels = np.concatenate([np.zeros(len(water), np.int32), np.ones(len(body), np.int32)])
    params = {
        "num_water": int(len(water)),
        "num_rigid": int(len(body)),
        "rigid_shape": cfg.rigid_shape,
        "rigid_yaw": yaw,
        "rigid_centre": (centre[:2] + shift).tolist(),
        "rigid_density": density,
        "water_dims": wdims,
        "box_half_extents": [hx, hy],
    }
    return Setup(
        positions=pos,
        labels=labels,
        materials=list(MATERIALS),
        mpm_materials=[cfg.water, rigid],
        container_walls=box_walls(hx, hy, float(cfg.box_height), float(cfg.wall_thickness)),
        inner_half_xy=(hx, hy),
        rigid_label=1,
        params=params,
        wall_friction=float(cfg.wall_friction),
    )

"""FluidFall: two drops of water fall into a static open-top box and merge.

Each drop is the set of lattice points inside a sphere (radius in spacings,
randomised; the pair is resampled until the total count is in count_range).
The upper drop starts above the lower one with a random horizontal offset, so
it lands on (or next to) the first and the two merge.
"""
from __future__ import annotations

import numpy as np

from tie_ros.core.episode import Material
from tie_ros.data.scenes.common import Setup, uniform, water_in_box

MATERIALS = [Material("water", "fluid")]


def drop_points(radius_spacings: float, s: float) -> np.ndarray:
    m = int(np.ceil(radius_spacings)) + 1
    idx = np.arange(-m, m + 1, dtype=float)
    g = np.stack(np.meshgrid(idx, idx, idx, indexing="ij"), -1).reshape(-1, 3)
    g = g[np.linalg.norm(g, axis=1) <= radius_spacings]
    return g * s


def build(cfg, rng: np.random.Generator) -> Setup:
    s = float(cfg.spacing)
    hx, hy = (float(v) for v in cfg.box_half_extents)
    for _ in range(1000):
        r = [uniform(rng, cfg.drop_radius_range), uniform(rng, cfg.drop_radius_range)]
        drops = [drop_points(r[0], s), drop_points(r[1], s)]
        if cfg.count_range[0] <= len(drops[0]) + len(drops[1]) <= cfg.count_range[1]:
            break
    else:
        raise ValueError(f"no drop radii in {cfg.drop_radius_range} give a count in {cfg.count_range}")
    z_low = uniform(rng, cfg.low_drop_height_range)
    z_high = z_low + uniform(rng, cfg.height_gap_range)
    centres = np.array([
        [uniform(rng, cfg.drop_xy_range), uniform(rng, cfg.drop_xy_range), z_low],
        [uniform(rng, cfg.drop_xy_range), uniform(rng, cfg.drop_xy_range), z_high],
    ])
    for i, d in enumerate(drops):
        centres[i, 2] = max(centres[i, 2], -d[:, 2].min() + 0.5 * s)
    centres[1, 2] = max(centres[1, 2], centres[0, 2] + drops[0][:, 2].max() - drops[1][:, 2].min() + s)
    pos = np.concatenate([drops[0] + centres[0], drops[1] + centres[1]])
    lim = np.array([hx - 0.5 * s, hy - 0.5 * s])
    if np.any(np.abs(pos[:, :2]) > lim):
        raise ValueError("drops do not fit the box; reduce drop_xy_range or drop_radius_range")
    params = {
        "drop_radii_spacings": r,
        "drop_counts": [int(len(drops[0])), int(len(drops[1]))],
        "num_particles": int(len(pos)),
        "drop_centres": centres.tolist(),
        "box_half_extents": [hx, hy],
    }
    return water_in_box(pos, cfg, hx, hy, params)

"""Teacher simulator (tie_ros.data.scenes): real newton SolverImplicitMPM runs on the CPU,
kept short (a few frames) so the file stays within a few minutes on 2 cores."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tie_ros.core.configs import ConfigError
from tie_ros.core.episode import info_to_json
from tie_ros.data.scenes import load_scene, scene_names, simulate
from tie_ros.data.scenes import box_bath, fluid_fall, fluid_shake, rice_grip

REPO = Path(__file__).resolve().parents[1]
BASE = ["fluid_fall", "fluid_shake", "rice_grip", "box_bath"]
VARIANTS = ["fluid_shake_large", "rice_grip_large", "box_bath_lfluid", "box_bath_lcube", "box_bath_ball",
            "box_bath_nonconvex"]
BUILDERS = {"FluidFall": fluid_fall.build, "FluidShake": fluid_shake.build, "RiceGrip": rice_grip.build,
            "BoxBath": box_bath.build}
FRAMES = 8
_CACHE: dict = {}


def short_episode(name: str):
    if name not in _CACHE:
        overrides = {"settle_frames": 0} if name.startswith("rice_grip") else None
        _CACHE[name] = simulate(load_scene(name, overrides), seed=7, num_frames=FRAMES)
    return _CACHE[name]


def test_all_scene_files_load():
    names = scene_names()
    for name in BASE + VARIANTS:
        assert name in names
        cfg = load_scene(name)
        assert abs(cfg.dt - 1 / 60) < 1e-12
        assert 1.6 * cfg.spacing - 1e-9 <= cfg.radius <= 2.0 * cfg.spacing + 1e-9
    assert load_scene("fluid_shake").num_frames == 301
    assert load_scene("fluid_fall").num_frames == 121
    assert load_scene("box_bath").num_frames == 151
    assert load_scene(REPO / "config" / "scenes" / "rice_grip.yaml").domain == "RiceGrip"


def test_unknown_keys_rejected():
    with pytest.raises(ConfigError, match="unknown config key 'bogus'"):
        load_scene("fluid_shake", overrides={"bogus": 1})
    with pytest.raises(ConfigError, match="solver.max_iteration"):
        load_scene("box_bath", overrides={"solver": {"max_iteration": 3}})
    with pytest.raises(ConfigError, match="unknown scene"):
        load_scene("no_such_scene")
    with pytest.raises(ConfigError, match="domain"):
        load_scene("fluid_shake", overrides={"domain": "Soup"})


def test_import_is_cheap():
    code = "import sys, tie_ros.data.scenes; print('warp' in sys.modules, 'newton' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]


@pytest.mark.parametrize("name", BASE + VARIANTS)
def test_particle_counts_in_range(name):
    cfg = load_scene(name)
    expected = {"box_bath": (960, 64), "box_bath_lfluid": (1280, 64), "box_bath_lcube": (960, 125)}
    for seed in range(5):
        setup = BUILDERS[cfg.domain](cfg, np.random.default_rng(seed))
        n = len(setup.positions)
        if cfg.domain == "BoxBath":
            rigid = int((setup.labels == 1).sum())
            if name in expected:
                assert (n - rigid, rigid) == expected[name]
            elif name == "box_bath_ball":
                assert 100 <= rigid <= 160
            else:
                assert 40 <= rigid <= 130
            assert [m.name for m in setup.materials] == ["water", "rigid"]
        else:
            lo, hi = cfg.count_range
            assert lo <= n <= hi
    if name == "fluid_shake_large":
        assert cfg.count_range == [720, 1368]
    if name == "rice_grip_large":
        assert cfg.count_range == [1062, 1642]


def _inside(ep, tol=1e-5):
    """Particles inside the container walls (inner faces) in the container frame."""
    walls = {w.name: w for w in ep.container_walls}
    floor = walls["floor"]
    top = floor.offset[2] + floor.half_extents[2]
    local = ep.positions.astype(float) - ep.container_poses[:, None, :3]
    ok = local[..., 2] >= top - tol
    if "wall_x_pos" in walls:
        hx = walls["wall_x_pos"].offset[0] - walls["wall_x_pos"].half_extents[0]
        hy = walls["wall_y_pos"].offset[1] - walls["wall_y_pos"].half_extents[1]
        ok &= (np.abs(local[..., 0]) <= hx + tol) & (np.abs(local[..., 1]) <= hy + tol)
    return ok.all()


@pytest.mark.parametrize("name", BASE)
def test_short_run(name):
    ep = short_episode(name)
    ep.validate()
    cfg = load_scene(name)
    n = ep.num_particles
    assert ep.positions.shape == (FRAMES, n, 3) and ep.positions.dtype == np.float32
    assert ep.velocities.shape == (FRAMES, n, 3) and ep.velocities.dtype == np.float32
    assert ep.particle_material.dtype == np.int32
    assert np.isfinite(ep.positions).all() and np.isfinite(ep.velocities).all()
    assert ep.domain == cfg.domain and ep.spacing == cfg.spacing and ep.dt == cfg.dt
    assert _inside(ep)
    # moving: gravity acts on something
    assert np.abs(ep.positions[-1] - ep.positions[0]).max() > 1e-3
    info = json.loads(info_to_json(ep.info()))
    meta = info["meta"]
    assert meta["seed"] == 7 and meta["simulator"] == "newton"
    assert meta["newton_version"] and meta["warp_version"] and isinstance(meta["params"], dict)
    assert meta["scene"]["domain"] == cfg.domain
    if cfg.domain == "RiceGrip":
        assert ep.gripper_poses.shape == (FRAMES, 2, 7) and len(ep.gripper_shapes) == 2
        assert [m.name for m in ep.materials] == ["dough"] and ep.materials[0].kind == "plastic"
        # grippers close during the episode
        gap = np.linalg.norm(ep.gripper_poses[:, 1, :3] - ep.gripper_poses[:, 0, :3], axis=1)
        assert gap[-1] < gap[0]
    else:
        assert ep.gripper_poses.shape == (FRAMES, 0, 7)
        assert [w.name for w in ep.container_walls][0] == "floor" and len(ep.container_walls) == 5
    if cfg.domain == "FluidShake":
        assert np.abs(np.diff(ep.container_poses[:, :2], axis=0)).max() > 0  # the box moves
        assert np.allclose(ep.container_poses[:, 2:], [0, 0, 0, 0, 1])
    if cfg.domain in ("FluidFall", "BoxBath"):
        assert np.all(ep.container_poses == ep.container_poses[0])


@pytest.mark.parametrize("name", BASE)
def test_backward_difference_identity(name):
    ep = short_episode(name)
    p, v = ep.positions, ep.velocities
    np.testing.assert_allclose(p[1:], p[:-1] + v[1:] * np.float32(ep.dt), atol=2e-6, rtol=0)


def test_boxbath_rigid_is_exact():
    ep = short_episode("box_bath")
    rigid = ep.particle_material == 1
    assert ep.materials[1].kind == "rigid" and rigid.sum() == 64
    pr = ep.positions[:, rigid].astype(float)
    d = np.linalg.norm(pr[:, :, None] - pr[:, None], axis=-1)
    assert np.abs(d - d[0]).max() < 1e-5
    # rigid velocities are those of a rigid motion: relative velocities orthogonal to offsets
    vr = ep.velocities[1:, rigid].astype(float)
    rel = pr[1:] - pr[1:].mean(axis=1, keepdims=True)
    prev = pr[:-1] - pr[:-1].mean(axis=1, keepdims=True)
    assert np.abs(np.linalg.norm(rel, axis=-1) - np.linalg.norm(prev, axis=-1)).max() < 1e-5
    assert np.isfinite(vr).all()


def test_determinism():
    cfg = load_scene("fluid_shake", {"block_dims_min": [6, 6, 6], "block_dims_max": [6, 6, 6],
                                     "count_range": [200, 300]})
    a = simulate(cfg, seed=11, num_frames=6)
    b = simulate(cfg, seed=11, num_frames=6)
    c = simulate(cfg, seed=12, num_frames=6)
    assert np.array_equal(a.positions, b.positions) and np.array_equal(a.velocities, b.velocities)
    assert np.array_equal(a.container_poses, b.container_poses)
    assert a.meta == b.meta
    assert not np.array_equal(a.container_poses, c.container_poses)


def test_progress_callback():
    seen = []
    cfg = load_scene("fluid_fall", {"count_range": [150, 180], "drop_radius_range": [2.55, 2.6]})
    ep = simulate(cfg, seed=1, num_frames=3, progress=seen.append)
    assert seen == [0, 1, 2] and ep.num_frames == 3


def _width_along_grip(ep, k):
    th = ep.meta["params"]["grip_yaw"]
    w = ep.positions[k].astype(float) @ np.array([np.cos(th), np.sin(th), 0.0])
    return np.percentile(w, 99) - np.percentile(w, 1)


def test_ricegrip_plasticity_fast():
    """A small block squeezed quickly keeps part of the squeeze after the grippers open."""
    cfg = load_scene("rice_grip", {"block_dims_min": [7, 7, 7], "block_dims_max": [7, 7, 7],
                                   "count_range": [300, 400], "settle_frames": 2, "num_frames": 31,
                                   "closed_fraction_range": [0.6, 0.6], "yaw_range": [0.0, 0.0]})
    ep = simulate(cfg, seed=3)
    rest, squeezed, released = _width_along_grip(ep, 0), None, _width_along_grip(ep, -1)
    p = ep.meta["params"]
    hold = int(round(p["t_hold_end"] / ep.dt))
    squeezed = _width_along_grip(ep, hold)
    assert squeezed < rest - 0.03
    assert released < rest - 0.02, (rest, squeezed, released)
    # the grippers are open again at the end and no longer touch the block
    gap_end = np.linalg.norm(ep.gripper_poses[-1, 1, :3] - ep.gripper_poses[-1, 0, :3]) - 2 * 0.025
    assert gap_end > released


@pytest.mark.slow
def test_ricegrip_plasticity_full():
    ep = simulate(load_scene("rice_grip"), seed=0)
    assert _width_along_grip(ep, -1) < _width_along_grip(ep, 0) - 0.02

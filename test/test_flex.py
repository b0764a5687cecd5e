"""The FleX recipe of docs/flex.md end to end on small synthetic DPI-Net-style episodes
the test writes itself: h5 frames -> scripts/flex_to_bags.py -> bag2data --scene ->
train -> evaluate; and the converter's other domains and errors."""
from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from tie_ros.data.dataset import load_dataset

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "scripts" / "flex_to_bags.py"
SPACING, DT = 0.05, 1 / 60
# BoxBath-like container: floor y = 0, x in [0, 1.25], z in [0, 0.4] (FleX planes n.x + w >= 0)
PLANES = [[0, 1, 0, 0], [1, 0, 0, 0], [-1, 0, 0, 1.25], [0, 0, 1, 0], [0, 0, -1, 0.4]]


def flex():
    spec = importlib.util.spec_from_file_location("flex_to_bags", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def write_frames(folder: Path, frames: list[dict]) -> None:
    folder.mkdir(parents=True)
    for t, data in enumerate(frames):
        with h5py.File(folder / f"{t}.h5", "w") as h5:
            for key, value in data.items():
                h5.create_dataset(key, data=value)


def box_bath_episode(folder: Path, seed: int, frames: int = 8) -> np.ndarray:
    """A 64-particle cube falling (y up) beside 120 water particles running in -x, as
    DPI-Net stores BoxBath: rigid particles first, `clusters` counting them."""
    rng = np.random.default_rng(seed)
    g = np.arange(4) * SPACING
    cube = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3) + [0.1, 0.25, 0.1]
    w = np.stack(np.meshgrid(np.arange(8), np.arange(3), np.arange(5), indexing="ij"), -1).reshape(-1, 3)
    start = np.concatenate([cube, w * SPACING + [0.5, 0.025, 0.05]]).astype(np.float64)
    positions = []
    for t in range(frames):
        p = start.copy()
        p[:64, 1] -= 0.5 * 9.81 * (t * DT) ** 2
        p[64:, 0] -= 0.2 * t * DT * (1 + 0.1 * seed)
        p[64:] += rng.normal(0, 0.001, p[64:].shape) * t
        positions.append(p)
    positions = np.asarray(positions, dtype=np.float32)
    velocities = np.concatenate([np.zeros_like(positions[:1]), np.diff(positions, axis=0) / DT])
    write_frames(folder, [{"positions": positions[t], "velocities": velocities[t],
                           "clusters": np.zeros((1, 1, 1, 64), np.int32)} for t in range(frames)])
    return positions


@pytest.fixture(scope="module")
def flex_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("flex") / "data_BoxBath"
    truth = {}
    for split, seeds in (("train", [0, 1]), ("valid", [2]), ("test", [3])):
        for s in seeds:
            truth[s] = box_bath_episode(root / split / str(s), s)
    with h5py.File(root / "walls.h5", "w") as h5:
        h5.create_dataset("planes", data=np.asarray(PLANES, np.float32))
    return root, truth


def run(*args, timeout=120):
    proc = subprocess.run([sys.executable, *map(str, args)], cwd=REPO, capture_output=True, text=True, timeout=timeout)
    assert "Traceback" not in proc.stderr, proc.stderr
    return proc


def test_recipe_end_to_end(flex_root, tmp_path):
    root, truth = flex_root
    bags = tmp_path / "bags"
    proc = run(SCRIPT, root, "--domain", "BoxBath", "-o", bags, "--spacing", SPACING)
    assert proc.returncode == 0, proc.stderr
    assert sorted(p.name for p in (bags / "train").iterdir()) == ["boxbath_0", "boxbath_1"]
    scene = bags / "scene.yaml"
    data = tmp_path / "data"
    proc = run("-m", "tie_ros.data.bag2data", bags, "--split-by-folder", "--scene", scene, "-o", data, "--no-progress")
    assert proc.returncode == 0, proc.stderr
    ds = load_dataset(data)
    assert [(m.name, m.kind) for m in ds.materials] == [("water", "fluid"), ("rigid", "rigid")]
    assert (ds.split("train"), ds.split("test")) == (["boxbath_0", "boxbath_1"], ["boxbath_3"])
    ep = ds.episode("boxbath_3")
    assert ep.spacing == SPACING and ep.dt == pytest.approx(DT) and len(ep.container_walls) == 5
    np.testing.assert_array_equal(ep.particle_material[:64], 1)
    np.testing.assert_array_equal(ep.particle_material[64:], 0)
    # y up -> z up: FleX (x, y, z) is ROS (x, -z, y); the floor is z = 0, walls outside the particles
    np.testing.assert_allclose(ep.positions, np.stack([truth[3][..., 0], -truth[3][..., 2], truth[3][..., 1]], -1),
                               atol=1e-6)
    floor = next(w for w in ep.container_walls if w.name == "floor")
    assert floor.offset[2] + floor.half_extents[2] == pytest.approx(0.0, abs=1e-9)
    assert ep.positions[..., 2].min() > 0
    # the shipped BoxBath checkpoint: the materials match now, the spacing does not, with numbers
    proc = run("-m", "tie_ros.tools.evaluate", "-c", "box_bath_tie_plus", data, "--split", "test", "-o", tmp_path / "e0",
               "--pictures", "0")
    assert proc.returncode == 2
    assert "particle spacing 0.05 m is 2x checkpoint box_bath_tie_plus.pt's 0.025 m" in proc.stderr
    # train a few steps on it, evaluate the result
    proc = run("-m", "tie_ros.tools.train", "--config", "config/models/tie_plus_small.yaml", "--data", data,
               f"out={tmp_path / 'runs' / 'flex'}", "max_steps=3", "epochs=1", "valid_rollouts=1",
               "valid_rollout_steps=5", "model.hidden=16", "model.heads=2", "model.blocks=1", "model.ffn=16")
    assert proc.returncode == 0, proc.stderr
    ckpt = tmp_path / "runs" / "flex" / "last.pt"
    proc = run("-m", "tie_ros.tools.evaluate", "-c", ckpt, data, "--split", "test", "-o", tmp_path / "eval",
               "--pictures", "0")
    assert proc.returncode == 0, proc.stderr
    row, = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    assert row["episode"] == "data/boxbath_3" and row["frames"] == 8 and np.isfinite(row["position_m3se"])


def test_shape_domains(tmp_path):
    """FluidShake (5 moving walls) and RiceGrip (2 grippers, 6-wide rows): shape rows are
    taken off the particles and become kinematic boxes with their poses."""
    module = flex()
    rng = np.random.default_rng(0)
    for domain, width, shapes, params in (("FluidShake", 3, 5, [0, 0, 0, 10, 15, 3, 0.8, 0.2]),
                                          ("RiceGrip", 6, 2, [9, 9, 9, 0.5, 0.1, 0.2])):
        n = 40
        frames = []
        for t in range(4):
            grid = np.stack(np.meshgrid(*[np.arange(4)] * 2, np.arange(3), indexing="ij"), -1).reshape(-1, 3)[:n]
            p = np.zeros((n + shapes, width), np.float32)
            p[:n, -3:] = grid * SPACING + [0.1 * t, 0.03, 0.0] + rng.normal(0, 1e-3, (n, 3))
            p[n:, :3] = [[0.1 * t, 0.5 + k, 0.0] for k in range(shapes)]
            frames.append({"positions": p, "velocities": np.full_like(p, 0.1 * 60),
                           "shape_quats": np.tile([0, 0, 0, 1], (shapes, 1)).astype(np.float32),
                           "scene_params": np.asarray(params, np.float32)})
        write_frames(tmp_path / domain / "0", frames)
        out = tmp_path / f"bags_{domain}"
        assert module.main([str(tmp_path / domain), "--domain", domain, "-o", str(out)]) == 0
        data = tmp_path / f"data_{domain}"
        from tie_ros.data import bag2data
        assert bag2data.main([str(out), "--scene", str(out / "scene.yaml"), "-o", str(data), "--no-progress"]) == 0
        ep = load_dataset(data).episode(f"{domain.lower()}_0")
        assert ep.num_particles == n and ep.gripper_poses.shape == (4, shapes, 7)
        # shape k's centre (0.1 t, 0.5 + k, 0) in FleX is (0.1 t, 0, 0.5 + k) in ROS
        np.testing.assert_allclose(ep.gripper_poses[2, 1, :3], [0.2, 0.0, 1.5], atol=1e-6)
        assert ep.spacing == pytest.approx(SPACING, rel=0.1)
        if domain == "FluidShake":
            assert [g.name for g in ep.gripper_shapes][:2] == ["floor", "wall_left"]
            assert ep.gripper_shapes[0].half_extents == pytest.approx([0.4, 0.1, 0.0125])   # dis_x/2, dis_z/2, border/2
        else:
            assert ep.gripper_shapes[0].half_extents == pytest.approx([0.15, 0.15, 0.8])
            assert [m.kind for m in ep.materials] == ["plastic"]


def test_converter_errors(tmp_path, capsys):
    module = flex()
    assert module.main([str(tmp_path / "nothing"), "--domain", "BoxBath", "-o", str(tmp_path / "o")]) == 1
    assert "no such folder" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert module.main([str(tmp_path / "empty"), "--domain", "BoxBath", "-o", str(tmp_path / "o")]) == 1
    assert "no episode folder" in capsys.readouterr().err
    write_frames(tmp_path / "gap" / "0", [{"positions": np.zeros((3, 3)), "velocities": np.zeros((3, 3))}] * 2)
    (tmp_path / "gap" / "0" / "1.h5").rename(tmp_path / "gap" / "0" / "2.h5")
    assert module.main([str(tmp_path / "gap"), "--domain", "FluidFall", "-o", str(tmp_path / "o")]) == 1
    assert "without gaps" in capsys.readouterr().err
    write_frames(tmp_path / "rice" / "0", [{"positions": np.zeros((3, 3)), "velocities": np.zeros((3, 3))}] * 2)
    assert module.main([str(tmp_path / "rice"), "--domain", "RiceGrip", "-o", str(tmp_path / "o")]) == 1
    assert "need 'shape_quats'; is --domain right?" in capsys.readouterr().err

"""bag2data CLI end to end, and the dataset reader."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import make_episode

from tie_ros.data import bag2data
from tie_ros.data.bags import write_episode_bag
from tie_ros.data.dataset import FORMAT_VERSION, DatasetError, assign_splits, load_dataset
from tie_ros.core.episode import Material

REPO = Path(__file__).resolve().parents[1]
ARRAYS = ("positions", "velocities", "container_poses", "gripper_poses", "particle_material")


@pytest.fixture
def bags(tmp_path):
    """4 good bags in a folder, plus their episodes by name."""
    folder = tmp_path / "bags"
    folder.mkdir()
    episodes = {}
    for i in range(4):
        ep = make_episode(frames=5 + i, particles=30 + 3 * i, seed=i)
        ep.meta["radius"] = 0.045
        write_episode_bag(ep, folder / f"ep{i}")
        episodes[f"ep{i}"] = ep
    return folder, episodes


def leftovers(parent: Path):
    return [p.name for p in parent.iterdir() if ".tmp-" in p.name or ".old-" in p.name]


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "tie_ros.data.bag2data", *map(str, args)], cwd=REPO,
                          capture_output=True, text=True, timeout=120)


def test_help(capsys):
    assert bag2data.main(["--help"]) == 0
    out = capsys.readouterr().out
    assert "usage: bag2data" in out and "--split" in out and "exit codes" in out
    proc = run_cli("--help")
    assert proc.returncode == 0 and "--gt-topic" in proc.stdout and "Traceback" not in proc.stderr


def test_usage_errors(tmp_path, capsys):
    assert bag2data.main([str(tmp_path)]) == 1  # no -o
    assert "required" in capsys.readouterr().err
    assert bag2data.main([str(tmp_path), "-o", str(tmp_path / "ds"), "--split", "1", "-1", "0"]) == 1
    assert not (tmp_path / "ds").exists()


def test_subprocess_conversion_round_trip(tmp_path, bags):
    folder, episodes = bags
    out = tmp_path / "ds"
    proc = run_cli(folder, "-o", out, "--seed", "3")
    assert proc.returncode == 0, proc.stderr
    assert "frames/s" in proc.stdout and "Traceback" not in proc.stderr
    ds = load_dataset(out)
    assert sorted(ds.names) == sorted(episodes) and len(ds) == 4
    assert [(m.name, m.kind) for m in ds.materials] == [("dough", "plastic"), ("water", "fluid")]
    assert ds.dt == episodes["ep0"].dt and ds.info["spacing"] == 0.025 and ds.info["radius"] == 0.045
    assert sorted(ds.split("train") + ds.split("valid") + ds.split("test")) == sorted(episodes)
    for name, ep in episodes.items():
        back = ds.episode(name)
        for key in ARRAYS:
            a, b = getattr(ep, key), getattr(back, key)
            assert a.dtype == b.dtype
            np.testing.assert_array_equal(a, b, err_msg=key)
        assert back.container_walls == ep.container_walls and back.gripper_shapes == ep.gripper_shapes
        assert back.meta == ep.meta and back.info() == ep.info()
        entry = ds.entry(name)
        assert entry["source"] == str(folder / name) and len(entry["source_sha256"]) == 64
        assert entry["frames"] == ep.num_frames and entry["particles"] == ep.num_particles
    # statistics over the train split
    train = [episodes[n] for n in ds.split("train")]
    pos = np.concatenate([e.positions.reshape(-1, 3) for e in train]).astype(np.float64)
    vel = np.concatenate([e.velocities.reshape(-1, 3) for e in train]).astype(np.float64)
    acc = np.concatenate([(np.diff(e.velocities.astype(np.float64), axis=0) / e.dt).reshape(-1, 3) for e in train])
    for key, values in (("position", pos), ("velocity", vel), ("acceleration", acc)):
        np.testing.assert_allclose(ds.stats[f"{key}_mean"], values.mean(axis=0), rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(ds.stats[f"{key}_std"], values.std(axis=0), rtol=1e-7)
    assert set(ds.stats) == {f"{k}_{s}" for k in ("position", "velocity", "acceleration") for s in ("mean", "std")}
    assert leftovers(tmp_path) == []


def test_mixed_good_and_bad(tmp_path, bags):
    folder, episodes = bags
    (folder / "junk.mcap").write_bytes(b"not an mcap at all")
    broken = write_episode_bag(make_episode(seed=9), folder / "broken")
    (broken / "metadata.yaml").unlink()
    other = make_episode(seed=7)
    other.materials = [Material("sand", "plastic"), Material("water", "fluid")]
    write_episode_bag(other, folder / "zz_other_materials")
    out = tmp_path / "ds"
    proc = run_cli(folder, tmp_path / "missing_bag", "-o", out)
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr and "Traceback" not in proc.stdout
    lines = proc.stderr.splitlines()
    for bad, why in ((folder / "junk.mcap", "truncated or corrupt"), (broken, "no metadata.yaml"),
                     (folder / "zz_other_materials", "materials"), (tmp_path / "missing_bag", "no such file")):
        hits = [line for line in lines if line.startswith(f"{bad}: ")]
        assert len(hits) == 1 and why in hits[0], (bad, lines)
    assert sorted(load_dataset(out).names) == sorted(episodes)
    assert leftovers(tmp_path) == []


def test_all_bad_writes_nothing(tmp_path, capsys):
    (tmp_path / "junk.mcap").write_bytes(b"x")
    out = tmp_path / "ds"
    assert bag2data.main([str(tmp_path / "junk.mcap"), "-o", str(out), "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert "junk.mcap: cannot read the bag" in err and "nothing written" in err
    assert not out.exists() and leftovers(tmp_path) == []


def test_refuses_overwrite_without_force(tmp_path, bags, capsys):
    folder, episodes = bags
    out = tmp_path / "ds"
    assert bag2data.main([str(folder / "ep0"), "-o", str(out), "--no-progress"]) == 0
    before = (out / "dataset.json").read_text()
    assert bag2data.main([str(folder), "-o", str(out), "--no-progress"]) == 1
    assert "pass --force" in capsys.readouterr().err
    assert (out / "dataset.json").read_text() == before
    assert bag2data.main([str(folder), "-o", str(out), "--force", "--no-progress"]) == 0
    assert len(load_dataset(out)) == 4
    assert leftovers(tmp_path) == []
    # --force never replaces a folder that is not a dataset
    precious = tmp_path / "precious"
    precious.mkdir()
    (precious / "notes.txt").write_text("keep me")
    assert bag2data.main([str(folder), "-o", str(precious), "--force", "--no-progress"]) == 1
    assert (precious / "notes.txt").read_text() == "keep me"


def test_glob_input_and_split_reproducible(tmp_path, bags):
    folder, episodes = bags
    splits = []
    for i, seed in enumerate((5, 5)):
        out = tmp_path / f"ds{i}"
        assert bag2data.main([str(folder / "ep*"), "-o", str(out), "--seed", str(seed), "--no-progress",
                              "--split", "0.5", "0.25", "0.25"]) == 0
        ds = load_dataset(out)
        splits.append({s: ds.split(s) for s in ("train", "valid", "test")})
    assert splits[0] == splits[1]
    assert [len(splits[0][s]) for s in ("train", "valid", "test")] == [2, 1, 1]


def test_assign_splits():
    names = [f"e{i:02d}" for i in range(20)]
    a = assign_splits(names, (0.8, 0.1, 0.1), seed=0)
    assert a == assign_splits(list(reversed(names)), (0.8, 0.1, 0.1), seed=0)  # order of inputs does not matter
    assert sorted(a.values()).count("train") == 16 and list(a.values()).count("test") == 2
    assert any(assign_splits(names, (0.8, 0.1, 0.1), seed=s) != a for s in range(1, 4))
    assert list(assign_splits(["only"], (0.1, 0.5, 0.5)).values()) == ["train"]   # a train share: one at least
    assert set(assign_splits(names[:4], (0.0, 1.0, 0.0)).values()) == {"valid"}    # no train share: none
    assert list(assign_splits(names[:3], (0, 0, 1)).values()) == ["test"] * 3
    with pytest.raises(ValueError):
        assign_splits(names, (1, -1, 0))


def test_split_by_folder_keeps_the_users_splits(tmp_path):
    root = tmp_path / "mine"
    for split, seeds in (("train", [0, 1]), ("valid", [2]), ("test", [3])):
        (root / split).mkdir(parents=True)
        for i in seeds:
            write_episode_bag(make_episode(frames=5, particles=30, seed=i), root / split / f"ep{i}")
    out = tmp_path / "ds"
    assert bag2data.main([str(root), "-o", str(out), "--split-by-folder", "--no-progress"]) == 0
    ds = load_dataset(out)
    assert (ds.split("train"), ds.split("valid"), ds.split("test")) == (["ep0", "ep1"], ["ep2"], ["ep3"])
    assert ds.meta["split_by_folder"] and ds.meta["stats_info"]["episodes"] == 2   # statistics from train only
    write_episode_bag(make_episode(frames=5, particles=30, seed=4), root / "loose")
    err = tmp_path / "err"
    assert bag2data.main([str(root), "-o", str(err), "--split-by-folder", "--no-progress"]) == 2
    assert load_dataset(err).meta["episodes"].keys() == {"ep0", "ep1", "ep2", "ep3"}


def test_interrupted_run_leaves_nothing(tmp_path, bags, monkeypatch):
    from tie_ros.data import dataset as dataset_mod
    folder, _ = bags
    calls = []
    real = dataset_mod.save_episode

    def flaky(episode, path):
        calls.append(path)
        if len(calls) == 2:
            raise KeyboardInterrupt
        real(episode, path)
    monkeypatch.setattr(dataset_mod, "save_episode", flaky)
    out = tmp_path / "ds"
    assert bag2data.main([str(folder), "-o", str(out), "--no-progress"]) == 130
    assert not out.exists() and leftovers(tmp_path) == []


def test_dataset_errors(tmp_path, bags):
    folder, _ = bags
    with pytest.raises(DatasetError, match="no such dataset"):
        load_dataset(tmp_path / "nothing")
    with pytest.raises(DatasetError, match="no dataset.json"):
        load_dataset(folder)
    out = tmp_path / "ds"
    assert bag2data.main([str(folder), "-o", str(out), "--no-progress"]) == 0
    index = out / "dataset.json"
    meta = json.loads(index.read_text())
    with pytest.raises(DatasetError, match="no split"):
        load_dataset(out).split("training")
    with pytest.raises(DatasetError, match="no episode"):
        load_dataset(out).episode("nope")
    (out / "episodes" / "ep1.npz").write_bytes(b"PK\x03\x04 broken")
    with pytest.raises(DatasetError, match="corrupt") as info:
        load_dataset(out).episode("ep1")
    assert "\n" not in str(info.value)
    (out / "episodes" / "ep2.npz").unlink()
    with pytest.raises(DatasetError, match="missing"):
        load_dataset(out)
    index.write_text(json.dumps(dict(meta, format_version=FORMAT_VERSION + 1)))
    with pytest.raises(DatasetError, match="format version"):
        load_dataset(out)
    index.write_text("{not json")
    with pytest.raises(DatasetError, match="corrupt dataset index"):
        load_dataset(out)

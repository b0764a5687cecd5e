"""The recording path with the real teacher: record_scenes -> rosbag2 MCAP -> bag2data
gives back exactly what the simulator produced; the shipped sample bags are valid."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tie_ros.data import bag2data, record, scenes
from tie_ros.data.bags import read_episode
from tie_ros.data.dataset import load_dataset

REPO = Path(__file__).resolve().parents[1]
SHIPPED = sorted(p for p in (REPO / "bags").iterdir() if (p / "metadata.yaml").is_file())
BASE_DOMAINS = {"fluid_fall": "FluidFall", "fluid_shake": "FluidShake", "rice_grip": "RiceGrip",
                "box_bath": "BoxBath"}


def test_record_then_bag2data_round_trip_equals_the_simulator(tmp_path):
    frames, seed = 6, 7
    assert record.main(["fluid_fall", "-o", str(tmp_path / "bags"), "--seed", str(seed),
                        "--frames", str(frames)]) == 0
    assert bag2data.main([str(tmp_path / "bags"), "-o", str(tmp_path / "data"), "--no-progress",
                          "--split", "1", "0", "0"]) == 0
    dataset = load_dataset(tmp_path / "data")
    (name,) = dataset.split("train")
    stored = dataset.episode(name)
    direct = scenes.simulate(scenes.load_scene("fluid_fall"), seed=seed, num_frames=frames)
    for field in ("positions", "velocities", "particle_material", "container_poses", "gripper_poses"):
        assert np.array_equal(getattr(stored, field), getattr(direct, field)), field
    assert stored.info() == direct.info()


def test_record_refuses_to_overwrite_and_reports_bad_scene(tmp_path, capsys):
    out = tmp_path / "bags"
    assert record.main(["fluid_fall", "-o", str(out), "--frames", "3"]) == 0
    before = (out / "fluid_fall_00000" / "metadata.yaml").stat().st_mtime_ns
    assert record.main(["fluid_fall", "-o", str(out), "--frames", "3"]) == 0
    assert "exists, skipped" in capsys.readouterr().err
    assert (out / "fluid_fall_00000" / "metadata.yaml").stat().st_mtime_ns == before
    assert record.main(["no_such_scene", "-o", str(out)]) == 2


def test_every_base_domain_and_variant_is_shipped_and_small():
    names = {p.name for p in SHIPPED}
    assert set(BASE_DOMAINS) <= names
    assert {"fluid_shake_large", "rice_grip_large", "box_bath_lfluid", "box_bath_lcube", "box_bath_ball",
            "box_bath_nonconvex"} <= names
    total = sum(f.stat().st_size for p in SHIPPED for f in p.rglob("*") if f.is_file())
    assert total < 25e6, f"shipped bags take {total / 1e6:.1f} MB"


@pytest.mark.parametrize("bag", SHIPPED, ids=lambda p: p.name)
def test_shipped_bag_passes_pymcap_doctor_and_reads_back(bag):
    (mcap,) = bag.glob("*.mcap")
    proc = subprocess.run([str(Path(sys.executable).parent / "pymcap-cli"), "doctor", "--format", "jsonl",
                           str(mcap)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout[-1000:] + proc.stderr[-1000:]
    summary = [json.loads(line) for line in proc.stdout.splitlines() if line.startswith("{")][-1]
    assert summary["errors"] == 0 and summary["warnings"] == 0
    episode, report = read_episode(bag)
    assert report.clean, report.summary()
    if bag.name in BASE_DOMAINS:
        assert episode.domain == BASE_DOMAINS[bag.name]
        assert episode.num_frames == scenes.load_scene(bag.name).num_frames
    assert episode.meta["seed"] == 9000  # held out: training sets use other seeds


def _payloads(bag: Path) -> list[tuple[str, int, bytes]]:
    from rosbags.rosbag2 import Reader
    with Reader(bag) as reader:
        return [(c.topic, t, raw) for c, t, raw in reader.messages()]


def test_same_seed_gives_byte_identical_payloads(tmp_path):
    for run in ("a", "b"):
        assert record.main(["rice_grip", "-o", str(tmp_path / run), "--seed", "3", "--frames", "4"]) == 0
    a, b = (_payloads(tmp_path / run / "rice_grip_00003") for run in ("a", "b"))
    assert len(a) == len(b) > 0 and a == b

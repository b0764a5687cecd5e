"""README claims that had no test, checked on the real components: `precision: auto`
against this CPU's flags and bf16 against fp32 on a shipped bag (real shipped model),
checkpoint format errors as one-line CheckpointErrors, `benchmark models` and
`benchmark precision` end to end, and record_scenes' seeds (the real teacher, real
bags).  The preview-worker claims are in test_preview_worker_lifecycle.py."""
from __future__ import annotations

import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from ros_helpers import save_test_checkpoint, small_scene
from tie_ros.sim import checkpoint
from tie_ros.sim.checkpoint import Checkpoint, CheckpointError, RuntimeOptions

REPO = Path(__file__).resolve().parents[1]
torch.set_num_threads(1)
# what torch.cpu's detectors (and so checkpoint.native_bf16) look for
NATIVE_BF16_FLAGS = {"avx512_bf16", "amx_bf16", "amx_tile"}


@pytest.fixture(scope="module")
def scene():
    return small_scene(particles=60)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory, scene) -> Path:
    return save_test_checkpoint(tmp_path_factory.mktemp("claims") / "tiny.pt", scene, radius=0.04)


@pytest.fixture(scope="module")
def scene_bag(tmp_path_factory, scene) -> str:
    from tie_ros.data.bags import write_episode_bag
    return str(write_episode_bag(scene, tmp_path_factory.mktemp("claims_bag") / "scene_bag"))


def cpu_flags() -> set[str]:
    """The CPU's feature flags as the kernel reports them (x86 /proc/cpuinfo `flags`)."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        pytest.skip("no /proc/cpuinfo")
    for line in text.splitlines():
        if line.startswith("flags"):
            return set(line.split(":", 1)[1].split())
    pytest.skip("/proc/cpuinfo has no x86 flags line")


# ---------------------------------------------------------------- precision: auto

def test_precision_auto_is_bf16_exactly_on_cpus_with_native_bf16(tiny, scene):
    """Checked against the flags read here, not through torch: on this CPU, whichever
    branch it has; test below covers the other one."""
    from tie_ros.runtime.twin_build import twin_from_episode
    native = bool(cpu_flags() & NATIVE_BF16_FLAGS)
    expected = "bf16" if native else "fp32"
    assert checkpoint.native_bf16() is native
    assert checkpoint.resolve_precision("auto") == expected
    ckpt = Checkpoint.load(tiny)
    assert ckpt.build_model(RuntimeOptions(precision="auto")).bf16 is native
    assert RuntimeOptions(precision="auto").resolved().precision == expected
    twin = twin_from_episode(ckpt, scene, options=RuntimeOptions(precision="auto"))   # the node's default
    assert twin.status(0.0)["precision"] == expected
    assert checkpoint.resolve_precision("auto", "cuda") == "fp32"     # native_bf16 is about CPUs
    assert [checkpoint.resolve_precision(p) for p in ("fp32", "bf16")] == ["fp32", "bf16"]


@pytest.mark.parametrize("native", [True, False], ids=["native", "not_native"])
def test_precision_auto_takes_both_branches(tiny, monkeypatch, native):
    """Both branches on any CPU: torch's own detectors, which native_bf16 asks, told
    what a CPU with (or without) AMX / AVX512-BF16 says."""
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: native, raising=False)
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: native, raising=False)
    assert checkpoint.native_bf16() is native
    assert checkpoint.resolve_precision("auto") == ("bf16" if native else "fp32")
    assert Checkpoint.load(tiny).build_model(RuntimeOptions(precision="auto")).bf16 is native


def test_bf16_rollout_stays_close_to_fp32_on_a_shipped_bag():
    """Shipped fluid_fall model on the shipped fluid_fall bag, 60 steps: bf16 GEMMs change
    the rollout (they are in use) but not its error (docs/precision.md: within a few %)."""
    from tie_ros.core.metrics import m3se
    from tie_ros.sim.rollout import rollout
    from tie_ros.runtime.twin_build import episode_for_scene
    ckpt = Checkpoint.load("fluid_fall_tie_plus")
    episode, _ = episode_for_scene("fluid_fall")
    pred, error = {}, {}
    for precision in ("fp32", "bf16"):
        sim = ckpt.simulator(episode.container_walls, episode.gripper_shapes, RuntimeOptions(precision=precision))
        assert sim.model.bf16 is (precision == "bf16")
        pred[precision], _ = rollout(sim, episode, steps=60)
        truth = episode.positions[:len(pred[precision])]
        error[precision] = float(m3se(pred[precision][1:], truth[1:], episode.particle_material))
    assert len(pred["fp32"]) == 61 and np.isfinite(pred["bf16"]).all()
    gap = float(np.linalg.norm(pred["fp32"] - pred["bf16"], axis=-1).max())
    assert gap > 0, "bf16 gave the fp32 rollout bit for bit: its GEMMs did not run in bfloat16"
    assert abs(error["bf16"] - error["fp32"]) <= 0.1 * error["fp32"], error
    assert gap < 0.5 * episode.spacing, f"bf16 drifted {gap:.4f} m from fp32 in 60 steps (spacing {episode.spacing} m)"


# ---------------------------------------------------------------- checkpoint format errors

def saved(path: Path, payload) -> Path:
    torch.save(payload, path)
    return path


def raw(tiny: Path) -> dict:
    return torch.load(tiny, map_location="cpu", weights_only=True)


def broken(kind: str, tiny: Path, folder: Path) -> tuple[str, str]:
    """(what to load, a regex the error must match) for one kind of broken checkpoint."""
    path = folder / f"{kind}.pt"
    if kind == "not_a_checkpoint":
        path.write_bytes(b"this is not a checkpoint\n" * 10)
        return str(path), r"not readable"
    if kind == "not_a_dict":
        return str(saved(path, [1, 2, 3])), r"is not a tie_ros checkpoint"
    if kind == "wrong_format":
        return str(saved(path, dict(raw(tiny), format="someone_else.checkpoint"))), r"is not a tie_ros checkpoint"
    if kind == "wrong_format_version":
        return str(saved(path, dict(raw(tiny), format_version=checkpoint.FORMAT_VERSION + 1))), \
            rf"format version {checkpoint.FORMAT_VERSION + 1}, this tie_ros reads version {checkpoint.FORMAT_VERSION}"
    if kind == "state_dict_mismatch":
        payload = raw(tiny)
        name = next(k for k, v in payload["state_dict"].items() if v.ndim == 2)
        payload["state_dict"][name] = torch.zeros(payload["state_dict"][name].shape[0] + 1,
                                                  payload["state_dict"][name].shape[1])
        return str(saved(path, payload)), rf"does not match its model config: .*{re.escape(name)}"
    if kind == "missing_weight":
        payload = raw(tiny)
        name = sorted(payload["state_dict"])[0]
        del payload["state_dict"][name]
        return str(saved(path, payload)), rf"does not match its model config: .*{re.escape(name)}"
    if kind == "unknown_model_config_key":
        payload = raw(tiny)
        payload["model_config"]["hiden"] = 64
        return str(saved(path, payload)), r"unknown config key 'hiden' for ModelConfig"
    if kind == "missing_name":
        return "no_such_model", r"no checkpoint named 'no_such_model'; shipped ones: .*rice_grip_tie_plus"
    if kind == "missing_file":
        return str(path), r"checkpoint file not found"
    raise AssertionError(kind)


@pytest.mark.parametrize("kind", ["not_a_checkpoint", "not_a_dict", "wrong_format", "wrong_format_version",
                                  "state_dict_mismatch", "missing_weight", "unknown_model_config_key",
                                  "missing_name", "missing_file"])
def test_checkpoint_format_errors_are_one_line_and_name_the_problem(kind, tiny, scene_bag, tmp_path):
    target, expected = broken(kind, tiny, tmp_path)
    with pytest.raises(CheckpointError) as info:
        Checkpoint.load(target).build_model()      # load (resolve, parse) or build: whichever finds it
    text = str(info.value)
    assert "\n" not in text, f"more than one line:\n{text}"
    assert re.search(expected, text), text
    assert target in text                               # which file (or name) it is about
    # the way the node and the tools load a model reports it the same way
    from tie_ros.runtime.twin_build import build_twin
    with pytest.raises(CheckpointError, match=expected):
        build_twin(target, scene_bag)


# ---------------------------------------------------------------- benchmarks

def benchmark(*args: str, timeout: float = 300) -> str:
    proc = subprocess.run([sys.executable, "-m", "tie_ros.tools.benchmark", *args], capture_output=True, text=True,
                          cwd=REPO, timeout=timeout)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
    return proc.stdout


def numbers(text: str) -> list[float]:
    return [float(x) for x in re.findall(r"-?\d+(?:\.\d+)?(?:e-?\d+)?", text)]


def test_benchmark_models_runs_and_prints_the_models_side_by_side():
    from tie_ros.tools.bench_models import configs
    out = benchmark("models", "--", "--threads", "1", "--repeats", "1", "--particles", "64", "--memory-sizes", "",
                    "--no-dense")
    assert "scene: 64 particles" in out, out
    for name in configs(0.1):                 # every model, fp32 and bf16 columns
        line = next(ln for ln in out.splitlines() if ln.startswith(name + " "))   # the speed table's row
        params, *times = numbers(line[len(name):])
        assert params > 1000 and len(times) == 4 and all(t > 0 and math.isfinite(t) for t in times), line
    assert re.search(r"GNS / TIE\+: fp32 [\d.]+x, bf16 [\d.]+x", out), out


def test_benchmark_models_memory_child_measures_a_forward(capsys):
    """What `benchmark models` runs in a fresh process per memory cell (it prints `err`
    there when that process fails, so the run above would not notice)."""
    from tie_ros.tools.bench_models import _peak_child
    for name in ("TIE+ (D) bf16", "GNS-4-128"):
        _peak_child(name, 64, 0.1, 1)
        (line,) = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("PEAK")]
        mib, ms = numbers(line)
        assert mib >= 0 and ms > 0, line


def test_benchmark_precision_runs_and_prints_fp32_beside_bf16(tmp_path):
    out = benchmark("precision", "--", "--domains", "fluid_fall", "--out", str(tmp_path / "precision.md"))
    (row,) = [ln for ln in out.splitlines() if ln.startswith("| fluid_fall |")]
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert len(cells) == 9, row
    particles, steps, m_fp32, m_bf16, gap, ms_fp32, ms_bf16 = map(float, cells[1:8])
    assert particles > 100 and steps == 120 and cells[8].endswith("x"), row
    assert m_fp32 > 0 and abs(m_bf16 - m_fp32) <= 0.1 * m_fp32 and 0 < gap < 0.1, row
    assert ms_fp32 > 0 and ms_bf16 > 0
    table = (tmp_path / "precision.md").read_text()
    assert row in table and "| rollout M3SE fp32 | rollout M3SE bf16 |" in table
    native = bool(cpu_flags() & NATIVE_BF16_FLAGS)
    assert f"native bf16 on this CPU: {native}." in table


# ---------------------------------------------------------------- record_scenes seeds

def bag_payloads(bag: Path) -> list[tuple[str, int, bytes]]:
    """Every message of a bag as (topic, log time ns, serialized payload), in order."""
    from rosbags.rosbag2 import Reader
    with Reader(bag) as reader:
        return [(conn.topic, stamp, bytes(data)) for conn, stamp, data in reader.messages()]


def test_record_scenes_same_seed_same_bytes_other_seed_other_bag(tmp_path):
    from tie_ros.data import record
    from tie_ros.data.bags import read_episode
    assert record.main(["fluid_fall", "--frames", "3", "-n", "2", "--seed", "0", "-o", str(tmp_path / "a")]) == 0
    assert record.main(["fluid_fall", "--frames", "3", "--seed", "0", "-o", str(tmp_path / "b")]) == 0
    first, other, again = (tmp_path / "a" / "fluid_fall_00000", tmp_path / "a" / "fluid_fall_00001",
                           tmp_path / "b" / "fluid_fall_00000")
    p_first, p_other, p_again = map(bag_payloads, (first, other, again))
    assert len(p_first) > 3 and p_first == p_again             # seed 0 twice: byte for byte
    assert p_first != p_other
    e_first, e_other, e_again = (read_episode(b)[0] for b in (first, other, again))
    for field in ("positions", "velocities", "particle_material", "container_poses", "gripper_poses"):
        np.testing.assert_array_equal(getattr(e_first, field), getattr(e_again, field), err_msg=field)
    assert e_first.num_frames == 3 and e_other.num_frames == 3
    assert e_first.num_particles != e_other.num_particles or \
        not np.array_equal(e_first.positions, e_other.positions)   # seed 1: another episode
    assert e_first.meta.get("seed") == 0 and e_other.meta.get("seed") == 1, (e_first.meta, e_other.meta)

"""The product as shipped: the predictor starts with no parameters at all (bundled
RiceGrip checkpoint and bag), and a shipped bag replayed live through the node scores
the same as the offline replay of the same rollout code."""
from pathlib import Path

import numpy as np

from ros_helpers import NodeProcess, Probe, claim_domain_id
from tie_ros.sim import checkpoint
from tie_ros.data.bags import read_episode
from tie_ros.core.cloud import unpack_cloud
from tie_ros.tools.evaluate import EpisodeSource, evaluate_offline, evaluate_live

REPO = Path(__file__).resolve().parents[1]
SHIPPED_BAG = REPO / "bags" / "rice_grip"


def test_every_base_domain_has_a_shipped_checkpoint():
    names = checkpoint.shipped_names()
    for domain in ("fluid_fall", "fluid_shake", "rice_grip", "box_bath"):
        assert f"{domain}_tie_plus" in names
        ckpt = checkpoint.Checkpoint.load(f"{domain}_tie_plus")
        assert ckpt.model_config.abstract_particles and "optimizer" not in ckpt.training
        ckpt.build_model()


def test_predictor_runs_with_no_parameters(tmp_path):
    probe = Probe()
    node = NodeProcess("predictor", tmp_path)
    try:
        assert probe.wait_connected(timeout=60), node.output()
        assert probe.spin_until(lambda: len(probe.particles) >= 3, 60), node.output()
        episode, _ = read_episode(SHIPPED_BAG)
        pos, vel, material = unpack_cloud(probe.particles[-1], require_velocity=True, require_material=True)
        assert pos.shape == (episode.num_particles, 3) and np.isfinite(pos).all()
        assert probe.spin_until(lambda: probe.latest_diagnostics().get("model") == "rice_grip_tie_plus", 10), \
            probe.latest_diagnostics()
    finally:
        assert node.stop() == 0, node.output()
        probe.close()


def test_offline_and_live_replay_agree_on_a_shipped_bag():
    claim_domain_id()
    ckpt = checkpoint.Checkpoint.load("rice_grip_tie_plus")
    episode, _ = read_episode(SHIPPED_BAG)
    source = EpisodeSource("rice_grip", episode, str(SHIPPED_BAG))
    offline, offline_p, _ = evaluate_offline(ckpt, source, steps=8)
    live, live_p, _ = evaluate_live(ckpt, source, steps=8)
    assert live_p.shape == offline_p.shape == (9, episode.num_particles, 3)
    np.testing.assert_allclose(live_p, offline_p, atol=1e-4)  # float32 clouds vs float64 in-process
    assert abs(live["position_m3se"] - offline["position_m3se"]) <= 1e-3 * offline["position_m3se"] + 1e-9
    assert live["latency_ms_median"] > 0


def test_node_benchmark_measures_every_preview_against_real_time():
    # the benchmark's own path end to end (real predictor process over DDS), small and short
    claim_domain_id()
    from tie_ros.tools import bench_node
    rows = bench_node.run([64], seconds=1.0, preview_steps=20, previews=2)
    (row,) = rows
    assert row["achieved_rate_hz"] > 0 and row["latency_ms_median"] > 0
    assert len(row["preview_ms"]) == 2 and all(ms > 0 for ms in row["preview_ms"])
    assert row["preview_steps"] == 20 and row["preview_ran_in"]
    assert abs(row["real_time_ms"] - 20 * 1000 / 60) < 1e-6
    assert len(row["rollout_alone_ms"]) == 4         # before and after the node
    line = bench_node.format_row(row)
    assert "2 previews of 20 steps" in line and "x real time" in line

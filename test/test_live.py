"""tie_ros.ros.live without DDS: what a live replay sends for a shipped bag's frames is
what the bag holds, the clouds it gets back are matched to frames and stacked, the
predictor's diagnostics are picked out, and the predictor is found as `ros2 run` finds
it (the full replay over DDS is test_evaluate's)."""
from __future__ import annotations

import os
import subprocess
from pathlib import Path

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray

from ros_helpers import bag_messages
from tie_ros.data.bags import read_episode
from tie_ros.ros import live
from tie_ros.ros import ros_convert as rc

BAGS = Path(__file__).resolve().parents[1] / "bags"


@pytest.fixture(scope="module")
def rice_grip():
    episode, _report = read_episode(BAGS / "rice_grip")
    return episode, bag_messages("rice_grip")


def test_the_inputs_sent_for_each_frame_are_the_bags_own(rice_grip):
    episode, messages = rice_grip
    for k in range(episode.num_frames):
        grippers, container = live.input_messages(episode, k)
        recorded_g, recorded_c = messages["/gripper_poses"][k], messages["/container_pose"][k]
        assert grippers.header == recorded_g.header and container.header == recorded_c.header, k
        assert grippers.header.frame_id == "world"
        assert grippers.poses == recorded_g.poses and container.pose == recorded_c.pose, k
        t, poses = rc.pose_array_to_numpy(grippers, "world")
        assert t == pytest.approx(episode.stamps()[k], abs=1e-9)
        np.testing.assert_array_equal(poses, episode.gripper_poses[k])


def test_clouds_are_matched_to_frames_and_stacked(rice_grip):
    episode, messages = rice_grip
    t0, dt, last = episode.stamps()[0], episode.dt, episode.num_frames - 1
    clouds = messages["/particles_gt"]
    frames = [live.frame_of(rc.stamp_to_seconds(m.header.stamp), t0, dt, last) for m in clouds]
    assert frames == list(range(episode.num_frames))
    assert live.frame_of(t0 + 3 * dt + 0.2 * dt, t0, dt, last) == 3                    # within a quarter step
    assert live.frame_of(t0 + 3 * dt + 0.3 * dt, t0, dt, last) is None                 # between frames
    assert live.frame_of(t0 - dt, t0, dt, last) is None and live.frame_of(t0 + (last + 1) * dt, t0, dt, last) is None
    assert live.frame_of(t0 + 10 * dt, t0, dt, last=5) is None                         # past a shortened replay
    positions, velocities = live.cloud_arrays(clouds)
    assert positions.shape == velocities.shape == (episode.num_frames, episode.num_particles, 3)
    assert positions.dtype == np.float64
    np.testing.assert_array_equal(positions, episode.positions)
    np.testing.assert_array_equal(velocities, episode.velocities)
    from sensor_msgs.msg import PointCloud2, PointField
    from tie_ros.core.cloud import make_cloud
    bare = make_cloud(PointCloud2, PointField, clouds[0].header, episode.positions[0], None, episode.particle_material)
    positions, velocities = live.cloud_arrays([bare])
    np.testing.assert_array_equal(positions[0], episode.positions[0])
    assert not velocities.any()                                                         # none sent: zeros


def test_the_predictors_diagnostics_are_picked_out():
    array = DiagnosticArray(status=[
        rc.diagnostic_status("predictor: twin", "tiny", "ok", "stepping", {"particles": 640, "steps": 12}),
        rc.diagnostic_status("camera_driver", "cam", "warn", "dropped frames", {"steps": "other"})])
    assert live.predictor_values(array) == {"particles": "640", "steps": "12"}
    assert live.predictor_values(DiagnosticArray()) == {}


def test_replay_parameters_and_their_ros_arguments(tmp_path, monkeypatch):
    monkeypatch.chdir(BAGS)
    params = live.replay_params("rice_grip", "rice_grip_tie_plus", {"torch_threads": 2, "preview_worker": True})
    assert params == {"checkpoint": "rice_grip_tie_plus", "scene": str(BAGS / "rice_grip"), "use_sim_time": True,
                      "preview_worker": True, "torch_threads": 2}                   # absolute; extras win
    assert live.replay_params(BAGS / "rice_grip", "x.pt")["preview_worker"] is False
    assert live.ros_arguments({"use_sim_time": True, "rate_hz": 30.0, "scene": "/b", "tracking": False}) == [
        "--ros-args", "-p", "use_sim_time:=true", "-p", "rate_hz:=30.0", "-p", "scene:=/b", "-p", "tracking:=false"]


def test_the_predictor_is_found_and_runs(tmp_path, monkeypatch):
    command = live.predictor_command()
    assert Path(command[-1] if command[0] == "bash" else command[0]).name == "predictor"
    done = subprocess.run(command + ["--help"], capture_output=True, text=True, timeout=120,
                          env={k: v for k, v in os.environ.items() if k != "_ROS_WHEELS_BOOTSTRAP_COMPLETE"})
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith("usage: ros2 run tie_ros predictor")
    # neither sourced nor built: one clear error
    monkeypatch.delenv("AMENT_PREFIX_PATH", raising=False)
    monkeypatch.setattr(live, "REPO", tmp_path)
    with pytest.raises(live.LiveError, match=r"predictor executable not found: run `make setup`"):
        live.predictor_command()

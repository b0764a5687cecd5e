"""NodeCore (tie_ros.ros.node_core): the predictor node's logic without rclpy or DDS,
driven as PredictorNode drives it: real messages converted by ros_convert, a real Twin
(random-weight TIE+ on a test bag), the node clock as a value the test moves, and
what it logs and publishes recorded."""
from __future__ import annotations

import time

import numpy as np
import pytest
import torch
from rclpy.clock import ClockChange, TimeJump
from rclpy.duration import Duration

from ros_helpers import plan_msg, save_test_checkpoint, small_scene
from tie_ros.ros import ros_convert as rc
from tie_ros.ros.node_core import NodeCore, StartupError
from tie_ros.ros.node_params import DEFAULTS

DT = 1.0 / 60.0
G0 = [[0.05, 0, 0.1, 0, 0, 0, 1], [0.10, 0, 0.1, 0, 0, 0, 1]]
torch.set_num_threads(1)


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    from tie_ros.data.bags import write_episode_bag
    folder = tmp_path_factory.mktemp("node_core")
    scene = small_scene(particles=50)
    return scene, save_test_checkpoint(folder / "tiny.pt", scene, radius=0.04), write_episode_bag(scene, folder / "bag")


class Harness:
    """A NodeCore with the node's callables: clock, log, the stepping and plan handlers."""

    def __init__(self, files, **overrides):
        _scene, ckpt, bag = files
        self.clock, self.lines, self.published, self.done = [1.0], [], [], []
        self.p = {**DEFAULTS, "checkpoint": str(ckpt), "scene": str(bag), "preview_worker": False,
                  "preview_max_steps": 150, **overrides}
        self.core = NodeCore(self.p, lambda: self.clock[0], lambda: True, self.log, self.on_wake, self.on_plan)

    def log(self, level, line):
        self.lines.append((level, line))

    def on_wake(self):
        self.core.step(self.published.append)

    def on_plan(self, msg):
        twin = self.core.twin
        self.done.append(self.core.previews.run(twin, lambda: rc.plan_to_points(msg, twin.gripper_names, "world"),
                                                self.core.p["preview_max_steps"], lambda state, t: None))

    def values(self) -> dict:
        return self.core.diagnostics(use_sim_time=True)[3]


def poses_msg(poses, stamp, frame="world"):
    from geometry_msgs.msg import Point, Pose, PoseArray, Quaternion
    from std_msgs.msg import Header
    return PoseArray(header=Header(stamp=rc.seconds_to_stamp(stamp), frame_id=frame),
                     poses=[Pose(position=Point(x=p[0], y=p[1], z=p[2]),
                                 orientation=Quaternion(x=p[3], y=p[4], z=p[5], w=p[6])) for p in poses])


def test_start_up_problems_are_one_line(files):
    with pytest.raises(StartupError, match=r"^parameter rate_hz=0\.0 is outside \[0\.1, 1000\.0\]$"):
        Harness(files, rate_hz=0.0)
    with pytest.raises(StartupError) as info:
        Harness(files, checkpoint=str(files[1]) + ".missing")
    assert "\n" not in str(info.value) and "not found" in str(info.value)
    with pytest.raises(StartupError, match="observed_material 'oil' is not a material of the model"):
        Harness(files, observed_material="oil")


def test_the_stepping_thread_publishes_each_state_once(files):
    h = Harness(files)
    h.core.start()
    try:
        h.core.wake()                                   # first tick: the initial state, anchored at the clock
        end = time.monotonic() + 10
        while not h.published and time.monotonic() < end:
            time.sleep(0.01)
        h.clock[0] = 1.0 + 3 * DT
        h.core.poses(lambda: rc.pose_array_to_numpy(poses_msg(G0, 1.0 + 3 * DT), "world"))   # a pose wakes it
        while len(h.published) < 4 and time.monotonic() < end:
            time.sleep(0.01)
    finally:
        h.core.close()
    assert not h.core._stepper.is_alive()               # close() ended the thread
    times = [s.time for s in h.published]
    np.testing.assert_allclose(times, 1.0 + DT * np.arange(4), atol=1e-9)
    assert h.core.until_due() is None                   # under sim time: /clock moves it, no wall-clock wait


def test_bad_inputs_are_counted_and_logged_once_per_throttle_period(files):
    h = Harness(files)
    for _ in range(3):
        h.core.poses(lambda: rc.pose_array_to_numpy(poses_msg(G0[:1], 1.0), "world"))       # one of two grippers
    h.core.poses(lambda: rc.pose_array_to_numpy(poses_msg(G0, 1.0, frame="map"), "world"))
    model, level, message, values = h.core.diagnostics(use_sim_time=True)
    assert model == "tiny" and level == "warn" and message.startswith("4 input(s) rejected: gripper_poses: frame_id")
    assert values["rejected_gripper_count"] == 3 and values["rejected_frame_mismatch"] == 1
    assert values["use_sim_time"] is True and values["frame_id"] == "world" and values["rate_hz_target"] == 60.0
    warnings = [line for level, line in h.lines if level == "warning"]
    assert len(warnings) == 2 and warnings[0].startswith("rejected input (gripper_count): ")
    assert warnings[1].startswith("rejected input (frame_mismatch): gripper_poses: frame_id 'map' != 'world'")
    assert h.core.diagnostics(use_sim_time=True)[1] == "ok"          # nothing new since: no warning
    h.core.callback_failed("_on_grippers", RuntimeError("boom"))
    values = h.values()
    assert values["last_rejection"] == "_on_grippers failed: RuntimeError: boom"
    assert ("error", "_on_grippers failed: RuntimeError: boom") in h.lines


def test_parameter_changes_apply_all_or_none(files):
    h = Harness(files)
    twin = h.core.twin
    assert h.core.set_parameters([("max_lag_s", 0.2), ("device", "tpu")]) == "device must be one of cpu, cuda, got 'tpu'"
    assert h.core.p["max_lag_s"] == 0.5 and twin.max_lag_s == 0.5
    missing = str(files[1]) + ".missing"
    reason = h.core.set_parameters([("max_lag_s", 0.2), ("checkpoint", missing)])
    assert "not found" in reason and h.core.twin is twin and h.core.p["checkpoint"] == str(files[1])
    assert h.values()["rejected_parameter"] == 2 and h.values()["last_rejection"] == reason
    assert h.core.set_parameters([("max_lag_s", 0.2), ("tracking_gain", 0.5), ("use_sim_time", True)]) is None
    assert h.core.twin is twin and twin.max_lag_s == 0.2 and twin.tracker.config.gain == 0.5
    assert h.core.set_parameters([("precision", "fp32")]) is None                 # a new twin
    assert h.core.twin is not twin and h.core.twin.max_lag_s == 0.2
    assert any(level == "info" and line.startswith("twin reloaded: model tiny") for level, line in h.lines)
    assert h.values()["precision"] == "fp32"


def test_initial_state_observations_reset_and_time_jumps(files):
    from sensor_msgs.msg import PointCloud2, PointField
    from std_msgs.msg import Header
    from tie_ros.core.cloud import make_cloud
    h = Harness(files)
    h.core.step(h.published.append)
    pos = np.random.default_rng(0).uniform(-0.05, 0.05, (30, 3)).astype(np.float32)
    msg = make_cloud(PointCloud2, PointField, Header(frame_id="world"), pos, None, np.arange(30) % 2)
    h.core.initial_state(lambda twin: rc.cloud_to_numpy(msg, "world", twin.max_particles))
    assert h.core.twin.num_particles == 30
    assert ("info", "twin re-initialised from ~/initial_state: 30 particles (no velocities: zero)") in h.lines
    big = make_cloud(PointCloud2, PointField, Header(frame_id="world"), np.zeros((51, 3), np.float32), None,
                     np.zeros(51))
    too_many = Harness(files, max_particles=50)
    too_many.core.initial_state(lambda twin: rc.cloud_to_numpy(big, "world", twin.max_particles))
    assert too_many.values()["rejected_too_many_particles"] == 1 and too_many.core.twin.num_particles == 50
    assert h.core.reset() == "reset to the initial state of " + h.core.twin.scene_name + " (50 particles)"
    h.core.p["tracking"] = False
    h.core.observed(lambda twin: rc.cloud_to_numpy(msg, "world", twin.max_particles, require_material=False))
    assert h.core.twin.events["observation_ignored"] == 1
    resets = h.core.twin.events["reset"]
    h.core.time_jump(TimeJump(ClockChange.ROS_TIME_NO_CHANGE, Duration(seconds=0.5)))       # forward: nothing
    assert h.core.twin.events["reset"] == resets
    h.core.time_jump(TimeJump(ClockChange.ROS_TIME_NO_CHANGE, Duration(nanoseconds=-2_500_000_000)))
    assert h.core.twin.events["reset"] == resets + 1
    assert ("info", "clock jumped back 2.500 s") in h.lines
    h.core.time_jump(TimeJump(ClockChange.ROS_TIME_ACTIVATED, Duration(seconds=0)))
    assert h.core.twin.events["reset"] == resets + 2


def test_previews_go_through_the_service(files):
    h = Harness(files, preview_max_steps=20)
    h.core.step(h.published.append)
    h.core.start()
    try:
        h.core.previews.submit(plan_msg([(10 * DT, np.array(G0))], stamp_s=2.0))
        h.core.previews.submit(plan_msg([(1.0, np.array(G0))]))                    # 60 steps > 20
        end = time.monotonic() + 30
        while len(h.done) < 2 and time.monotonic() < end:
            time.sleep(0.01)
    finally:
        h.core.close()
    assert h.done[0]["ok"] and h.done[0]["steps"] == 10 and h.done[0]["ran_in"] == "node thread"
    assert not h.done[1]["ok"] and h.done[1]["reason"].startswith("plan_too_long: plan spans 60 steps")
    values = h.values()
    assert values["rejected_plan_too_long"] == 1 and values["preview_worker"] == "off (previews on a node thread)"

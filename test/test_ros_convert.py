"""ros_convert (ROS messages <-> numpy) with real rclpy message classes, no DDS: the
shipped bags' own messages (deserialised from their MCAP files) read back as the bag
reader reads them, clouds and plans built here, and every malformed input refused with
its reason key and a one-line message."""
from __future__ import annotations

import array
import json
import math
from pathlib import Path

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import PoseArray, PoseStamped, Transform
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Header
from trajectory_msgs.msg import MultiDOFJointTrajectory, MultiDOFJointTrajectoryPoint

from ros_helpers import bag_messages, plan_msg
from tie_ros.core.cloud import make_cloud
from tie_ros.data.bags import read_episode
from tie_ros.ros import ros_convert as rc
from tie_ros.runtime.twin_inputs import InputRejected
from tie_ros.sim.rollout import TwinState

BAGS = Path(__file__).resolve().parents[1] / "bags"
GRIPPERS = ["gripper_0", "gripper_1"]


def rejected(call) -> InputRejected:
    with pytest.raises(InputRejected) as info:
        call()
    assert "\n" not in str(info.value) and str(info.value)
    return info.value


# ---------------------------------------------------------------- stamps

def test_stamps_round_trip_to_the_nanosecond():
    for t in (0.0, 1.0, 1.016666666, 1234567.000000001):
        stamp = rc.seconds_to_stamp(t)
        assert 0 <= stamp.nanosec < 1_000_000_000
        assert rc.stamp_to_seconds(stamp) == pytest.approx(t, abs=1e-9)
    assert rc.seconds_to_stamp(2.5).sec == 2 and rc.seconds_to_stamp(2.5).nanosec == 500_000_000
    assert (rc.seconds_to_stamp(-3.0).sec, rc.seconds_to_stamp(-3.0).nanosec) == (0, 0)   # never negative


# ---------------------------------------------------------------- the shipped bags' messages

@pytest.mark.parametrize("name", ["rice_grip", "box_bath"])
def test_the_bags_messages_read_as_the_bag_reader_reads_them(name):
    episode, _report = read_episode(BAGS / name)
    messages = bag_messages(name)
    stamps = episode.stamps()
    assert len(messages["/particles_gt"]) == episode.num_frames
    for k in (0, 1, episode.num_frames // 2, episode.num_frames - 1):
        t, poses = rc.pose_array_to_numpy(messages["/gripper_poses"][k], "world")
        assert t == pytest.approx(stamps[k], abs=1e-9) and poses.dtype == np.float64
        np.testing.assert_allclose(poses, episode.gripper_poses[k], atol=1e-6)          # (G, 7); G = 0 in BoxBath
        t, pose = rc.pose_stamped_to_numpy(messages["/container_pose"][k], "world")
        assert t == pytest.approx(stamps[k], abs=1e-9)
        np.testing.assert_allclose(pose, episode.container_poses[k], atol=1e-6)
        t, pos, vel, mat = rc.cloud_to_numpy(messages["/particles_gt"][k], "world", episode.num_particles)
        assert t == pytest.approx(stamps[k], abs=1e-9)
        np.testing.assert_array_equal(pos, episode.positions[k])
        np.testing.assert_array_equal(vel, episode.velocities[k])
        np.testing.assert_array_equal(mat, episode.particle_material)


def test_a_bag_message_in_another_frame_or_too_large_is_refused():
    messages = bag_messages("rice_grip")
    err = rejected(lambda: rc.pose_array_to_numpy(messages["/gripper_poses"][0], "map"))
    assert err.reason == "frame_mismatch"
    assert str(err) == "gripper_poses: frame_id 'world' != 'map' (no tf2 here: publish in the twin's frame)"
    assert rejected(lambda: rc.pose_stamped_to_numpy(messages["/container_pose"][0], "map")).reason == "frame_mismatch"
    cloud = messages["/particles_gt"][0]
    err = rejected(lambda: rc.cloud_to_numpy(cloud, "world", 639))
    assert (err.reason, str(err)) == ("too_many_particles", "initial_state: 640 points > max_particles 639")
    err = rejected(lambda: rc.cloud_to_numpy(cloud, "map", 10_000, "observed_particles"))
    assert err.reason == "frame_mismatch" and str(err).startswith("observed_particles: ")
    unstamped = PoseArray(poses=messages["/gripper_poses"][0].poses)     # no frame, no stamp: taken as ours
    t, poses = rc.pose_array_to_numpy(unstamped, "map")
    assert t == 0.0 and poses.shape == (2, 7)


# ---------------------------------------------------------------- clouds

def cloud(positions, velocities=None, material=None, frame="world", stamp=0.0):
    header = Header(stamp=rc.seconds_to_stamp(stamp), frame_id=frame)
    return make_cloud(PointCloud2, PointField, header, positions, velocities, material)


def test_malformed_clouds_are_refused_with_their_reason():
    pos = np.random.default_rng(0).uniform(-1, 1, (10, 3)).astype(np.float32)
    short = cloud(pos, material=np.zeros(10))
    short.data = array.array("B", bytes(short.data)[:-4])
    assert rejected(lambda: rc.cloud_to_numpy(short, "world", 100)).reason == "bad_cloud"
    err = rejected(lambda: rc.cloud_to_numpy(cloud(pos), "world", 100))            # no material field
    assert err.reason == "bad_cloud" and str(err).startswith("initial_state: ")
    assert rejected(lambda: rc.cloud_to_numpy(PointCloud2(), "world", 100)).reason == "bad_cloud"   # no fields
    empty = cloud(np.zeros((0, 3), np.float32), material=np.zeros(0))
    err = rejected(lambda: rc.cloud_to_numpy(empty, "world", 100))
    assert (err.reason, str(err)) == ("empty_cloud", "initial_state: cloud has no points")
    nofields = PointCloud2(width=3, height=1, point_step=12, row_step=36, data=array.array("B", bytes(36)))
    assert rejected(lambda: rc.cloud_to_numpy(nofields, "world", 100)).reason == "bad_cloud"
    # a camera's cloud needs no material
    t, got, vel, mat = rc.cloud_to_numpy(cloud(pos, stamp=4.25), "world", 100, "observed_particles",
                                         require_material=False)
    assert t == 4.25 and vel is None and mat is None
    np.testing.assert_array_equal(got, pos)


def test_a_state_becomes_a_cloud_and_back():
    rng = np.random.default_rng(1)
    state = TwinState(positions=rng.normal(size=(7, 3)), velocity_history=rng.normal(size=(2, 7, 3)),
                      material=np.array([0, 1, 0, 1, 1, 0, 0]), container_pose=np.array([0, 0, 0, 0, 0, 0, 1.0]),
                      gripper_poses=np.zeros((0, 7)), time=12.5)
    msg = rc.state_to_cloud(state, "world")
    assert [f.name for f in msg.fields] == ["x", "y", "z", "vx", "vy", "vz", "material"]
    assert msg.header.frame_id == "world" and rc.stamp_to_seconds(msg.header.stamp) == 12.5
    assert (msg.width, msg.height) == (7, 1)
    t, pos, vel, mat = rc.cloud_to_numpy(msg, "world", 7)
    assert t == 12.5
    np.testing.assert_allclose(pos, state.positions, rtol=1e-6)           # float32 on the wire
    np.testing.assert_allclose(vel, state.velocities, rtol=1e-6)
    np.testing.assert_array_equal(mat, state.material)
    bare = rc.state_to_cloud(state, "odom", with_velocity=False, stamp=13.0)
    assert [f.name for f in bare.fields] == ["x", "y", "z", "material"] and bare.header.frame_id == "odom"
    assert rc.stamp_to_seconds(bare.header.stamp) == 13.0
    assert rc.cloud_to_numpy(bare, "odom", 7)[2] is None


# ---------------------------------------------------------------- plans

G = np.array([[0.05, 0, 0.1, 0, 0, 0, 1], [0.10, 0.01, 0.1, 0, 0, 0.6, 0.8]])


def test_plans_name_the_grippers_in_any_order():
    stamp, points = rc.plan_to_points(plan_msg([(0.25, G), (1.5, G + [0.01, 0, 0, 0, 0, 0, 0])], names=GRIPPERS,
                                               stamp_s=7.5), GRIPPERS, "world")
    assert stamp == 7.5 and [p.time_from_start for p in points] == [0.25, 1.5]
    np.testing.assert_allclose(points[0].grippers, G)
    assert points[0].container is None
    _, swapped = rc.plan_to_points(plan_msg([(0.25, G[::-1])], names=GRIPPERS[::-1]), GRIPPERS, "world")
    np.testing.assert_allclose(swapped[0].grippers, G)                          # back in the scene's order
    _, aliased = rc.plan_to_points(plan_msg([(0.25, G)], names=("gripper_0", "gripper_1")), ["left", "right"],
                                   "world")
    np.testing.assert_allclose(aliased[0].grippers, G)                          # gripper_<i> names the i-th
    _, unnamed = rc.plan_to_points(plan_msg([(0.25, G)], names=()), GRIPPERS, "world")
    np.testing.assert_allclose(unnamed[0].grippers, G)                          # no names: the scene's order
    box = np.array([0.0, 0.0, 0.02, 0, 0, 0, 1])
    stamp, points = rc.plan_to_points(plan_msg([(0.5, [box, *G])], names=("container", *GRIPPERS)), GRIPPERS,
                                      "world")
    assert stamp == 0.0                                                         # unstamped: from the state's time
    np.testing.assert_allclose(points[0].container, box)
    np.testing.assert_allclose(points[0].grippers, G)
    _, none = rc.plan_to_points(plan_msg([(0.5, [box])], names=("container",)), [], "world")   # BoxBath
    assert none[0].grippers.shape == (0, 7)


def test_malformed_plans_are_refused_with_their_reason():
    err = rejected(lambda: rc.plan_to_points(plan_msg([(0.5, G)], names=("gripper_0", "elbow")), GRIPPERS, "world"))
    assert err.reason == "bad_plan"
    assert str(err) == ("preview plan: joint 'elbow' is not a gripper of this scene (gripper_0, gripper_1) "
                        "nor 'container', or is repeated")
    assert rejected(lambda: rc.plan_to_points(plan_msg([(0.5, G)], names=("gripper_0", "gripper_0")), GRIPPERS,
                                              "world")).reason == "bad_plan"
    err = rejected(lambda: rc.plan_to_points(plan_msg([(0.5, G[:1])], names=("gripper_1",)), GRIPPERS, "world"))
    assert (err.reason, str(err)) == ("gripper_count", "preview plan names no transform for gripper(s) gripper_0")
    msg = plan_msg([(0.5, G)], names=GRIPPERS)
    msg.points.append(MultiDOFJointTrajectoryPoint(transforms=[Transform()]))
    err = rejected(lambda: rc.plan_to_points(msg, GRIPPERS, "world"))
    assert (err.reason, str(err)) == ("bad_plan", "preview plan point 1: 1 transforms for 2 joint(s)")
    other = plan_msg([(0.5, G)], names=GRIPPERS)
    other.header.frame_id = "map"
    assert rejected(lambda: rc.plan_to_points(other, GRIPPERS, "world")).reason == "frame_mismatch"
    stamp, points = rc.plan_to_points(MultiDOFJointTrajectory(), GRIPPERS, "world")
    assert points == []                  # empty: the twin refuses it (empty_plan), with the plan's other checks


# ---------------------------------------------------------------- outputs

def test_done_messages_and_diagnostic_statuses():
    text = rc.done_message(steps=3, ok=True, reason="", last_stamp=1.05)
    assert text == '{"last_stamp": 1.05, "ok": true, "reason": "", "steps": 3}'
    assert json.loads(text)["ok"] is True
    values = {"particles": 640, "state_finite": True, "step_time_ms_mean": 1.25, "stale_inputs": "none"}
    for level, code in (("ok", DiagnosticStatus.OK), ("warn", DiagnosticStatus.WARN),
                        ("error", DiagnosticStatus.ERROR), ("stale", DiagnosticStatus.STALE)):
        status = rc.diagnostic_status("predictor: twin", "tiny", level, "stepping", values)
        assert status.level == code and status.name == "predictor: twin" and status.hardware_id == "tiny"
    assert [(kv.key, kv.value) for kv in status.values] == [("particles", "640"), ("state_finite", "True"),
                                                           ("step_time_ms_mean", "1.25"), ("stale_inputs", "none")]
    with pytest.raises(KeyError):
        rc.diagnostic_status("predictor: twin", "tiny", "fine", "", {})
    assert math.isclose(rc.stamp_to_seconds(rc.seconds_to_stamp(1.05)), 1.05)

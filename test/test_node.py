"""The installed predictor executable as a real process over Fast DDS, driven by a test
node on this process's own ROS_DOMAIN_ID (see ros_helpers).  Needs `make setup`."""
from __future__ import annotations

import json
import math
import os
import signal
import time

import numpy as np
import pytest

from ros_helpers import (NodeProcess, base_params, plan_msg, probe,  # noqa: F401 (probe: a fixture)
                         save_test_checkpoint, scene_files_in, write_params)
from tie_ros.core.cloud import unpack_cloud
from tie_ros.ros.node import LOG_THROTTLE_S, PARAMETERS, PLAN_QUEUE_DEPTH

DT = 1.0 / 60.0
MAX_LAG_S = PARAMETERS["max_lag_s"].default   # the node's default (base_params keeps it)
FIELDS = ["x", "y", "z", "vx", "vy", "vz", "material"]


def stamp_s(stamp) -> float:
    return stamp.sec + 1e-9 * stamp.nanosec


def pose_msg(p):
    from geometry_msgs.msg import Pose
    pose = Pose()
    pose.position.x, pose.position.y, pose.position.z = map(float, p[:3])
    pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w = map(float, p[3:])
    return pose


def gripper_msg(probe, poses, stamp=None, frame="world"):
    from geometry_msgs.msg import PoseArray
    msg = PoseArray(poses=[pose_msg(p) for p in poses])
    msg.header.frame_id = frame
    msg.header.stamp = probe.node.get_clock().now().to_msg() if stamp is None else stamp
    return msg


def cloud_msg(positions, material=None, velocities=None, stamp=None):
    from sensor_msgs.msg import PointCloud2, PointField
    from std_msgs.msg import Header
    from tie_ros.core.cloud import make_cloud
    header = Header(frame_id="world")
    if stamp is not None:
        header.stamp = stamp
    return make_cloud(PointCloud2, PointField, header, positions, velocities, material)


@pytest.fixture(scope="module")
def scene_files(tmp_path_factory):
    return scene_files_in(tmp_path_factory.mktemp("predictor"))






@pytest.fixture(scope="module")
def predictor(scene_files, probe):
    folder, episode, ckpt, bag = scene_files
    params = write_params(folder / "predictor.yaml", "predictor", base_params(ckpt, bag))
    proc = NodeProcess("predictor", folder / "run", params_file=params)
    try:
        assert probe.wait_connected(timeout=30), f"predictor did not come up:\n{proc.output()}"
        assert probe.spin_until(lambda: len(probe.particles) > 0, 15), proc.output()
        yield proc
    finally:
        rc = proc.stop()
        assert rc == 0, f"exit code {rc} after SIGINT:\n{proc.output()}"
        assert "Traceback" not in proc.output()


def recent_clouds(probe, count, timeout=10.0):
    start = len(probe.particles)
    assert probe.spin_until(lambda: len(probe.particles) >= start + count, timeout), \
        f"got {len(probe.particles) - start} of {count} clouds"
    return probe.particles[start:start + count]


def wait_diag(probe, predicate, timeout=6.0):
    """The latest diagnostics once `predicate(values)` holds (fails otherwise)."""
    ok = probe.spin_until(lambda: bool(probe.latest_diagnostics()) and predicate(probe.latest_diagnostics()), timeout)
    values = probe.latest_diagnostics()
    assert ok, f"diagnostics never satisfied the condition: {values}"
    return values


def publish_until_fresh(probe, poses_at, timeout=10.0):
    """Publish gripper poses at 30 Hz (best effort: any one may be lost) until the
    diagnostics report an input younger than the node's input timeout."""
    count = [0]

    def fresh():
        probe.grippers.publish(gripper_msg(probe, poses_at(count[0])))
        count[0] += 1
        probe.spin_for(1 / 30)
        age = probe.latest_diagnostics().get("gripper_input_age_s", "never")
        return age != "never" and float(age) < 0.45
    assert probe.spin_until(fresh, timeout), str(probe.latest_diagnostics())


# ---------------------------------------------------------------- the normal path

def test_publishes_particles_with_fields_and_stamps(predictor, probe, scene_files):
    clouds = recent_clouds(probe, 10)
    for msg in clouds:
        assert [f.name for f in msg.fields] == FIELDS
        assert msg.header.frame_id == "world" and msg.width == 100 and msg.height == 1
        pos, vel, mat = unpack_cloud(msg, require_velocity=True, require_material=True)
        assert np.isfinite(pos).all() and np.isfinite(vel).all()
        np.testing.assert_array_equal(mat, scene_files[1].particle_material)
    stamps = np.array([stamp_s(m.header.stamp) for m in clouds])
    steps = np.diff(stamps)
    # each step advances the state's time by dt; only a lag resync (a twin more than
    # max_lag_s behind the clock, as a loaded CPU can make it) jumps further, to the clock
    resync = steps > MAX_LAG_S
    assert np.all(resync | np.isclose(steps, DT, rtol=0, atol=1e-6)), steps
    assert (~resync).any(), steps
    now = probe.node.get_clock().now().nanoseconds * 1e-9
    assert abs(now - stamps[-1]) < 1.0                            # in the node clock's time base
    # diagnostics from after those steps (one from before the first step has no step times)
    values = wait_diag(probe, lambda v: v.get("particles") == "100" and int(v["steps"]) >= 10)
    assert values["model"] == "tiny" and values["state_finite"] == "True"
    assert np.count_nonzero(resync) <= int(values.get("events_lag_resync", 0))   # each jump a counted resync
    assert float(values["step_time_ms_mean"]) > 0 and float(values["achieved_rate_hz"]) > 5
    assert float(values["step_time_ms_median"]) > 0


def test_follows_stamped_gripper_poses(predictor, probe):
    base = wait_diag(probe, lambda v: True)
    rejected = int(base["rejected_total"])
    publish_until_fresh(probe, lambda k: [[0.05 + 0.001 * k, 0, 0.1, 0, 0, 0, 1],
                                          [0.10 + 0.001 * k, 0, 0.1, 0, 0, 0, 1]])
    values = probe.latest_diagnostics()
    assert int(values["rejected_total"]) == rejected, values["last_rejection"]
    assert values["stale_inputs"] == "none"
    probe.spin_for(1.0)  # inputs stop: held still, reported stale, still publishing
    values = wait_diag(probe, lambda v: "gripper_poses" in v["stale_inputs"])
    assert values["level"] == 1  # WARN
    recent_clouds(probe, 3)


def positions_of(msg):
    return unpack_cloud(msg)[0]


def wait_cloud(probe, start, predicate, timeout=10.0, what="cloud"):
    """The first cloud received after index `start` for which predicate(msg) holds."""
    found = []

    def seen():
        found[:] = [m for m in probe.particles[start:] if predicate(m)][:1]
        return bool(found)
    assert probe.spin_until(seen, timeout), f"no {what} among {len(probe.particles) - start} clouds"
    return found[0]


def test_reset_and_initial_state(predictor, probe, scene_files):
    episode = scene_files[1]

    def at_frame_0(m):
        return m.width == 100 and np.array_equal(positions_of(m), episode.positions[0])
    rng = np.random.default_rng(0)
    pos = rng.uniform(-0.05, 0.05, (40, 3)).astype(np.float32)
    mark = len(probe.particles)
    probe.initial_state.publish(cloud_msg(pos, material=np.arange(40) % 2))
    first = wait_cloud(probe, mark, lambda m: m.width == 40, 5, "initial_state cloud")
    np.testing.assert_allclose(positions_of(first), pos, atol=1e-6)  # the observed state itself, first
    for attempt in range(2):   # from the observed state, then from the scene's own, moved on
        mark = len(probe.particles)
        answer = probe.reset()
        assert answer.success and "100 particles" in answer.message
        # frame 0 in a cloud received after the reset call: the reset put it there
        wait_cloud(probe, mark, at_frame_0, 5, "frame-0 cloud after the reset")
        mark = len(probe.particles)
        wait_cloud(probe, mark, lambda m: m.width == 100 and not at_frame_0(m), 5, "cloud moved off frame 0")


def test_preview_round_trip(predictor, probe):
    wait_diag(probe, lambda v: v.get("preview_worker") == "ready", timeout=60)
    before = len(probe.particles)
    start_preview = len(probe.preview)
    g0 = np.array([[0.05, 0, 0.1, 0, 0, 0, 1], [0.10, 0, 0.1, 0, 0, 0, 1]])
    g1 = g0.copy()
    g1[:, 0] += 0.03
    msg = plan_msg([(0.5, g0), (100 * DT, g1)])
    msg.header.stamp = probe.node.get_clock().now().to_msg()
    probe.plan.publish(msg)
    assert probe.spin_until(lambda: len(probe.done) > 0, 30), "no ~/preview/done"
    done = json.loads(probe.done[-1].data)
    assert done["ok"] and done["steps"] == 100 and done["ran_in"] == "worker", done
    assert probe.spin_until(lambda: len(probe.preview) >= start_preview + 100, 5)
    clouds = probe.preview[start_preview:start_preview + 100]
    stamps = np.array([stamp_s(m.header.stamp) for m in clouds])
    np.testing.assert_allclose(stamps - stamp_s(msg.header.stamp), DT * np.arange(1, 101), atol=1e-6)
    assert stamps[-1] == pytest.approx(done["last_stamp"], abs=1e-6)  # the documented end marker
    assert all([f.name for f in m.fields] == FIELDS and m.width == 100 for m in clouds)
    assert len(probe.particles) > before  # the live twin kept publishing
    print(f"\npreview 100 steps / 100 particles over DDS: {done['elapsed_ms']:.0f} ms "
          f"(rollout {done['rollout_ms']:.0f} ms)")
    # and on a node thread
    (result,) = probe.set_parameters(preview_worker=False)
    assert result.successful, result.reason
    wait_diag(probe, lambda v: v.get("preview_worker", "").startswith("off"))
    start_thread = len(probe.preview)
    probe.plan.publish(msg)
    assert probe.spin_until(lambda: len(probe.done) > 1, 30), "no ~/preview/done"
    done = json.loads(probe.done[-1].data)
    assert done["ok"] and done["ran_in"] == "node thread", done
    assert probe.spin_until(lambda: len(probe.preview) >= start_thread + 100, 5)
    (result,) = probe.set_parameters(preview_worker=True)
    assert result.successful, result.reason


def test_plans_roll_out_in_order_and_a_full_queue_refuses(predictor, probe):
    """Plans wait for the preview thread in arrival order; with PLAN_QUEUE_DEPTH waiting,
    the next is refused at once with a done message (preview_busy). The preview worker
    process is held (SIGSTOP) while the plans arrive, so the first plan stays running and
    what waits does not depend on how fast previews run."""
    wait_diag(probe, lambda v: v.get("preview_worker") == "ready", timeout=60)
    (worker,) = predictor.children("tie_ros.runtime.preview_worker")
    g0 = np.array([[0.05, 0, 0.1, 0, 0, 0, 1], [0.10, 0, 0.1, 0, 0, 0, 1]])
    before = len(probe.done)

    def done():
        return [json.loads(m.data) for m in probe.done[before:]]

    def send(stamp):
        msg = plan_msg([(DT, g0)])
        msg.header.stamp.sec = stamp
        probe.plan.publish(msg)
    queued = [1001 + k for k in range(PLAN_QUEUE_DEPTH)]
    os.kill(worker, signal.SIGSTOP)
    try:
        send(1000)
        probe.spin_for(1.0)          # the preview thread takes it (within ms) and waits on the held worker
        for stamp in queued:
            send(stamp)
            probe.spin_for(0.3)      # apart: the subscription keeps the last 5 undelivered
        for k in range(3):           # each further plan is refused while the worker is held
            send(2000 + k)
            assert probe.spin_until(lambda: len(done()) > k, 10), done()
    finally:
        os.kill(worker, signal.SIGCONT)
    assert probe.spin_until(lambda: len(done()) >= 4 + PLAN_QUEUE_DEPTH, 60), done()
    probe.spin_for(0.2)
    refused, ran = done()[:3], done()[3:]
    assert all(not d["ok"] and d["reason"].startswith("preview_busy") for d in refused), refused
    assert [d["start_stamp"] for d in ran] == [1000, *queued], ran      # in arrival order, nothing else
    assert all(d["ok"] and d["ran_in"] == "worker" for d in ran), ran


def test_parameter_validation(predictor, probe, scene_files):
    cases = {"rate_hz": -5.0, "device": "tpu", "preview_max_steps": 0, "checkpoint": "/no/such/file.pt",
             "scene": "/no/such/bag", "input_timeout_s": "fast", "precision": "half", "max_lag_s": 0.0}
    for name, value in cases.items():
        (result,) = probe.set_parameters(**{name: value})
        assert not result.successful, name
        assert result.reason, name
    (result,) = probe.set_parameters(checkpoint="/no/such/file.pt")
    assert "not found" in result.reason
    (result,) = probe.set_parameters(rate_hz=30.0)
    assert result.successful, result.reason
    (result,) = probe.set_parameters(rate_hz=60.0)
    assert result.successful
    (result,) = probe.set_parameters(max_lag_s=0.2)              # applied to the running twin
    assert result.successful, result.reason
    assert float(wait_diag(probe, lambda v: v.get("max_lag_s") == "0.2")["max_lag_s"]) == 0.2
    (result,) = probe.set_parameters(max_lag_s=0.5)
    assert result.successful
    (result,) = probe.set_parameters(precision="fp32")          # reloads the model, float32 GEMMs
    assert result.successful, result.reason
    assert wait_diag(probe, lambda v: v.get("precision") == "fp32")["model"] == "tiny"
    (result,) = probe.set_parameters(precision="auto")
    assert result.successful, result.reason
    recent_clouds(probe, 5)
    assert predictor.alive()


def test_checkpoint_for_other_materials_is_refused(predictor, probe, scene_files, tmp_path):
    import copy
    from tie_ros.core.episode import Material
    episode = scene_files[1]
    other = copy.deepcopy(episode)
    other.materials = [Material("dough", "plastic"), Material("honey", "fluid")]
    ckpt = save_test_checkpoint(tmp_path / "honey.pt", other, radius=0.04)
    before = int(wait_diag(probe, lambda v: True).get("rejected_parameter", 0))
    (result,) = probe.set_parameters(checkpoint=str(ckpt))
    assert not result.successful
    assert "water" in result.reason, result.reason     # names the material the checkpoint lacks
    values = wait_diag(probe, lambda v: int(v.get("rejected_parameter", 0)) > before)
    assert "water" in values["last_rejection"]
    assert values["model"] == "tiny"                     # the running twin is untouched
    assert all(m.width == 100 for m in recent_clouds(probe, 5))
    assert predictor.alive()


# ---------------------------------------------------------------- bad input: never dies, never lies

def rejections(base, values, reasons):
    return {k: int(values.get(f"rejected_{k}", 0)) - int(base.get(f"rejected_{k}", 0)) for k in reasons}


def test_bad_inputs_are_rejected_and_node_keeps_publishing(predictor, probe):
    from sensor_msgs.msg import PointCloud2
    base = wait_diag(probe, lambda v: True)
    good = [[0.05, 0, 0.1, 0, 0, 0, 1], [0.1, 0, 0.1, 0, 0, 0, 1]]
    publish_until_fresh(probe, lambda k: good)
    now = probe.node.get_clock().now()
    old = (now - __import__("rclpy").duration.Duration(seconds=5)).to_msg()
    bad_poses = {"non_finite": ([[math.nan, 0, 0.1, 0, 0, 0, 1], good[1]], {}),
                 "gripper_count": (good[:1], {}),
                 "bad_quaternion": ([[0.05, 0, 0.1, 0, 0, 0, 2.0], good[1]], {}),     # |q| = 2
                 "stamp_backwards": (good, dict(stamp=old)),
                 "frame_mismatch": (good, dict(frame="map"))}
    # best effort (sensor-data QoS): any one message may be lost, so each is sent again
    # until the node has counted it (the count is at least one, not exactly one)
    def all_counted():
        counts = rejections(base, probe.latest_diagnostics(), bad_poses)
        for reason, (poses, kw) in bad_poses.items():
            if counts[reason] < 1:
                probe.grippers.publish(gripper_msg(probe, poses, **kw))
                probe.spin_for(0.05)   # the subscription keeps 5: let the node take each one
        return all(n >= 1 for n in counts.values())
    assert probe.spin_until(all_counted, 20), rejections(base, probe.latest_diagnostics(), bad_poses)
    done_before = len(probe.done)
    sent = time.monotonic()
    bad = cloud_msg(np.zeros((10, 3), np.float32), material=np.zeros(10))
    bad.data = bad.data[:-4]                                                                   # short data
    probe.initial_state.publish(bad)
    probe.initial_state.publish(cloud_msg(np.zeros((10, 3), np.float32)))                     # no material
    probe.initial_state.publish(cloud_msg(np.zeros((10, 3), np.float32), material=np.full(10, 9)))
    probe.initial_state.publish(PointCloud2())                                                 # no fields
    probe.initial_state.publish(cloud_msg(np.zeros((0, 3), np.float32), material=np.zeros(0)))  # no points
    probe.plan.publish(plan_msg([]))                                                           # empty plan
    probe.plan.publish(plan_msg([(10.0, good)]))                                               # 600 > 150 steps
    probe.plan.publish(plan_msg([(0.5, good)], names=("finger_0", "elbow")))                   # unknown joint
    # reliable: each arrives once, so these counts are exact
    expected = {"bad_cloud": 3, "unknown_material": 1, "empty_cloud": 1,
                "empty_plan": 1, "plan_too_long": 1, "bad_plan": 1}
    values = wait_diag(probe, lambda v: rejections(base, v, expected) == expected, timeout=10)
    assert values["last_rejection"]
    assert probe.spin_until(lambda: len(probe.done) >= done_before + 3, 10)
    done = [json.loads(m.data) for m in probe.done[done_before:]]
    assert len(done) == 3 and not any(d["ok"] for d in done), done
    assert sorted(d["reason"].split(":")[0] for d in done) == ["bad_plan", "empty_plan", "plan_too_long"], done
    assert predictor.alive()
    clouds = recent_clouds(probe, 5)
    assert all(m.width == 100 for m in clouds)
    # throttled: one line per reason per LOG_THROTTLE_S, so the three bad clouds, sent
    # together, give one line (one more per LOG_THROTTLE_S had the node taken that long)
    lines = predictor.output().count("rejected input (bad_cloud)")
    assert 1 <= lines <= 1 + int((time.monotonic() - sent) / LOG_THROTTLE_S), lines


def test_non_finite_state_stops_publishing_and_reset_recovers(predictor, probe, scene_files):
    episode = scene_files[1]
    velocities = np.zeros_like(episode.positions[0])
    velocities[0, 0] = 1e30                      # finite, so accepted; the model's next state is not
    probe.initial_state.publish(cloud_msg(episode.positions[0], material=episode.particle_material,
                                          velocities=velocities))
    values = wait_diag(probe, lambda v: v.get("state_finite") == "False", timeout=10)
    assert "non-finite" in values["halted"], values
    count = len(probe.particles)
    probe.spin_for(0.5)
    assert len(probe.particles) == count                 # nothing published while halted
    latest = probe.latest_diagnostics()
    assert latest["level"] == 2 and "reset" in latest["message"]   # ERROR, and what to do
    assert probe.reset().success
    clouds = recent_clouds(probe, 5)
    assert all(np.isfinite(unpack_cloud(m)[0]).all() for m in clouds)
    assert wait_diag(probe, lambda v: v.get("state_finite") == "True")
    assert predictor.alive()


# ---------------------------------------------------------------- separate processes

def test_domain_ids_are_held_machine_wide(tmp_path):
    """A test process in another checkout of this repository takes its ROS_DOMAIN_ID
    from the same machine-wide locks: while it runs, its ID is held for everyone here,
    and the kernel frees it when that process ends. Every test process keeps DDS
    discovery on this host."""
    import fcntl
    import shutil
    import subprocess
    import sys
    from pathlib import Path

    import ros_helpers
    other = tmp_path / "other_checkout" / "test"
    other.mkdir(parents=True)
    shutil.copy(ros_helpers.__file__, other / "ros_helpers.py")
    code = ("import sys; sys.path.insert(0, sys.argv[1]); import ros_helpers; "
            "print(ros_helpers.claim_domain_id(), flush=True); sys.stdin.read()")
    holder = subprocess.Popen([sys.executable, "-c", code, str(other)], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True)
    try:
        domain = int(holder.stdout.readline())
        with open(ros_helpers.DOMAIN_LOCKS / f"{domain}.lock", "a") as lock:
            with pytest.raises(BlockingIOError):
                fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    finally:
        holder.stdin.close()
        assert holder.wait(timeout=30) == 0
    with open(ros_helpers.DOMAIN_LOCKS / f"{domain}.lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)     # free again: no stale lock
        fcntl.flock(lock, fcntl.LOCK_UN)
    assert os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"      # conftest, for every test process
    bare = {k: v for k, v in os.environ.items() if k != "ROS_AUTOMATIC_DISCOVERY_RANGE"}
    code = ("import sys; sys.path.insert(0, sys.argv[1]); import ros_helpers; "
            "print(ros_helpers.sourced_env()['ROS_AUTOMATIC_DISCOVERY_RANGE'])")
    out = subprocess.run([sys.executable, "-c", code, str(Path(ros_helpers.__file__).parent)], env=bare,
                         capture_output=True, text=True, check=True).stdout
    assert out.strip() == "LOCALHOST"                                          # and ros_helpers without it



def test_sim_time_backwards_jump_resets_and_sigint_exits_cleanly(scene_files, probe, tmp_path):
    from rosgraph_msgs.msg import Clock
    from builtin_interfaces.msg import Time
    folder, episode, ckpt, bag = scene_files
    # own node name and output topic: the module's predictor may run beside it on this domain
    params = write_params(tmp_path / "sim.yaml", "predictor_sim", base_params(ckpt, bag, use_sim_time=True))
    proc = NodeProcess("predictor", tmp_path / "run", params_file=params,
                       ros_args=["-r", "__node:=predictor_sim", "-r", "particles:=sim_particles"])
    from sensor_msgs.msg import PointCloud2
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    got = []
    sub = probe.node.create_subscription(PointCloud2, "/sim_particles", got.append,
                                         QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE))
    try:
        assert probe.spin_until(lambda: probe.clock.get_subscription_count() >= 1 and sub.get_publisher_count() >= 1,
                                30), proc.output()

        def play(t0, frames):
            for k in range(frames):
                t = t0 + k * DT
                probe.clock.publish(Clock(clock=Time(sec=int(t), nanosec=int(round((t - int(t)) * 1e9)))))
                probe.spin_for(0.02)
        play(10.0, 30)
        assert probe.spin_until(lambda: len(got) >= 10, 10), proc.output()
        stamps = [stamp_s(m.header.stamp) for m in got]
        assert 10.0 - 1e-6 <= min(stamps) and max(stamps) <= 10.0 + 30 * DT + 1e-6  # sim time, not wall time
        n_before = len(got)
        play(2.0, 10)   # the bag looped: time jumps back
        assert probe.spin_until(lambda: any(stamp_s(m.header.stamp) < 5 for m in got[n_before:]), 10)
        first_after = next(m for m in got[n_before:] if stamp_s(m.header.stamp) < 5)
        np.testing.assert_array_equal(unpack_cloud(first_after)[0], episode.positions[0])  # reset to frame 0
        assert proc.alive()
    finally:
        probe.node.destroy_subscription(sub)
        rc = proc.stop(signal.SIGINT)
    assert rc == 0, proc.output()
    assert "Traceback" not in proc.output()


@pytest.mark.parametrize("problem", ["missing", "corrupt"])
def test_bad_checkpoint_is_one_line_error(scene_files, tmp_path, problem):
    folder, episode, ckpt, bag = scene_files
    path = tmp_path / "broken.pt"
    if problem == "corrupt":
        path.write_bytes(b"not a checkpoint")
    params = write_params(tmp_path / "p.yaml", "predictor", base_params(path, bag))
    proc = NodeProcess("predictor", tmp_path / "run", params_file=params)
    rc = proc.wait(timeout=60)
    err = proc.stderr().strip().splitlines()
    assert rc == 1   # as the README says
    assert len(err) == 1 and err[0].startswith("predictor: error:") and "broken.pt" in err[0], err
    assert "Traceback" not in proc.output()


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signals_end_the_node_cleanly_with_a_subscriber_connected(scene_files, probe, tmp_path, sig):
    """What launch and process managers send: exit 0 and no traceback, three times over,
    each while clouds are flowing to a subscriber."""
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import PointCloud2
    folder, episode, ckpt, bag = scene_files
    # own node name and topic: the module's predictor may publish /particles beside it
    params = write_params(tmp_path / "p.yaml", "predictor_sig", base_params(ckpt, bag))
    for attempt in range(3):
        # a subscription of its own per process: the last one's clouds still queued in an
        # older reader would count as this one's, and the signal would come before its start
        got = []
        sub = probe.node.create_subscription(PointCloud2, "/sig_particles", got.append,
                                             QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE))
        proc = NodeProcess("predictor", tmp_path / f"run{attempt}", params_file=params,
                           ros_args=["-r", "__node:=predictor_sig", "-r", "particles:=sig_particles"])
        try:
            assert probe.spin_until(lambda: len(got) > 5, 30), proc.output()   # this process's clouds
        finally:
            rc = proc.stop(sig)
            probe.node.destroy_subscription(sub)
        assert rc == 0, f"attempt {attempt}: exit code {rc}:\n{proc.output()}"
        assert "Traceback" not in proc.output() and "RCLError" not in proc.output(), proc.output()

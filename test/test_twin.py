"""Twin: pure logic, no DDS.  A real (random-weight) TIE+ model saved and loaded as a Checkpoint."""
from __future__ import annotations

import contextlib
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import make_episode
from ros_helpers import save_test_checkpoint, small_scene
from tie_ros.sim import checkpoint
from tie_ros.runtime.twin import Twin
from tie_ros.runtime.twin_build import build_twin, twin_from_episode
from tie_ros.core.kinematics import slerp
from tie_ros.runtime.twin_inputs import InputRejected, PlanPoint, PoseTrack, SceneError, interpolate_poses, plan_schedule
from tie_ros.sim.checkpoint import RuntimeOptions

DT = 1.0 / 60.0
torch.set_num_threads(1)  # as the node's default torch_threads: 2 threads on a busy 2-core CPU are ~10x slower

FP32 = RuntimeOptions(precision="fp32")


@pytest.fixture(scope="module")
def scene():
    return small_scene(particles=100)


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory, scene):
    path = save_test_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny.pt", scene, radius=0.04)
    return checkpoint.Checkpoint.load(path)


@pytest.fixture
def twin(ckpt, scene) -> Twin:
    return twin_from_episode(ckpt, scene, scene_name="synthetic", model_name="tiny", input_timeout_s=0.5)


def quat_z(angle):
    return [0.0, 0.0, math.sin(angle / 2), math.cos(angle / 2)]


def grippers_at(x, angle=0.0):
    return np.array([[x, 0.0, 0.1, *quat_z(angle)], [x + 0.05, 0.0, 0.1, *quat_z(angle)]])


@contextlib.contextmanager
def recorded_steps(twin):
    """Inside: the (start-state gripper poses, next gripper poses) of each model step."""
    seen, real_step = [], twin.sim.step
    twin.sim.step = lambda state, c, g: seen.append((state.gripper_poses.copy(), g.copy())) or real_step(state, c, g)
    try:
        yield seen
    finally:
        twin.sim.step = real_step


# ---------------------------------------------------------------- poses

def test_slerp_halfway_and_extrapolation():
    q0, q1 = np.array(quat_z(0.0)), np.array(quat_z(0.4))
    np.testing.assert_allclose(slerp(q0, q1, 0.5), quat_z(0.2), atol=1e-12)
    np.testing.assert_allclose(slerp(q0, q1, 1.5), quat_z(0.6), atol=1e-12)
    np.testing.assert_allclose(slerp(q0, -q1, 0.5), quat_z(0.2), atol=1e-12)  # shortest arc


def test_pose_track_interpolates_by_stamp_not_arrival():
    track = PoseTrack("g")
    track.push(10.0, grippers_at(0.0), arrival=100.0, timeout=1.0)
    track.push(10.1, grippers_at(0.01, 0.2), arrival=100.9, timeout=1.0)  # arrival gap 0.9 s, stamp gap 0.1 s
    mid = track.at(10.05, now=100.9, timeout=1.0, max_extrapolation=0.1)
    np.testing.assert_allclose(mid, interpolate_poses(grippers_at(0.0), grippers_at(0.01, 0.2), 0.5), atol=1e-12)
    np.testing.assert_allclose(mid[0, 0], 0.005, atol=1e-12)
    # extrapolation is capped at max_extrapolation past the latest stamp
    far = track.at(20.0, now=100.9, timeout=1.0, max_extrapolation=0.1)
    np.testing.assert_allclose(far[0, 0], 0.02, atol=1e-12)
    # before the older sample: clamped to it
    np.testing.assert_allclose(track.at(0.0, now=100.9, timeout=1.0, max_extrapolation=0.1)[0, 0], 0.0)


def test_timeout_holds_still_and_restarts_track():
    track = PoseTrack("g")
    track.push(1.0, grippers_at(0.0), arrival=1.0, timeout=0.5)
    track.push(1.1, grippers_at(0.01), arrival=1.1, timeout=0.5)
    assert track.stale(now=2.0, timeout=0.5)
    np.testing.assert_allclose(track.at(2.0, now=2.0, timeout=0.5, max_extrapolation=0.1), grippers_at(0.01))
    track.push(3.0, grippers_at(0.5), arrival=3.0, timeout=0.5)  # resumes: no interpolation across the gap
    assert len(track.samples) == 1


def test_first_sample_and_resume_place_the_object_without_a_jump(twin):
    """A gripper first seen (or seen again after a timeout) far from where the twin held
    it appears there: the step does not turn the unobserved jump into a velocity."""
    with recorded_steps(twin) as seen:
        twin.tick(1.0)
        held = twin.state.gripper_poses.copy()
        twin.set_gripper_poses(1.0, grippers_at(0.3), arrival=1.0)      # 0.3 m from the scene's pose
        twin.tick(1.0 + DT)
        twin.set_gripper_poses(1.0 + DT, grippers_at(0.3 + 0.1 * DT), arrival=1.0 + DT)
        twin.tick(1.0 + 2 * DT)
        twin.set_gripper_poses(5.0, grippers_at(0.6), arrival=5.0)      # resumes after a 4 s gap
        twin.tick(5.0)
    assert not np.allclose(held[:, 0], [0.3, 0.35])
    (b0, a0), (b1, a1), (b2, a2) = seen[0], seen[1], seen[-1]
    np.testing.assert_allclose(b0, a0)                                   # placed: no motion in that step
    np.testing.assert_allclose(a0[:, 0], [0.3, 0.35], atol=1e-9)
    np.testing.assert_allclose(a1[:, 0] - b1[:, 0], 0.2 * DT, atol=1e-9)  # then as the stamps say (to 1 + 2 dt)
    np.testing.assert_allclose(b2, a2)
    np.testing.assert_allclose(a2[:, 0], [0.6, 0.65], atol=1e-9)


def test_a_pose_before_the_first_clock_does_not_restart_the_track(twin):
    """use_sim_time: a pose can arrive before /clock (node time 0); its stamp stands in
    for its arrival, so the next pose continues the track instead of restarting it."""
    twin.set_gripper_poses(5.0, grippers_at(0.0), arrival=0.0)
    twin.grippers.restarted = False
    twin.set_gripper_poses(5.0 + DT, grippers_at(0.01), arrival=5.0)
    assert len(twin.grippers.samples) == 2 and not twin.grippers.restarted
    assert not twin.grippers.stale(now=5.0, timeout=twin.input_timeout_s)


def test_input_validation(twin):
    good = grippers_at(0.0)
    twin.set_gripper_poses(1.0, good, arrival=1.0)
    cases = {
        "non_finite": grippers_at(np.nan),
        "gripper_count": good[:1],
        "bad_quaternion": np.concatenate([good[:, :3], 2 * good[:, 3:]], axis=1),
    }
    for reason, poses in cases.items():
        with pytest.raises(InputRejected) as info:
            twin.set_gripper_poses(1.1, poses, arrival=1.1)
        assert info.value.reason == reason
    with pytest.raises(InputRejected) as info:
        twin.set_gripper_poses(0.5, good, arrival=1.2)
    assert info.value.reason == "stamp_backwards"
    with pytest.raises(InputRejected) as info:
        twin.set_container_pose(1.0, [0, 0, 0, 0, 0, 0, np.inf], arrival=1.0)
    assert info.value.reason == "non_finite"
    assert twin.rejected == {"non_finite": 2, "gripper_count": 1, "bad_quaternion": 1, "stamp_backwards": 1}
    # nearly-unit quaternions are normalised, not rejected
    near = good.copy()
    near[:, 3:] *= 1.0005
    twin.set_gripper_poses(1.2, near, arrival=1.2)
    np.testing.assert_allclose(np.linalg.norm(twin.grippers.latest.poses[:, 3:], axis=1), 1.0)
    status = twin.status(1.3)
    assert status["rejected_total"] == 5 and status["rejected_stamp_backwards"] == 1
    assert status["constraints"] == "project"
    assert status["particles_inside_gripper"] == twin.sim.violations(twin.state)["inside_gripper"]


# ---------------------------------------------------------------- stepping

def test_tick_anchors_then_steps_at_dt_with_interpolated_poses(twin, scene):
    assert twin.tick(0.0) == []                      # no clock yet (sim time before /clock)
    first = twin.tick(5.0)
    assert len(first) == 1 and first[0].time == 5.0
    np.testing.assert_array_equal(first[0].positions, scene.positions[0])
    twin.set_gripper_poses(5.0, grippers_at(0.0), arrival=5.0)
    twin.set_gripper_poses(5.0 + 4 * DT, grippers_at(0.04), arrival=5.0 + 4 * DT)
    states = twin.tick(5.0 + 2 * DT)
    assert [round((s.time - 5.0) / DT, 9) for s in states] == [1, 2]
    # the poses applied at the step ending at 5 + 2 dt are the interpolation at that time
    np.testing.assert_allclose(states[-1].gripper_poses[:, 0], [0.02, 0.07], atol=1e-9)
    assert all(s.is_finite() for s in states)
    assert twin.steps == 2 and twin.step_time.last > 0


def test_next_due_is_when_tick_takes_the_next_step(twin):
    assert twin.next_due() is None                   # unanchored: the first tick anchors
    twin.tick(1.0)
    due = twin.next_due()
    assert due == pytest.approx(1.0 + 0.5 * DT)
    assert twin.tick(due - 1e-6) == []               # just before: nothing to do
    assert len(twin.tick(due)) == 1                  # at it: one step, to 1 + dt
    assert twin.next_due() == pytest.approx(1.0 + 1.5 * DT)
    twin.halted = "test"
    assert twin.next_due() is None                   # halted: no step ahead
    twin.reset()
    assert twin.next_due() is None


def test_lag_resync(twin):
    twin.tick(1.0)
    twin.tick(1.0 + DT)
    out = twin.tick(10.0)  # far behind: re-synchronised to the clock, not 500 steps
    assert 1 <= len(out) <= twin.max_steps_per_tick
    assert abs(twin.state.time - 10.0) <= DT
    assert twin.events["lag_resync"] == 1


def test_lag_resync_moves_kinematics_to_the_new_time(twin):
    """After a resync the first step sees the grippers move over one dt (here 0.1 m/s),
    not the whole skipped span at once."""
    twin.input_timeout_s = 100.0      # the poses kept coming; only the model fell behind
    twin.tick(1.0)
    twin.set_gripper_poses(1.0, grippers_at(0.0), arrival=1.0)
    twin.tick(1.0 + DT)
    with recorded_steps(twin) as seen:
        twin.set_gripper_poses(9.9, grippers_at(0.1 * 8.9), arrival=9.9)
        twin.set_gripper_poses(10.0, grippers_at(0.1 * 9.0), arrival=10.0)
        out = twin.tick(10.0)
    assert twin.events["lag_resync"] == 1 and len(out) == 1
    before, after = seen[0]
    np.testing.assert_allclose(after[:, 0] - before[:, 0], 0.1 * DT, atol=1e-9)   # was 0.9 m in one step
    np.testing.assert_allclose(after[:, 0], 0.1 * 9.0 + np.array([0.0, 0.05]), atol=1e-9)


def test_reset_returns_to_initial_state(twin, scene):
    twin.tick(1.0)
    for k in range(1, 4):
        twin.tick(1.0 + k * DT)
    assert not np.array_equal(twin.state.positions, scene.positions[0])
    twin.set_gripper_poses(2.0, grippers_at(0.0), arrival=2.0)
    twin.reset()
    assert not twin.anchored and twin.grippers.latest is None
    np.testing.assert_array_equal(twin.state.positions, scene.positions[0])
    twin.set_gripper_poses(0.5, grippers_at(0.0), arrival=0.5)  # earlier stamps are fine after a reset


def test_set_state_from_observed_cloud(twin):
    rng = np.random.default_rng(1)
    pos = rng.uniform(-0.05, 0.05, (30, 3))
    twin.set_state(pos, None, np.arange(30) % 2, stamp=3.0)
    assert twin.num_particles == 30 and twin.state.time == 3.0
    assert np.all(twin.state.velocity_history == 0)
    assert len(twin.tick(3.0 + DT)) == 1
    for bad, reason in [(dict(material=np.full(30, 7)), "unknown_material"),
                        (dict(material=None), "bad_cloud"),
                        (dict(positions=np.zeros((0, 3)), material=np.zeros(0)), "empty_cloud"),
                        (dict(positions=np.full((30, 3), np.nan)), "non_finite"),
                        (dict(positions=np.zeros((30000, 3)), material=np.zeros(30000)), "too_many_particles")]:
        args = dict(positions=pos, velocities=None, material=np.zeros(30))
        args.update(bad)
        with pytest.raises(InputRejected) as info:
            twin.set_state(**args)
        assert info.value.reason == reason
    assert twin.num_particles == 30


def test_non_finite_state_halts_and_reset_recovers(twin):
    twin.tick(1.0)
    assert len(twin.tick(1.0 + DT)) == 1
    params = [p for p in twin.sim.model.parameters()]
    saved = [p.detach().clone() for p in params]
    with torch.no_grad():
        for p in params:
            p.fill_(float("nan"))
    try:
        good = twin.state
        assert twin.tick(1.0 + 2 * DT) == []
        assert twin.halted and twin.state is good and twin.state.is_finite()
        assert twin.tick(1.0 + 3 * DT) == []              # stays halted: nothing to publish
        assert twin.status(1.1)["state_finite"] is False
        with pytest.raises(InputRejected):
            twin.preview([PlanPoint(0.1, grippers_at(0.0))], max_steps=100)
    finally:
        with torch.no_grad():
            for p, s in zip(params, saved):
                p.copy_(s)
    twin.reset()
    assert not twin.halted
    twin.tick(2.0)
    assert len(twin.tick(2.0 + DT)) == 1


# ---------------------------------------------------------------- preview

def test_plan_schedule_resamples_at_dt():
    now_g = grippers_at(0.0)
    now_c = np.array([0, 0, 0, 0, 0, 0, 1.0])
    times, g, c = plan_schedule([PlanPoint(10 * DT, grippers_at(0.1))], DT, now_g, now_c, max_steps=100)
    assert len(times) == 10
    np.testing.assert_allclose(g[:, 0, 0], 0.01 * np.arange(1, 11), atol=1e-12)
    np.testing.assert_allclose(c, np.tile(now_c, (10, 1)))
    for points, reason in [([], "empty_plan"),
                           ([PlanPoint(0.0, now_g)], "empty_plan"),
                           ([PlanPoint(0.2, now_g), PlanPoint(0.1, now_g)], "bad_plan"),
                           ([PlanPoint(10.0, now_g)], "plan_too_long"),
                           ([PlanPoint(0.1, now_g[:1])], "gripper_count"),
                           ([PlanPoint(0.1, grippers_at(np.inf))], "non_finite")]:
        with pytest.raises(InputRejected) as info:
            plan_schedule(points, DT, now_g, now_c, max_steps=100)
        assert info.value.reason == reason


def test_preview_does_not_disturb_the_twin(twin):
    twin.tick(1.0)
    twin.tick(1.0 + DT)
    before = twin.state.copy()
    seen = []
    result = twin.preview([PlanPoint(0.5, grippers_at(0.02)), PlanPoint(100 * DT, grippers_at(0.05))],
                          max_steps=200, on_state=lambda k, t, s: seen.append((k, t)))
    assert len(result.states) == 100 and len(seen) == 100
    np.testing.assert_allclose(result.times_from_start, DT * np.arange(1, 101))
    assert result.states[-1].time == pytest.approx(before.time + 100 * DT)
    np.testing.assert_allclose(result.states[-1].gripper_poses[:, 0], [0.05, 0.10])
    assert twin.state.time == before.time
    np.testing.assert_array_equal(twin.state.positions, before.positions)
    np.testing.assert_array_equal(twin.state.velocity_history, before.velocity_history)
    np.testing.assert_array_equal(twin.state.gripper_poses, before.gripper_poses)
    assert not np.array_equal(result.states[-1].positions, before.positions)
    print(f"preview of 100 steps, 100 particles: {1000 * result.elapsed_s:.0f} ms "
          f"({10 * result.elapsed_s:.1f} ms/step)")


# ---------------------------------------------------------------- building from checkpoint + scene

def test_build_twin_from_bag_and_mismatches(tmp_path, ckpt, scene):
    from tie_ros.data.bags import write_episode_bag
    bag = write_episode_bag(scene, tmp_path / "scene_bag")
    twin = build_twin(ckpt.path, str(bag))
    assert twin.num_particles == 100 and twin.gripper_names == ["finger_0", "finger_1"]
    np.testing.assert_allclose(twin.state.positions, scene.positions[0], atol=1e-7)
    with pytest.raises(SceneError, match="not found"):
        build_twin(ckpt.path, str(tmp_path / "no_such_bag"))
    other = make_episode(frames=3, particles=20)
    other.materials[1].name = "honey"
    with pytest.raises(SceneError, match="honey"):
        twin_from_episode(ckpt, other)
    with pytest.raises(checkpoint.CheckpointError):
        build_twin(str(tmp_path / "missing.pt"), str(bag))


# ---------------------------------------------------------------- previews in a worker process

@pytest.fixture(scope="module")
def scene_bag(tmp_path_factory, scene):
    from tie_ros.data.bags import write_episode_bag
    return str(write_episode_bag(scene, tmp_path_factory.mktemp("bag") / "scene_bag"))


def wait_ready(worker, seconds=60.0):
    import time
    end = time.monotonic() + seconds
    while not worker.ready() and time.monotonic() < end and worker.state == "starting":
        time.sleep(0.05)
    return worker.ready()


def test_preview_in_worker_process_equals_preview_here(ckpt, scene_bag):
    from tie_ros.runtime.preview_worker import PreviewWorker
    twin = build_twin(ckpt.path, scene_bag, FP32)
    worker = PreviewWorker(ckpt.path, scene_bag, FP32)
    try:
        assert wait_ready(worker), worker.state
        import tie_ros   # the child runs the same copy of the package as this process
        assert worker.info["tie_ros"] == str(Path(tie_ros.__file__).resolve())
        twin.tick(1.0)
        plan = [PlanPoint(0.5, grippers_at(0.02)), PlanPoint(60 * DT, grippers_at(0.05))]
        here, there = twin.preview(plan, 200), twin.preview(plan, 200, worker=worker)
        assert len(there.states) == len(here.states) == 60
        for a, b in zip(here.states, there.states):
            np.testing.assert_array_equal(a.positions, b.positions)
            assert a.time == b.time
        # a caller that stops early (an exception in on_state) leaves the worker in step
        with pytest.raises(KeyError):
            twin.preview(plan, 200, on_state=lambda k, t, s: {}[k] if k == 3 else None, worker=worker)
        again = twin.preview(plan, 200, worker=worker)
        np.testing.assert_array_equal(again.states[-1].positions, here.states[-1].positions)
    finally:
        worker.close()
    assert worker.state == "closed" and worker._proc.poll() is not None


def test_preview_goes_on_here_when_the_worker_dies(ckpt, scene_bag):
    from tie_ros.runtime.preview_worker import PreviewWorker
    twin = build_twin(ckpt.path, scene_bag, FP32)
    worker = PreviewWorker(ckpt.path, scene_bag, FP32)
    assert wait_ready(worker), worker.state
    twin.tick(1.0)
    plan = [PlanPoint(300 * DT, grippers_at(0.03))]   # more states than the socket buffers: the worker is mid-plan
    here = twin.preview(plan, 400)

    def kill_at_10(k, t, state):
        if k == 10:
            worker._proc.kill()
            worker._proc.wait()
    result = twin.preview(plan, 400, on_state=kill_at_10, worker=worker)
    assert len(result.states) == 300 and twin.events["preview_worker_lost"] == 1
    assert worker.state.startswith("failed")
    np.testing.assert_allclose(result.states[-1].positions, here.states[-1].positions, atol=1e-9)
    # a worker that cannot start says why and is never used
    bad = PreviewWorker(ckpt.path + ".missing", scene_bag, FP32)
    assert not wait_ready(bad) and "not found" in bad.state.lower(), bad.state
    bad.close()


def test_run_preview_gives_the_done_fields_and_refusals(twin):
    from tie_ros.runtime.previews import run_preview
    twin.tick(1.0)
    clouds = []
    done, refused = run_preview(twin, [PlanPoint(0.05, grippers_at(0.02))], 1.0, 100, None,
                                lambda state, t: clouds.append(t))
    assert refused is None and done["ok"] and done["steps"] == len(clouds) == 3 and done["ran_in"] == "node thread"
    assert done["last_stamp"] == pytest.approx(clouds[-1]) and clouds[0] == pytest.approx(1.0 + DT)
    done, refused = run_preview(twin, [], 1.0, 100, None, lambda state, t: None)
    assert not done["ok"] and refused.reason == done["reason"].split(":")[0]

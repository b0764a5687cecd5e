"""Hard geometric constraints, leak counts and boundary features (tie_ros.core.constraints),
and the one step function every caller goes through (rollout.Simulator.step)."""
from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import pytest
import torch

from conftest import make_episode
from ros_helpers import save_test_checkpoint
from tie_ros.sim import checkpoint
from tie_ros.sim.checkpoint import Checkpoint, RuntimeOptions
from tie_ros.core.constraints import SceneConstraints, container_inside
from tie_ros.core.episode import BoxShape
from tie_ros.sim.rollout import PhysicsConfig, Simulator, TwinState
from tie_ros.data.scenes.common import box_walls

torch.set_num_threads(1)
S = 0.025            # spacing
M = 0.5 * S          # the default margin
FLOOR_ONLY = [BoxShape("floor", [0.5, 0.5, 0.025], [0.0, 0.0, -0.025, 0.0, 0.0, 0.0, 1.0])]
BOX = box_walls(0.2, 0.1, 0.3, 0.05)      # inside: |x| < 0.2, |y| < 0.1, z > 0
FINGER = BoxShape("finger", [0.02, 0.03, 0.05])
IDENTITY = np.array([0, 0, 0, 0, 0, 0, 1.0])


def pose(x=0.0, y=0.0, z=0.0, yaw=0.0):
    return np.array([x, y, z, 0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)])


def solids(walls=BOX, grippers=(FINGER,)):
    return SceneConstraints(walls, list(grippers), M)


def test_container_inside_from_the_walls():
    lower, upper = container_inside(BOX)
    np.testing.assert_allclose(lower, [-0.2, -0.1, 0.0])
    np.testing.assert_allclose(upper[:2], [0.2, 0.1])
    assert upper[2] == np.inf                                   # open top
    lower, upper = container_inside(FLOOR_ONLY)
    assert lower[2] == 0.0 and np.isinf(lower[:2]).all() and np.isinf(upper).all()
    assert np.isinf(container_inside([])[0]).all()


def test_a_particle_1cm_inside_a_wall_goes_to_the_inner_face_plus_margin():
    c = solids()
    p = np.array([[0.21, 0.0, 0.1],      # 1 cm into the +x wall
                  [-0.205, 0.02, 0.1],   # 5 mm into the -x wall
                  [0.0, 0.0, 0.1]])      # free: untouched
    out, moved = c.project(p, np.zeros(3, int), [], IDENTITY, [pose(5.0)])
    np.testing.assert_allclose(out[0], [0.2 - M, 0.0, 0.1])
    np.testing.assert_allclose(out[1], [-0.2 + M, 0.02, 0.1])
    np.testing.assert_array_equal(out[2], p[2])
    assert moved.tolist() == [True, True, False]


def test_below_the_floor_and_outside_the_box_are_clamped_in():
    c = solids()
    p = np.array([[0.05, 0.0, -0.01],    # in the floor
                  [0.0, 0.0, -0.3],      # far below the floor (tunnelled through it)
                  [0.6, 0.5, 0.2]])      # outside beside the box
    out, _ = c.project(p, np.zeros(3, int), [], IDENTITY, [pose(5.0)])
    np.testing.assert_allclose(out[0], [0.05, 0.0, M])
    np.testing.assert_allclose(out[1], [0.0, 0.0, M])
    np.testing.assert_allclose(out[2], [0.2 - M, 0.1 - M, 0.2])
    assert not c.violations(out, IDENTITY, [pose(5.0)])["outside_container"]


def test_a_container_that_moved_and_turned_carries_its_inside():
    c = solids()
    moved = pose(0.5, 0.2, 0.1, yaw=math.pi / 2)   # box now long along y, centred at (0.5, 0.2)
    p = np.array([[0.5, 0.2 + 0.15, 0.2],           # inside the turned box (|local x| = 0.15 < 0.2)
                  [0.5 + 0.15, 0.2, 0.2]])          # outside: local y = -0.15, beyond 0.1
    out, moved_mask = c.project(p, np.zeros(2, int), [], moved, [pose(5.0)])
    assert moved_mask.tolist() == [False, True]
    np.testing.assert_allclose(out[1], [0.5 + 0.1 - M, 0.2, 0.2], atol=1e-12)


def test_a_particle_inside_a_moving_gripper_is_pushed_out_of_it_where_it_now_is():
    c = solids(FLOOR_ONLY)
    finger = pose(0.1, 0.0, 0.1, yaw=math.pi / 2)   # turned: its 0.02 half extent now lies along y
    p = np.array([[0.1, 0.005, 0.1],                 # 5 mm off the finger's centre along world y
                  [0.1, 0.0, 0.2]])                  # above the finger: free
    out, moved = c.project(p, np.zeros(2, int), [], IDENTITY, [finger])
    np.testing.assert_allclose(out[0], [0.1, 0.02 + M, 0.1], atol=1e-12)
    assert moved.tolist() == [True, False]
    assert c.violations(p, IDENTITY, [finger])["inside_gripper"] == 1
    assert c.violations(out, IDENTITY, [finger])["inside_gripper"] == 0


def test_a_rigid_body_crossing_a_wall_is_moved_back_as_a_whole():
    c = solids()
    cube = np.stack(np.meshgrid(*[np.arange(4) * S] * 3, indexing="ij"), -1).reshape(-1, 3)
    body = cube + [0.2 - 2 * S, 0.0, -0.01]          # two layers through the +x wall and 1 cm into the floor
    water = np.array([[0.0, 0.0, 0.05]])
    p = np.concatenate([body, water])
    material = np.array([1] * len(body) + [0])
    out, moved = c.project(p, material, [1], IDENTITY, [pose(5.0)])
    shift = out[:-1] - body
    np.testing.assert_allclose(shift, np.broadcast_to(shift[0], shift.shape), atol=1e-12)   # one translation
    np.testing.assert_allclose(shift[0], [-(S + M), 0.0, 0.01 + M], atol=1e-12)
    assert moved[:-1].all() and not moved[-1]
    assert sum(c.violations(out, IDENTITY, [pose(5.0)]).values()) == 0


def test_violations_count_each_kind_without_margin():
    c = solids()
    finger = pose(0.0, 0.0, 0.1)
    p = np.array([[0.0, 0.0, 0.1],      # in the finger
                  [0.3, 0.0, 0.1],      # outside the box, beyond the +x wall
                  [0.22, 0.0, 0.1],     # inside the +x wall: outside the container too
                  [0.1, 0.0, 0.005],    # inside, closer than the margin: allowed
                  [np.nan, 0.0, 0.0]])  # lost: outside
    assert c.violations(p, IDENTITY, [finger]) == {"outside_container": 3, "inside_wall": 1, "inside_gripper": 1}


def test_boundary_features_by_hand():
    c = solids(FLOOR_ONLY, ())
    R = 0.045
    p = np.array([[0.0, 0.0, 0.02],     # 2 cm above the floor
                  [0.0, 0.0, 0.06],     # beyond R: zero
                  [0.0, 0.0, -0.01]])   # inside the floor: its nearest face, closeness 1 - 0.01/R... inside
    f = c.boundary_features(p, IDENTITY, [], R)
    np.testing.assert_allclose(f[0], [0.0, 0.0, 0.02 / R, 1 - 0.02 / R])
    np.testing.assert_array_equal(f[1], 0.0)
    np.testing.assert_allclose(f[2], [0.0, 0.0, -0.01 / R, 1 - 0.01 / R])
    # the nearer of two surfaces: a corner of the box (1 cm from the -x wall, 3 cm above the floor)
    f = solids((BOX), ()).boundary_features(np.array([[-0.19, 0.0, 0.03]]), IDENTITY, [], R)
    np.testing.assert_allclose(f[0], [0.01 / R, 0.0, 0.0, 1 - 0.01 / R])
    # a gripper counts as a surface too, at its pose
    f = solids(FLOOR_ONLY, (FINGER,)).boundary_features(np.array([[0.0, 0.0, 0.2]]), IDENTITY,
                                                       [pose(0.0, 0.0, 0.2 + 0.05 + 0.01)], R)
    np.testing.assert_allclose(f[0], [0.0, 0.0, -0.01 / R, 1 - 0.01 / R])


def test_surface_samples_are_dense_enough_for_the_radius():
    """Every point within R - (half the sample diagonal) of a face has a surface sample
    within R: with samples at most one spacing apart, up to 0.041 m for S = 0.025 and
    R = 0.045, well beyond the 0.5 S margin where constrained particles sit."""
    from tie_ros.core.kinematics import sample_box_surface
    samples = sample_box_surface([0.2, 0.1, 0.15], S)
    rng = np.random.default_rng(0)
    reach = math.sqrt(0.045 ** 2 - (S * math.sqrt(2) / 2) ** 2)
    points = np.column_stack([rng.uniform(-0.2, 0.2, 500), rng.uniform(-0.1, 0.1, 500),
                              0.15 + rng.uniform(0.0, reach - 1e-6, 500)])
    nearest = np.min(np.linalg.norm(points[:, None] - samples[None], axis=-1), axis=1)
    assert nearest.max() <= 0.045


# ---------------------------------------------------------------- the step, through every caller

def leaky_scene(frames=12):
    """A closed-box episode whose random-weight model flings particles several cm a step."""
    episode = make_episode(frames=frames, particles=60, grippers=1)
    episode.container_walls = box_walls(0.15, 0.15, 0.4, 0.05)
    episode.gripper_shapes = [FINGER]
    episode.gripper_poses[:, 0, :3] = [0.05, 0.0, 0.15]
    episode.gripper_poses[:, 0, 3:] = [0, 0, 0, 1]
    episode.container_poses[:] = IDENTITY
    episode.spacing = S
    c = SceneConstraints(episode.container_walls, episode.gripper_shapes, M)
    for t in range(frames):   # a physical truth: every frame inside
        moved = episode.positions[t].astype(np.float64) + [0.0, 0.0, 0.12]
        episode.positions[t] = c.corrected(moved, IDENTITY, episode.gripper_poses[t])
    return episode


@pytest.fixture(scope="module")
def leaky(tmp_path_factory):
    episode = leaky_scene()
    path = save_test_checkpoint(tmp_path_factory.mktemp("ckpt") / "leaky.pt", episode, radius=0.05)
    ckpt = Checkpoint.load(path)
    ckpt.stats["acceleration_std"] = [30.0] * 3      # model outputs of order 1 -> tens of cm a step
    ckpt.save(path)                                  # the preview worker reads the file
    return Checkpoint.load(path), episode


def count_leaks(frames, episode):
    c = SceneConstraints(episode.container_walls, episode.gripper_shapes, 0.0)
    return sum(sum(c.violations(p, episode.container_poses[t], episode.gripper_poses[t]).values())
               for t, p in enumerate(frames))


def callers(ckpt, episode, tmp_path):
    """Each entry point's predicted frames for the episode (what it publishes or scores)."""
    from tie_ros.tools import evaluate, report_jobs, stability, train
    from tie_ros.runtime.twin import PlanPoint
    from tie_ros.runtime.twin_build import twin_from_episode
    out = {}
    source = evaluate.EpisodeSource("leaky", episode)
    out["evaluate"] = evaluate.evaluate_offline(ckpt, source, None)[1]
    out["stability"] = stability.safe_rollout(
        ckpt.simulator(episode.container_walls, episode.gripper_shapes), episode)[0]
    sim = ckpt.simulator(episode.container_walls, episode.gripper_shapes)
    stepped = []
    real = sim.step
    sim.step = lambda *a: stepped.append(real(*a)) or stepped[-1]
    report_jobs.one_step_m3se(sim, episode, episode.num_frames - 1, frames=5)
    out["report one-step"] = [s.positions for s in stepped]
    model, cfg = ckpt.build_model(), ckpt.model_config
    sampler = _Sampler(episode)
    sampler_sims = train.Pusher(train.episode_simulators(model, sampler, ckpt.stats, cfg, episode.materials,
                                                         ckpt.physics, "cpu"), sampler)
    from tie_ros.sim.rollout import state_from_episode
    out["train pushforward"] = [sampler_sims(0, state_from_episode(episode, 0, cfg.history), 0, 8).positions]
    twin = twin_from_episode(ckpt, episode, scene_name="leaky", model_name="leaky")
    live = []
    for k in range(1, 8):
        t = float(episode.stamps()[k])
        twin.set_gripper_poses(t, episode.gripper_poses[k], t)
        twin.set_container_pose(t, episode.container_poses[k], t)
        state = twin.step(now=t)
        live.append(twin.state.positions if state is None else state.positions)
    out["twin"] = live
    plan = [PlanPoint(10 * episode.dt, episode.gripper_poses[-1])]
    out["preview"] = [s.positions for s in twin.preview(plan, 20).states]
    return out


class _Sampler:   # what train.Pusher and episode_simulators read of a FrameSampler
    def __init__(self, episode):
        self.episodes = [episode]


def test_every_caller_steps_through_the_constraints(leaky, tmp_path):
    """The random-weight model flings particles out of the box; with the checkpoint's
    default constraints no caller's frames leak, with constraints none they all do: a
    caller that stepped the model itself would show up here."""
    ckpt, episode = leaky
    assert ckpt.physics.constraints == "project"
    for name, frames in callers(ckpt, episode, tmp_path).items():
        assert len(frames) and count_leaks(frames, episode) == 0, name
    loose = dataclasses.replace(ckpt, physics=PhysicsConfig(constraints="none"))
    for name, frames in callers(loose, episode, tmp_path).items():
        assert count_leaks(frames, episode) > 0, name


def test_the_preview_worker_steps_through_the_constraints(leaky, tmp_path):
    from tie_ros.data.bags import write_episode_bag
    from tie_ros.runtime.preview_worker import PreviewWorker
    from tie_ros.runtime.twin import PlanPoint
    from tie_ros.runtime.twin_build import twin_from_episode
    ckpt, episode = leaky
    bag = write_episode_bag(episode, tmp_path / "leaky_bag")
    worker = PreviewWorker(ckpt.path, str(bag), RuntimeOptions(precision="fp32", threads=1))
    try:
        deadline = time.monotonic() + 60
        while not worker.ready() and worker.state == "starting" and time.monotonic() < deadline:
            time.sleep(0.05)
        assert worker.ready(), worker.state
        twin = twin_from_episode(ckpt, episode, scene_name="leaky", model_name="leaky",
                                 options=RuntimeOptions(precision="fp32"))
        plan = [PlanPoint(10 * episode.dt, episode.gripper_poses[-1])]
        there = twin.preview(plan, 20, worker=worker)
        assert twin.events["preview_worker_lost"] == 0      # the worker rolled it out
        here = twin.preview(plan, 20)
        frames = [s.positions for s in there.states]
        assert count_leaks(frames, episode) == 0
        np.testing.assert_allclose(frames[-1], here.states[-1].positions, atol=1e-9)
    finally:
        worker.close()


def test_the_step_keeps_tangential_velocity_and_drops_the_normal_one_into_a_wall(leaky):
    """Model velocities replaced by a hand-made field (the constraint stage is under test):
    straight down at 1 m/s plus 0.3 m/s along x, from 1 cm above the floor."""
    ckpt, episode = leaky
    sim = ckpt.simulator(episode.container_walls, [], RuntimeOptions(precision="fp32"))
    state = TwinState(np.array([[0.0, 0.0, 0.01]]), np.zeros((3, 1, 3)), np.zeros(1, np.int64), IDENTITY.copy(),
                      np.zeros((0, 7)))
    sim.predict_velocities = lambda *a: np.array([[0.3, 0.0, -1.0]])
    nxt = sim.step(state, IDENTITY, np.zeros((0, 7)))
    dt = episode.dt
    np.testing.assert_allclose(nxt.positions[0], [0.3 * dt, 0.0, M])
    np.testing.assert_allclose(nxt.velocities[0], [0.3, 0.0, (M - 0.01) / dt])
    np.testing.assert_allclose(nxt.positions, state.positions + nxt.velocities * dt)   # integration holds
    off = Simulator.create(sim.model, sim.model_config, sim.stats, episode.materials, episode.container_walls, [],
                           dt=dt, spacing=S, physics=PhysicsConfig(constraints="none"))
    off.predict_velocities = sim.predict_velocities
    assert off.step(state, IDENTITY, np.zeros((0, 7))).positions[0, 2] < 0


def test_physics_config_is_validated_and_stored(tmp_path, leaky):
    with pytest.raises(ValueError, match="constraints must be one of"):
        PhysicsConfig(constraints="clamp")
    ckpt, _ = leaky
    assert ckpt.physics_with("none").constraints == "none" and ckpt.physics.constraints == "project"
    assert ckpt.simulator([], [], constraints="none").physics.constraints == "none"
    with pytest.raises(checkpoint.CheckpointError, match="constraints must be one of"):
        ckpt.physics_with("soft")
    with pytest.raises(checkpoint.CheckpointError, match="constraints must be one of"):
        Checkpoint.from_payload({**ckpt.to_payload(), "physics": {"constraints": "soft"}}, ckpt.path)
    with pytest.raises(checkpoint.CheckpointError, match="unknown config key"):
        Checkpoint.from_payload({**ckpt.to_payload(), "physics": {"walls": 1}}, ckpt.path)

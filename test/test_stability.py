"""Stability suite: the input transforms do what they say, teacher-case overrides leave
the training range, and failure detection fires on an exploding rollout, not on truth."""
import numpy as np
import pytest

from conftest import make_episode
from tie_ros.tools import stability
from tie_ros.sim.rollout import TwinState
from tie_ros.data.scenes import fluid_shake, load_scene, rice_grip


def _angle(q0, q1):
    """Rotation angle (rad) between unit quaternions, elementwise over leading axes."""
    return 2 * np.arccos(np.clip(np.abs(np.sum(q0 * q1, axis=-1)), 0, 1))


def test_pose_noise_perturbs_inputs_only():
    ep = make_episode(frames=400, particles=10, grippers=2)
    noisy = stability.add_pose_noise(ep, std_position=2e-3, std_angle_deg=1.0, seed=3)
    # truth and frame 0 untouched
    assert np.array_equal(noisy.positions, ep.positions) and np.array_equal(noisy.velocities, ep.velocities)
    assert np.array_equal(noisy.container_poses[0], ep.container_poses[0])
    assert np.array_equal(noisy.gripper_poses[0], ep.gripper_poses[0])
    # position noise: zero mean, the requested std per axis
    dp = np.concatenate([(noisy.container_poses[1:, :3] - ep.container_poses[1:, :3]).ravel(),
                         (noisy.gripper_poses[1:, :, :3] - ep.gripper_poses[1:, :, :3]).ravel()])
    assert abs(dp.mean()) < 2e-4 and dp.std() == pytest.approx(2e-3, rel=0.1)
    # orientation noise: unit quaternions, |angle| ~ half-normal with std 1 deg
    q = noisy.gripper_poses[1:, :, 3:]
    assert np.allclose(np.linalg.norm(q, axis=-1), 1.0)
    angles = np.rad2deg(_angle(q, ep.gripper_poses[1:, :, 3:]))
    assert np.sqrt(np.mean(angles ** 2)) == pytest.approx(1.0, rel=0.15)
    # deterministic in the seed, different across seeds; the source episode is not modified
    again = stability.add_pose_noise(ep, std_position=2e-3, std_angle_deg=1.0, seed=3)
    assert np.array_equal(again.gripper_poses, noisy.gripper_poses)
    assert not np.array_equal(stability.add_pose_noise(ep, seed=4).gripper_poses, noisy.gripper_poses)
    assert np.array_equal(ep.gripper_poses, make_episode(frames=400, particles=10, grippers=2).gripper_poses)


def test_drop_mask_counts():
    kept = stability.drop_mask(101, 0.3, seed=1)
    assert kept[0] and (~kept).sum() == 30
    assert np.array_equal(kept, stability.drop_mask(101, 0.3, seed=1))
    with pytest.raises(ValueError):
        stability.drop_mask(10, 1.0)


def test_dropped_messages_hold_last_received_pose():
    ep = make_episode(frames=60, particles=10, grippers=2)
    out = stability.drop_pose_messages(ep, 0.3, seed=5, policy="hold")
    kept = stability.drop_mask(60, 0.3, seed=5)
    assert np.array_equal(out.positions, ep.positions)
    last = 0
    for t in range(60):
        if kept[t]:
            last = t
            assert np.array_equal(out.gripper_poses[t], ep.gripper_poses[t])
            assert np.array_equal(out.container_poses[t], ep.container_poses[t])
        else:
            assert np.array_equal(out.gripper_poses[t], ep.gripper_poses[last])
            assert np.array_equal(out.container_poses[t], ep.container_poses[last])
    assert out.meta["stability"]["dropped"] == 18


def test_dropped_messages_node_policy_extrapolates_like_the_twin():
    """make_episode's grippers move at constant linear and angular velocity, so the node's
    policy (extrapolate the two latest samples up to 0.1 s) recovers dropped poses exactly
    within that horizon, and holds beyond it; holding does not recover them."""
    ep = make_episode(frames=80, particles=10, grippers=2)
    kept = stability.drop_mask(80, 0.3, seed=7)
    node = stability.drop_pose_messages(ep, 0.3, seed=7, policy="node")
    hold = stability.drop_pose_messages(ep, 0.3, seed=7, policy="hold")
    checked = 0
    for t in range(2, 80):
        received = [k for k in range(t) if kept[k]]
        if kept[t] or len(received) < 2 or received[-1] - received[-2] != 1:
            continue
        ahead = (t - received[-1]) * ep.dt
        if ahead <= 0.1 + 1e-9:
            assert np.allclose(node.gripper_poses[t], ep.gripper_poses[t], atol=1e-9)
            assert not np.allclose(hold.gripper_poses[t], ep.gripper_poses[t], atol=1e-9)
            checked += 1
    assert checked >= 5
    with pytest.raises(ValueError, match="policy"):
        stability.drop_pose_messages(ep, 0.3, policy="guess")


def test_teacher_overrides_leave_the_training_range():
    cfg = load_scene("fluid_shake")
    fast = load_scene("fluid_shake", stability.fast_container_overrides(cfg, 2.0))

    def speed(c):
        setup = fluid_shake.build(c, np.random.default_rng(9000))
        t = np.arange(0, 5, c.dt)
        xy = np.array([setup.container_pose(x)[:2] for x in t])
        return np.abs(np.diff(xy, axis=0)).max() / c.dt

    assert speed(fast) == pytest.approx(2 * speed(cfg), rel=0.05)
    grip_cfg = load_scene("rice_grip", stability.gripper_out_of_range_overrides(load_scene("rice_grip")))
    base = load_scene("rice_grip")
    for seed in range(5):
        p = rice_grip.build(grip_cfg, np.random.default_rng(seed)).params
        total = (grip_cfg.num_frames - 1) * grip_cfg.dt
        assert p["gap_closed"] / p["block_width_along_grip"] < base.closed_fraction_range[0]
        assert p["t_close_end"] / total < base.close_end_range[0]
    assert stability.long_frames(cfg) == 3 * (cfg.num_frames - 1) + 1
    with pytest.raises(ValueError):
        stability.fast_container_overrides(base)


def test_failure_detection_fires_on_explosion_not_on_truth():
    ep = make_episode(frames=40, particles=60, grippers=0)
    truth_p = ep.positions.astype(np.float64)
    ok = stability.judge(truth_p, ep.velocities.astype(np.float64), ep, ep.spacing)
    assert ok["failure_step"] is None and ok["finite"] and not ok["failed"] and ok["position_m3se"] == 0.0
    # exploding rollout: particles fly apart from the centre, exponentially
    centre = truth_p.mean(axis=1, keepdims=True)
    growth = 1.3 ** np.arange(40)[:, None, None]
    boom = centre + (truth_p - centre) * growth
    bad = stability.judge(boom, np.gradient(boom, ep.dt, axis=0), ep, ep.spacing)
    assert bad["failed"] and 0 < bad["failure_step"] < 40
    assert bad["failure_reason"] in ("out of bounds", "density", "error")
    # a rollout that turns NaN: failure "non-finite" at that frame, finite = False
    nan = truth_p.copy()
    nan[25:] = np.nan
    res = stability.judge(nan, ep.velocities.astype(np.float64), ep, ep.spacing)
    assert res["failure_step"] == 25 and res["failure_reason"] == "non-finite" and not res["finite"]
    assert res["finite_frames"] == 25 and res["m3se_finite_frames"] == 0.0


class _Exploding:
    """A stand-in simulator whose velocities double every step, then turn NaN."""

    class model_config:
        history = 1

    def __init__(self, nan_at):
        self.nan_at, self.k = nan_at, 0

    def set_rest_shapes(self, state):
        pass

    from tie_ros.sim.rollout import Simulator
    material_names = ["dough", "water"]            # conftest's episode
    unroll = Simulator.unroll                      # the real rollout loop around this step
    initial_state, material_index = Simulator.initial_state, Simulator.material_index

    def step(self, state, container_next, grippers_next):
        self.k += 1
        v = state.velocities * 2.0 + 0.01
        if self.k >= self.nan_at:
            v = v * np.nan
        return TwinState(state.positions + v / 60, v[None], state.material, container_next, grippers_next)


def test_safe_rollout_stops_at_non_finite_and_keeps_shape():
    ep = make_episode(frames=30, particles=20, grippers=0)
    p, v, why = stability.safe_rollout(_Exploding(nan_at=12), ep)
    assert p.shape == ep.positions.shape and "non-finite at step 12" in why
    assert np.isfinite(p[:12]).all() and np.isnan(p[12:]).all()
    res = stability.judge(p, v, ep, ep.spacing, stopped=why)
    assert res["failed"] and not res["finite"] and res["failure_step"] <= 12
    p, _, why = stability.safe_rollout(_Exploding(nan_at=10 ** 6), ep, steps=8)
    assert len(p) == 9 and why == ""

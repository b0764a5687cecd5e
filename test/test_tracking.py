"""Tracking observed clouds (tie_ros.sim.tracking): plain logic on a real Simulator (a
random-weight TIE+ Checkpoint saved and loaded) in a closed box."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from conftest import make_episode
from ros_helpers import save_test_checkpoint
from tie_ros.sim.checkpoint import Checkpoint
from tie_ros.core.episode import Material
from tie_ros.tools import accuracy
from tie_ros.tools.evaluate import EpisodeSource, evaluate_offline, main as evaluate_main
from tie_ros.data.scenes.common import box_walls
from tie_ros.sim import tracking
from tie_ros.sim.tracking import (ObserveOptions, Observation, SyntheticCamera, Tracker, TrackingConfig, discrepancy,
                                  synthetic_observation, voxel_resample)
from tie_ros.runtime.twin import InputRejected
from tie_ros.runtime.twin_build import twin_from_episode

torch.set_num_threads(1)
S = 0.025   # spacing


def lattice(nx, ny, nz, origin=(-0.1, -0.05, 0.02)):
    grid = np.stack(np.meshgrid(*(np.arange(n) for n in (nx, ny, nz)), indexing="ij"), -1).reshape(-1, 3)
    return np.asarray(origin) + S * grid.astype(np.float64)


@pytest.fixture(scope="module")
def scene():
    """Water (a 10 x 5 x 4 lattice) and a rigid 2 x 2 x 2 cube in a closed box |x|, |y| < 0.2, z > 0."""
    water, cube = lattice(10, 5, 4), lattice(2, 2, 2, origin=(0.12, 0.0, 0.02))
    frames = 4
    episode = make_episode(frames=frames, particles=len(water) + len(cube), grippers=0)
    episode.materials = [Material("water", "fluid"), Material("cube", "rigid")]
    episode.particle_material = np.r_[np.zeros(len(water)), np.ones(len(cube))].astype(np.int32)
    episode.positions = np.repeat(np.r_[water, cube][None], frames, 0).astype(np.float32)
    episode.velocities = np.zeros_like(episode.positions)
    episode.container_walls = box_walls(0.2, 0.2, 0.3, 0.05)
    episode.container_poses[:] = [0, 0, 0, 0, 0, 0, 1.0]
    episode.spacing = S
    return episode


@pytest.fixture(scope="module")
def sim(scene, tmp_path_factory):
    path = save_test_checkpoint(tmp_path_factory.mktemp("ckpt") / "track.pt", scene, radius=0.045)
    return Checkpoint.load(path).simulator(scene.container_walls, scene.gripper_shapes)


@pytest.fixture
def state(sim, scene):
    s = sim.initial_state(scene, 0)
    sim.set_rest_shapes(s)
    return s


def observed(points, material=None, fraction=1.0, seed=0, noise=0.0):
    rng = np.random.default_rng(seed)
    keep = rng.random(len(points)) < fraction
    q = points[keep] + rng.normal(0, noise, (int(keep.sum()), 3))
    return Observation(q, None if material is None else np.asarray(material)[keep])


def water(state):
    return state.material == 0


def test_config_rejects_bad_values_naming_the_key():
    for bad in [dict(gain=0.0), dict(gain=1.5), dict(iterations=0), dict(velocity_gain=-1),
                dict(support_spacings="far"), dict(reinit_after=True), dict(iterations=2.5),
                dict(height_passes=-1), dict(height_passes=1.5)]:
        with pytest.raises(ValueError, match=f"tracking.{next(iter(bad))}|integers"):
            TrackingConfig(**bad)


def test_an_exact_observation_moves_nothing_and_a_noisy_one_little(sim, state):
    """Observed points right on the particles (edges included) leave no residual; 30 % of
    them with 2 mm noise move the particles by less than the noise."""
    new, report = Tracker(TrackingConfig(), S).correct(sim, state, observed(state.positions, state.material))
    np.testing.assert_array_equal(new.positions, state.positions)
    assert report.discrepancy_before == pytest.approx(0.0, abs=1e-12)
    noisy = observed(state.positions, state.material, fraction=0.3, noise=0.002)
    new, _ = Tracker(TrackingConfig(), S).correct(sim, state, noisy)
    assert np.sqrt(((new.positions - state.positions) ** 2).sum(1).mean()) < 0.002


def test_a_shifted_partial_noisy_observation_pulls_the_water_toward_it(sim, state):
    """A shift of 0.4 spacings (a good model's error between two observations at 10 Hz);
    on a regular lattice one beyond half a spacing aliases to a neighbour's place."""
    truth = state.positions + [0.008, 0.0, 0.004]
    obs = observed(truth, state.material, fraction=0.3, noise=0.002)
    tracker = Tracker(TrackingConfig(), S)
    new, report = tracker.correct(sim, state, obs)
    w = water(state)
    before = np.linalg.norm(state.positions[w] - truth[w], axis=1).mean()
    after = np.linalg.norm(new.positions[w] - truth[w], axis=1).mean()
    assert after < 0.5 * before, (before, after)
    assert report.discrepancy_after < report.discrepancy_before and report.moved > 0
    assert tracker.corrections == 1 and tracker.reinits == 0
    # velocities follow the move (velocity_gain of it per elapsed time, here one dt)
    move = new.positions[w] - state.positions[w]
    np.testing.assert_allclose(new.velocities[w], 0.3 * move / sim.dt, atol=1e-9)


def test_an_occluded_part_follows_its_seen_neighbours_less_with_distance(sim, state):
    """Without the global height fits, the hidden part moves with the smooth correction of
    the seen one, less the farther it is; beyond support_spacings of every observed point
    it keeps its prediction."""
    truth = state.positions + [0.008, 0.0, 0.0]
    seen = state.positions[:, 0] < -0.02          # only the left part is observed
    obs = observed(truth[seen], state.material[seen])
    new, _ = Tracker(TrackingConfig(height_passes=0), S).correct(sim, state, obs)
    shift = new.positions[:, 0] - state.positions[:, 0]
    w = water(state)
    inner = w & (state.positions[:, 0] < -0.02 - 2 * S)      # observed, away from the occluder's edge
    near = w & ~seen & (state.positions[:, 0] < -0.02 + 3 * S)
    far = w & (state.positions[:, 0] > -0.02 + 5 * S)
    assert shift[inner].mean() > 0.6 * 0.008
    assert shift[inner].mean() > shift[near].mean() > shift[far].mean() > 0
    narrow = TrackingConfig(support_spacings=2.0, height_passes=0)
    new, _ = Tracker(narrow, S).correct(sim, state, obs)
    beyond = state.positions[:, 0] > -0.02 + narrow.support_spacings * S + S   # out of support of every point
    assert beyond.sum() > 50
    np.testing.assert_array_equal(new.positions[beyond], state.positions[beyond])


def test_a_hidden_part_shares_the_seen_parts_lift_and_stretch_in_height(sim, state):
    """A prediction that sits low and packs denser (the truth 4 mm higher and 15 % taller)
    seen on the left only: the height fits lift the water beyond every observed point's
    support too, each particle by its height; without them that part keeps its error."""
    w = water(state)
    truth = state.positions.copy()
    truth[w, 2] = 0.024 + 1.15 * (state.positions[w, 2] - 0.02)
    seen = w & (state.positions[:, 0] < -0.02)
    obs = observed(truth[seen], state.material[seen])
    narrow = dict(support_spacings=2.0, reinit_after=0)
    beyond = w & (state.positions[:, 0] > -0.02 + 3 * S)
    error = lambda positions: np.linalg.norm(positions[beyond] - truth[beyond], axis=1).mean()  # noqa: E731
    lifted, _ = Tracker(TrackingConfig(**narrow), S).correct(sim, state, obs)
    kept, _ = Tracker(TrackingConfig(height_passes=0, **narrow), S).correct(sim, state, obs)
    assert error(kept.positions) == pytest.approx(error(state.positions))
    assert error(lifted.positions) < 0.3 * error(state.positions), (error(lifted.positions), error(state.positions))
    top = beyond & (state.positions[:, 2] > 0.09)
    bottom = beyond & (state.positions[:, 2] < 0.03)
    rise = lifted.positions[:, 2] - state.positions[:, 2]
    assert rise[top].mean() > rise[bottom].mean() + 0.005   # a stretch, not only a lift
    np.testing.assert_array_equal(lifted.positions[~w], state.positions[~w])   # the cube is not observed


def test_height_fits_fit_each_body_to_its_own_points():
    """Two drops apart (more than BODY_LINK_SPACINGS): the one seen 5 mm higher lifts, the
    one seen where it is stays; the fits move nothing sideways."""
    left, right = lattice(4, 4, 4), lattice(4, 4, 4, origin=(0.1, -0.05, 0.02))
    p = np.r_[left, right]
    body = tracking.bodies(p, S)
    assert body[0] == 2 and len(set(body[1][:64])) == 1 and body[1][0] != body[1][-1]
    move = tracking._height_fits(p, np.r_[left + [0.0, 0.0, 0.005], right], body, S, TrackingConfig())
    np.testing.assert_allclose(move[:64, 2], 0.005 * 64 / 65, rtol=1e-6)   # a prior of one point
    np.testing.assert_array_equal(move[64:], 0.0)
    np.testing.assert_array_equal(move[:, :2], 0.0)


def test_a_rigid_body_moves_as_a_whole(sim, state):
    cube = state.material == 1
    truth = state.positions.copy()
    truth[cube] += [0.0, 0.008, 0.0]
    new, _ = Tracker(TrackingConfig(), S).correct(sim, state, observed(truth, state.material, fraction=0.6))
    body = new.positions[cube]
    shift = body - state.positions[cube]
    rest = state.positions[cube]
    pairwise = lambda x: np.linalg.norm(x[:, None] - x[None], axis=-1)   # noqa: E731
    np.testing.assert_allclose(pairwise(body), pairwise(rest), atol=1e-9)   # one rigid motion
    np.testing.assert_allclose(shift, shift.mean(0)[None].repeat(len(shift), 0), atol=1e-5)
    assert shift.mean(0)[1] > 0.004


def test_corrections_respect_the_container(sim, state):
    """An observation beyond the wall (a bad sensor) cannot pull particles out of the box."""
    truth = state.positions + [-0.2, 0.0, -0.05]     # through the x wall and the floor
    new, _ = Tracker(TrackingConfig(max_correction_spacings=10.0, reinit_after=0), S).correct(
        sim, state, observed(truth, state.material))
    assert sim.violations(new) == {"outside_container": 0, "inside_wall": 0, "inside_gripper": 0}
    assert (new.positions != state.positions).any()


def test_a_lift_within_reach_is_followed_not_reinitialised(sim, state):
    """The water observed 7 spacings higher (farther than reinit_spacings, within reach):
    each observation moves it up to max_correction_spacings, so the discrepancy falls
    under the threshold before reinit_after far ones in a row (the node's test lifts its
    scene beyond reach to see a re-initialisation)."""
    truth = state.positions[water(state)] + [0.0, 0.0, 7 * S]
    tracker = Tracker(TrackingConfig(reinit_after=2), S)
    s, errors = state, []
    for _ in range(4):
        s, report = tracker.correct(sim, s, Observation(truth, np.zeros(len(truth), np.int64)))
        errors.append(report.discrepancy_before)
    assert tracker.reinits == 0 and errors[0] > 4 * S
    assert errors[-1] < 0.5 * errors[0] and errors == sorted(errors, reverse=True)


def test_far_observations_reinitialise_with_each_materials_count(sim, state):
    cloud = lattice(20, 10, 8, origin=(-0.15, -0.1, 0.03))[::2]      # another scene, denser than spacing/1
    labels = np.zeros(len(cloud), np.int64)
    tracker = Tracker(TrackingConfig(reinit_spacings=2.0, reinit_after=2, max_correction_spacings=0.0), S)
    s = state
    s, first = tracker.correct(sim, s, Observation(cloud, labels))
    assert not first.reinitialised and tracker.far_in_a_row == 1
    s, second = tracker.correct(sim, s, Observation(cloud, labels))
    assert second.reinitialised and tracker.reinits == 1
    assert len(s.positions) == len(state.positions) and (s.material == state.material).all()
    assert second.discrepancy_after < 0.5 * second.discrepancy_before
    np.testing.assert_array_equal(s.positions[~water(state)], state.positions[~water(state)])  # not observed
    assert np.all(s.velocity_history == 0)


def test_voxel_resample_counts_and_places():
    rng = np.random.default_rng(0)
    points = rng.uniform(0, 0.1, (5000, 3))
    centres = voxel_resample(points, S)
    assert len(centres) == 4 ** 3
    for count in (10, 64, 100):
        out = voxel_resample(points, S, count)
        assert out.shape == (count, 3) and (out > -S).all() and (out < 0.1 + S).all()


def test_discrepancy_is_one_sided_and_per_material(state):
    obs = Observation(state.positions[:10] + [0.01, 0, 0], state.material[:10])
    assert discrepancy(state.positions, state.material, obs) == pytest.approx(0.01, rel=1e-6)
    # labelled as the other material, the same points are farther away
    assert discrepancy(state.positions, state.material, Observation(obs.positions, 1 - obs.material)) > 0.01


def test_synthetic_camera_samples_hides_and_keeps_its_rate(scene):
    truth = np.repeat(lattice(10, 10, 4)[None], 13, 0)
    cam = SyntheticCamera(truth, np.zeros(400, np.int64), every=6, fraction=0.3, noise=0.0)
    assert cam.observe(5) is None and cam.observe(12) is not None
    obs = cam.observe(6)
    assert 60 < len(obs.positions) < 180 and (obs.positions[:, 1] <= cam.hidden_above_y).all()
    rng = np.random.default_rng(0)
    noisy = synthetic_observation(truth[0], np.zeros(400), rng, fraction=1.0, noise=0.002)
    assert np.std(noisy.positions - truth[0]) == pytest.approx(0.002, rel=0.2)
    assert ObserveOptions(rate_hz=10).every(1 / 60) == 6


def test_twin_observe_validates_and_applies_at_the_next_tick(sim, scene, tmp_path):
    path = save_test_checkpoint(tmp_path / "t.pt", scene, radius=0.045)
    twin = twin_from_episode(Checkpoint.load(path), scene, scene_name="s", model_name="m")
    twin.tick(1.0)
    for bad, reason in [(np.full((5, 3), np.nan), "non_finite"), (np.zeros((0, 3)), "empty_cloud"),
                        (np.zeros((5, 2)), "bad_cloud")]:
        with pytest.raises(InputRejected) as info:
            twin.observe(bad, None, stamp=1.0, arrival=1.0)
        assert info.value.reason == reason
    with pytest.raises(InputRejected) as info:
        twin.observe(np.zeros((5, 3)), np.full(5, 9), stamp=1.0, arrival=1.0)
    assert info.value.reason == "unknown_material"
    with pytest.raises(InputRejected) as info:
        twin.observe(np.zeros((5, 3)), None, stamp=0.2, arrival=1.0)   # 0.8 s behind the state
    assert info.value.reason == "stale_observation"
    before = twin.state.positions.copy()
    twin.observe(before + [0.01, 0, 0], twin.state.material, stamp=1.0, arrival=1.0)
    assert twin.status(1.0)["tracking_corrections"] == 0        # queued, not applied yet
    twin.tick(1.0 + 1 / 60)
    status = twin.status(1.1)
    assert status["tracking_corrections"] == 1 and status["tracking_particles_moved_last"] > 0
    assert status["observation_age_s"] == pytest.approx(0.1)
    assert status["tracking_discrepancy_after_m"] < status["tracking_discrepancy_before_m"]


def test_initial_state_from_a_dense_sensor_cloud_is_voxelised(scene, tmp_path):
    path = save_test_checkpoint(tmp_path / "t.pt", scene, radius=0.045)
    twin = twin_from_episode(Checkpoint.load(path), scene, scene_name="s", model_name="m")
    rng = np.random.default_rng(0)
    cloud = rng.uniform([-0.1, -0.05, 0.02], [0.0, 0.05, 0.07], (4000, 3))   # 4 x 4 x 2 voxels of S
    twin.set_state(cloud, None, np.zeros(4000), stamp=2.0, voxelise=True)
    assert 25 <= twin.num_particles <= 4 * 5 * 3 and twin.events["set_state_resampled"] == 1
    assert np.all(twin.state.velocity_history == 0)


def test_evaluate_observe_writes_tracked_rows(scene, tmp_path):
    from tie_ros.data.bags import write_episode_bag
    bag = tmp_path / "bag"
    longer = dataclasses.replace(scene, positions=np.repeat(scene.positions[:1], 13, 0),
                                 velocities=np.zeros((13, *scene.positions.shape[1:]), np.float32),
                                 container_poses=np.repeat(scene.container_poses[:1], 13, 0),
                                 gripper_poses=np.zeros((13, 0, 7)))
    write_episode_bag(longer, bag)
    path = save_test_checkpoint(tmp_path / "t.pt", scene, radius=0.045)
    assert evaluate_main(["-c", str(path), str(bag), "-o", str(tmp_path / "ev"), "--observe", "--pictures", "0"]) == 0
    import json
    rows = json.loads((tmp_path / "ev" / "metrics.json").read_text())
    assert [r["model"] for r in rows] == ["t", "t+tracking"]
    assert rows[1]["tracking"]["observations"] == 2 and rows[1]["tracking"]["every_frames"] == 6
    assert "tracking" not in rows[0]


def test_an_outlier_point_far_away_does_not_break_the_correction(sim, state):
    """One stray point a kilometre off: no cell grid spans that (the KD-tree takes over)."""
    truth = state.positions + [0.01, 0.0, 0.0]
    obs = observed(truth, state.material, fraction=0.5)
    obs = Observation(np.r_[obs.positions, [[1000.0, 0.0, 0.0]]], np.r_[obs.material, 0])
    new, report = Tracker(TrackingConfig(reinit_after=0), S).correct(sim, state, obs)
    assert np.isfinite(new.positions).all() and report.moved > 0
    assert sim.violations(new)["outside_container"] == 0


# the least gain in whole-rollout M3SE each shipped checkpoint's bundled bag must show, a
# margin below the measured one: RiceGrip 3.8x, FluidShake 4.1x, FluidFall 4.8x, BoxBath
# 1.6x (its checkpoint of 2026-12-22 leaves 0.00148 untracked on this bag, against
# 0.0058 for the one before; tracked, both end near 0.0009)
LEAST_TRACKING_GAIN = {"rice_grip": 2.0, "fluid_shake": 2.0, "fluid_fall": 2.0, "box_bath": 1.3}


@pytest.mark.parametrize("domain", accuracy.DOMAINS)
def test_tracking_lowers_each_shipped_models_error_with_the_far_half_hidden(domain):
    """The shipped checkpoint on its bundled bag, corrected by evaluate --observe's camera
    (10 Hz, 30 % of the particles, 2 mm noise, the far half never seen): the whole rollout's
    M3SE falls by LEAST_TRACKING_GAIN, no particle leaks and the rollout does not fail
    (evaluate's failure: out of bounds, density, error). A registration that moves a
    right prediction (the first one did: 9 mm RMS) makes this fail."""
    ckpt, episode = accuracy.shipped(domain)
    source = EpisodeSource(domain, episode)
    plain, _, _ = evaluate_offline(ckpt, source, None)
    tracked, _, _ = evaluate_offline(ckpt, source, None, observe=ObserveOptions())
    assert tracked["position_m3se"] * LEAST_TRACKING_GAIN[domain] < plain["position_m3se"], \
        (domain, plain["position_m3se"], tracked["position_m3se"])
    assert tracked["outside_container_max"] == tracked["inside_gripper_max"] == 0, domain
    # a model that corrections drive off its training (one BoxBath run: 19/20 tracked
    # rollouts out of bounds, none untracked) fails here before it ships
    assert tracked["failure_step"] is None, (domain, tracked["failure_reason"], tracked["failure_step"])

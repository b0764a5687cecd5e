"""~/observed_particles over Fast DDS: the installed predictor as a real process on
simulated time (each /clock message this test publishes is one model step, so what
the node computes can be compared with the same twin stepped in this process)."""
from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from ros_helpers import NodeProcess, Probe, base_params, save_test_checkpoint, scene_files_in, write_params
from tie_ros.sim.checkpoint import Checkpoint
from tie_ros.core.cloud import unpack_cloud
from tie_ros.sim.tracking import Observation, Tracker, TrackingConfig
from tie_ros.runtime.twin_build import twin_from_episode

DT = 1.0 / 60.0
NODE = "predictor_track"
SUPPORT_SPACINGS = 0.5   # a small support, so most of a 20 cm test scene is out of reach of half of it
torch.set_num_threads(1)


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import PointCloud2
    folder = tmp_path_factory.mktemp("tracking")
    _, episode, _, bag = scene_files_in(folder)
    # no abstract particles: every particle's step then depends on its neighbours only
    ckpt = save_test_checkpoint(folder / "local.pt", episode, radius=0.04, abstract_particles=False)
    files = (folder, episode, ckpt, bag)
    params = base_params(ckpt, bag, use_sim_time=True, tracking_support_spacings=SUPPORT_SPACINGS,
                         tracking_coarse_spacings=1.0, tracking_reinit_after=2)
    proc = NodeProcess("predictor", folder / "run", params_file=write_params(folder / "track.yaml", NODE, params),
                       ros_args=["-r", f"__node:={NODE}"])
    probe = Probe(target=NODE)
    observed = probe.node.create_publisher(PointCloud2, f"/{NODE}/observed_particles", qos_profile_sensor_data)
    try:
        assert probe.spin_until(lambda: probe.clock.get_subscription_count() >= 1 and observed.get_subscription_count()
                                >= 1 and probe.reset_client.service_is_ready(), 30), proc.output()
        yield files, proc, probe, observed
    finally:
        rc = proc.stop()
        probe.close()
        assert rc == 0, proc.output()
        assert "Traceback" not in proc.output()


CLOCK = itertools.count(1)   # sim time only goes forward across the tests (a jump back resets the twin)


def play(probe, frames: int = 1):
    """Publish /clock `frames` steps on; returns the clouds the node published meanwhile."""
    from builtin_interfaces.msg import Time
    from rosgraph_msgs.msg import Clock
    start = len(probe.particles)
    for _ in range(frames):
        t = 10.0 + next(CLOCK) * DT
        probe.clock.publish(Clock(clock=Time(sec=int(t), nanosec=int(round((t - int(t)) * 1e9)))))
        probe.spin_until(lambda: len(probe.particles) > start, 15)
        start = len(probe.particles)
    return probe.particles


def observation(positions, material=None, frame="world"):
    from sensor_msgs.msg import PointCloud2, PointField
    from std_msgs.msg import Header
    from tie_ros.core.cloud import make_cloud
    return make_cloud(PointCloud2, PointField, Header(frame_id=frame), np.asarray(positions, np.float32), None,
                      material)


def deliver(probe, publisher, msg, timeout=30.0):
    """Publish (best effort) until the node holds it: a second copy replaces the first
    (events_observation_superseded), so at least one has arrived."""
    start = int(probe.latest_diagnostics().get("events_observation_superseded", 0))

    def arrived():
        publisher.publish(msg)
        probe.spin_for(0.1)
        return int(probe.latest_diagnostics().get("events_observation_superseded", 0)) > start
    assert probe.spin_until(arrived, timeout), probe.latest_diagnostics()


def fresh_start(probe):
    """Reset the node's twin and anchor it at the next clock: -> the frame-0 cloud."""
    assert probe.reset().success
    before = len(probe.particles)
    play(probe)
    assert probe.spin_until(lambda: len(probe.particles) > before, 15)
    return probe.particles[-1]


def diag(probe, predicate, timeout=15.0):
    ok = probe.spin_until(lambda: bool(probe.latest_diagnostics()) and predicate(probe.latest_diagnostics()), timeout)
    assert ok, probe.latest_diagnostics()
    return probe.latest_diagnostics()


def test_a_cloud_of_another_size_without_labels_corrects_the_twin(setup):
    _files, proc, probe, observed = setup
    first = fresh_start(probe)
    pos = unpack_cloud(first)[0]
    before = int(probe.latest_diagnostics().get("tracking_corrections", 0))
    deliver(probe, observed, observation(pos[:37] + [0.01, 0.0, 0.0]))     # 37 points for 100 particles
    play(probe)
    values = diag(probe, lambda v: int(v["tracking_corrections"]) > before)
    assert int(values["tracking_particles_moved_last"]) > 0
    assert float(values["tracking_discrepancy_after_m"]) < float(values["tracking_discrepancy_before_m"])
    assert values["observation_age_s"] != "never"
    assert proc.alive()


def test_observations_in_another_frame_or_with_nans_are_rejected(setup):
    _files, proc, probe, observed = setup
    pos = unpack_cloud(fresh_start(probe))[0]
    base = probe.latest_diagnostics()
    nan = pos.copy()
    nan[3] = np.nan
    for msg, reason in [(observation(pos, frame="map"), "frame_mismatch"), (observation(nan), "non_finite")]:
        key = f"rejected_{reason}"

        def counted():
            observed.publish(msg)
            probe.spin_for(0.1)
            return int(probe.latest_diagnostics().get(key, 0)) > int(base.get(key, 0))
        assert probe.spin_until(counted, 10), probe.latest_diagnostics()
    assert "observed_particles" in probe.latest_diagnostics()["last_rejection"]
    assert len(play(probe, 3)) and proc.alive()


def test_the_occluded_half_keeps_the_prediction(setup):
    """Only x < -0.05 is observed (shifted 1 cm): particles out of the support and the
    model's radius of the seen ones step exactly as a twin that saw nothing."""
    (_folder, episode, ckpt, _bag), _proc, probe, observed = setup
    first = fresh_start(probe)
    pos, _vel, mat = unpack_cloud(first)
    seen = pos[:, 0] < -0.05
    deliver(probe, observed, observation(pos[seen] + [0.01, 0.0, 0.0], mat[seen]))
    before = len(probe.particles)
    play(probe)
    tracked = unpack_cloud(probe.particles[before])[0]
    loaded = Checkpoint.load(ckpt)
    twin = twin_from_episode(loaded, episode, scene_name="s", model_name="m")
    # the same twin seeing nothing near any particle (the correction's constraint pass still
    # runs, as in the node: frame 0 has particles inside the grippers)
    nothing = Observation(np.array([[0.0, 0.0, 0.5]]))
    state, _ = Tracker(TrackingConfig(), loaded.spacing).correct(twin.sim, twin.state, nothing)
    blind = twin.sim.step(state, state.container_pose, state.gripper_poses).positions
    reach = SUPPORT_SPACINGS * loaded.spacing + loaded.model_config.radius + 0.02
    far = pos[:, 0] > -0.05 + reach
    assert far.sum() >= 20
    np.testing.assert_allclose(tracked[far], blind[far], atol=1e-6)
    assert np.abs(tracked[seen] - blind[seen]).max() > 1e-3     # the seen side was corrected


def test_a_replaced_scene_reinitialises_from_the_observation(setup):
    _files, proc, probe, observed = setup
    pos, _vel, mat = unpack_cloud(fresh_start(probe))
    # the scene was replaced 60 cm higher: beyond the tracker's reach (10 spacings, 40 cm
    # here), so no correction can follow it (a lift within reach the height fits follow)
    elsewhere = pos + [0.0, 0.0, 0.6]
    before = int(probe.latest_diagnostics().get("tracking_reinits", 0))
    for _ in range(6):                               # reinit_after = 2 far observations in a row
        deliver(probe, observed, observation(elsewhere, mat))
        play(probe)
        if int(probe.latest_diagnostics().get("tracking_reinits", 0)) > before:
            break
    values = diag(probe, lambda v: int(v["tracking_reinits"]) > before)
    assert int(values["events_tracking_reinit"]) >= 1
    latest = unpack_cloud(play(probe)[-1])[0]
    assert len(latest) == len(pos)
    assert abs(latest[:, 2].mean() - elsewhere[:, 2].mean()) < 0.05

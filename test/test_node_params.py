"""The node's rclpy-free interface (tie_ros.ros.node_params): config/predictor.yaml states every
parameter at its default; validation, log throttling and the diagnostics summary."""
from pathlib import Path

import yaml

from tie_ros.ros.node_params import PARAMETERS, USAGE, LogThrottle, diagnostics_summary, tracking_config, validate_value

YAML = Path(__file__).resolve().parent.parent / "config" / "predictor.yaml"


def test_predictor_yaml_lists_every_parameter_at_its_default():
    values = yaml.safe_load(YAML.read_text())["predictor"]["ros__parameters"]
    assert sorted(values) == sorted(PARAMETERS)
    for name, (default, _help, _range) in PARAMETERS.items():
        assert values[name] == default and type(values[name]) is type(default), name


def test_every_parameter_is_in_the_help_with_its_range():
    for name, (_default, _help, rng) in PARAMETERS.items():
        assert f"  {name} " in USAGE, name
        if isinstance(rng, tuple) and not isinstance(rng[0], str):
            assert f"[{rng[0]}..{rng[1]}]" in USAGE, name


def test_validation_names_the_problem():
    assert validate_value("rate_hz", 0.0) == "rate_hz=0.0 is outside [0.1, 1000.0]"
    assert validate_value("rate_hz", "fast") == "rate_hz must be a number"
    assert validate_value("tracking_iterations", 2.0) == "tracking_iterations must be an integer"
    assert validate_value("tracking", 1) == "tracking must be a bool"
    assert validate_value("device", "tpu").startswith("device must be one of cpu, cuda")
    assert validate_value("scene", " ") == "scene must not be empty"
    assert validate_value("tracking_gain", 0.5) is None
    defaults = {name: default for name, (default, _h, _r) in PARAMETERS.items()}
    assert tracking_config(defaults).gain == PARAMETERS["tracking_gain"][0]


def test_log_throttle_counts_what_it_suppresses():
    throttle = LogThrottle(5.0)
    assert throttle.line("a", "first", 0.0) == "first"
    assert throttle.line("a", "again", 1.0) is None and throttle.line("a", "again", 2.0) is None
    assert throttle.line("b", "other key", 2.0) == "other key"
    assert throttle.line("a", "later", 6.0) == "later (+2 similar suppressed)"


def test_diagnostics_summary_levels():
    ok = {"stale_inputs": "none", "achieved_rate_hz": 60.0, "step_time_ms_mean": 9.5}
    assert diagnostics_summary(ok, "", 0, "", 1.0) == ("ok", "stepping at 60.0 Hz, 9.5 ms/step")
    assert diagnostics_summary(ok, "non-finite", 0, "", 1.0)[0] == "error"
    assert diagnostics_summary({**ok, "stale_inputs": "gripper_poses"}, "", 0, "", 1.0)[0] == "warn"
    assert diagnostics_summary(ok, "", 2, "bad pose", 1.0) == ("warn", "2 input(s) rejected: bad pose")
    assert diagnostics_summary(ok, "", 0, "", 0.0) == ("warn", "waiting for /clock (use_sim_time)")


def test_live_settings_are_applied_all_or_none(tmp_path):
    from ros_helpers import save_test_checkpoint, small_scene
    from tie_ros.sim import checkpoint
    from tie_ros.ros.node_params import apply_live_settings
    from tie_ros.runtime.twin_build import twin_from_episode
    scene = small_scene(particles=20)
    twin = twin_from_episode(checkpoint.load(save_test_checkpoint(tmp_path / "t.pt", scene, radius=0.04)), scene)
    defaults = {name: default for name, (default, _h, _r) in PARAMETERS.items()}
    bad = {**defaults, "observed_material": "oil", "input_timeout_s": 2.0, "tracking_gain": 0.5}
    assert apply_live_settings(bad, twin) == "observed_material 'oil' is not a material of the model (dough, water)"
    assert twin.input_timeout_s == 0.5 and twin.tracker.config.gain == 1.0     # nothing applied
    good = {**bad, "observed_material": "water"}
    assert apply_live_settings(good, twin) is None
    assert twin.input_timeout_s == 2.0 and twin.tracker.config.gain == 0.5

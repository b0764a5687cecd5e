"""The node's rclpy-free interface (tie_ros.ros.node_params): one spec of the
parameters, and what comes from it: config/predictor.yaml, the README's table,
--help and the node's parameter descriptors agree with it; validation, parameter
changes, log throttling and the diagnostics summary."""
from pathlib import Path

import pytest
import yaml

from tie_ros.ros import node_params
from tie_ros.ros.node_params import (DEFAULTS, PARAMETERS, USAGE, LogThrottle, Param, diagnostics_summary,
                                     merged_parameters, needs_reload, tracking_config, validate_value)

REPO = Path(__file__).resolve().parent.parent
YAML = REPO / "config" / "predictor.yaml"
FIX = "regenerate with: .venv/bin/python -m tie_ros.ros.node_params --write"


# ---------------------------------------------------------------- one spec, four renderings

def test_the_spec_is_one_frozen_param_per_parameter():
    assert all(isinstance(p, Param) and p.name == name for name, p in PARAMETERS.items())
    with pytest.raises(AttributeError):
        PARAMETERS["rate_hz"].default = 1.0
    for p in PARAMETERS.values():
        assert p.description and p.validate(p.default) is None, p.name       # every default is accepted
        assert not (p.range and p.choices), p.name
        assert type(p.default) in (bool, int, float, str), p.name
        if p.range:
            assert isinstance(p.default, (int, float)) and p.range[0] <= p.default <= p.range[1], p.name
    assert PARAMETERS["max_lag_s"].default == 0.5
    assert PARAMETERS["device"].choices == ("cpu", "cuda") and PARAMETERS["checkpoint"].range is None


def test_predictor_yaml_is_rendered_from_the_spec():
    assert YAML.read_text() == node_params.predictor_yaml(), FIX
    values = yaml.safe_load(YAML.read_text())["predictor"]["ros__parameters"]
    assert list(values) == list(PARAMETERS)
    for name, p in PARAMETERS.items():
        assert values[name] == p.default and type(values[name]) is type(p.default), name


def test_readme_table_is_rendered_from_the_spec():
    readme = (REPO / "README.md").read_text()
    block = node_params.readme_block(readme)
    assert block is not None, "README.md lacks the <!-- parameters:begin --> ... <!-- parameters:end --> markers"
    assert block == node_params.readme_table(), FIX
    rows = [line for line in block.splitlines()[2:]]
    assert [row.split("|")[1].strip().strip("`") for row in rows] == [*PARAMETERS, "use_sim_time"]
    for row, p in zip(rows, PARAMETERS.values()):
        cells = [c.strip() for c in row.split("|")[1:-1]]
        assert yaml.safe_load(cells[1].strip("`")) == p.default, p.name
        assert cells[2] == p.limits("readme") and cells[3] == p.description, p.name


def test_help_is_rendered_from_the_spec(capsys):
    from tie_ros.ros import node
    assert node.main(["--help"]) == 0
    out = capsys.readouterr().out
    assert out == USAGE + "\n"
    lines = out.splitlines()
    for p in PARAMETERS.values():
        (line,) = [ln for ln in lines if ln.startswith(f"  {p.name} ")]
        assert line == p.help_line() and repr(p.default) in line and p.description in line, p.name
        if p.range:
            assert line.endswith(f"[{p.range[0]}..{p.range[1]}]"), p.name
        if p.choices:
            assert line.endswith("{" + "|".join(p.choices) + "}"), p.name
    assert any(ln.startswith("  use_sim_time ") for ln in lines)


def test_the_node_declares_the_spec_ranges():
    """What the node declares (rcl ParameterDescriptor, shown by `ros2 param describe`)."""
    from tie_ros.ros.node import descriptor
    rate = descriptor(PARAMETERS["rate_hz"])
    assert rate.description == PARAMETERS["rate_hz"].description
    assert (rate.floating_point_range[0].from_value, rate.floating_point_range[0].to_value) == (0.1, 1000.0)
    steps = descriptor(PARAMETERS["preview_max_steps"]).integer_range[0]
    assert (steps.from_value, steps.to_value, steps.step) == (1, 100_000, 1)
    assert descriptor(PARAMETERS["precision"]).additional_constraints == "one of: auto, fp32, bf16"
    plain = descriptor(PARAMETERS["frame_id"])
    assert not plain.floating_point_range and not plain.integer_range and not plain.additional_constraints


# ---------------------------------------------------------------- validation

def test_validation_names_the_problem():
    assert validate_value("rate_hz", 0.0) == "rate_hz=0.0 is outside [0.1, 1000.0]"
    assert validate_value("rate_hz", 1000.5) == "rate_hz=1000.5 is outside [0.1, 1000.0]"
    assert validate_value("rate_hz", 0.1) is None and validate_value("rate_hz", 1000.0) is None   # inclusive
    assert validate_value("rate_hz", 30) is None                  # an int where a float is declared: a number
    assert validate_value("rate_hz", "fast") == "rate_hz must be a number"
    assert validate_value("rate_hz", True) == "rate_hz must be a number"
    assert validate_value("tracking_iterations", 2.0) == "tracking_iterations must be an integer"
    assert validate_value("tracking_iterations", 21) == "tracking_iterations=21 is outside [1, 20]"
    assert validate_value("tracking", 1) == "tracking must be a bool"
    assert validate_value("device", "tpu") == "device must be one of cpu, cuda, got 'tpu'"
    assert validate_value("precision", "half") == "precision must be one of auto, fp32, bf16, got 'half'"
    assert validate_value("frame_id", 3) == "frame_id must be a string"
    assert validate_value("scene", " ") == "scene must not be empty"
    assert validate_value("checkpoint", "") == "checkpoint must not be empty"
    assert validate_value("observed_material", "") is None       # '' = any material
    assert validate_value("tracking_gain", 0.5) is None
    assert tracking_config(DEFAULTS).gain == PARAMETERS["tracking_gain"].default


def test_machine_checks_refuse_what_this_machine_lacks():
    import torch
    from tie_ros.sim.checkpoint import native_bf16
    cuda = validate_value("device", "cuda")
    assert (cuda is None) == torch.cuda.is_available()
    assert cuda is None or cuda.startswith("device cuda requested but torch.cuda.is_available() is False")
    bf16 = validate_value("precision", "bf16")
    assert (bf16 is None) == native_bf16("cpu")
    assert validate_value("precision", "fp32") is None and validate_value("device", "cpu") is None


def test_a_parameter_change_is_merged_all_or_none():
    new, reason = merged_parameters(DEFAULTS, [("rate_hz", 30.0), ("use_sim_time", True), ("max_lag_s", 0.2)])
    assert reason is None and new["rate_hz"] == 30.0 and new["max_lag_s"] == 0.2 and "use_sim_time" not in new
    assert DEFAULTS["rate_hz"] == 60.0                                          # a copy
    same, reason = merged_parameters(DEFAULTS, [("rate_hz", 30.0), ("device", "tpu"), ("max_lag_s", 0.2)])
    assert reason == "device must be one of cpu, cuda, got 'tpu'" and same == DEFAULTS
    assert not needs_reload(DEFAULTS, new, num_particles=640)
    assert needs_reload(DEFAULTS, {**DEFAULTS, "precision": "fp32"}, num_particles=640)
    assert needs_reload(DEFAULTS, {**DEFAULTS, "max_particles": 639}, num_particles=640)
    assert not needs_reload(DEFAULTS, {**DEFAULTS, "max_particles": 640}, num_particles=640)


# ---------------------------------------------------------------- logs and diagnostics

def test_log_throttle_counts_what_it_suppresses():
    throttle = LogThrottle(5.0)
    assert throttle.line("a", "first", 0.0) == "first"
    assert throttle.line("a", "again", 1.0) is None and throttle.line("a", "again", 2.0) is None
    assert throttle.line("b", "other key", 2.0) == "other key"
    assert throttle.line("a", "later", 6.0) == "later (+2 similar suppressed)"
    assert throttle.line("a", "quiet since", 12.0) == "quiet since"


def test_diagnostics_summary_levels():
    ok = {"stale_inputs": "none", "achieved_rate_hz": 60.0, "step_time_ms_mean": 9.5}
    assert diagnostics_summary(ok, "", 0, "", 1.0) == ("ok", "stepping at 60.0 Hz, 9.5 ms/step")
    assert diagnostics_summary(ok, "non-finite", 0, "", 1.0) == ("error", "state non-finite: not publishing; "
                                                                  "call ~/reset")
    stale = {**ok, "stale_inputs": "gripper_poses"}
    assert diagnostics_summary(stale, "", 0, "", 1.0) == ("warn", "inputs stale (gripper_poses): holding them still")
    assert diagnostics_summary(ok, "", 2, "bad pose", 1.0) == ("warn", "2 input(s) rejected: bad pose")
    assert diagnostics_summary(ok, "", 0, "", 0.0) == ("warn", "waiting for /clock (use_sim_time)")
    # the worst first: halted over stale over rejections over no clock
    assert diagnostics_summary(stale, "non-finite", 3, "x", 0.0)[0] == "error"
    assert diagnostics_summary(stale, "", 3, "x", 0.0)[1].startswith("inputs stale")
    assert diagnostics_summary(ok, "", 3, "x", 0.0)[1].startswith("3 input(s) rejected")


def test_live_settings_are_applied_all_or_none(tmp_path):
    from ros_helpers import save_test_checkpoint, small_scene
    from tie_ros.sim.checkpoint import Checkpoint
    from tie_ros.ros.node_params import apply_live_settings
    from tie_ros.runtime.twin_build import twin_from_episode
    scene = small_scene(particles=20)
    twin = twin_from_episode(Checkpoint.load(save_test_checkpoint(tmp_path / "t.pt", scene, radius=0.04)), scene)
    bad = {**DEFAULTS, "observed_material": "oil", "input_timeout_s": 2.0, "tracking_gain": 0.5}
    assert apply_live_settings(bad, twin) == "observed_material 'oil' is not a material of the model (dough, water)"
    assert twin.input_timeout_s == 0.5 and twin.tracker.config.gain == 1.0     # nothing applied
    good = {**bad, "observed_material": "water"}
    assert apply_live_settings(good, twin) is None
    assert twin.input_timeout_s == 2.0 and twin.tracker.config.gain == 0.5

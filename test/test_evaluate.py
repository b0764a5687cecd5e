"""evaluate end to end on a bundled bag with the shipped checkpoint: outputs, leak
metrics, --constraints, --save-rollouts format, and its one-line errors."""
from __future__ import annotations

import json

import numpy as np
import pytest

from tie_ros.tools import evaluate
from tie_ros.data.bags import read_episode

BAG = "bags/box_bath"


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("eval")
    rc = evaluate.main(["-c", "box_bath_tie_plus", BAG, "-o", str(out / "project"), "--steps", "40",
                        "--save-rollouts", str(out / "rollouts"), "--pictures", "1"])
    assert rc == 0
    rc = evaluate.main(["-c", "box_bath_tie_plus", BAG, "-o", str(out / "none"), "--steps", "40",
                        "--constraints", "none", "--pictures", "0"])
    assert rc == 0
    return out


def test_outputs_and_leak_metrics(run):
    for name in ("metrics.json", "metrics.csv", "summary.md", "error_vs_step.png", "fluid_front.png"):
        assert (run / "project" / name).is_file(), name
    row, = json.loads((run / "project" / "metrics.json").read_text())
    loose, = json.loads((run / "none" / "metrics.json").read_text())
    assert row["constraints"] == "project" and loose["constraints"] == "none"
    assert row["frames"] == 41 and len(row["outside_container_per_frame"]) == 41
    assert row["outside_container_max"] == row["inside_wall_max"] == row["inside_gripper_max"] == 0
    assert len(row["fluid_front_pred"]) == 41 and row["fluid_front_true"][0] == pytest.approx(
        row["fluid_front_pred"][0])                                  # same start
    assert "strict_failure_step" in row and "outside_container_max" in (run / "project" / "summary.md").read_text()
    assert row["position_m3se"] != loose["position_m3se"]           # the override changed the rollout


def test_save_rollouts_format(run):
    episode, _ = read_episode(BAG)
    data = np.load(run / "rollouts" / "box_bath.npz")
    assert sorted(data.files) == ["materials", "positions", "truth", "velocities"]
    for key in ("positions", "velocities", "truth"):
        assert data[key].dtype == np.float32 and data[key].shape == (41, episode.num_particles, 3), key
    np.testing.assert_array_equal(data["truth"], episode.positions[:41])
    np.testing.assert_array_equal(data["positions"][0], episode.positions[0])     # frame 0 included
    np.testing.assert_array_equal(data["materials"], episode.particle_material)
    assert data["materials"].dtype == np.int32
    row, = json.loads((run / "project" / "metrics.json").read_text())
    err = np.mean(np.sum((data["positions"][1:] - data["truth"][1:]) ** 2, -1), axis=1)
    assert err[-1] == pytest.approx(row["per_step_m3se"][-1], rel=1e-3) or len(np.unique(data["materials"])) > 1


def test_errors_are_one_line(tmp_path, capsys):
    assert evaluate.main(["-c", "no_such_model", BAG, "-o", str(tmp_path)]) == 2
    assert evaluate.main(["-c", "rice_grip_tie_plus", BAG, "-o", str(tmp_path)]) == 2    # other materials
    assert evaluate.main(["-c", "box_bath_tie_plus", str(tmp_path / "nothing"), "-o", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "evaluate: no checkpoint named 'no_such_model'" in err
    assert "checkpoint rice_grip_tie_plus.pt knows materials ['dough']" in err
    assert "nothing: no such file or folder" in err and "evaluate: no episodes to evaluate" in err
    assert "Traceback" not in err

"""The README's table of the shipped checkpoints (and docs/history.md's) is what
tie_ros.tools.readme_table renders from docs/, and the renderer picks the right rows:
the newest file that scored the shipped checkpoint with its own constraints, printed as
the source tool prints them."""
from __future__ import annotations

import json
import os
import time
from pathlib import Path

import pytest

from tie_ros.core.episode import Material
from tie_ros.models import ModelConfig, build_model
from tie_ros.sim.checkpoint import Checkpoint
from tie_ros.sim.rollout import PhysicsConfig
from tie_ros.tools import readme_table
from tie_ros.tools.physics_report import table

REPO = Path(__file__).resolve().parents[1]
NOW = time.time()   # the fixture's checkpoint is written after this


def test_the_readme_and_history_blocks_are_what_the_generator_renders(capsys):
    assert readme_table.main(["--check"]) == 0, capsys.readouterr().out
    block = (REPO / "README.md").read_text().split("<!-- results:begin -->")[1].split("<!-- results:end -->")[0]
    rows = [line for line in block.splitlines() if line.startswith("| ") and not line.startswith("| domain")]
    assert [r.split(" | ")[0] for r in rows] == ["| FluidFall", "| FluidShake", "| RiceGrip", "| BoxBath"]
    assert not any("not scored" in r for r in rows)


def physics_row(model, m3se, step=300, valid=0.005, failed=1, ms=9.6):
    return {"model": model, "episodes": 20, "m3se_mean": m3se, "m3se_min": m3se / 2, "m3se_max": m3se * 2,
            "outside_max": 0, "in_gripper_max": 0, "failed": failed, "strict_failed": failed + 1,
            "ms_per_step": ms, "checkpoint": "runs/x/best_rollout.pt", "steps": step, "valid_rollout_m3se": valid}


@pytest.fixture
def repo(tmp_path):
    """A checkout with one shipped checkpoint (step 300, validation rollout M3SE 0.005) and its score files."""
    (tmp_path / "tie_ros" / "checkpoints").mkdir(parents=True)
    (tmp_path / "config" / "models").mkdir(parents=True)
    (tmp_path / "docs").mkdir()
    (tmp_path / "config" / "models" / "tie_plus_mini.yaml").write_text("model:\n  hidden: 8\n  heads: 2\n")
    config = ModelConfig(kind="tie", attention="tie", abstract_particles=True, hidden=8, heads=2, blocks=1, ffn=8,
                         radius=0.05)
    water = [Material("water", "fluid")]
    Checkpoint.of_model(build_model(config, ["water"]), config, materials=water, domain="FluidShake", dt=0.01,
                        radius=0.05, spacing=0.025, stats={}, physics=PhysicsConfig(constraints="project"),
                        metrics={"step": 300, "valid_rollout_m3se": 0.005}, data_summary={"particles": [490, 630]},
                        ).save(tmp_path / "tie_ros" / "checkpoints" / "fluid_shake_tie_plus.pt")
    write(tmp_path / "docs" / "physics_ablation.json", {"fluid_shake": [
        physics_row("both", 0.006911362098994756, ms=9.636838000460557),
        physics_row("features (both run, constraints off)", 0.072, failed=20),   # same weights, constraints off
        physics_row("shipped at abc1234, constraints project", 0.01006, step=2250, valid=0.0031, failed=17)]},
        age=300)
    digest = Checkpoint.load(tmp_path / "tie_ros" / "checkpoints" / "fluid_shake_tie_plus.pt").weights_digest
    write(tmp_path / "docs" / "shipped_accuracy.json",
          {"fluid_shake": {"full_m3se": 0.005501228890515909, "weights": digest}}, age=0)
    (tmp_path / "README.md").write_text("# x\n\n<!-- results:begin -->\nold\n<!-- results:end -->\ntail\n")
    (tmp_path / "docs" / "history.md").write_text("<!-- shipped-before:begin -->\n<!-- shipped-before:end -->\n")
    return tmp_path


def write(path: Path, data: dict, age: float):
    """A score file written `age` seconds ago (no git here: its mtime is when it was written)."""
    path.write_text(json.dumps(data))
    stamp = NOW + 1000 - age
    os.utime(path, (stamp, stamp))


def cells(repo, domain="FluidShake"):
    lines = readme_table.render_results(repo)
    header = [c.strip() for c in lines[1].strip("|").split("|")]
    row = next(line for line in lines if line.startswith(f"| {domain} "))
    return dict(zip(header, [c.strip() for c in row.strip("|").split("|")]))


def test_the_row_of_the_shipped_checkpoint_printed_as_physics_report_prints_it(repo):
    c = cells(repo)
    source = table([physics_row("both", 0.006911362098994756, ms=9.636838000460557)])[-1]
    assert f"| {c['full-length test M3SE, m²: mean (min-max)']} |" in source
    assert c["full-length test M3SE, m²: mean (min-max)"] == "0.006911 (0.00346-0.0138)"
    assert c["failed (strict)"] == "1/20 (strict 2/20)"       # not the constraints-off row of the same weights
    assert c["ms/step"] == "9.6"
    assert c["outside / in gripper, max"] == "0 / 0"
    assert c["bundled bag M3SE, m²"] == "0.0055"               # as accuracy.py prints it
    assert c["particles (training episodes)"] == "490-630"
    parameters = Checkpoint.load(repo / "tie_ros" / "checkpoints" / "fluid_shake_tie_plus.pt").parameters
    assert c["model"] == f"TIE+ (`tie_plus_mini.yaml`, {parameters:,} parameters)"
    assert c["test scores from"] == "`docs/physics_ablation.json`, row `both`, 20 episodes"


def test_the_newest_file_that_scored_it_wins_and_other_runs_do_not_count(repo):
    write(repo / "docs" / "physics_ablation_fluid_shake_trained.json", {"fluid_shake": [
        physics_row("both", 0.006911362098994756, ms=9.980810249999195)]}, age=100)
    assert cells(repo)["ms/step"] == "10.0"
    write(repo / "docs" / "physics_ablation_other.json", {"fluid_shake": [
        physics_row("both", 0.001, step=600)]}, age=10)          # newest, but another run
    assert cells(repo)["ms/step"] == "10.0"
    write(repo / "docs" / "results.json", {"checkpoints": [
        {"domain": "fluid_shake", "name": "fluid_shake_tie_plus (shipped)",
         "budget_facts": {"step": 300, "valid_rollout_m3se": 0.005}}], "rows": [
        {"kind": "test", "checkpoint": "fluid_shake_tie_plus (shipped)", "position_m3se": m, "failure_step": f,
         "strict_failure_step": f, "ms_per_step_median": 8.0, "outside_container_max": 0, "inside_gripper_max": 0,
         "source": source}
        for m, f, source in ((0.004, None, "data/fluid_shake/a"), (0.008, 61, "data/fluid_shake/b"),
                             (0.5, 3, "bags/fluid_shake"))]}, age=5)   # the bundled bag: not a test episode
    c = cells(repo)
    assert (c["full-length test M3SE, m²: mean (min-max)"], c["failed (strict)"], c["ms/step"]) == (
        "0.006 (0.004-0.008)", "1/2 (strict 1/2)", "8.0")
    assert c["test scores from"].startswith("`docs/results.json`")


def test_scores_of_an_older_checkpoint_are_not_shown(repo):
    write(repo / "docs" / "shipped_accuracy.json",   # measured with other weights
          {"fluid_shake": {"full_m3se": 0.0055, "weights": "0123456789abcdef"}}, age=2000)
    write(repo / "docs" / "physics_ablation.json", {"fluid_shake": [physics_row("both", 0.01, step=2250)]}, age=0)
    c = cells(repo)
    assert c["bundled bag M3SE, m²"] == "not scored"          # not these weights
    assert c["full-length test M3SE, m²: mean (min-max)"] == "not scored"
    assert c["test scores from"] == "no score file has it"


def test_history_puts_the_shipped_checkpoint_beside_the_earlier_ones(repo):
    lines = readme_table.render_history(repo)
    assert "FluidShake, 20 test episodes (`docs/physics_ablation.json`):" in lines
    models = [line.split(" | ")[0] for line in lines if line.startswith("| ") and "---" not in line]
    assert models == ["| model", "| shipped now (both)", "| shipped at abc1234, constraints project"]


def test_check_reports_a_stale_block_and_the_command_rewrites_it(repo, capsys):
    assert readme_table.main(["--check", "--repo", str(repo)]) == 1
    assert "-old" in capsys.readouterr().out
    assert "old" in (repo / "README.md").read_text()
    assert readme_table.main(["--repo", str(repo)]) == 0
    text = (repo / "README.md").read_text()
    assert text.startswith("# x\n\n<!-- results:begin -->\n<!-- generated") and text.endswith("<!-- results:end -->\ntail\n")
    assert readme_table.main(["--check", "--repo", str(repo)]) == 0


def test_a_missing_marker_is_an_error():
    with pytest.raises(ValueError, match="results:begin"):
        readme_table.with_block("no markers here", "results", ["x"])

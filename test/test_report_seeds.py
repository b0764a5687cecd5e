"""report over seeds and budgets: run folders <domain>_<model>_<size>_seed<N> (tiny
models trained for a few steps with a 30 CPU-minute budget recorded, last.pt saying the
budget was used) each with a best_rollout_10min.pt (the run's weights, perturbed), and a
run without a seed. The grouped rows must be the mean and min-max over the seeds of the
per-seed numbers, at each budget, and the run without a seed must stay a row of its own."""
import dataclasses
import json
import re

import numpy as np
import pytest
import torch

from conftest import assert_picture, make_episode
from tie_ros.data import bag2data
from tie_ros.data.bags import write_episode_bag
from tie_ros.sim import checkpoint
from tie_ros.tools import report, report_checkpoints, report_markdown, report_text, train

TINY = ["model.hidden=16", "model.heads=2", "model.blocks=1", "model.ffn=32", "batch_size=2",
        "steps_per_epoch=3", "valid_samples=8", "threads=1", "epochs=1"]
# the comparison's budget (scripts/train_comparison.sh), stopped early here by epochs=1
COMPARE = ["max_minutes=30", "budget_clock=cpu", "snapshot_minutes=10", "valid_rollouts=1", "valid_rollout_steps=3"]
GNS = ["model.kind=gns", "model.gns_latent=16", "model.gns_steps=1"]
FULL, SMALL = "30 CPU-min, 1 thread", "10 CPU-min, 1 thread (snapshot of a 30-min run)"


def _used_the_budget(run, seed: int) -> None:
    """last.pt as a finished 30 CPU-minute run leaves it (its validation not counted)."""
    last = checkpoint.Checkpoint.load(run / "last.pt")
    dataclasses.replace(last, training={**last.training, "train_cpu_seconds": 2100.0 + seed,
                                        "validation_cpu_seconds": 300.0}).save(run / "last.pt")


def _snapshot(run, seed: int) -> None:
    """best_rollout_10min.pt: the run's selection with its weights perturbed (other numbers)."""
    ckpt = checkpoint.Checkpoint.load(run / "best_rollout.pt")
    gen = torch.Generator().manual_seed(100 + seed)
    state = {k: v * (1 + 0.05 * torch.randn(v.shape, generator=gen)) if v.is_floating_point() else v
             for k, v in ckpt.state_dict.items()}
    dataclasses.replace(ckpt, state_dict=state).save(run / "best_rollout_10min.pt")


def _dataset(root) -> None:
    """conftest.make_dataset's episodes, one of them in the test split: <root>/datasets/rice_grip."""
    (root / "bags").mkdir()
    (root / "datasets").mkdir()
    for i in range(4):
        write_episode_bag(make_episode(frames=8, particles=30, seed=i), root / "bags" / f"ep{i}")
    assert bag2data.main([str(root / "bags"), "-o", str(root / "datasets" / "rice_grip"), "--split", "0.5", "0.25",
                          "0.25", "--no-progress"]) == 0
    (root / "data").symlink_to(root / "datasets" / "rice_grip")


@pytest.fixture(scope="module")
def compare(tmp_path_factory):
    """Two seeds of TIE+ and GNS (tiny) with their snapshots, and a Transformer without a seed."""
    root = tmp_path_factory.mktemp("compare")
    _dataset(root)
    runs = root / "runs_compare"
    for seed in (0, 1):
        for name, extra in (("rice_grip_tie_plus_tiny", []), ("rice_grip_gns_tiny", GNS)):
            out = runs / f"{name}_seed{seed}"
            train.train(train.load_config(None, str(root / "data"), [f"out={out}", f"seed={seed}", *TINY, *COMPARE,
                                                                      *extra]))
            _used_the_budget(out, seed)
            _snapshot(out, seed)
    train.train(train.load_config(None, str(root / "data"), [f"out={runs / 'rice_grip_transformer_tiny'}", *TINY,
                                                             "model.attention=transformer"]))
    return root


def _report(compare, out):
    """The report on the runs (RiceGrip: the shipped bag and one test episode, 4 steps) ->
    (its folder, RESULTS.md, results.json)."""
    assert report.main(["--out", str(out), "--runs", str(compare / "runs_compare"), "--domains", "rice_grip",
                        "--data", str(compare / "datasets"), "--test-episodes", "2", "--steps", "4", "--quick",
                        "--one-step-frames", "2", "--cases", "pose_noise", "--no-shipped"]) == 0
    return out, (out / "RESULTS.md").read_text(), json.loads((out / "results.json").read_text())


def _per_seed(data: dict, names: list[str], key: str) -> list[float]:
    """Each checkpoint's mean over its test episodes, from the rows of results.json."""
    return [float(np.mean([r[key] for r in data["rows"] if r["kind"] == "test" and r["checkpoint"] == n]))
            for n in names]


def _detail_row(text: str, model: str, budget: str) -> list[str]:
    """Table 1's detail row of one model at one budget, as its cells."""
    (line,) = [ln for ln in text.splitlines() if ln.startswith(f"| RiceGrip | {model} | {budget} |")]
    return [c.strip() for c in line.strip("|").split("|")]


def test_seeded_runs_end_to_end(compare, tmp_path):
    """Discovery, the grouped rows and the run without a seed, in one test: one report run,
    and one build of the runs however pytest-xdist spreads the tests."""
    _check_discovery(compare)
    reported = _report(compare, tmp_path)
    _check_groups(reported)
    _check_run_without_seed(reported)
    # these runs validated on 1 episode of 3 steps: the shipping rule names them left out
    ship = reported[1].split("## What to ship")[1].split("\n## ")[0]
    assert "No checkpoint was selected on enough" in ship and "1 validation episode(s) of 3 steps" in ship


def _check_discovery(compare):
    entries, notes = report_checkpoints.discover([compare / "runs_compare"], ("rice_grip",), shipped=False)
    found = {(e.family, e.seed, e.snapshot_minutes): e for e in entries}
    assert set(found) == {(f, s, m) for f in ("tie_plus", "gns") for s in (0, 1) for m in (None, 10.0)} | {
        ("transformer", None, None)}
    assert all(e.size == "tiny" for e in entries)
    assert found[("tie_plus", 1, None)].budget_label == FULL and found[("tie_plus", 1, 10.0)].budget_label == SMALL
    assert found[("tie_plus", 1, 10.0)].name == "rice_grip_tie_plus_tiny_seed1@10min"
    assert found[("tie_plus", 1, 10.0)].path.endswith("best_rollout_10min.pt")
    assert "30.0 CPU-min" in found[("tie_plus", 1, None)].budget   # last.pt's train_cpu_seconds
    plain = found[("transformer", None, None)]
    assert plain.name == "rice_grip_transformer_tiny" and plain.run_label == plain.label == "Transformer (tiny)"
    assert plain.budget_label == "no time budget" and notes == []
    # only the snapshots asked for; a missing one is named
    none, _ = report_checkpoints.discover([compare / "runs_compare"], ("rice_grip",), shipped=False, budgets=())
    assert all(e.snapshot_minutes is None for e in none) and len(none) == 5
    _, notes = report_checkpoints.discover([compare / "runs_compare"], ("rice_grip",), shipped=False, budgets=(20.0,))
    assert sum("no best_rollout_20min.pt (train it with snapshot_minutes=20)" in n for n in notes) == 5


def _check_groups(reported):
    out, text, data = reported
    groups = {(g["model"], g["budget"]): g for g in data["groups"]}
    assert set(groups) == {(m, b) for m in ("TIE+ (tiny)", "GNS (tiny)") for b in (FULL, SMALL)} | {
        ("Transformer (tiny)", "no time budget")}
    for (model, budget), g in groups.items():
        seeded = model != "Transformer (tiny)"
        assert g["seeds"] == ([0, 1] if seeded else [None])
        episodes = g["rollouts"] // len(g["seeds"])
        assert episodes == 2                                    # the shipped bag and one test episode
        row = _detail_row(text, model, budget)
        assert row[5] == str(len(g["seeds"])) and row[6] == str(episodes)
        rows = [r for r in data["rows"] if r["kind"] == "test" and r["checkpoint"] in g["checkpoints"]]
        assert row[13] == f"{sum(r['failure_step'] is not None for r in rows)} of {len(rows)}" == \
            f"{g['failed']} of {g['rollouts']}"                  # summed over seeds x episodes
        assert row[14] == f"{sum(r['strict_failure_step'] is not None for r in rows)} of {len(rows)}"
        assert row[15] == (f"{max(r['outside_container_max'] for r in rows)} / "
                           f"{max(r['inside_gripper_max'] for r in rows)}")   # the worst frame of any rollout
        assert row[3] == {FULL: "3 steps, 30.0 CPU-min", SMALL: "selected at step 3, 0.0 CPU-min"}.get(
            budget, "3 steps, 0.0 min")                          # last.pt: 1800 and 1801 CPU-s
        for key, cell, fmt in (("position_m3se", 9, report_text.sci), ("one_step_m3se", 7, report_text.sci),
                               ("ms_per_step_median", 16, lambda v: f"{v:.1f}")):
            per_seed = _per_seed(data, g["checkpoints"], key)
            assert np.allclose(g[key]["per_seed"], per_seed, rtol=1e-12, equal_nan=True)
            mean = float(np.mean(per_seed))
            assert np.isclose(g[key]["mean"], mean, rtol=1e-12, equal_nan=True)
            assert g[key]["min_max"] == [min(per_seed), max(per_seed)]
            if seeded and key != "ms_per_step_median":
                assert per_seed[0] != per_seed[1]                # the seeds differ: a wrong mean would show
            expected = fmt(mean) if not seeded else f"{fmt(mean)} ({fmt(min(per_seed))}–{fmt(max(per_seed))})"
            assert row[cell] == expected, (model, budget, key)
    # the two budgets of one model hold different checkpoints: nothing is shared between them
    assert groups[("TIE+ (tiny)", FULL)]["checkpoints"] == ["rice_grip_tie_plus_tiny_seed0", "rice_grip_tie_plus_tiny_seed1"]
    assert groups[("TIE+ (tiny)", SMALL)]["checkpoints"] == [
        "rice_grip_tie_plus_tiny_seed0@10min", "rice_grip_tie_plus_tiny_seed1@10min"]
    # the overview: one row per model and budget, seed means, the seed count named
    tie = groups[("TIE+ (tiny)", FULL)]
    cell = f"{report_text.sci(tie['one_step_m3se']['mean'])} / {report_text.sci(tie['position_m3se']['mean'])} (2 seeds)"
    assert f"| TIE+ (tiny), {FULL} | {cell} |" in text
    assert "min–max" in text and "mean over seeds" in text
    # the sentences compare the models at one budget each
    assert re.search(rf"- RiceGrip \[{re.escape(FULL)}\]: .*TIE\+", text)
    assert re.search(rf"- RiceGrip \[{re.escape(SMALL)}\]: .*TIE\+", text)
    assert re.search(r"- RiceGrip: TIE\+ \(tiny\) rollout M3SE \S+ at 10 CPU-min, 1 thread .* at 30 CPU-min", text)
    assert_picture(out / "speed_vs_accuracy_rice_grip.png")


def _check_run_without_seed(reported):
    text, data = reported[1:]
    (g,) = [g for g in data["groups"] if g["model"] == "Transformer (tiny)"]
    assert g["checkpoints"] == ["rice_grip_transformer_tiny"] and g["rollouts"] == 2
    rows = [r for r in data["rows"] if r["kind"] == "test" and r["checkpoint"] == "rice_grip_transformer_tiny"]
    assert g["position_m3se"]["mean"] == pytest.approx(np.mean([r["position_m3se"] for r in rows]))
    assert all(r["seed"] is None for r in rows)
    row = _detail_row(text, "Transformer (tiny)", "no time budget")
    assert row[9] == report_text.sci(np.mean([r["position_m3se"] for r in rows]))   # no range with one seed
    assert "| RiceGrip | pose noise 1 mm / 0.5 deg | Transformer (tiny) | 4 |" in text   # Table 4 label as before
    assert "| RiceGrip | pose noise 1 mm / 0.5 deg | TIE+ (tiny), seed 1, at 10 min | 4 |" in text


def _group(family: str, per_seed: list[list[float]], ms: float = 10.0, budget: float = 30) -> report_text.Group:
    """A group of seeds with these per-episode rollout M3SEs."""
    members = []
    for seed, m3se in enumerate(per_seed):
        facts = {"budget_minutes": budget, "budget_clock": "cpu", "threads": 1, "trained_steps": 100 + seed}
        e = report_checkpoints.Entry("fluid_shake", family, "small", f"fluid_shake_{family}_small_seed{seed}",
                                     f"runs/fluid_shake_{family}_small_seed{seed}/best_rollout.pt", 1000,
                                     budget_facts=facts, seed=seed)
        rows = [{"position_m3se": v, "one_step_m3se": v / 100, "ms_per_step_median": ms + seed, "failure_step": None}
                for v in m3se]
        members.append(report_text.Summary(e, rows))
    (group,) = report_text.group_summaries(members)
    return group


def test_sentences_use_seed_means_and_say_when_seeds_overlap():
    ours = _group("tie_plus", [[2e-3, 4e-3], [1e-3, 1e-3]])            # seed means 3e-3, 1e-3
    assert ours.seeds == 2 and ours.rollout == pytest.approx(2e-3) and ours.spread("position_m3se") == (1e-3, 3e-3)
    assert ours.cell("position_m3se") == "0.002 (0.001–0.003)" and ours.failed() == "0 of 4"
    tied = _group("gns", [[1.5e-3], [2.5e-3]], ms=30.0)                # 1.5e-3..2.5e-3 overlaps 1e-3..3e-3
    text = " ".join(report_text.loss_sentences("FluidShake", [ours, tied]))
    assert "TIE+ loses" not in text and "lowest rollout M3SE" not in text
    assert ("on rollout M3SE TIE+ (0.002, 2 seeds 0.001–0.003) **cannot be told apart** from GNS (small) "
            "(0.002, 2 seeds 0.0015–0.0025): the seed ranges overlap.") in text
    assert "TIE+ is the fastest per step (10.5 ms/step)" in text    # ms ranges 10-11 and 30-31 do not overlap
    better = _group("gns", [[5e-4], [7e-4]])
    text = " ".join(report_text.loss_sentences("FluidShake", [ours, better]))
    assert "**TIE+ loses on rollout M3SE** (0.002, 2 seeds 0.001–0.003) to GNS (small) (6.00e-04, 70% lower; 2 seeds 5.00e-04–7.00e-04)" in text
    assert "cannot be told apart** from GNS (small) (10.5 ms/step, 2 seeds 10.0–11.0)" in text   # same ms: no winner
    worse = _group("gns", [[5e-3], [6e-3]])
    assert "TIE+ has the lowest seed-mean rollout M3SE (0.002, 2 seeds 0.001–0.003) of the 2 models." in " ".join(
        report_text.loss_sentences("FluidShake", [ours, worse]))
    # more budget: said only where the seeds can tell
    short = _group("tie_plus", [[5e-3], [6e-3]], budget=10)
    (change,) = report_text.budget_change_sentences("FluidShake", [short, ours])
    assert "rollout M3SE 0.0055 at 10 CPU-min, 1 thread -> 0.002 at 30 CPU-min, 1 thread: 64% lower." in change
    (same,) = report_text.budget_change_sentences("FluidShake", [_group("tie_plus", [[2.5e-3], [5e-3]], budget=10), ours])
    assert "these seeds cannot tell the two budgets apart" in same


def test_run_names_with_seeds_and_bad_inputs(tmp_path, capsys):
    assert report_checkpoints.parse_run_name("fluid_shake_tie_plus_small_seed1") == ("fluid_shake", "tie_plus", "small")
    assert report_checkpoints.split_seed("fluid_shake_tie_small_seed12") == ("fluid_shake_tie_small", 12)
    assert report_checkpoints.split_seed("box_bath_gns") == ("box_bath_gns", None)
    (tmp_path / "runs" / "box_bath_gns_small_seedX").mkdir(parents=True)
    entries, notes = report_checkpoints.discover([tmp_path / "runs"], shipped=False)
    assert entries == [] and len(notes) == 1 and "the seed in its name is not a number" in notes[0]
    with pytest.raises(SystemExit):
        report.main(["--budgets", "ten", "--out", str(tmp_path / "r")])
    assert "--budgets 'ten': give all, none or positive minutes" in capsys.readouterr().err


def test_ablation_rows_and_sentences_over_seeds():
    a, b = _group("transformer", [[4e-3], [5e-3]]), _group("implicit", [[4.5e-3], [6e-3]])   # overlap
    c, d = _group("tie", [[1e-3], [2e-3]]), _group("tie_plus", [[1.5e-3], [2.5e-3]])         # overlap
    short = _group("tie_plus", [[9e-3], [9.5e-3]], budget=10)
    text = "\n".join(report_markdown._table3({"fluid_shake": [a, b, c, d, short]}))
    assert "| D | TIE+ (small) | 30 CPU-min, 1 thread | yes | yes | yes | 1,000 | 2 | 2.00e-05 (1.50e-05–2.50e-05) | " \
           "0.002 (0.0015–0.0025) | 0 of 2 | 10.5 (10.0–11.0) |" in text
    assert "| D | TIE+ (small) | 10 CPU-min, 1 thread | yes | yes | yes | 1,000 | 2 |" in text
    assert "| A | Transformer | 10 CPU-min, 1 thread | no | no | no | not trained |" in text   # per budget
    assert "- [30 CPU-min, 1 thread] A -> B: rollout M3SE 0.0045 -> 0.00525; the seed ranges overlap" in text
    assert "- [30 CPU-min, 1 thread] B -> C: rollout M3SE 0.00525 -> 0.0015 (lowers it, 71% lower)." in text
    assert ("- [30 CPU-min, 1 thread] The lowest mean rollout M3SE is C's (0.0015), but the seed ranges of TIE+ (D) "
            "and C overlap: these seeds cannot tell which configuration is best.") in text
    assert "TIE+ (D) is not the best" not in text


def test_the_water_front_table_is_the_seed_mean_of_each_frames_ratio():
    group = _group("tie_plus", [[1e-3], [2e-3]])
    for member, ratios in zip(group.members, ([0.9, 0.8, 1.0], [0.7, 1.0, 0.9])):
        member.rows[0].update({f"fluid_front_ratio_f{f}": r for f, r in zip((25, 50, 150), ratios)})
    lines = report_markdown._fronts(["fluid_shake"], {"fluid_shake": [group]})
    assert "| FluidShake | TIE+ (small) | 30 CPU-min, 1 thread | 0.80 | 0.90 | 0.95 |" in lines
    assert report_markdown._fronts(["fluid_shake"], {"fluid_shake": [_group("gns", [[1e-3]])]}) == []


def test_a_kept_run_reads_its_whole_record_from_the_log(compare, tmp_path):
    """A run as scripts/train_comparison.sh keeps it (best_rollout.pt exported and
    train_log.csv, no last.pt): the whole run's steps come from the log's last row."""
    import shutil
    source = compare / "runs_compare" / "rice_grip_tie_plus_tiny_seed0"
    kept = tmp_path / "kept" / source.name
    kept.mkdir(parents=True)
    shutil.copy(source / "train_log.csv", kept / "train_log.csv")
    checkpoint.export(source / "best_rollout.pt", kept / "best_rollout.pt")
    assert (kept / "best_rollout.pt").stat().st_size < 0.6 * (source / "best_rollout.pt").stat().st_size
    (original,) = [e for e in report_checkpoints.discover([compare / "runs_compare"], ("rice_grip",), shipped=False,
                                                          budgets=())[0] if e.name == source.name]
    (entry,), notes = report_checkpoints.discover([tmp_path / "kept"], ("rice_grip",), shipped=False, budgets=())
    last_row = (kept / "train_log.csv").read_text().strip().splitlines()[-1].split(",")
    assert entry.budget_facts["trained_steps"] == original.budget_facts["trained_steps"] == int(last_row[1])
    assert entry.budget_facts["trained_cpu_seconds"] == float(last_row[-1])
    assert f"trained {last_row[1]} steps" in entry.budget
    assert f"1 thread(s) of {checkpoint.cpu_model()}" in entry.budget   # the CPU that the budget bought steps on
    # the budget check sees the log's CPU time too (this tiny run trained well under 30 min)
    trained = float(last_row[-1]) / 60      # seconds; a first run's JIT compiles may make it more than 0.0 min
    assert notes == [report_checkpoints.short_of_budget(entry)]
    assert notes[0].startswith(f"{source.name}: trained {trained:.1f} of its 30 CPU-min") and trained < 1

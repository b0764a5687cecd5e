"""report end to end on a tiny run (two tiny checkpoints trained for a few steps on a
synthetic dataset, the shipped RiceGrip bag, short rollouts), its generated sentences,
its grouping of seeds (run folders ..._seed<N> with a best_rollout_10min.pt) and
bench_scaling at tiny sizes."""
import csv
import json

import numpy as np
import pytest
from PIL import Image

from conftest import assert_picture, make_dataset
from tie_ros.tools import bench_scaling, benchmark, report, report_checkpoints, report_figures, report_text, train

TINY = ["model.hidden=16", "model.heads=2", "model.blocks=1", "model.ffn=32", "batch_size=2",
        "steps_per_epoch=3", "valid_samples=8", "threads=1", "epochs=1"]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("report")
    make_dataset(root)
    for name, extra in (("rice_grip_tie_plus_tiny", []),
                        ("rice_grip_gns_tiny", ["model.kind=gns", "model.gns_latent=16", "model.gns_steps=1"])):
        cfg = train.load_config(None, str(root / "data"), [f"out={root / 'runs' / name}", *TINY, *extra])
        train.train(cfg)
    (root / "runs" / "fluid_shake_tie_plus_unfinished").mkdir()   # a run folder without best.pt
    return root


def test_report_on_a_tiny_run(runs, tmp_path):
    out = tmp_path / "docs"
    code = report.main(["--out", str(out), "--runs", str(runs / "runs"), "--domains", "rice_grip,fluid_shake",
                        "--data", str(runs / "nodata"), "--steps", "4", "--quick", "--one-step-frames", "2",
                        "--cases", "variant,pose_noise,dropped_inputs", "--no-shipped"])
    assert code == 0
    text = (out / "RESULTS.md").read_text()
    assert text.startswith("# Results") and "python -m tie_ros.tools.report --out" in text
    for heading in ("Table 1", "Table 2", "Table 3", "Table 4", "Checkpoints and training budgets"):
        assert f"## {heading}" in text, heading
    assert "TIE+ (tiny)" in text and "GNS (tiny)" in text
    assert "trained 3 steps x batch 2 in" in text                 # budget read from the run (last.pt)
    assert "not trained" in text and "fluid_shake_tie_plus_unfinished: no best_rollout.pt or best.pt" in text
    assert "rice_grip_large" in text                              # generalisation variant row
    assert "30% poses dropped (hold)" in text and "pose noise 1 mm" in text
    assert ("TIE+ loses on rollout M3SE" in text) or ("TIE+ has the lowest rollout M3SE" in text)
    for name in ("speed_vs_accuracy_rice_grip.png", "error_vs_step_rice_grip.png", "snapshots_rice_grip.png"):
        assert_picture(out / name)
    gif = Image.open(out / "rollout_rice_grip.gif")
    assert gif.n_frames >= 2 and (out / "rollout_rice_grip.gif").stat().st_size < report_figures.GIF_LIMIT_BYTES
    data = json.loads((out / "results.json").read_text())
    kinds = {(r["kind"], r["checkpoint"]) for r in data["rows"]}
    assert ("test", "rice_grip_tie_plus_tiny") in kinds and ("stability", "rice_grip_gns_tiny") in kinds
    rows = list(csv.DictReader((out / "results.csv").open()))
    assert rows and all(r["frames"] == "5" for r in rows)        # --steps 4: frame 0 + 4 steps
    # every M3SE in Table 1 is one of the numbers in results.json (no hand-typed values)
    tie = [r for r in data["rows"] if r["kind"] == "test" and r["checkpoint"] == "rice_grip_tie_plus_tiny"]
    assert report_text.sci(np.mean([r["position_m3se"] for r in tie])) in text
    # leaks and strict failures (the constraints must not hide a wrong rollout) in Tables 1 and 4
    assert "| strict failed | outside / in gripper (max) |" in text and "strict failed: a frame's M3SE" in text
    strict = sum(r["strict_failure_step"] is not None for r in tie)
    row = next(line for line in text.splitlines()
               if line.startswith("| RiceGrip | TIE+ (tiny) |") and f" of {len(tie)} |" in line)   # Table 1's
    leaks = f"{max(r['outside_container_max'] for r in tie)} / {max(r['inside_gripper_max'] for r in tie)}"
    assert f"| {strict} of {len(tie)} | {leaks} |" in row
    assert "| finite | outside / in gripper (max) |" in text


def test_discovery_prefers_rollout_selected_checkpoints(runs):
    entries, notes = report_checkpoints.discover([runs / "runs"], shipped=False)
    assert {e.name for e in entries} == {"rice_grip_tie_plus_tiny", "rice_grip_gns_tiny"}
    for e in entries:
        run = runs / "runs" / e.name
        expected = "best_rollout.pt" if (run / "best_rollout.pt").is_file() else "best.pt"
        assert e.path.endswith(expected) and e.parameters > 0 and "steps x batch 2" in e.budget
    assert any("unfinished" in n for n in notes)
    only_best, _ = report_checkpoints.discover([runs / "runs"], files=("best.pt",), shipped=False)
    assert all(e.path.endswith("best.pt") for e in only_best)
    shipped = [e for e in report_checkpoints.discover([runs / "nothing"], shipped=True)[0]]
    assert all(e.size == "shipped" and e.label.endswith("(shipped)") for e in shipped)


def test_run_names_and_generated_sentences():
    assert report_checkpoints.parse_run_name("fluid_shake_tie_plus_small") == ("fluid_shake", "tie_plus", "small")
    assert report_checkpoints.parse_run_name("fluid_shake_tie_small") == ("fluid_shake", "tie", "small")
    assert report_checkpoints.parse_run_name("box_bath_gns") == ("box_bath", "gns", "")
    assert report_checkpoints.parse_run_name("rice_grip_mystery") is None

    def summary(family, m3se, ms):
        e = report_checkpoints.Entry("fluid_shake", family, "small", f"fluid_shake_{family}_small", "x.pt", 1000)
        rows = [{"position_m3se": v, "one_step_m3se": v / 100, "ms_per_step_median": ms, "failure_step": None}
                for v in m3se]
        return report_text.Group([report_text.Summary(e, rows)])

    ours, gns = summary("tie_plus", [2e-3, 3e-3], 10.0), summary("gns", [1e-3, 1.2e-3], 20.0)
    text = " ".join(report_text.loss_sentences("FluidShake", [ours, gns]))
    assert "**TIE+ loses on rollout M3SE** (0.0025)" in text and "GNS (small) (0.0011" in text
    assert "TIE+ is the fastest per step" in text
    faster = summary("gns", [9e-3, 9.5e-3], 5.0)
    text = " ".join(report_text.loss_sentences("FluidShake", [ours, faster]))
    assert "TIE+ has the lowest rollout M3SE" in text and "**TIE+ is slower** (10.0 ms/step)" in text
    assert "only TIE+ (TIE+ (small)) was evaluated" in report_text.loss_sentences("RiceGrip", [ours])[0]
    diverged = summary("tie_plus", [float("nan"), 1e-3], 10.0)   # a non-finite rollout ranks worst
    assert "**TIE+ loses on rollout M3SE** (NaN)" in " ".join(report_text.loss_sentences("X", [diverged, gns]))


def test_bench_scaling_tiny(tmp_path):
    rows = bench_scaling.run([48, 96], tmp_path, repeats=1, time_limit=30, memory_limit_gb=0.002,
                             measures=("inference ms/step", "training ms/iter, batch 4"),
                             models=["TIE+", bench_scaling.DENSE], log=lambda _m: None)
    cells = {(r["model"], r["measure"], r["particles"]): r for r in rows}
    assert len(cells) == 8
    small = cells[("TIE+", "inference ms/step", 48)]
    assert small["ms"] > 0 and small["interactions"] > 48 and small["status"] == "ok"
    assert cells[("TIE+", "inference ms/step", 96)]["interactions"] > small["interactions"]
    # the dense reference's score tensors outgrow a 2 MiB limit: stopped, not measured
    stopped = [r for r in rows if r["ms"] is None]
    assert stopped and all(r["status"].startswith("stopped: over memory limit") for r in stopped)
    assert any(r["model"] == bench_scaling.DENSE for r in stopped)
    assert_picture(tmp_path / "cost_vs_interactions.png")
    with (tmp_path / "cost_vs_interactions.csv").open() as f:
        assert len(list(csv.DictReader(f))) == 8
    # the benchmark executable's subcommand reaches it
    assert benchmark.main(["scaling", "--sizes", "32", "--models", "TIE+", "--repeats", "1",
                           "--out", str(tmp_path / "cli")]) == 0
    assert (tmp_path / "cli" / "cost_vs_interactions.json").is_file()


def test_safe_rollout_equals_the_node_rollout(runs):
    """The suite's stepping loop is rollout.rollout's (same Simulator.step) while finite."""
    from tie_ros.sim import checkpoint
    from tie_ros.tools import stability
    from tie_ros.data.bags import read_episode
    from tie_ros.sim.rollout import rollout
    ep, _ = read_episode(report_checkpoints.REPO / "bags" / "rice_grip")
    ckpt = checkpoint.Checkpoint.load(runs / "runs" / "rice_grip_tie_plus_tiny" / "best.pt")
    a, va = rollout(ckpt.simulator(ep.container_walls, ep.gripper_shapes), ep, steps=5)
    b, vb, why = stability.safe_rollout(ckpt.simulator(ep.container_walls, ep.gripper_shapes), ep, 5)
    assert why == "" and np.array_equal(a, b) and np.array_equal(va, vb)

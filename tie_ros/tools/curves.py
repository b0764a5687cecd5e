"""curves: learning curves of training runs from their train_log.csv.

    python -m tie_ros.tools.curves runs_physics/box_bath_* --out docs/learning_curves_box_bath.png

One figure, three panels against training samples seen (optimiser steps x batch size):
the full-length (or valid_rollout_steps) validation rollout M3SE, the validation and
training one-step losses, and the learning rate; and a fourth with the validation rollout
M3SE against the CPU time of the training steps (train_log.csv's train_cpu_seconds: the
budget of the comparison, fair between models whose steps cost differently; for a run
logged before that column, dashed: its steps spread evenly over the training CPU time that
its last.pt stores). One colour per run, the epoch that
best_rollout.pt keeps marked. Whether a run had flattened when it stopped shows here.
"""
from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import numpy as np

from tie_ros.sim.checkpoint import Checkpoint
from tie_ros.tools.report_checkpoints import training_cpu


def read_log(run: Path) -> dict:
    rows = list(csv.DictReader((run / "train_log.csv").open()))
    if not rows:
        raise ValueError(f"{run}/train_log.csv has no epochs yet")
    cols = {k: [float(r[k]) if r[k] not in ("", "nan") else float("nan") for r in rows] for k in rows[0]}
    return cols


def batch_size(run: Path) -> int:
    for name in ("last.pt", "best.pt", "best_rollout.pt"):   # a kept run has only the last
        if (run / name).is_file():
            return int((Checkpoint.load(run / name).train_config or {}).get("batch_size") or 4)
    return 4


def cpu_minutes(run: Path, log: dict) -> tuple[np.ndarray | None, bool]:
    """(training CPU minutes at each logged epoch, measured?): the log's column, else each
    step at the run's mean CPU per step (last.pt's training CPU less its validation's)."""
    if "train_cpu_seconds" in log:
        return np.asarray(log["train_cpu_seconds"]) / 60, True
    if not (run / "last.pt").is_file():
        return None, False
    last = Checkpoint.load(run / "last.pt")
    cpu, steps = training_cpu(last), last.training.get("step")
    if not cpu or not steps:
        return None, False
    return np.asarray(log["step"]) * (cpu / steps) / 60, False


def plot(runs: list[Path], out: Path, title: str) -> None:
    # matplotlib only when drawing, Agg chosen before pyplot loads (as charts._plt)
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 4, figsize=(20, 4.2))
    for k, run in enumerate(runs):
        log, colour = read_log(run), f"C{k % 10}"
        samples = np.asarray(log["step"]) * batch_size(run)
        rollout = np.asarray(log["valid_rollout_m3se"])
        minutes, measured = cpu_minutes(run, log)
        axes[0].plot(samples, rollout, "o-", ms=3, color=colour, label=run.name)
        if minutes is not None:
            axes[3].plot(minutes, rollout, "o-" if measured else "o--", ms=3, color=colour)
        if np.isfinite(rollout).any():
            best = int(np.nanargmin(rollout))
            axes[0].plot(samples[best], rollout[best], "*", ms=14, color=colour)
            if minutes is not None:
                axes[3].plot(minutes[best], rollout[best], "*", ms=14, color=colour)
        axes[1].plot(samples, log["valid_loss"], "-", color=colour, label=f"{run.name} valid")
        axes[1].plot(samples, log["train_loss"], ":", color=colour)
        axes[2].plot(samples, log["lr"], "-", color=colour)
    axes[0].set(yscale="log", ylabel="validation rollout M3SE (m²)", title="rollouts (★ kept as best_rollout.pt)")
    axes[1].set(yscale="log", ylabel="one-step loss (normalised)", title="one-step: valid (solid), train (dotted)")
    axes[2].set(yscale="log", ylabel="learning rate", title="schedule")
    axes[3].set(yscale="log", ylabel="validation rollout M3SE (m²)", xlabel="CPU minutes in training steps",
                title="against the budget (dashed: estimated from last.pt)")
    for ax in axes:
        if ax is not axes[3]:
            ax.set_xlabel("training samples seen")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="curves", description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", type=Path, help="run folders (each with train_log.csv)")
    parser.add_argument("--out", type=Path, required=True, help="PNG to write")
    parser.add_argument("--title", default="Learning curves")
    args = parser.parse_args(argv)
    runs = [r for r in args.runs if (r / "train_log.csv").is_file()]
    missing = [str(r) for r in args.runs if r not in runs]
    if missing:
        print(f"curves: no train_log.csv in {', '.join(missing)} (skipped)", file=sys.stderr)
    if not runs:
        print("curves: no run to plot", file=sys.stderr)
        return 2
    try:
        plot(runs, args.out, args.title)
    except ValueError as err:
        print(f"curves: {err}", file=sys.stderr)
        return 2
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

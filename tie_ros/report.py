"""report: evaluate every trained checkpoint and write docs/RESULTS.md with tables and
pictures, all from one run.

    python -m tie_ros.report --out docs                 # the published results
    python -m tie_ros.report --out /tmp/r --quick       # a few minutes: shipped bags only, short rollouts

Checkpoints are found by name: <runs>/<domain>_<model>[_<size>]/best_rollout.pt (the
epoch with the best validation rollouts) or else best.pt, e.g. runs/fluid_shake_tie_plus_small/
(model: tie_plus, tie, implicit, transformer, gns; --runs may repeat), plus the shipped
tie_ros/checkpoints/<domain>_<model>.pt. Test episodes per domain: the shipped bag bags/<domain> (held-
out seed 9000) and the first --test-episodes of the test split of data/<domain>.

Every checkpoint is rolled out (tie_ros.stability.safe_rollout: rollout.Simulator.step,
the node's stepping code) on its domain's test episodes, on the generalisation
variants and on the stability cases (tie_ros.stability); scores come from
evaluate.score. RESULTS.md holds: Table 1 one-step and rollout M3SE per domain and
model with parameters and ms/step, Table 2 generalisation, Table 3 the A-D ablation on
FluidShake, Table 4 stability (error, failure step, finite), and sentences generated
from the numbers, including where TIE+ loses. Pictures: speed_vs_accuracy_<domain>.png,
error_vs_step_<domain>.png, snapshots_<domain>.png, rollout_<domain>.gif. All numbers
also go to results.json and results.csv.
"""
from __future__ import annotations

import argparse
import csv
import datetime
import json
import math
import os
import platform
import shlex
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
DOMAINS = ("fluid_fall", "fluid_shake", "rice_grip", "box_bath")        # the paper's column order
TITLES = {"fluid_fall": "FluidFall", "fluid_shake": "FluidShake", "rice_grip": "RiceGrip", "box_bath": "BoxBath"}
# model key in the run name -> label, ablation configuration (paper Table 3) or None
FAMILIES = {"tie_plus": ("TIE+", "D"), "tie": ("TIE", "C"), "implicit": ("Implicit edges", "B"),
            "transformer": ("Transformer", "A"), "gns": ("GNS", None)}
TABLE1_FAMILIES = ("tie_plus", "tie", "transformer", "gns")
ABLATION = {"A": ("transformer", "no", "no", "no"), "B": ("implicit", "yes", "no", "no"),
            "C": ("tie", "yes", "yes", "no"), "D": ("tie_plus", "yes", "yes", "yes")}
GIF_LIMIT_BYTES = 1_500_000
CASE_ORDER = {"long_3x": 0, "fast_container": 1, "gripper_out_of_range": 2, "pose_noise": 3, "dropped_inputs": 4}


# ----------------------------------------------------------------- checkpoints

@dataclass
class Entry:
    """One checkpoint found under a runs folder."""

    domain: str
    family: str
    size: str
    name: str          # the run folder's name
    path: str
    parameters: int = 0
    budget: str = ""
    budget_facts: dict = field(default_factory=dict)
    arch: str = ""     # size of the network, from the checkpoint's model_config

    @property
    def label(self) -> str:
        base = FAMILIES.get(self.family, (self.family, None))[0]
        return base if self.size in ("", "default") else f"{base} ({self.size})"


def parse_run_name(name: str):
    """'fluid_shake_tie_plus_small' -> ('fluid_shake', 'tie_plus', 'small'); None if unknown."""
    for domain in sorted(DOMAINS, key=len, reverse=True):
        if not name.startswith(domain + "_"):
            continue
        rest = name[len(domain) + 1:]
        for family in sorted(FAMILIES, key=len, reverse=True):
            if rest == family:
                return domain, family, ""
            if rest.startswith(family + "_"):
                return domain, family, rest[len(family) + 1:]
    return None


def describe_budget(payload: dict, last: dict | None = None) -> tuple[str, dict]:
    """The training budget as stored in the checkpoint (train_config, metrics, data_summary);
    `last`: the run's last.pt, whose step count is the whole run's (the best checkpoint
    may be from an earlier epoch)."""
    tc = payload.get("train_config") or {}
    met = payload.get("metrics") or {}
    data = payload.get("data_summary") or {}
    facts = {"epoch": met.get("epoch", payload.get("epoch")), "step": met.get("step", payload.get("step")),
             "batch_size": tc.get("batch_size"), "max_minutes": tc.get("max_minutes"),
             "train_seconds": payload.get("train_seconds") or met.get("train_seconds"),
             "valid_loss": met.get("valid_loss"), "valid_rollout_m3se": met.get("valid_rollout_m3se"),
             "valid_rollout_steps": met.get("valid_rollout_steps"),
             "train_episodes": data.get("train_episodes"), "train_frames": data.get("train_frames"),
             "threads": tc.get("threads"), "device": tc.get("device")}
    if last is not None:
        lm = last.get("metrics") or {}
        facts["trained_steps"] = lm.get("step", last.get("step"))
        facts["trained_seconds"] = last.get("train_seconds") or lm.get("train_seconds") or 0.0
    parts = []
    if facts.get("trained_steps") is not None:
        parts.append(f"trained {facts['trained_steps']} steps x batch {facts['batch_size']} in "
                     f"{facts['trained_seconds'] / 60:.1f} min; this checkpoint from step {facts['step']} "
                     f"(epoch {facts['epoch']})")
    else:
        if facts["step"] is not None:
            parts.append(f"{facts['step']} steps x batch {facts['batch_size']} (epoch {facts['epoch']})")
        if facts["train_seconds"]:
            parts.append(f"{facts['train_seconds'] / 60:.1f} min")
    if facts["max_minutes"]:
        parts.append(f"budget {facts['max_minutes']:g} min")
    if facts["device"]:
        parts.append(f"{facts['device']}" + (f", {facts['threads']} thread(s)" if facts["threads"] else ""))
    if facts["valid_rollout_m3se"] is not None:
        parts.append(f"validation rollout M3SE {facts['valid_rollout_m3se']:.3g} over {facts['valid_rollout_steps']} steps")
    if facts["train_episodes"] is not None:
        parts.append(f"{facts['train_episodes']} train episodes / {facts['train_frames']} frames")
    return "; ".join(parts) or "not recorded", facts


def describe_arch(mc: dict) -> str:
    if mc.get("kind") == "gns":
        return f"GNS latent {mc.get('gns_latent')}, {mc.get('gns_steps')} message-passing steps"
    return (f"{mc.get('attention')} attention, width {mc.get('hidden')}, {mc.get('heads')} heads, "
            f"{mc.get('blocks')} blocks" + (", abstract particles" if mc.get("abstract_particles") else ""))


CHECKPOINT_FILES = ("best_rollout.pt", "best.pt")   # preference order inside a run folder


def _entry(domain, family, size, name, path: Path, payload) -> Entry:
    last = None
    if Path(path).name != "last.pt" and (Path(path).parent / "last.pt").is_file():
        from tie_ros import checkpoint
        try:
            last = checkpoint.load(Path(path).parent / "last.pt")
        except checkpoint.CheckpointError:
            last = None
    budget, facts = describe_budget(payload, last)
    params = sum(v.numel() for v in payload["state_dict"].values())
    return Entry(domain, family, size, name, str(path), params, budget, facts,
                 describe_arch(payload.get("model_config") or {}))


def _same_weights(path: str, payload: dict) -> bool:
    import torch
    from tie_ros import checkpoint
    other = checkpoint.load(path)["state_dict"]
    mine = payload["state_dict"]
    return other.keys() == mine.keys() and all(torch.equal(other[k], mine[k]) for k in mine)


def discover(runs_dirs: list[Path], domains=DOMAINS, files=CHECKPOINT_FILES,
             shipped: bool = True) -> tuple[list[Entry], list[str]]:
    """Checkpoints <runs>/<domain>_<model>[_<size>]/<file> (the first of `files` that exists:
    best_rollout.pt is the epoch with the best validation rollouts, best.pt the best
    one-step validation loss), the shipped ones (tie_ros/checkpoints/<domain>_<model>.pt)
    when `shipped`, and notes on run folders without a checkpoint."""
    from tie_ros import checkpoint
    entries, notes = [], []
    for runs in runs_dirs:
        if not Path(runs).is_dir():
            notes.append(f"runs folder {runs} does not exist")
            continue
        for folder in sorted(Path(runs).iterdir()):
            parsed = parse_run_name(folder.name) if folder.is_dir() else None
            if parsed is None or parsed[0] not in domains:
                continue
            found = next((folder / f for f in files if (folder / f).is_file()), None)
            if found is None:
                notes.append(f"{folder}: no {' or '.join(files)} (training not finished or failed)")
                continue
            try:
                payload = checkpoint.load(found)
            except checkpoint.CheckpointError as err:
                notes.append(f"{found}: {err}")
                continue
            entries.append(_entry(*parsed, folder.name, found, payload))
    if shipped:
        seen = set()
        for folder in checkpoint.shipped_dirs():
            for path in sorted(Path(folder).glob("*.pt")) if Path(folder).is_dir() else []:
                parsed = parse_run_name(path.stem)
                if parsed is None or parsed[0] not in domains or path.stem in seen:
                    continue
                seen.add(path.stem)
                try:
                    payload = checkpoint.load(path)
                except checkpoint.CheckpointError as err:
                    notes.append(f"{path}: {err}")
                    continue
                same = next((e for e in entries if e.domain == parsed[0] and _same_weights(e.path, payload)), None)
                if same is not None:   # an export of a run already found: evaluate it once
                    notes.append(f"shipped {path.name} has the weights of {same.name} ({Path(same.path).name}): "
                                 "evaluated once, under the run's name")
                    continue
                entries.append(_entry(parsed[0], parsed[1], "shipped", f"{path.stem} (shipped)", path, payload))
    order = {f: i for i, f in enumerate(FAMILIES)}
    entries.sort(key=lambda e: (DOMAINS.index(e.domain), order[e.family], e.size == "shipped", e.parameters))
    return entries, notes


# ----------------------------------------------------------------- test episodes

@dataclass
class Source:
    name: str
    episode: object
    shipped: bool = False


def test_sources(domain: str, bags_root: Path, data_root: Path, max_test: int) -> tuple[list[Source], list[str]]:
    from tie_ros.bags import BagError, read_episode
    sources, notes = [], []
    bag = bags_root / domain
    if bag.exists():
        try:
            sources.append(Source(f"bags/{domain}", read_episode(bag)[0], shipped=True))
        except BagError as err:
            notes.append(str(err))
    else:
        notes.append(f"{bag}: no shipped bag")
    data = data_root / domain
    if max_test > 0 and (data / "dataset.json").is_file():
        from tie_ros.dataset import load_dataset
        dataset = load_dataset(data)
        names = dataset.split("test")[:max_test]
        sources += [Source(f"data/{domain}/{n}", dataset.episode(n)) for n in names]
        if not names:
            notes.append(f"{data}: empty test split")
    elif max_test > 0:
        notes.append(f"{data}: no dataset (only the shipped bag is used)")
    return sources, notes


# ----------------------------------------------------------------- evaluation (worker side)

def one_step_m3se(sim, episode, last_frame: int, frames: int = 20) -> float:
    """Mean position M3SE of single steps from the true state at t to t + 1, over up to
    `frames` evenly spaced t in [0, last_frame)."""
    from tie_ros import metrics
    ts = np.unique(np.linspace(0, last_frame - 1, min(frames, last_frame)).round().astype(int))
    sim.set_rest_shapes(sim.initial_state(episode, 0))
    errors = []
    for t in ts:
        state = sim.initial_state(episode, int(t))
        with np.errstate(all="ignore"):
            nxt = sim.step(state, episode.container_poses[t + 1], episode.gripper_poses[t + 1])
        errors.append(metrics.m3se(nxt.positions, episode.positions[t + 1].astype(np.float64),
                                   episode.particle_material))
    return float(np.mean(errors))


def _strip(row: dict) -> dict:
    return {k: v for k, v in row.items() if k not in ("position_mse_per_material",)}


def evaluate_entry(job: dict) -> dict:
    """Worker: every evaluation of one checkpoint. Returns rows and the predictions on
    the shipped bag (for the pictures)."""
    import torch
    torch.set_num_threads(1)
    from tie_ros import checkpoint, evaluate, stability
    payload = checkpoint.load(job["path"])
    steps = job["steps"]
    test_rows, stab_rows, pictures, errors = [], [], {}, []
    for source in job["sources"]:
        episode = source.episode
        try:
            evaluate.check_compatible(payload, episode, source.name)
        except evaluate.EvaluationError as err:
            errors.append(str(err))
            continue
        sim = checkpoint.simulator(payload, episode.container_walls, episode.gripper_shapes)
        case = stability.Case("test", job["domain"], source.name, episode, source.name)
        row, pred = stability.run_case(payload, case, steps)
        last = len(pred) - 1
        row["one_step_m3se"] = one_step_m3se(sim, episode, last, job["one_step_frames"]) if last > 0 else None
        row["shipped"] = source.shipped
        test_rows.append(_strip(row))
        if source.shipped:
            pictures[source.name] = pred.astype(np.float32)
    for case in job["cases"]:
        try:
            row, pred = stability.run_case(payload, case, steps if case.case != "long_3x" else job["long_steps"])
        except evaluate.EvaluationError as err:
            errors.append(str(err))
            continue
        stab_rows.append(_strip(row))
    return {"name": job["name"], "test": test_rows, "stability": stab_rows, "pictures": pictures, "errors": errors}


# ----------------------------------------------------------------- formatting helpers

def sci(x, digits: int = 3) -> str:
    if x is None:
        return "n/a"
    if isinstance(x, float) and not math.isfinite(x):
        return "NaN" if math.isnan(x) else "inf"
    return f"{x:.{digits}g}" if abs(x) >= 1e-3 and abs(x) < 1e4 else f"{x:.{digits - 1}e}"


def mean(values):
    vals = [v for v in values if v is not None]
    return float(np.mean(vals)) if vals else None


def finite_mean(values):
    vals = [v for v in values if v is not None and math.isfinite(v)]
    return float(np.mean(vals)) if vals else None


def table(header: list[str], rows: list[list]) -> list[str]:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return out


def rank(x) -> float:
    """A value for comparisons: None and NaN (a diverged rollout) rank worst."""
    return math.inf if x is None or not math.isfinite(x) else float(x)


def pct(a: float, b: float) -> str:
    """How much lower b is than a, in words."""
    if rank(a) == math.inf or rank(b) == math.inf or a <= 0:
        return ""
    return f"{100 * (a - b) / a:.0f}% lower" if b < a else f"{b / a:.2g}x higher"


@dataclass
class Summary:
    """Aggregates of one checkpoint over its domain's test episodes."""

    entry: Entry
    rows: list

    def values(self, key):
        return [r.get(key) for r in self.rows]

    @property
    def rollout(self):
        return mean(self.values("position_m3se"))

    @property
    def one_step(self):
        return mean(self.values("one_step_m3se"))

    @property
    def ms(self):
        return mean(self.values("ms_per_step_median"))

    @property
    def failures(self) -> int:
        return sum(r["failure_step"] is not None for r in self.rows)

    def span(self, key="position_m3se"):
        vals = [v for v in self.values(key) if v is not None and math.isfinite(v)]
        return (min(vals), max(vals)) if vals else None


def overlap(a: Summary, b: Summary, key="position_m3se") -> bool:
    sa, sb = a.span(key), b.span(key)
    return bool(sa and sb and len(a.rows) > 1 and len(b.rows) > 1 and sa[0] <= sb[1] and sb[0] <= sa[1])


# ----------------------------------------------------------------- pictures

def plot_errors(path: Path, domain: str, summaries: list[Summary], long_rows: dict) -> Path:
    from tie_ros.charts import _plt
    plt = _plt()
    panels = 2 if long_rows else 1
    fig, axes = plt.subplots(1, panels, figsize=(6.2 * panels, 4.2), squeeze=False)
    for k, s in enumerate(summaries):
        colour = f"C{k % 10}"
        for j, r in enumerate(s.rows):
            curve = np.asarray(r["per_step_m3se"], dtype=np.float64)
            steps = np.arange(1, len(curve))
            axes[0, 0].plot(steps, np.maximum(curve[1:], 1e-12), color=colour, alpha=0.75, lw=1.2,
                            label=s.entry.label if j == 0 else None)
            if r["failure_step"] is not None:
                t = min(r["failure_step"], len(curve) - 1)
                axes[0, 0].plot([t], [max(curve[t], 1e-12) if math.isfinite(curve[t]) else 1.0], "x",
                                color=colour, markersize=10, mew=2)
        row = long_rows.get(s.entry.name)
        if row is not None:
            curve = np.asarray(row["per_step_m3se"], dtype=np.float64)
            axes[0, 1].plot(np.arange(1, len(curve)), np.maximum(curve[1:], 1e-12), color=colour, lw=1.2,
                            label=s.entry.label)
            if row["failure_step"] is not None:
                t = min(row["failure_step"], len(curve) - 1)
                y = curve[t] if math.isfinite(curve[t]) else (curve[np.isfinite(curve)].max()
                                                              if np.isfinite(curve).any() else 1.0)
                axes[0, 1].plot([t], [max(y, 1e-12)], "x", color=colour, markersize=10, mew=2)
    axes[0, 0].set_title(f"{TITLES[domain]}: test episodes (x = failure)", fontsize=10)
    if long_rows:
        first = next(iter(long_rows.values()))
        axes[0, 1].set_title(f"{TITLES[domain]}: {first['label']} (x = failure)", fontsize=10)
        axes[0, 1].axvline(first["detail"].get("training_frames", 0) - 1, color="grey", ls="--", lw=1)
        axes[0, 1].text(first["detail"].get("training_frames", 0) - 1, 1, " training length", fontsize=7,
                        color="grey", transform=axes[0, 1].get_xaxis_transform(), va="top")
    for ax in axes[0]:
        ax.set_yscale("log")
        ax.set_xlabel("rollout step")
        ax.set_ylabel("position M3SE (m²)")
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def make_gif(path: Path, true, pred, material, title: str, max_frames: int = 24) -> tuple[Path, int]:
    """charts.animation with frames subsampled until the GIF is under GIF_LIMIT_BYTES."""
    from tie_ros import charts
    every = max(1, math.ceil(len(true) / max_frames))
    while True:
        charts.animation(path, true, pred, material, every=every, title=title)
        if path.stat().st_size <= GIF_LIMIT_BYTES or every >= len(true):
            return path, every
        every = math.ceil(every * 1.5)


# ----------------------------------------------------------------- the report

def by_domain(entries):
    out = {}
    for e in entries:
        out.setdefault(e.domain, []).append(e)
    return out


def tie_plus_of(summaries: list[Summary]) -> Summary | None:
    return next((s for s in summaries if s.entry.family == "tie_plus"), None)


def loss_sentences(where: str, summaries: list[Summary]) -> list[str]:
    """Generated comparisons of TIE+ with the other models of one domain (or variant)."""
    ours = tie_plus_of(summaries)
    others = [s for s in summaries if s.entry.family != "tie_plus"]   # other TIE+ sizes are not rivals
    if ours is None:
        return [f"{where}: no TIE+ checkpoint, so no comparison with TIE+."] if summaries else []
    if not others:
        return [f"{where}: only TIE+ ({', '.join(s.entry.label for s in summaries)}) was evaluated, so there is "
                "no other method to compare it with."]
    out = []
    for key, what in (("position_m3se", "rollout M3SE"), ("one_step_m3se", "one-step M3SE")):
        a = mean(ours.values(key))
        if a is None:
            continue
        better = [(s, mean(s.values(key))) for s in others if rank(mean(s.values(key))) < rank(a)]
        if better:
            names = ", ".join(f"{s.entry.label} ({sci(v)}" + (f", {pct(a, v)}" if pct(a, v) else "")
                              + ("; per-episode ranges overlap" if key == "position_m3se" and overlap(ours, s) else "")
                              + ")" for s, v in better)
            out.append(f"{where}: **TIE+ loses on {what}** ({sci(a)}) to {names}.")
        else:
            out.append(f"{where}: TIE+ has the lowest {what} ({sci(a)}) of the {len(summaries)} models.")
    faster = [s for s in others if s.ms is not None and ours.ms is not None and s.ms < ours.ms]
    if faster:
        out.append(f"{where}: **TIE+ is slower** ({ours.ms:.1f} ms/step) than "
                   + ", ".join(f"{s.entry.label} ({s.ms:.1f} ms/step)" for s in faster) + ".")
    elif ours.ms is not None:
        out.append(f"{where}: TIE+ is the fastest per step ({ours.ms:.1f} ms/step).")
    if any(s.failures for s in summaries):
        out.append(f"{where}: failed rollouts (metrics.failure_step): "
                   + ", ".join(f"{s.entry.label} {s.failures}/{len(s.rows)}" for s in summaries) + ".")
    return out


def budget_sentences(where: str, entries: list[Entry]) -> list[str]:
    """Whether the models of one domain had comparable training, from their checkpoints."""
    steps = {e.label: e.budget_facts.get("trained_steps") or e.budget_facts.get("step") for e in entries
             if (e.budget_facts.get("trained_steps") or e.budget_facts.get("step")) is not None}
    minutes = {e.budget_facts.get("max_minutes") for e in entries}
    if len(set(steps.values())) > 1:
        budget = (f"the same wall-time budget ({next(iter(minutes)):g} min)" if len(minutes) == 1 and None not in minutes
                  and next(iter(minutes)) else "different or unrecorded wall-time budgets")
        return [f"{where}: the runs had {budget} but trained different numbers of optimiser steps ("
                + ", ".join(f"{k}: {v}" for k, v in steps.items()) + ")."]
    return []


def case_legend(r: dict) -> str:
    """What a stability case did, from the parameters stored with its row."""
    d = r.get("detail") or {}
    if r["case"] == "long_3x":
        return (f"teacher run of {d.get('frames')} frames (training episodes: {d.get('training_frames')}), same scene "
                f"config, seed {d.get('seed')}; scripted motions end where training episodes end (FluidShake keeps "
                "shaking)")
    if r["case"] in ("fast_container", "gripper_out_of_range"):
        return f"teacher run with scene overrides {json.dumps(d.get('overrides'))}, source `{_shown(r['source'], REPO)}`"
    if r["case"] == "pose_noise":
        return (f"Gaussian noise on every streamed pose after frame 0: {d.get('std_position_m')} m per axis, "
                f"{d.get('std_angle_deg')} deg about a random axis; truth = the clean bag")
    if r["case"] == "dropped_inputs":
        how = ("the last received pose is held" if d.get("policy") == "hold" else
               "the predictor's input policy (tie_ros.twin.PoseTrack: interpolate, extrapolate up to 0.1 s, then hold)")
        return (f"{100 * d.get('fraction', 0):g}% of the pose frames after frame 0 never arrive; {how}"
                + ("; this domain's poses never change, so nothing is lost" if d.get("static") else ""))
    return r["case"]


def build_markdown(ctx: dict) -> str:
    entries: list[Entry] = ctx["entries"]
    test = ctx["test"]                      # entry name -> rows
    stab = ctx["stability"]                 # entry name -> rows
    doms = ctx["domains"]
    L = ["# Results", "",
         f"Generated by `{ctx['command']}` on {ctx['started']} ({ctx['machine']}); the run took "
         f"{ctx['wall_min']:.1f} min. Every number and every comparison sentence below is computed by this run "
         "(tie_ros/report.py); nothing is typed by hand. Rerun the command to refresh it.", ""]
    if ctx["quick"]:
        L += ["**Quick run** (`--quick`): shipped bags only and short rollouts: numbers are indicative only.", ""]
    # checkpoints
    L += ["## Checkpoints and training budgets", ""]
    rows = [[TITLES[e.domain], e.label, f"`{_shown(e.path, ctx['root'])}`", e.arch,
             f"{e.parameters:,}", e.budget, sci(e.budget_facts.get("valid_loss"))] for e in entries]
    L += table(["domain", "model", "checkpoint", "network", "parameters", "training budget (from the checkpoint)",
                "best valid loss"], rows) if rows else ["No checkpoints found."]
    L += [""]
    expected = [(d, f) for d in doms for f in TABLE1_FAMILIES] + (
        [("fluid_shake", "implicit")] if "fluid_shake" in doms else [])   # B is an ablation-only model
    missing = [f"{TITLES[d]} {FAMILIES[f][0]}" for d, f in expected
               if not any(e.domain == d and e.family == f for e in entries)]
    if missing:
        L += ["Not trained (no `runs/<domain>_<model>*/best.pt`): " + ", ".join(missing) + ".", ""]
    for note in ctx["notes"]:
        L += [f"- {note}"]
    if ctx["notes"]:
        L += [""]
    # episodes
    L += ["## Test episodes", ""]
    for d in doms:
        srcs = ctx["sources"].get(d, [])
        L += [f"- {TITLES[d]}: " + (", ".join(f"`{s['name']}` ({s['frames']} frames, {s['particles']} particles)"
                                               for s in srcs) or "none")]
    length = "the whole episode" if ctx["steps"] is None else f"at most {ctx['steps']} steps"
    L += ["", f"Rollouts run {length} (the 3x-length case: 3x that); "
          f"one-step errors use up to {ctx['one_step_frames']} evenly spaced frames per episode. ms/step is the median "
          f"wall time of one full twin step (neighbour search, model, rigid projection) on this CPU with 1 torch "
          f"thread, {ctx['jobs']} evaluation process(es) in parallel.", ""]
    summaries = {d: [Summary(e, test.get(e.name, [])) for e in entries if e.domain == d and test.get(e.name)]
                 for d in doms}
    # Table 1
    L += ["## Table 1: one-step and rollout position M3SE (m²) per domain", ""]
    fams = [f for f in FAMILIES if f in TABLE1_FAMILIES or any(e.family == f for e in entries)]
    pivot = []
    for f in fams:
        for size in sorted({e.size for e in entries if e.family == f} or {""}):
            cells = []
            for d in doms:
                s = next((s for s in summaries[d] if s.entry.family == f and s.entry.size == size), None)
                cells.append("not trained" if s is None else f"{sci(s.one_step)} / {sci(s.rollout)}")
            label = FAMILIES[f][0] + (f" ({size})" if size else "")
            pivot.append([label] + cells)
    L += ["One-step / full-rollout M3SE, mean over the test episodes:", ""]
    L += table(["model"] + [TITLES[d] for d in doms], pivot) + [""]
    detail = []
    for d in doms:
        for s in summaries[d]:
            r = s.rows
            detail.append([TITLES[d], s.entry.label, f"{s.entry.parameters:,}", len(r), sci(s.one_step),
                           sci(mean(s.values("position_h10"))), sci(s.rollout), sci(mean(s.values("velocity_m3se"))),
                           sci(mean(s.values("chamfer_last"))), sci(mean(s.values("emd_last"))),
                           f"{s.failures}/{len(r)}", "n/a" if s.ms is None else f"{s.ms:.1f}",
                           sci(mean(s.values("particle_steps_per_s")))])
    L += table(["domain", "model", "params", "episodes", "one-step M3SE", "M3SE @10", "rollout M3SE",
                "velocity M3SE", "Chamfer (m, last)", "EMD (m, last)", "failed", "ms/step", "particle-steps/s"],
               detail) + [""]
    sentences = []
    for d in doms:
        sentences += loss_sentences(TITLES[d], summaries[d])
        sentences += budget_sentences(TITLES[d], [s.entry for s in summaries[d]])
    L += [f"- {s}" for s in sentences] + [""]
    # Table 2
    L += ["## Table 2: generalisation variants", "",
          "Each variant (its shipped bag bags/<variant>, held-out seed) is rolled out with the base domain's checkpoint; "
          "\"base M3SE @same steps\" is that checkpoint's error on its own domain's test episodes over the same "
          "number of steps.", ""]
    rows2, var_summaries = [], {}
    for e in entries:
        for r in stab.get(e.name, []):
            if r["case"] != "variant":
                continue
            n = r["frames"] - 1
            base = [np.nanmean(np.asarray(t["per_step_m3se"][1:n + 1], dtype=np.float64))
                    for t in test.get(e.name, []) if len(t["per_step_m3se"]) > n]
            b = mean(base)
            rows2.append([r["label"], TITLES[e.domain], e.label, r["particles"], n, sci(r["position_m3se"]),
                          sci(b), ("n/a" if rank(b) == math.inf or rank(r["position_m3se"]) == math.inf or b == 0
                               else f"{r['position_m3se'] / b:.3g}x"),
                          r["failure_step"] if r["failure_step"] is not None else "none",
                          "yes" if r["finite"] else "**no**"])
            var_summaries.setdefault(r["label"], []).append(Summary(e, [r]))
    L += (table(["variant", "base domain", "model", "particles", "steps", "M3SE", "base M3SE @same steps",
                 "ratio", "failure step", "finite"], rows2) if rows2 else ["No variant results (no checkpoints or bags)."])
    L += [""]
    s2 = []
    for variant, group in var_summaries.items():
        s2 += [s for s in loss_sentences(f"{variant}", group) if "ms/step" not in s and "one-step" not in s]
    L += [f"- {s}" for s in s2] + [""]
    # Table 3
    L += ["## Table 3: ablation A-D on FluidShake", "",
          "A = masked Transformer, B = + implicit edges, C = + normalisation (TIE), D = + abstract particles (TIE+). "
          "Networks and budgets as stored in the checkpoints (see above).", ""]
    rows3, abl = [], {}
    fs = summaries.get("fluid_shake", [])
    of = lambda fam, size: next((s for s in fs if s.entry.family == fam and s.entry.size == size), None)  # noqa: E731
    fams = [fam for fam, *_ in ABLATION.values()]
    # one network size for all four configurations: the one most of them were trained at (small first)
    size = max(dict.fromkeys(s.entry.size for s in fs if s.entry.family in fams),
               key=lambda z: (sum(of(f, z) is not None for f in fams), z == "small"), default="")
    for letter, (fam, implicit, norm, abstract) in ABLATION.items():
        s = of(fam, size)
        if s is None:
            rows3.append([letter, FAMILIES[fam][0], implicit, norm, abstract, "not trained", "", "", "", ""])
            continue
        abl[letter] = s
        rows3.append([letter, s.entry.label, implicit, norm, abstract, f"{s.entry.parameters:,}", sci(s.one_step),
                      sci(s.rollout), f"{s.failures}/{len(s.rows)}", "n/a" if s.ms is None else f"{s.ms:.1f}"])
    L += table(["config", "model", "implicit edges", "normalisation", "abstract particles", "params",
                "one-step M3SE", "rollout M3SE", "failed", "ms/step"], rows3) + [""]
    s3 = []
    letters = [x for x in "ABCD" if x in abl]
    for prev, cur in zip(letters, letters[1:]):
        a, b = abl[prev].rollout, abl[cur].rollout
        if rank(a) < math.inf and rank(b) < math.inf:
            change = "lowers" if b < a else "**raises**"
            s3.append(f"{prev} -> {cur}: rollout M3SE {sci(a)} -> {sci(b)} ({change} it, {pct(a, b)}"
                      + ("; per-episode ranges overlap" if overlap(abl[prev], abl[cur]) else "") + ").")
    if "D" in abl and len(abl) > 1:
        best = min(abl.items(), key=lambda kv: rank(kv[1].rollout))
        if best[0] != "D":
            s3.append(f"**TIE+ (D) is not the best configuration on FluidShake**: {best[0]} "
                      f"({best[1].entry.label}) has the lowest rollout M3SE ({sci(best[1].rollout)} vs {sci(abl['D'].rollout)}).")
        else:
            s3.append(f"TIE+ (D) has the lowest rollout M3SE of the {len(abl)} configurations.")
    if len(abl) < 4:
        s3.append(f"Configurations without a checkpoint: {', '.join(x for x in 'ABCD' if x not in abl)}.")
    L += [f"- {s}" for s in s3] + [""]
    # Table 4
    L += ["## Table 4: stability", "",
          "Error = position M3SE over the rolled-out frames (NaN once non-finite; then the error over the finite "
          "frames is given in brackets). Failure = first step where the rollout is non-finite, a particle leaves the "
          "truth's bounding box by 2 spacings, the mean nearest-neighbour distance leaves [0.25, 4] x the truth's, "
          "or the frame's M3SE exceeds (10 spacings)² (tie_ros.metrics.failure_step). Cases (tie_ros/stability.py):", ""]
    legend = {}
    for e in entries:
        for r in stab.get(e.name, []):
            if r["case"] != "variant" and r["label"] not in legend:
                legend[r["label"]] = case_legend(r)
    L += [f"- {k}: {v}" for k, v in legend.items()] + [""]
    rows4, stab_groups = [], {}
    for e in entries:
        for r in stab.get(e.name, []):
            if r["case"] == "variant":
                continue
            err = sci(r["position_m3se"])
            if not r["finite"]:
                err += f" ({sci(r.get('m3se_finite_frames'))})"
            fail = "none" if r["failure_step"] is None else f"{r['failure_step']} ({r['failure_reason']})"
            rows4.append(((DOMAINS.index(e.domain), CASE_ORDER.get(r["case"], 9), r["label"], entries.index(e)),
                          [TITLES[e.domain], r["label"], e.label, r["frames"] - 1, err, fail,
                           "yes" if r["finite"] else "**no**"]))
            stab_groups.setdefault((e.domain, r["label"]), []).append((e, r))
    rows4 = [r for _, r in sorted(rows4, key=lambda kv: kv[0])]
    L += (table(["domain", "case", "model", "steps", "M3SE", "failure step (reason)", "finite"], rows4)
          if rows4 else ["No stability results."])
    L += [""]
    s4 = []
    for (d, label), group in stab_groups.items():
        ours = [(e, r) for e, r in group if e.family == "tie_plus"][:1]
        for e, r in ours:
            if r["failure_step"] is not None:
                s4.append(f"{TITLES[d]}, {label}: **TIE+ fails** at step {r['failure_step']} ({r['failure_reason']}).")
            if not r["finite"]:
                s4.append(f"{TITLES[d]}, {label}: **TIE+ went non-finite** (at frame {r['finite_frames']}).")
            for e2, r2 in group:
                if e2.family == "tie_plus":
                    continue
                if r2["failure_step"] is None and r["failure_step"] is not None:
                    s4.append(f"{TITLES[d]}, {label}: {e2.label} does not fail where TIE+ does.")
                a, b = r["position_m3se"], r2["position_m3se"]
                if rank(b) < rank(a):
                    s4.append(f"{TITLES[d]}, {label}: **TIE+ loses** to {e2.label} ({sci(a)} vs {sci(b)}).")
    clean = {}
    for e in entries:
        base = mean([r["position_m3se"] for r in test.get(e.name, []) if r.get("shipped")])
        for r in stab.get(e.name, []):
            if r["case"] in ("pose_noise", "dropped_inputs") and base:
                clean.setdefault(e.label + " on " + TITLES[e.domain], []).append(
                    f"{r['label']}: {r['position_m3se'] / base:.3g}x" if r["position_m3se"] is not None and
                    math.isfinite(r["position_m3se"]) else f"{r['label']}: non-finite")
    for who, items in clean.items():
        s4.append(f"Input sensitivity, {who} (error relative to the clean shipped bag): " + "; ".join(items) + ".")
    if not any("fails" in s or "non-finite" in s for s in s4) and rows4:
        s4.append("No TIE+ rollout failed or went non-finite in these cases.")
    L += [f"- {s}" for s in s4] + [""]
    # cost vs interactions (separate command)
    if ctx.get("scaling"):
        sc = ctx["scaling"]
        L += ["## Cost vs interactions", "",
              f"From `{sc['meta'].get('command', 'benchmark scaling')}` run on {sc['meta'].get('date', '?')} "
              f"({sc['meta'].get('threads', '?')} thread(s); limits {sc['meta'].get('time_limit', '?')} s per call, "
              f"{sc['meta'].get('memory_limit_gb', '?')} GiB): a separate command; its numbers are read from "
              "docs/cost_vs_interactions.csv.", "", "![cost vs interactions](cost_vs_interactions.png)", ""]
        models = list(dict.fromkeys(r["model"] for r in sc["rows"]))
        measures = list(dict.fromkeys(r["measure"] for r in sc["rows"]))
        sizes = list(dict.fromkeys(int(r["particles"]) for r in sc["rows"]))
        head = ["model", "measure"] + [f"{n} particles" for n in sizes]
        body = []
        for m in models:
            for me in measures:
                cells = []
                for n in sizes:
                    r = next((r for r in sc["rows"] if r["model"] == m and r["measure"] == me
                              and int(r["particles"]) == n), None)
                    cells.append("" if r is None else (f"{float(r['ms']):.0f} ms" if r["ms"] not in (None, "")
                                                       else r["status"].replace("stopped: ", "stopped (") + ")"))
                body.append([m, me] + cells)
        L += table(head, body) + [""]
        inter = {int(r["particles"]): r["interactions"] for r in sc["rows"] if r["model"] == models[0]}
        L += ["Interactions (edges of one scene's radius graph) per size: "
              + ", ".join(f"{n}: {inter.get(n, '?')}" for n in sizes) + ".", ""]
    # figures
    L += ["## Figures", ""]
    for d in doms:
        for kind, what in (("speed_vs_accuracy", "speed vs accuracy"), ("error_vs_step", "error vs rollout step"),
                           ("snapshots", "truth (top) vs prediction (bottom)"), ("rollout", "rollout animation")):
            f = ctx["figures"].get((d, kind))
            if f:
                L += [f"![{TITLES[d]} {what}]({f})"]
        L += [""]
    if ctx["figure_notes"]:
        L += [f"- {n}" for n in ctx["figure_notes"]] + [""]
    L += ["## Definitions", "",
          "- M3SE (paper eq. 19): mean over materials of the per-material mean squared position error "
          "(m², summed over x, y, z); equals the MSE for one material. Rollout M3SE averages frames 1..T; "
          "one-step M3SE is the error of a single step from the true state.",
          "- M3SE @10: the error at rollout step 10. Chamfer and EMD (exact matching) at the last frame, in metres.",
          "- Speed-vs-accuracy charts plot ms/step (x, log) against rollout M3SE (y, log); labels are parameter "
          "counts. Only the model sizes that were trained appear.", ""]
    return "\n".join(L) + "\n"


def _json_default(x):
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    return str(x)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="report", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    parser.add_argument("--out", type=Path, default=Path("docs"), help="output folder (default docs)")
    parser.add_argument("--runs", type=Path, action="append", help="runs folder(s) to search (default runs/)")
    parser.add_argument("--bags", type=Path, default=REPO / "bags", help="shipped bags (default bags/)")
    parser.add_argument("--data", type=Path, default=REPO / "data", help="datasets root: <data>/<domain>/")
    parser.add_argument("--domains", default=",".join(DOMAINS), help="comma-separated subset of domains")
    parser.add_argument("--test-episodes", type=int, default=None,
                        help="test-split episodes per domain besides the shipped bag (default 2; --quick 0)")
    parser.add_argument("--steps", type=int, default=None, help="limit every rollout to this many steps "
                        "(default: whole episodes; --quick 60)")
    parser.add_argument("--one-step-frames", type=int, default=20)
    parser.add_argument("--cases", default=None, help="stability cases, comma-separated (default all; --quick: "
                        "those that need no new teacher run)")
    parser.add_argument("--jobs", type=int, default=1, help="evaluation processes in parallel (1 torch thread each)")
    parser.add_argument("--quick", action="store_true", help="shipped bags only, short rollouts, cached teacher runs only")
    parser.add_argument("--cache", type=Path, default=None, help="teacher-run cache (default data/stability)")
    parser.add_argument("--checkpoint-files", default=",".join(CHECKPOINT_FILES),
                        help="file names tried in each run folder, in order (default best_rollout.pt,best.pt)")
    parser.add_argument("--no-shipped", action="store_true", help="leave out the shipped checkpoints")
    parser.add_argument("--exclude", action="append", default=[],
                        help="run folder name to leave out (e.g. one still training); repeatable")
    args = parser.parse_args(argv)
    from tie_ros import stability
    started_wall = time.perf_counter()
    started = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    command = "python -m tie_ros.report " + " ".join(shlex.quote(a) for a in (argv if argv is not None else sys.argv[1:]))
    domains = [d for d in args.domains.split(",") if d]
    bad = set(domains) - set(DOMAINS)
    if bad:
        parser.error(f"unknown domain(s) {sorted(bad)}; known: {', '.join(DOMAINS)}")
    max_test = args.test_episodes if args.test_episodes is not None else (0 if args.quick else 2)
    steps = args.steps if args.steps is not None else (60 if args.quick else None)
    cases = args.cases.split(",") if args.cases else list(stability.CASES)
    cache = args.cache or stability.CACHE
    runs = args.runs or [REPO / "runs"]
    log = lambda m: print(f"report: {m}", file=sys.stderr, flush=True)  # noqa: E731

    entries, notes = discover(runs, domains, tuple(args.checkpoint_files.split(",")), not args.no_shipped)
    for name in args.exclude:
        if any(e.name == name for e in entries):
            notes.append(f"{name}: left out of this report (--exclude)")
    entries = [e for e in entries if e.name not in args.exclude]
    log(f"{len(entries)} checkpoint(s): " + ", ".join(e.name for e in entries))
    jobs, sources_info = [], {}
    for d in domains:
        mine = [e for e in entries if e.domain == d]
        sources, snotes = test_sources(d, args.bags, args.data, max_test)
        notes += snotes
        sources_info[d] = [{"name": s.name, "frames": s.episode.num_frames if steps is None
                            else min(steps + 1, s.episode.num_frames), "particles": s.episode.num_particles}
                           for s in sources]
        if not mine:
            continue
        domain_cases = list(cases)
        if args.quick:   # teacher runs only from the cache
            domain_cases = [c for c in domain_cases if c not in ("long_3x", "fast_container", "gripper_out_of_range")
                            or _cached(stability, d, c, cache)]
        shipped = next((s for s in sources if s.shipped), None)
        try:
            built = stability.build_cases(d, domain_cases, bag=None if shipped is None else shipped.episode,
                                          bag_path="" if shipped is None else shipped.name, bags_root=args.bags,
                                          cache=cache, log=log)
        except Exception as err:   # a teacher failure must not cost the whole report
            notes.append(f"{TITLES[d]}: stability cases not built ({type(err).__name__}: {err})")
            built = []
        for e in mine:
            jobs.append({"name": e.name, "path": e.path, "domain": d, "sources": sources, "cases": built,
                         "steps": steps, "long_steps": None if steps is None else 3 * steps,
                         "one_step_frames": args.one_step_frames})
    def cost(job):   # rough particle-steps, GNS steps cost more: start the longest jobs first
        n = sum(s.episode.num_frames * s.episode.num_particles for s in job["sources"])
        n += sum(c.episode.num_frames * c.episode.num_particles for c in job["cases"])
        return n * (3 if "_gns" in job["name"] else 1)

    jobs.sort(key=cost, reverse=True)
    log(f"{len(jobs)} evaluation job(s), {args.jobs} process(es)")
    results = []
    if args.jobs > 1 and len(jobs) > 1:
        import multiprocessing as mp
        with mp.get_context("spawn").Pool(args.jobs) as pool:
            for res in pool.imap_unordered(evaluate_entry, jobs):
                log(f"done {res['name']}")
                results.append(res)
    else:
        for job in jobs:
            results.append(evaluate_entry(job))
            log(f"done {job['name']}")
    test = {r["name"]: r["test"] for r in results}
    stab = {r["name"]: r["stability"] for r in results}
    for r in results:
        notes += [f"{r['name']}: {e}" for e in r["errors"]]

    # pictures
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    from tie_ros import charts
    figures, figure_notes = {}, []
    preds = {r["name"]: r["pictures"] for r in results}
    for d in domains:
        mine = [e for e in entries if e.domain == d and test.get(e.name)]
        if not mine:
            continue
        summaries = [Summary(e, test[e.name]) for e in mine]
        pts = [{"family": FAMILIES.get(e.family, (e.family, None))[0], "size": e.size or "default",
                "params": e.parameters, "ms_per_step": s.ms, "m3se": s.rollout}
               for e, s in zip(mine, summaries) if s.ms and s.rollout and math.isfinite(s.rollout)]
        if pts:
            charts.speed_vs_accuracy(out / f"speed_vs_accuracy_{d}.png", pts,
                                     f"{TITLES[d]}: speed vs accuracy ({len(mine)} model(s), this CPU)")
            figures[(d, "speed_vs_accuracy")] = f"speed_vs_accuracy_{d}.png"
        long_rows = {e.name: r for e in mine for r in stab.get(e.name, []) if r["case"] == "long_3x"}
        plot_errors(out / f"error_vs_step_{d}.png", d, summaries, long_rows)
        figures[(d, "error_vs_step")] = f"error_vs_step_{d}.png"
        pic = next((e for e in mine if e.family == "tie_plus"), mine[0])
        bag_name, pred = next(iter(preds.get(pic.name, {}).items()), (None, None))
        if pred is not None:
            episode = next(s for j in jobs if j["name"] == pic.name for s in j["sources"] if s.name == bag_name).episode
            true = episode.positions[:len(pred)]
            charts.snapshots(out / f"snapshots_{d}.png", true, pred, episode.particle_material,
                             title=f"{pic.label} on {bag_name}", episode=episode)
            figures[(d, "snapshots")] = f"snapshots_{d}.png"
            gif, every = make_gif(out / f"rollout_{d}.gif", true, pred, episode.particle_material,
                                  f"{TITLES[d]}: truth vs {pic.label}")
            figures[(d, "rollout")] = f"rollout_{d}.gif"
            figure_notes.append(f"rollout_{d}.gif: {pic.label} on {bag_name}, 1 frame in {every}, "
                                f"{gif.stat().st_size / 1e6:.2f} MB")
    scaling = None
    scaling_csv = out / "cost_vs_interactions.csv"
    if scaling_csv.is_file():
        meta_path = out / "cost_vs_interactions.json"
        with scaling_csv.open() as f:
            rows = list(csv.DictReader(f))
        scaling = {"rows": rows, "meta": json.loads(meta_path.read_text()) if meta_path.is_file() else {}}
    import torch
    ctx = {"entries": entries, "test": test, "stability": stab, "domains": domains, "notes": notes,
           "command": command, "started": started, "quick": args.quick, "steps": steps,
           "one_step_frames": args.one_step_frames, "jobs": args.jobs, "sources": sources_info,
           "figures": figures, "figure_notes": figure_notes, "scaling": scaling, "root": REPO,
           "machine": f"{platform.machine()}, {os.cpu_count()} CPU(s), torch {torch.__version__}",
           "wall_min": (time.perf_counter() - started_wall) / 60}
    (out / "RESULTS.md").write_text(build_markdown(ctx))
    flat = []
    for kind, table_rows in (("test", test), ("stability", stab)):
        for name, rs in table_rows.items():
            e = next(e for e in entries if e.name == name)
            for r in rs:
                flat.append({"kind": kind, "checkpoint": name, "domain": e.domain, "model": e.label,
                             "parameters": e.parameters, **{k: v for k, v in r.items() if k != "per_step_m3se"}})
    (out / "results.json").write_text(json.dumps(
        {"command": command, "date": started, "checkpoints": [e.__dict__ for e in entries], "rows": flat,
         "notes": notes}, indent=1, default=_json_default))
    keys = list(dict.fromkeys(k for r in flat for k, v in r.items() if not isinstance(v, (dict, list))))
    with (out / "results.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=keys, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(flat)
    log(f"wrote {out / 'RESULTS.md'}, results.json, results.csv and {len(figures)} figure(s) in "
        f"{(time.perf_counter() - started_wall) / 60:.1f} min")
    return 0


def _shown(path: str, root: Path) -> str:
    """A path relative to the repository when it is inside it."""
    full = Path(path).resolve()
    return str(full.relative_to(root)) if root in full.parents else str(full)


def _cached(stability, domain: str, case: str, cache: Path) -> bool:
    """Whether a teacher-recorded case already has a bag in the cache (any seed)."""
    tags = {"long_3x": "long", "fast_container": "fast", "gripper_out_of_range": "grip_out_of_range"}
    return any((p / "bag").exists() for p in Path(cache).glob(f"{domain}_{tags[case]}*"))


if __name__ == "__main__":
    sys.exit(main())

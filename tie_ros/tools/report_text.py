"""The report's words and numbers: values formatted for tables, the aggregates of one
checkpoint over its test episodes (Summary), and the sentences generated from them
(where TIE+ wins or loses, training budgets, what each stability case did)."""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tie_ros.tools.report_checkpoints import REPO, Entry


def sci(x, digits: int = 3) -> str:
    if x is None:
        return "n/a"
    if isinstance(x, float) and not math.isfinite(x):
        return "NaN" if math.isnan(x) else "inf"
    return f"{x:.{digits}g}" if abs(x) >= 1e-3 and abs(x) < 1e4 else f"{x:.{digits - 1}e}"


def mean(values):
    vals = [v for v in values if v is not None]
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
        return f"teacher run with scene overrides {json.dumps(d.get('overrides'))}, source `{shown(r['source'], REPO)}`"
    if r["case"] == "pose_noise":
        return (f"Gaussian noise on every streamed pose after frame 0: {d.get('std_position_m')} m per axis, "
                f"{d.get('std_angle_deg')} deg about a random axis; truth = the clean bag")
    if r["case"] == "dropped_inputs":
        how = ("the last received pose is held" if d.get("policy") == "hold" else
               "the predictor's input policy (tie_ros.runtime.twin_inputs.PoseTrack: interpolate, extrapolate up to 0.1 s, then hold)")
        return (f"{100 * d.get('fraction', 0):g}% of the pose frames after frame 0 never arrive; {how}"
                + ("; this domain's poses never change, so nothing is lost" if d.get("static") else ""))
    return r["case"]


def shown(path: str, root: Path) -> str:
    """A path relative to the repository when it is inside it."""
    full = Path(path).resolve()
    return str(full.relative_to(root)) if root in full.parents else str(full)

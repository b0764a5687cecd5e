"""The report's words and numbers: values formatted for tables, the aggregates of one
checkpoint over its test episodes (Summary) and of one configuration over its seeds
(Group), and the sentences generated from them (where TIE+ wins or loses, or where the
seeds cannot tell, training budgets, what each stability case did)."""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tie_ros.tools.report_checkpoints import REPO, Entry, split_seed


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


@dataclass(eq=False)   # a group is itself, not its numbers
class Group:
    """One configuration (domain, model, size, budget) over its seeds: one Summary per seed.
    A number of the group is the mean over seeds of each seed's mean over the test
    episodes; its spread is the min-max over seeds (a diverged seed, NaN, is the max)."""

    members: list[Summary]

    @property
    def entry(self) -> Entry:
        return self.members[0].entry

    @property
    def seeds(self) -> int:
        return len(self.members)

    @property
    def rows(self) -> list:
        return [r for s in self.members for r in s.rows]

    def per_seed(self, key) -> list:
        return [mean(s.values(key)) for s in self.members]

    def mean(self, key):
        return mean(self.per_seed(key))

    def spread(self, key) -> tuple | None:
        vals = [v for v in self.per_seed(key) if v is not None]
        return (min(vals, key=rank), max(vals, key=rank)) if vals else None

    @property
    def rollout(self):
        return self.mean("position_m3se")

    @property
    def one_step(self):
        return self.mean("one_step_m3se")

    @property
    def ms(self):
        return self.mean("ms_per_step_median")

    @property
    def failures(self) -> int:
        return sum(s.failures for s in self.members)

    def failed(self) -> str:
        """Failed rollouts over seeds x episodes: '1 of 4'."""
        return f"{self.failures} of {len(self.rows)}"

    def strict_failed(self) -> str:
        """Rollouts whose frame error ever exceeded (5 spacings)^2 (evaluate's strict
        failure: it fires inside the box too), over seeds x episodes."""
        return f"{sum(r.get('strict_failure_step') is not None for r in self.rows)} of {len(self.rows)}"

    def leaks(self) -> str:
        """'outside / in gripper': the most particles outside the container, and inside a
        gripper, at any frame of any rollout."""
        return leak_text(self.rows)

    def cell(self, key, fmt=sci) -> str:
        """The seed mean, with '(min–max)' over seeds when there are several."""
        m = self.mean(key)
        if m is None:
            return "n/a"
        lo, hi = self.spread(key)
        return fmt(m) if self.seeds < 2 else f"{fmt(m)} ({fmt(lo)}–{fmt(hi)})"


def leak_text(rows: list) -> str:
    """'outside / in gripper' maxima over rows (evaluate.leaks' per-rollout maxima)."""
    most = [max((r.get(k) or 0 for r in rows), default=0) for k in ("outside_container_max", "inside_gripper_max")]
    return f"{most[0]} / {most[1]}"


def group_key(e: Entry) -> tuple:
    """What seeds share: a run folder's name less its _seed<N>, in one runs folder, at one budget."""
    return (e.domain, e.family, e.size, e.budget_label, str(Path(e.path).parent.parent), split_seed(e.run)[0])


def group_summaries(summaries: list[Summary], notes: list[str] | None = None) -> list[Group]:
    """The summaries grouped over seeds (group_key), in their order; a note (into `notes`)
    for a group whose seeds do not share one network."""
    groups: dict[tuple, list[Summary]] = {}
    for s in summaries:
        groups.setdefault(group_key(s.entry), []).append(s)
    out = [Group(members) for members in groups.values()]
    for g in out:
        if notes is not None and len({(s.entry.parameters, s.entry.arch) for s in g.members}) > 1:
            notes.append(f"{g.entry.label} on {g.entry.domain}: its seeds have different networks ("
                         + ", ".join(f"{s.entry.name}: {s.entry.parameters:,}" for s in g.members)
                         + "); they are averaged all the same: retrain them with one configuration")
    return out


def seeds_overlap(a: Group, b: Group, key="position_m3se") -> bool:
    """Both have several seeds and their min-max ranges over seeds overlap: these seeds
    cannot tell the two apart."""
    if a.seeds < 2 or b.seeds < 2 or a.spread(key) is None or b.spread(key) is None:
        return False
    (la, ha), (lb, hb) = a.spread(key), b.spread(key)
    return rank(la) <= rank(hb) and rank(lb) <= rank(ha)


def seed_range(g: Group, key, fmt=sci) -> str:
    lo, hi = g.spread(key)
    return f"{g.seeds} seeds {fmt(lo)}–{fmt(hi)}"


def tie_plus_of(groups: list[Group]) -> Group | None:
    return next((g for g in groups if g.entry.family == "tie_plus"), None)


def _tied(ours: Group, tied: list[Group], key: str, what: str, where: str, fmt=sci, unit: str = "") -> str:
    """The sentence for rivals whose seed ranges overlap TIE+'s: no winner."""
    told = lambda g: f"{fmt(g.mean(key))}{unit}, {seed_range(g, key, fmt)}"  # noqa: E731
    return (f"{where}: on {what} TIE+ ({told(ours)}) **cannot be told apart** from "
            + ", ".join(f"{g.entry.label} ({told(g)})" for g in tied) + ": the seed ranges overlap.")


def _evidence(ours: Group, g: Group, key: str) -> str:
    """What backs a rival's lower mean: its seed range, or with one seed each the
    per-episode overlap (as before seeds)."""
    if g.seeds > 1:
        return f"; {seed_range(g, key)}"
    if ours.seeds > 1:
        return "; 1 seed"
    return ("; per-episode ranges overlap" if key == "position_m3se" and overlap(ours.members[0], g.members[0])
            else "")


def _accuracy_sentences(where: str, ours: Group, others: list[Group], n_models: int) -> list[str]:
    """TIE+ against the others on rollout and one-step M3SE (seed means)."""
    out = []
    for key, what in (("position_m3se", "rollout M3SE"), ("one_step_m3se", "one-step M3SE")):
        a = ours.mean(key)
        if a is None:
            continue
        tied = [g for g in others if g.mean(key) is not None and seeds_overlap(ours, g, key)]
        better = [(g, g.mean(key)) for g in others if g not in tied and rank(g.mean(key)) < rank(a)]
        if better:
            names = ", ".join(f"{g.entry.label} ({sci(v)}" + (f", {pct(a, v)}" if pct(a, v) else "")
                              + _evidence(ours, g, key) + ")" for g, v in better)
            mine = f", {seed_range(ours, key)}" if ours.seeds > 1 else ""
            out.append(f"{where}: **TIE+ loses on {what}** ({sci(a)}{mine}) to {names}.")
        elif not tied:
            seeds = f"seed-mean {what} ({sci(a)}, {seed_range(ours, key)})" if ours.seeds > 1 else f"{what} ({sci(a)})"
            out.append(f"{where}: TIE+ has the lowest {seeds} of the {n_models} models.")
        if tied:
            out.append(_tied(ours, tied, key, what, where))
    return out


def _speed_sentences(where: str, ours: Group, others: list[Group]) -> list[str]:
    """TIE+'s ms/step against the others (seed means)."""
    if ours.ms is None:
        return []
    ms = lambda v: f"{v:.1f} ms/step"  # noqa: E731
    key = "ms_per_step_median"
    tied = [g for g in others if g.ms is not None and seeds_overlap(ours, g, key)]
    faster = [g for g in others if g.ms is not None and g not in tied and g.ms < ours.ms]
    out = []
    if faster:
        out.append(f"{where}: **TIE+ is slower** ({ms(ours.ms)}) than "
                   + ", ".join(f"{g.entry.label} ({ms(g.ms)})" for g in faster) + ".")
    elif not tied:
        out.append(f"{where}: TIE+ is the fastest per step ({ms(ours.ms)}).")
    if tied:
        out.append(_tied(ours, tied, key, "ms/step", where, lambda v: f"{v:.1f}", " ms/step"))
    return out


def loss_sentences(where: str, groups: list[Group]) -> list[str]:
    """Generated comparisons of TIE+ with the other models of one domain (or variant) at
    one budget, from seed means; where both have several seeds and their ranges overlap,
    they are said to be indistinguishable instead of one winning."""
    ours = tie_plus_of(groups)
    others = [g for g in groups if g.entry.family != "tie_plus"]   # other TIE+ sizes are not rivals
    if ours is None:
        return [f"{where}: no TIE+ checkpoint, so no comparison with TIE+."] if groups else []
    if not others:
        return [f"{where}: only TIE+ ({', '.join(g.entry.label for g in groups)}) was evaluated, so there is "
                "no other method to compare it with."]
    out = _accuracy_sentences(where, ours, others, len(groups)) + _speed_sentences(where, ours, others)
    if any(g.failures for g in groups):
        out.append(f"{where}: failed rollouts (metrics.failure_step, over seeds x episodes): "
                   + ", ".join(f"{g.entry.label} {g.failed()}" for g in groups) + ".")
    return out


def by_budget(groups: list[Group]) -> dict[str, list[Group]]:
    """The groups of each budget label, in order: models are compared at one budget."""
    out: dict[str, list[Group]] = {}
    for g in groups:
        out.setdefault(g.entry.budget_label, []).append(g)
    return out


def budget_change_sentences(where: str, groups: list[Group]) -> list[str]:
    """Per model trained at several time budgets: how its rollout M3SE changes from the
    smaller to the larger one (seed means; no verdict where the seed ranges overlap)."""
    models: dict[tuple, list[Group]] = {}
    for g in groups:
        if g.entry.budget_facts.get("budget_minutes"):
            models.setdefault((g.entry.family, g.entry.size), []).append(g)
    out, key = [], "position_m3se"
    for gs in models.values():
        gs.sort(key=lambda g: g.entry.budget_facts["budget_minutes"])
        for small, big in zip(gs, gs[1:]):
            a, b = small.rollout, big.rollout
            if a is None or b is None:
                continue
            if seeds_overlap(small, big, key):
                verdict = (f"the seed ranges overlap ({seed_range(small, key)}; {seed_range(big, key)}), so these "
                           "seeds cannot tell the two budgets apart")
            else:
                verdict = (pct(a, b) or "lower") if rank(b) < rank(a) else "**not lower**" + (
                    f", {pct(a, b)}" if pct(a, b) else "")
            out.append(f"{where}: {small.entry.label} rollout M3SE {sci(a)} at {small.entry.budget_label} -> {sci(b)} "
                       f"at {big.entry.budget_label}: {verdict}.")
    return out


def _span(values: list, fmt=str) -> str | None:
    """'4100' or '4100–4400' over seeds; None when none is recorded."""
    values = [v for v in values if v is not None]
    if not values:
        return None
    lo, hi = fmt(min(values)), fmt(max(values))
    return lo if lo == hi else f"{lo}–{hi}"


def _steps_text(g: Group) -> str | None:
    """Optimiser steps the group's runs trained ('4100–4400' over seeds); None for a
    snapshot (its run trained on past it) or when not recorded."""
    return _span([s.entry.budget_facts.get("trained_steps") or s.entry.budget_facts.get("step") for s in g.members
                  if s.entry.snapshot_minutes is None])


def trained_text(g: Group) -> str:
    """What the seeds' training states say they did: the runs' steps and minutes on the
    budget's clock (last.pt), or for a snapshot the step and time its checkpoint is from."""
    facts = [s.entry.budget_facts for s in g.members]
    cpu = g.entry.budget_facts.get("budget_clock") == "cpu"
    minutes = lambda f, k: None if not f.get(k) else f[k] / 60  # noqa: E731
    if g.entry.snapshot_minutes is not None:
        steps = _span([f.get("step") for f in facts])
        used = _span([minutes(f, "train_cpu_seconds" if cpu else "train_seconds") for f in facts], "{:.1f}".format)
        prefix = "selected at step "
    else:
        steps = _steps_text(g)
        used = _span([minutes(f, "trained_cpu_seconds" if cpu else "trained_seconds")
                      or minutes(f, "train_cpu_seconds" if cpu else "train_seconds") for f in facts], "{:.1f}".format)
        prefix = ""
    if steps is None:
        return "not recorded"
    return prefix + steps + (" steps" if not prefix else "") + (f", {used} {'CPU-min' if cpu else 'min'}" if used else "")


def budget_sentences(where: str, groups: list[Group]) -> list[str]:
    """Whether the models of one domain (at one budget) had comparable training, from their checkpoints."""
    steps = {g.entry.label: t for g in groups if (t := _steps_text(g)) is not None}
    budgets = {g.entry.budget_label for g in groups}
    timed = {g.entry.budget_facts.get("budget_minutes") for g in groups}
    if len(set(steps.values())) > 1:
        budget = (f"the same budget ({next(iter(budgets))})" if len(budgets) == 1 and None not in timed
                  else "different or unrecorded time budgets")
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

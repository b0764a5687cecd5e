"""Which checkpoint to ship per domain, by the training-at-scale issue's rule: the model
and size with the lowest full-length validation rollout M3SE (mean over its seeds), and
where another one's range over seeds overlaps the best one's, the cheapest of those
(ms/step, then parameters): a model no bigger than the scene needs.

Validation numbers compare only when they come from the same kind of selection, so only
checkpoints selected on at least MIN_VALID_EPISODES whole validation episodes compete
(train's valid_rollouts and valid_rollout_steps, stored in the checkpoint); the others
are named as left out. A run's N-minute snapshot is the same run at a smaller budget and
does not compete."""
from __future__ import annotations

import math
from dataclasses import dataclass

from tie_ros.tools.report_checkpoints import TITLES, Entry
from tie_ros.tools.report_text import sci, table

MIN_VALID_EPISODES = 8
WHOLE_EPISODE_STEPS = 1000   # valid_rollout_steps at least this: every dataset's episodes end sooner


@dataclass
class Candidate:
    """One model configuration of a domain at one budget, over its seeds."""

    members: list[Entry]
    values: list[float]          # each member's validation rollout M3SE
    ms_per_step: float | None    # measured by the report on the test episodes (mean over members)

    @property
    def entry(self) -> Entry:
        return self.members[0]

    @property
    def mean(self) -> float:
        return sum(self.values) / len(self.values)

    @property
    def spread(self) -> tuple[float, float]:
        return min(self.values), max(self.values)

    @property
    def cost(self) -> tuple[float, int]:
        return (math.inf if self.ms_per_step is None else self.ms_per_step, self.entry.parameters)

    @property
    def best_member(self) -> Entry:
        return min(zip(self.values, range(len(self.values)), self.members))[2]

    def overlaps(self, other: "Candidate") -> bool:
        (a, b), (c, d) = self.spread, other.spread
        return a <= d and c <= b


def _competes(e: Entry) -> str | None:
    """None when the checkpoint's selection compares, else why it does not."""
    facts = e.budget_facts
    if e.snapshot_minutes is not None:
        return "a snapshot of a longer run"
    if facts.get("valid_rollout_m3se") is None:
        return "no validation rollout M3SE stored"
    episodes, steps = facts.get("valid_rollouts") or 0, facts.get("valid_rollout_steps") or 0
    if episodes < MIN_VALID_EPISODES or steps < WHOLE_EPISODE_STEPS:
        return f"selected on {episodes} validation episode(s) of {steps} steps"
    return None


def candidates(entries: list[Entry], test: dict) -> tuple[dict[str, list[Candidate]], list[str]]:
    """The competing configurations per domain (grouped over seeds) and what was left out."""
    groups: dict[tuple, list[Entry]] = {}
    left_out = []
    for e in entries:
        why = _competes(e)
        if why:
            left_out.append(f"{TITLES.get(e.domain, e.domain)} {e.run_label}: {why}")
            continue
        groups.setdefault((e.domain, e.family, e.size, e.budget_label, e.seed is None and e.name), []).append(e)
    out: dict[str, list[Candidate]] = {}
    for (domain, *_), members in groups.items():
        ms = [r["ms_per_step_median"] for m in members for r in test.get(m.name, [])
              if r.get("ms_per_step_median") is not None]
        out.setdefault(domain, []).append(Candidate(members, [m.budget_facts["valid_rollout_m3se"] for m in members],
                                                    sum(ms) / len(ms) if ms else None))
    return out, left_out


def choose(cands: list[Candidate]) -> tuple[Candidate, Candidate, list[Candidate]]:
    """(lowest mean, the one to ship, those that cannot be told apart from the lowest)."""
    best = min(cands, key=lambda c: c.mean)
    tied = [c for c in cands if c is not best and c.overlaps(best)]
    return best, min([best] + tied, key=lambda c: c.cost), tied


def _ms(c: Candidate) -> str:
    return "n/a" if c.ms_per_step is None else f"{c.ms_per_step:.1f}"


def ship_section(entries: list[Entry], test: dict, domains, shown) -> list[str]:
    """RESULTS.md's section: per domain the competing checkpoints and the choice."""
    cands, left_out = candidates(entries, test)
    L = ["## What to ship", "",
         f"The rule: per domain the model and size with the lowest full-length validation rollout M3SE (mean over "
         f"seeds; checkpoints selected on at least {MIN_VALID_EPISODES} whole validation episodes), and where "
         "another's range over seeds overlaps it, the cheapest of them (ms/step on the test episodes, then "
         "parameters).", ""]
    rows, sentences = [], []
    for d in domains:
        if not cands.get(d):
            continue
        best, chosen, tied = choose(cands[d])
        for c in sorted(cands[d], key=lambda c: c.mean):
            lo, hi = c.spread
            verdict = "ship" if c is chosen else "lowest mean; a cheaper one is tied" if c is best else \
                "tied with the lowest" if c in tied else ""
            rows.append([TITLES[d], c.entry.label, c.entry.budget_label, len(c.members), sci(c.mean),
                         f"{sci(lo)}–{sci(hi)}" if len(c.members) > 1 else "", _ms(c), f"{c.entry.parameters:,}",
                         verdict])
        why = ("the lowest mean validation rollout M3SE" if chosen is best else
               f"its range over seeds overlaps that of {best.entry.label} ({best.entry.budget_label}), which has "
               f"the lowest mean, and it is cheaper ({_ms(chosen)} against {_ms(best)} ms/step)")
        sentences.append(f"{TITLES[d]}: ship {chosen.best_member.run_label} ({chosen.entry.budget_label}), "
                         f"`{shown(chosen.best_member.path)}`: {why}.")
    if rows:
        L += table(["domain", "model", "budget", "seeds", "validation rollout M3SE", "min–max", "ms/step",
                    "params", "verdict"], rows) + [""] + [f"- {s}" for s in sentences] + [""]
    else:
        L += ["No checkpoint was selected on enough whole validation episodes to compete.", ""]
    if left_out:
        L += ["Left out: " + "; ".join(left_out) + ".", ""]
    return L

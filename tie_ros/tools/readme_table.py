"""readme_table: the README's table of the shipped checkpoints and docs/history.md's table
of them against the checkpoints shipped before, rendered from the machine-written scores
in docs/ (nothing is rerun).

    python -m tie_ros.tools.readme_table            # rewrite both generated blocks
    python -m tie_ros.tools.readme_table --check    # exit 1 where a block differs

Per domain, the shipped checkpoint (tie_ros/checkpoints/<domain>_tie_plus.pt) gives the
model and its training particles. Its test scores are the row that scored it, with its
own constraints, in the most recently written of docs/physics_ablation*.json
(physics_report) and docs/results.json (report): a row scored it when the optimiser step
and validation-rollout M3SE it lists are the ones the checkpoint records. The bundled-bag
M3SE is docs/shipped_accuracy.json's (accuracy) when its entry names the checkpoint's
weights_digest. "Written" is a file's last commit, or its mtime when it differs from the
commit. Every number is printed as the tool that wrote the file prints it in its own
markdown.
"""
from __future__ import annotations

import argparse
import dataclasses
import difflib
import functools
import json
import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import yaml

from tie_ros.sim.checkpoint import Checkpoint
from tie_ros.tools.physics_report import summarise, table
from tie_ros.tools.report_checkpoints import FAMILIES, describe_arch

REPO = Path(__file__).resolve().parents[2]
DOMAINS = ("fluid_fall", "fluid_shake", "rice_grip", "box_bath")
TITLES = {"fluid_fall": "FluidFall", "fluid_shake": "FluidShake", "rice_grip": "RiceGrip", "box_bath": "BoxBath"}
NOT_SCORED = "not scored"


@dataclass
class Score:
    """One source's scores of one checkpoint on a domain's test episodes (strings as the source prints them)."""

    source: str        # file, relative to the repository
    written: float
    label: str         # the row's name in that file
    episodes: int
    m3se: str
    failed: str
    leaks: str         # most particles outside the container / inside a gripper at any frame
    ms: str
    row: dict          # the row itself (physics_report rows: for the history table)


def written_at(path: Path, repo: Path) -> float:
    """Last commit time of a file git has unchanged, else its mtime."""
    return _written_at(Path(path).resolve(), Path(repo).resolve(), Path(path).stat().st_mtime)


@functools.lru_cache(maxsize=None)
def _written_at(path: Path, repo: Path, mtime: float) -> float:
    rel = os.path.relpath(path, repo)
    try:
        dirty = subprocess.run(["git", "-C", str(repo), "status", "--porcelain", "--", rel],
                               capture_output=True, text=True, timeout=30)
        stamp = subprocess.run(["git", "-C", str(repo), "log", "-1", "--format=%ct", "--", rel],
                               capture_output=True, text=True, timeout=30)
        if dirty.returncode == 0 and not dirty.stdout.strip() and stamp.returncode == 0 and stamp.stdout.strip():
            return float(stamp.stdout.strip())
    except (OSError, subprocess.SubprocessError):
        pass
    return mtime


def same_run(step, valid_rollout_m3se, ckpt: Checkpoint) -> bool:
    stored = ckpt.metrics.get("step", ckpt.training.get("step"))
    return step is not None and step == stored and valid_rollout_m3se == ckpt.metrics.get("valid_rollout_m3se")


def row_constraints(row: dict, own: str) -> str:
    """The constraints a physics_report row ran with (its label says when they were overridden)."""
    if "constraints" in row:
        return row["constraints"]
    label = row.get("model", "")
    if "constraints off" in label or label.endswith("constraints none"):
        return "none"
    if label.endswith("constraints project"):
        return "project"
    return own


def cells_of(lines: list[str]) -> dict:
    """{header: cell} of a one-row markdown table."""
    split = [[c.strip() for c in line.strip().strip("|").split("|")] for line in (lines[0], lines[-1])]
    return dict(zip(*split))


def _score(path: Path, repo: Path, summary: dict, row: dict) -> Score:
    """A Score from a physics_report summary (its table's cells, as that file prints them)."""
    cells = cells_of(table([summary]))
    return Score(os.path.relpath(path, repo), written_at(path, repo), summary["model"], summary["episodes"],
                 cells["M3SE mean (min-max)"], f"{cells['failed']} (strict {cells['strict failed']})",
                 f"{cells['outside max']} / {cells['in gripper max']}", cells["ms/step"], row)


def physics_scores(path: Path, repo: Path, domain: str, ckpt: Checkpoint, own: str) -> list[Score]:
    rows = json.loads(path.read_text()).get(domain, [])
    return [_score(path, repo, row, row) for row in rows
            if same_run(row.get("steps"), row.get("valid_rollout_m3se"), ckpt) and row_constraints(row, own) == own]


def report_scores(path: Path, repo: Path, domain: str, ckpt: Checkpoint) -> list[Score]:
    """The report's test-split rollouts of this checkpoint (the bundled bag, a row of its
    own there, is the last column's), summarised as physics_report summarises its own."""
    data = json.loads(path.read_text())
    out = []
    for entry in data.get("checkpoints", []):
        facts = entry.get("budget_facts") or {}
        if entry.get("domain") != domain or not same_run(facts.get("step"), facts.get("valid_rollout_m3se"), ckpt):
            continue
        rows = [r for r in data.get("rows", []) if r.get("kind") == "test" and r.get("checkpoint") == entry["name"]
                and not str(r.get("source", "")).startswith("bags/")]
        if rows:
            out.append(_score(path, repo, summarise(entry["name"], rows), {}))
    return out


def scores_of(repo: Path, domain: str, ckpt: Checkpoint) -> list[Score]:
    """Every source's scores of this checkpoint, newest first."""
    own = ckpt.physics.constraints
    scores = []
    for path in sorted((repo / "docs").glob("physics_ablation*.json")):
        scores += physics_scores(path, repo, domain, ckpt, own)
    if (repo / "docs" / "results.json").is_file():
        scores += report_scores(repo / "docs" / "results.json", repo, domain, ckpt)
    return sorted(scores, key=lambda s: (s.written, s.source), reverse=True)


def bag_m3se(repo: Path, domain: str, ckpt: Checkpoint) -> str:
    """accuracy's bundled-bag M3SE when it was measured with these weights (its entries name
    their weights_digest), else NOT_SCORED."""
    path = repo / "docs" / "shipped_accuracy.json"
    entry = json.loads(path.read_text()).get(domain) if path.is_file() else None
    if entry is None or entry.get("weights") != ckpt.weights_digest:
        return NOT_SCORED
    return f"{entry['full_m3se']:.3g}"   # as accuracy.py prints it


def model_name(ckpt: Checkpoint, repo: Path) -> str:
    """The config/models file the checkpoint's model config comes from, else its architecture."""
    mc = dataclasses.asdict(ckpt.model_config)
    family = "gns" if mc.get("kind") == "gns" else (
        "tie_plus" if mc.get("attention") == "tie" and mc.get("abstract_particles") else mc.get("attention", "tie"))
    matches = []
    for path in sorted((repo / "config" / "models").glob("*.yaml")):
        model = (yaml.safe_load(path.read_text()) or {}).get("model") or {}
        if model and all(mc.get(k) == v for k, v in model.items()):
            matches.append((len(model), path.name))
    where = f"`{max(matches)[1]}`" if matches else describe_arch(mc)
    params = ckpt.parameters
    return f"{FAMILIES.get(family, (family,))[0]} ({where}, {params:,} parameters)"


def shipped(repo: Path) -> list[tuple[str, Path, Checkpoint]]:
    paths = [(d, repo / "tie_ros" / "checkpoints" / f"{d}_tie_plus.pt") for d in DOMAINS]
    return [(domain, path, Checkpoint.load(path)) for domain, path in paths if path.is_file()]


def render_results(repo: Path = REPO) -> list[str]:
    lines = ["<!-- generated by `python -m tie_ros.tools.readme_table` from the files it names; do not edit -->",
             "| domain | model | particles (training episodes) | full-length test M3SE, m²: mean (min-max) "
             "| failed (strict) | outside / in gripper, max | ms/step | bundled bag M3SE, m² | test scores from |",
             "|---" * 9 + "|"]
    for domain, _, ckpt in shipped(repo):
        scores = scores_of(repo, domain, ckpt)
        low, high = ckpt.data_summary.get("particles", ["?", "?"])
        cells = [TITLES[domain], model_name(ckpt, repo), str(low) if low == high else f"{low}-{high}"]
        if scores:
            s = scores[0]
            cells += [s.m3se, s.failed, s.leaks, s.ms, bag_m3se(repo, domain, ckpt),
                      f"`{s.source}`, row `{s.label}`, {s.episodes} episodes"]
        else:
            cells += [NOT_SCORED] * 4 + [bag_m3se(repo, domain, ckpt), "no score file has it"]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "Model and particles: the checkpoint `tie_ros/checkpoints/<domain>_tie_plus.pt` (its model "
              "config as in `config/models/`, the particle counts of its training episodes). Test scores: "
              "full-length rollouts from frame 0 with the checkpoint's own constraints, from the newest file that "
              "scored this checkpoint (the markdown beside it says how they ran); failed: `evaluate`'s failure "
              "(out of the truth's bounds by 2 spacings, density, or a frame's M3SE above (10 spacings)²; strict: "
              "(5 spacings)²); outside / in gripper: the most "
              "particles outside the container / inside a gripper at any frame of any episode; ms/step: the model "
              "step timed in that run. Bundled bag: `docs/shipped_accuracy.json`, the numbers "
              "`test/test_accuracy.py` holds the checkpoints to."]
    return lines


def render_history(repo: Path = REPO) -> list[str]:
    """Per domain, the shipped checkpoint beside the earlier ones that the same file scored."""
    lines = ["<!-- generated by `python -m tie_ros.tools.readme_table` from the files it names; do not edit -->"]
    for domain, _, ckpt in shipped(repo):
        for score in scores_of(repo, domain, ckpt):
            if not score.row:   # a report row: no earlier checkpoints beside it
                continue
            before = [r for r in json.loads((repo / score.source).read_text()).get(domain, [])
                      if r.get("model", "").startswith("shipped at ")]
            if before:
                now = dict(score.row, model=f"shipped now ({score.label})")
                lines += ["", f"{TITLES[domain]}, {score.episodes} test episodes (`{score.source}`):", ""]
                lines += table([now] + before)
                break
        else:
            lines += ["", f"{TITLES[domain]}: no score file has the shipped checkpoint beside earlier ones."]
    return lines


BLOCKS = {"results": "README.md", "shipped-before": "docs/history.md"}


def with_block(text: str, name: str, lines: list[str]) -> str:
    begin, end = f"<!-- {name}:begin -->", f"<!-- {name}:end -->"
    if text.count(begin) != 1 or text.count(end) != 1 or text.index(begin) > text.index(end):
        raise ValueError(f"expected one {begin} ... {end} block")
    head, rest = text.split(begin)
    return head + begin + "\n" + "\n".join(lines) + "\n" + end + rest.split(end, 1)[1]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="readme_table", description=__doc__.split("\n\n")[0])
    parser.add_argument("--check", action="store_true", help="change nothing; exit 1 if a block differs")
    parser.add_argument("--repo", type=Path, default=REPO, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    stale = 0
    for name, rel in BLOCKS.items():
        path = args.repo / rel
        text = path.read_text()
        new = with_block(text, name, (render_results if name == "results" else render_history)(args.repo))
        if new == text:
            continue
        if args.check:
            stale += 1
            sys.stdout.writelines(difflib.unified_diff(text.splitlines(True), new.splitlines(True), rel, rel))
        else:
            path.write_text(new)
            print(f"readme_table: rewrote the {name} block of {rel}")
    return 1 if stale else 0


if __name__ == "__main__":
    sys.exit(main())

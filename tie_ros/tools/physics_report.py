"""physics_report: score the physical-twin ablation (scripts/physics_ablation.sh) on a
dataset split and write a markdown table beside the shipped checkpoints.

    python -m tie_ros.tools.physics_report --runs runs_physics --domains fluid_shake,box_bath \\
        --out docs/physics_ablation.md

Rows per domain: each run's best_rollout.pt with the constraints it was trained with
(a variant without a run of its own, none or features, is its constrained sibling's
run with the constraints off at inference: the same weights, so it shows what the
projection alone does), and the shipped checkpoints (old or new) with constraints none
and project. Columns:
full-length position M3SE (mean and range over the episodes), the most particles
outside the container / inside a gripper at any frame, failed and strictly failed
rollouts (evaluate.score), BoxBath's fluid front against the truth's at frames 25, 50
and 150, and the model step time.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import torch

from tie_ros.sim.checkpoint import Checkpoint
from tie_ros.tools.evaluate import evaluate_offline, load_sources

VARIANTS = ("none", "projection", "features", "both")
OFF_AT_INFERENCE = {"none": "projection", "features": "both"}


def score_model(ckpt, sources, constraints: str | None) -> list[dict]:
    rows = []
    for source in sources:
        result, _, _ = evaluate_offline(ckpt, source, None, constraints=constraints)
        rows.append({k: v for k, v in result.items() if not isinstance(v, list)} | {"episode": source.name})
    return rows


def score_task(task) -> tuple[str, dict]:
    """One (domain, model) cell, in a worker process of its own (one torch thread)."""
    torch.set_num_threads(1)
    domain, label, path, constraints, data, split, episodes = task
    sources, _ = load_sources([str(Path(data) / domain)], split)
    sources = sources[:episodes] if episodes else sources
    ckpt = Checkpoint.load(path)
    summary = summarise(label, score_model(ckpt, sources, constraints))
    metrics = ckpt.metrics
    summary |= {"checkpoint": path, "steps": metrics.get("step"),
                "valid_rollout_m3se": float(metrics.get("valid_rollout_m3se", float("nan")))}
    print(f"{domain}: {table([summary])[-1]}", file=sys.stderr, flush=True)
    return domain, summary


def summarise(label: str, rows: list[dict]) -> dict:
    m3se = np.array([r["position_m3se"] for r in rows], dtype=np.float64)
    out = {"model": label, "episodes": len(rows),
           "m3se_mean": float(np.nanmean(m3se)) if np.isfinite(m3se).any() else float("nan"),
           "m3se_min": float(np.nanmin(m3se)), "m3se_max": float(np.nanmax(m3se)),
           "outside_max": max(r["outside_container_max"] for r in rows),
           "in_gripper_max": max(r["inside_gripper_max"] for r in rows),
           "failed": sum(r["failure_step"] is not None for r in rows),
           "strict_failed": sum(r["strict_failure_step"] is not None for r in rows),
           "ms_per_step": float(np.median([r["ms_per_step_median"] for r in rows]))}
    for key in ("fluid_front_ratio_f25", "fluid_front_ratio_f50", "fluid_front_ratio_f150"):
        values = [r[key] for r in rows if key in r]
        if values:
            out[key] = float(np.mean(values))
    return out


def table(summaries: list[dict]) -> list[str]:
    front = any("fluid_front_ratio_f50" in s for s in summaries)
    head = ["model", "M3SE mean (min-max)", "outside max", "in gripper max", "failed", "strict failed"]
    head += ["front / truth f25, f50, f150"] if front else []
    head += ["ms/step"]
    lines = ["| " + " | ".join(head) + " |", "|---" * len(head) + "|"]
    for s in summaries:
        cells = [s["model"], f"{s['m3se_mean']:.4g} ({s['m3se_min']:.3g}-{s['m3se_max']:.3g})",
                 str(s["outside_max"]), str(s["in_gripper_max"]), f"{s['failed']}/{s['episodes']}",
                 f"{s['strict_failed']}/{s['episodes']}"]
        if front:
            cells.append(", ".join(f"{s.get(k, float('nan')):.2f}" for k in
                                   ("fluid_front_ratio_f25", "fluid_front_ratio_f50", "fluid_front_ratio_f150")))
        cells.append(f"{s['ms_per_step']:.1f}")
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def models_for(domain: str, runs: Path, shipped: list[tuple[str, str]]):
    """(label, checkpoint path, constraints override) to score for a domain."""
    out = []
    trained = {v for v in VARIANTS if (runs / f"{domain}_{v}" / "best_rollout.pt").is_file()}
    for variant in VARIANTS:
        path = runs / f"{domain}_{variant}" / "best_rollout.pt"
        if variant in trained:
            out.append((f"{variant}", str(path), None))
        elif variant in OFF_AT_INFERENCE and OFF_AT_INFERENCE[variant] in trained:
            # no run of its own: the constrained run with the constraints off at inference
            source = OFF_AT_INFERENCE[variant]
            out.append((f"{variant} ({source} run, constraints off)",
                        str(runs / f"{domain}_{source}" / "best_rollout.pt"), "none"))
    for label, pattern in shipped:
        path = pattern.format(domain=domain)
        if Path(path).is_file():
            out += [(f"{label}, constraints none", path, "none"), (f"{label}, constraints project", path, "project")]
    return out


def checkout_shipped(rev: str, domains: list[str]) -> Path:
    """The shipped checkpoints of git revision `rev`, written to .cache/shipped_<rev>/;
    returns the path pattern with {domain}."""
    folder = Path(".cache") / f"shipped_{rev}"
    folder.mkdir(parents=True, exist_ok=True)
    for domain in domains:
        name = f"{domain}_tie_plus.pt"
        blob = subprocess.run(["git", "show", f"{rev}:tie_ros/checkpoints/{name}"], capture_output=True)
        if blob.returncode:
            raise SystemExit(f"physics_report: git show {rev}:tie_ros/checkpoints/{name}: "
                             f"{blob.stderr.decode().strip()}")
        (folder / name).write_bytes(blob.stdout)
    return folder / "{domain}_tie_plus.pt"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="physics_report", description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=Path, default=Path("runs_physics"))
    parser.add_argument("--data", type=Path, default=Path("data"), help="datasets root: <data>/<domain>/")
    parser.add_argument("--domains", default="fluid_shake,box_bath")
    parser.add_argument("--split", default="test")
    parser.add_argument("--episodes", type=int, default=None, help="first N episodes of the split (default all)")
    parser.add_argument("--shipped", action="append", default=[], metavar="LABEL=PATTERN",
                        help="checkpoint to compare, {domain} in the path (repeatable), e.g. "
                             "'shipped before=.cache/old/{domain}_tie_plus.pt'")
    parser.add_argument("--before", metavar="REV", default=None,
                        help="also score the checkpoints shipped at git revision REV (as 'shipped at REV')")
    parser.add_argument("--jobs", type=int, default=2, help="evaluation processes (default 2: both cores)")
    parser.add_argument("--out", type=Path, default=Path("docs/physics_ablation.md"))
    parser.add_argument("--title", default="Physical twin ablation", help="the markdown's heading")
    args = parser.parse_args(argv)
    shipped = [tuple(item.split("=", 1)) for item in args.shipped]
    if any(len(s) != 2 for s in shipped):
        parser.error("--shipped takes LABEL=PATTERN")
    if args.before:
        shipped.append((f"shipped at {args.before}", str(checkout_shipped(args.before, args.domains.split(",")))))
    lines = [f"# {args.title} ({args.split} split)", "",
             f"Generated by `python -m tie_ros.tools.physics_report {' '.join(argv or sys.argv[1:])}` "
             f"on {time.strftime('%Y-%m-%d', time.gmtime())}. Full-length rollouts from frame 0, fp32, one thread.",
             "`outside max` / `in gripper max`: the most particles outside the container / inside a gripper at "
             "any frame of any episode; `failed`: evaluate's failure (out of the truth's bounds by 2 spacings, "
             "density, or a frame's M3SE above (10 spacings)²); `strict failed`: the same with (5 spacings)², "
             "which still fires when a projection keeps wrong particles inside the box. Front: the fluid's "
             "largest distance from the -x inner wall, predicted over true (mean over episodes).", ""]
    domains = args.domains.split(",")
    for domain in domains:
        _, problems = load_sources([str(args.data / domain)], args.split)
        if problems:
            print(f"physics_report: {'; '.join(problems)}", file=sys.stderr)
            return 2
    tasks = [(domain, label, path, constraints, str(args.data), args.split, args.episodes)
             for domain in domains for label, path, constraints in models_for(domain, args.runs, shipped)]
    with ProcessPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        done = list(pool.map(score_task, tasks))
    everything = {}
    for domain in domains:
        summaries = [s for (d, s) in done if d == domain]
        everything[domain] = summaries
        count = summaries[0]["episodes"] if summaries else 0
        lines += [f"## {domain} ({count} episodes)", ""] + table(summaries) + [""]
        lines += [f"- {s['model']}: `{s['checkpoint']}` (optimiser step {s['steps']}, validation rollout "
                  f"M3SE {s['valid_rollout_m3se']:.4g} over its training's validation episodes)"
                  for s in summaries] + [""]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(lines) + "\n")
    args.out.with_suffix(".json").write_text(json.dumps(everything, indent=1))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())

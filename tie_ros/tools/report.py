"""report: evaluate every trained checkpoint and write docs/RESULTS.md with tables and
pictures, all from one run.

    python -m tie_ros.tools.report --out docs                 # the published results
    python -m tie_ros.tools.report --out /tmp/r --quick       # a few minutes: shipped bags only, short rollouts

Checkpoints are found by name: <runs>/<domain>_<model>[_<size>][_seed<N>]/best_rollout.pt (the
epoch with the best validation rollouts) or else best.pt, e.g. runs/fluid_shake_tie_plus_small/
(model: tie_plus, tie, implicit, transformer, gns; --runs may repeat), plus the shipped
tie_ros/checkpoints/<domain>_<model>.pt. A run's best_rollout_<N>min.pt (train's snapshot_minutes=N:
what an N-minute run selected) is evaluated as a checkpoint of its own, at that budget (--budgets).
Runs that differ only in _seed<N> are one configuration: the tables give the mean over seeds and
the min-max range, and the sentences call two models indistinguishable where those ranges overlap.
Test episodes per domain: the shipped bag bags/<domain> (held-out seed 9000) and the first
--test-episodes of the test split of data/<domain>.

    python -m tie_ros.tools.report --runs results/compare --out docs --test-episodes 20 --jobs 2
        # the 2-seed comparison (scripts/train_comparison.sh keeps its runs there) beside the shipped ones

Every checkpoint is rolled out (tie_ros.tools.stability.safe_rollout: rollout.Simulator.step,
the node's stepping code) on its domain's test episodes, on the generalisation
variants and on the stability cases (tie_ros.tools.stability); scores come from
evaluate.score. RESULTS.md holds: Table 1 one-step and rollout M3SE per domain and
model with parameters and ms/step, Table 2 generalisation, Table 3 the A-D ablation on
FluidShake, Table 4 stability (error, failure step, finite), and sentences generated
from the numbers, including where TIE+ loses. Pictures: speed_vs_accuracy_<domain>.png,
error_vs_step_<domain>.png, snapshots_<domain>.png, rollout_<domain>.gif. All numbers
also go to results.json and results.csv.
"""
# The steps live in their own modules: report_checkpoints (what is evaluated),
# report_jobs (the rollouts, in worker processes), report_text (numbers, aggregates and
# sentences), report_markdown (RESULTS.md), report_figures (pictures via charts).
from __future__ import annotations

import argparse
import csv
import datetime
import json
import os
import platform
import shlex
import sys
import time
from pathlib import Path

import numpy as np
import torch

from tie_ros.tools import stability
from tie_ros.tools.report_checkpoints import CHECKPOINT_FILES, DOMAINS, REPO, Entry, discover
from tie_ros.tools.report_figures import draw_figures
from tie_ros.tools.report_jobs import Settings, plan_jobs, run_jobs
from tie_ros.tools.report_markdown import build_markdown
from tie_ros.tools.report_text import Summary, group_summaries


def _parser() -> argparse.ArgumentParser:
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
                        help="run folder name to leave out (e.g. one still training), its snapshots too; repeatable")
    parser.add_argument("--budgets", default="all", help="which best_rollout_<N>min.pt snapshots of each run to "
                        "evaluate: all (default), none, or minutes, comma-separated (e.g. 10)")
    return parser


def _budgets(parser: argparse.ArgumentParser, text: str):
    """--budgets: None (every snapshot), () (none) or the minutes asked for."""
    if text == "all":
        return None
    if text == "none":
        return ()
    try:
        minutes = tuple(float(m) for m in text.split(",") if m)
    except ValueError:
        minutes = ()
    if not minutes or not all(0 < m < float("inf") for m in minutes):
        parser.error(f"--budgets {text!r}: give all, none or positive minutes, comma-separated (e.g. 10)")
    return minutes


def _settings(parser: argparse.ArgumentParser, args) -> Settings:
    """What to evaluate, with --quick's defaults (unknown domains: a usage error)."""
    domains = [d for d in args.domains.split(",") if d]
    bad = set(domains) - set(DOMAINS)
    if bad:
        parser.error(f"unknown domain(s) {sorted(bad)}; known: {', '.join(DOMAINS)}")
    return Settings(domains=domains, bags=args.bags, data=args.data,
                    max_test=args.test_episodes if args.test_episodes is not None else (0 if args.quick else 2),
                    steps=args.steps if args.steps is not None else (60 if args.quick else None),
                    one_step_frames=args.one_step_frames,
                    cases=args.cases.split(",") if args.cases else list(stability.CASES),
                    cache=args.cache or stability.CACHE, quick=args.quick, processes=args.jobs)


def _scaling(out: Path) -> dict | None:
    """The rows and metadata a `benchmark scaling` run left in `out`, if it did."""
    scaling_csv = out / "cost_vs_interactions.csv"
    if not scaling_csv.is_file():
        return None
    meta_path = out / "cost_vs_interactions.json"
    with scaling_csv.open() as f:
        rows = list(csv.DictReader(f))
    return {"rows": rows, "meta": json.loads(meta_path.read_text()) if meta_path.is_file() else {}}


def _physics_ablations(out: Path) -> list[dict]:
    """What `physics_report` runs left in `out` (physics_ablation*.json, oldest first): each
    file's tables per domain and the "Generated by" line of the markdown beside it."""
    found = []
    for path in sorted(out.glob("physics_ablation*.json"), key=lambda p: p.stat().st_mtime):
        md = path.with_suffix(".md")
        made = next((line for line in md.read_text().splitlines() if line.startswith("Generated by")), "") \
            if md.is_file() else ""
        found.append({"name": path.name, "made": made, "domains": json.loads(path.read_text())})
    return found


def _json_default(x):
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    return str(x)


def _group_rows(entries: list[Entry], test: dict) -> list[dict]:
    """Table 1's numbers per configuration over its seeds: mean and min-max over seeds."""
    out = []
    for g in group_summaries([Summary(e, test[e.name]) for e in entries if test.get(e.name)]):
        row = {"domain": g.entry.domain, "model": g.entry.label, "budget": g.entry.budget_label,
               "checkpoints": [s.entry.name for s in g.members], "seeds": [s.entry.seed for s in g.members],
               "rollouts": len(g.rows), "failed": g.failures}
        for key in ("position_m3se", "one_step_m3se", "ms_per_step_median"):
            row[key] = {"mean": g.mean(key), "per_seed": g.per_seed(key), "min_max": g.spread(key)}
        out.append(row)
    return out


def _write_rows(out: Path, entries: list[Entry], test: dict, stab: dict, command: str, started: str,
                notes: list[str]) -> None:
    """results.json and results.csv: every row of the run, one per checkpoint and episode or case."""
    flat = []
    for kind, table_rows in (("test", test), ("stability", stab)):
        for name, rs in table_rows.items():
            e = next(e for e in entries if e.name == name)
            for r in rs:
                flat.append({"kind": kind, "checkpoint": name, "domain": e.domain, "model": e.label,
                             "seed": e.seed, "budget": e.budget_label, "parameters": e.parameters,
                             **{k: v for k, v in r.items() if k != "per_step_m3se"}})
    (out / "results.json").write_text(json.dumps(
        {"command": command, "date": started, "checkpoints": [e.__dict__ for e in entries], "rows": flat,
         "groups": _group_rows(entries, test), "notes": notes}, indent=1, default=_json_default))
    keys = list(dict.fromkeys(k for r in flat for k, v in r.items() if not isinstance(v, (dict, list))))
    with (out / "results.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=keys, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(flat)


def main(argv=None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    started_wall = time.perf_counter()
    started = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    command = "python -m tie_ros.tools.report " + " ".join(shlex.quote(a) for a in (argv if argv is not None else sys.argv[1:]))
    settings = _settings(parser, args)
    log = lambda m: print(f"report: {m}", file=sys.stderr, flush=True)  # noqa: E731

    # collect: the checkpoints, then every rollout of each in a job
    entries, notes = discover(args.runs or [REPO / "runs"], settings.domains, tuple(args.checkpoint_files.split(",")),
                              not args.no_shipped, _budgets(parser, args.budgets))
    for name in args.exclude:
        if any(name in (e.name, e.run) for e in entries):
            notes.append(f"{name}: left out of this report (--exclude)")
    entries = [e for e in entries if e.name not in args.exclude and e.run not in args.exclude]
    log(f"{len(entries)} checkpoint(s): " + ", ".join(e.name for e in entries))
    jobs, sources_info = plan_jobs(entries, settings, notes, log)
    log(f"{len(jobs)} evaluation job(s), {args.jobs} process(es)")
    results = run_jobs(jobs, args.jobs, log)
    test = {r["name"]: r["test"] for r in results}
    stab = {r["name"]: r["stability"] for r in results}
    for r in results:
        notes += [f"{r['name']}: {e}" for e in r["errors"]]

    # render: pictures, RESULTS.md, the rows as JSON and CSV
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    figures, figure_notes = draw_figures(out, settings.domains, entries, test, stab, results, jobs)
    ctx = {"entries": entries, "test": test, "stability": stab, "domains": settings.domains, "notes": notes,
           "command": command, "started": started, "quick": args.quick, "steps": settings.steps,
           "one_step_frames": args.one_step_frames, "jobs": args.jobs, "sources": sources_info,
           "figures": figures, "figure_notes": figure_notes, "scaling": _scaling(out), "root": REPO,
           "physics": _physics_ablations(out),
           "machine": f"{platform.machine()}, {os.cpu_count()} CPU(s), torch {torch.__version__}",
           "wall_min": (time.perf_counter() - started_wall) / 60}
    (out / "RESULTS.md").write_text(build_markdown(ctx))
    _write_rows(out, entries, test, stab, command, started, notes)
    log(f"wrote {out / 'RESULTS.md'}, results.json, results.csv and {len(figures)} figure(s) in "
        f"{(time.perf_counter() - started_wall) / 60:.1f} min")
    return 0


if __name__ == "__main__":
    sys.exit(main())

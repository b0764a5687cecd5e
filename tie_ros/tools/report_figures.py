"""The report's pictures per domain, drawn by tie_ros.tools.charts: speed vs accuracy, error vs
rollout step (with the 3x-length case), and the TIE+ rollout on the shipped bag as
snapshots and a GIF kept under GIF_LIMIT_BYTES."""
from __future__ import annotations

import math
from pathlib import Path

from tie_ros.tools import charts
from tie_ros.tools.report_checkpoints import FAMILIES, TITLES, Entry
from tie_ros.tools.report_text import Summary, group_summaries

GIF_LIMIT_BYTES = 1_500_000


def make_gif(path: Path, true, pred, material, title: str, max_frames: int = 24) -> tuple[Path, int]:
    """charts.animation with frames subsampled until the GIF is under GIF_LIMIT_BYTES."""
    every = max(1, math.ceil(len(true) / max_frames))
    while True:
        charts.animation(path, true, pred, material, every=every, title=title)
        if path.stat().st_size <= GIF_LIMIT_BYTES or every >= len(true):
            return path, every
        every = math.ceil(every * 1.5)


def _speed_chart(out: Path, domain: str, summaries: list[Summary]) -> str | None:
    """One point per configuration and budget: the seed means, with the min-max over seeds
    as error bars."""
    groups = group_summaries(summaries)
    pts = [{"family": FAMILIES.get(g.entry.family, (g.entry.family, None))[0], "size": g.entry.size or "default",
            "params": g.entry.parameters, "ms_per_step": g.ms, "m3se": g.rollout, "seeds": g.seeds,
            "budget": g.entry.budget_label, "budget_minutes": g.entry.budget_facts.get("budget_minutes"),
            "ms_range": g.spread("ms_per_step_median") if g.seeds > 1 else None,
            "m3se_range": g.spread("position_m3se") if g.seeds > 1 else None}
           for g in groups if g.ms and g.rollout and math.isfinite(g.rollout)]
    if not pts:
        return None
    name = f"speed_vs_accuracy_{domain}.png"
    models = len({(p["family"], p["size"], p["params"]) for p in pts})
    charts.speed_vs_accuracy(out / name, pts, f"{TITLES[domain]}: speed vs accuracy ({models} model(s), this CPU)")
    return name


def _error_chart(out: Path, domain: str, summaries: list[Summary], long_rows: dict) -> str:
    """long_rows: entry name -> its 3x-length stability row."""
    series = []
    for s in summaries:
        row = long_rows.get(s.entry.name)
        series.append({"label": s.entry.run_label, "runs": [(r["per_step_m3se"], r["failure_step"]) for r in s.rows],
                       "long": None if row is None else (row["per_step_m3se"], row["failure_step"])})
    first = next(iter(long_rows.values()), None)
    name = f"error_vs_step_{domain}.png"
    charts.error_vs_step(out / name, f"{TITLES[domain]}: test episodes (x = failure)", series,
                         long_title=None if first is None else f"{TITLES[domain]}: {first['label']} (x = failure)",
                         training_frames=0 if first is None else first["detail"].get("training_frames", 0))
    return name


def _rollout_pictures(out: Path, domain: str, pic: Entry, predictions: dict, jobs: list[dict], figures: dict,
                      notes: list[str]) -> None:
    """Snapshots and GIF of `pic`'s rollout on the shipped bag, when the worker kept one."""
    bag_name, pred = next(iter(predictions.get(pic.name, {}).items()), (None, None))
    if pred is None:
        return
    episode = next(s for j in jobs if j["name"] == pic.name for s in j["sources"] if s.name == bag_name).episode
    true = episode.positions[:len(pred)]
    charts.snapshots(out / f"snapshots_{domain}.png", true, pred, episode.particle_material,
                     title=f"{pic.label} on {bag_name}", episode=episode)
    figures[(domain, "snapshots")] = f"snapshots_{domain}.png"
    gif, every = make_gif(out / f"rollout_{domain}.gif", true, pred, episode.particle_material,
                          f"{TITLES[domain]}: truth vs {pic.label}")
    figures[(domain, "rollout")] = f"rollout_{domain}.gif"
    notes.append(f"rollout_{domain}.gif: {pic.label} on {bag_name}, 1 frame in {every}, "
                 f"{gif.stat().st_size / 1e6:.2f} MB")


def draw_figures(out: Path, domains: list[str], entries: list[Entry], test: dict, stab: dict,
                 results: list[dict], jobs: list[dict]) -> tuple[dict, list[str]]:
    """Every domain's pictures in `out` -> ((domain, kind) -> file name, notes on them)."""
    figures, figure_notes = {}, []
    predictions = {r["name"]: r["pictures"] for r in results}
    for d in domains:
        mine = [e for e in entries if e.domain == d and test.get(e.name)]
        if not mine:
            continue
        summaries = [Summary(e, test[e.name]) for e in mine]
        speed = _speed_chart(out, d, summaries)
        if speed:
            figures[(d, "speed_vs_accuracy")] = speed
        long_rows = {e.name: r for e in mine for r in stab.get(e.name, []) if r["case"] == "long_3x"}
        figures[(d, "error_vs_step")] = _error_chart(out, d, summaries, long_rows)
        pic = next((e for e in mine if e.family == "tie_plus"), mine[0])
        _rollout_pictures(out, d, pic, predictions, jobs, figures, figure_notes)
    return figures, figure_notes

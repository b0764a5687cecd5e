"""The report's evaluation work: the test episodes of each domain, one job per checkpoint
(its test episodes and stability cases), the worker that runs a job (every rollout of
one checkpoint, one torch thread) and the pool that runs them all."""
from __future__ import annotations

import multiprocessing as mp
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from tie_ros.core import metrics
from tie_ros.sim import checkpoint
from tie_ros.tools import evaluate, stability
from tie_ros.data.bags import BagError, read_episode
from tie_ros.data.dataset import load_dataset
from tie_ros.tools.report_checkpoints import TITLES, Entry

TEACHER_CASES = ("long_3x", "fast_container", "gripper_out_of_range")   # need a new teacher run unless cached


@dataclass
class Settings:
    """What one report run evaluates (the command line, --quick's defaults applied)."""
    domains: list[str]
    bags: Path                 # shipped bags: <bags>/<domain>
    data: Path                 # datasets: <data>/<domain>/
    max_test: int              # test-split episodes per domain besides the shipped bag
    steps: int | None          # rollout length limit (None: whole episodes)
    one_step_frames: int
    cases: list[str]           # stability cases
    cache: Path                # teacher-run cache
    quick: bool                # teacher runs only from the cache
    processes: int             # evaluation processes in parallel


@dataclass
class Source:
    name: str
    episode: object
    shipped: bool = False


def test_sources(domain: str, bags_root: Path, data_root: Path, max_test: int) -> tuple[list[Source], list[str]]:
    """The shipped bag bags/<domain> and the first `max_test` episodes of the test split of
    data/<domain>, with notes on what is missing."""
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
        dataset = load_dataset(data)
        names = dataset.split("test")[:max_test]
        sources += [Source(f"data/{domain}/{n}", dataset.episode(n)) for n in names]
        if not names:
            notes.append(f"{data}: empty test split")
    elif max_test > 0:
        notes.append(f"{data}: no dataset (only the shipped bag is used)")
    return sources, notes


def _cached(domain: str, case: str, cache: Path) -> bool:
    """Whether a teacher-recorded case already has a bag in the cache (any seed)."""
    tags = {"long_3x": "long", "fast_container": "fast", "gripper_out_of_range": "grip_out_of_range"}
    return any((p / "bag").exists() for p in Path(cache).glob(f"{domain}_{tags[case]}*"))


def _stability_cases(domain: str, sources: list[Source], settings: Settings, notes: list[str], log) -> list:
    """The domain's stability cases (with --quick only the teacher runs already cached);
    none, with a note, when building them fails."""
    cases = list(settings.cases)
    if settings.quick:
        cases = [c for c in cases if c not in TEACHER_CASES or _cached(domain, c, settings.cache)]
    shipped = next((s for s in sources if s.shipped), None)
    try:
        return stability.build_cases(domain, cases, bag=None if shipped is None else shipped.episode,
                                     bag_path="" if shipped is None else shipped.name, bags_root=settings.bags,
                                     cache=settings.cache, log=log)
    except Exception as err:   # a teacher failure must not cost the whole report
        notes.append(f"{TITLES[domain]}: stability cases not built ({type(err).__name__}: {err})")
        return []


def plan_jobs(entries: list[Entry], settings: Settings, notes: list[str], log) -> tuple[list[dict], dict]:
    """One job per checkpoint, the longest first, and what each domain's test episodes are
    (domain -> name, frames, particles)."""
    jobs, sources_info = [], {}
    steps = settings.steps
    for d in settings.domains:
        mine = [e for e in entries if e.domain == d]
        sources, snotes = test_sources(d, settings.bags, settings.data, settings.max_test)
        notes += snotes
        sources_info[d] = [{"name": s.name, "frames": s.episode.num_frames if steps is None
                            else min(steps + 1, s.episode.num_frames), "particles": s.episode.num_particles}
                           for s in sources]
        if not mine:
            continue
        built = _stability_cases(d, sources, settings, notes, log)
        for e in mine:
            jobs.append({"name": e.name, "path": e.path, "domain": d, "sources": sources, "cases": built,
                         "steps": steps, "long_steps": None if steps is None else 3 * steps,
                         "one_step_frames": settings.one_step_frames})
    jobs.sort(key=_job_cost, reverse=True)
    return jobs, sources_info


def _job_cost(job: dict) -> int:
    """Rough particle-steps (GNS steps cost more): the pool starts the longest jobs first."""
    n = sum(s.episode.num_frames * s.episode.num_particles for s in job["sources"])
    n += sum(c.episode.num_frames * c.episode.num_particles for c in job["cases"])
    return n * (3 if "_gns" in job["name"] else 1)


def run_jobs(jobs: list[dict], processes: int, log) -> list[dict]:
    """evaluate_entry of every job, in `processes` spawned processes when more than one."""
    results = []
    if processes > 1 and len(jobs) > 1:
        with mp.get_context("spawn").Pool(processes) as pool:
            for res in pool.imap_unordered(evaluate_entry, jobs):
                log(f"done {res['name']}")
                results.append(res)
    else:
        for job in jobs:
            results.append(evaluate_entry(job))
            log(f"done {job['name']}")
    return results


def one_step_m3se(sim, episode, last_frame: int, frames: int = 20) -> float:
    """Mean position M3SE of single steps from the true state at t to t + 1, over up to
    `frames` evenly spaced t in [0, last_frame)."""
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
    torch.set_num_threads(1)
    ckpt = checkpoint.Checkpoint.load(job["path"])
    steps = job["steps"]
    test_rows, stab_rows, pictures, errors = [], [], {}, []
    for source in job["sources"]:
        episode = source.episode
        try:
            evaluate.check_compatible(ckpt, episode, source.name)
        except evaluate.EvaluationError as err:
            errors.append(str(err))
            continue
        sim = ckpt.simulator(episode.container_walls, episode.gripper_shapes)
        case = stability.Case("test", job["domain"], source.name, episode, source.name)
        row, pred = stability.run_case(ckpt, case, steps)
        last = len(pred) - 1
        row["one_step_m3se"] = one_step_m3se(sim, episode, last, job["one_step_frames"]) if last > 0 else None
        row["shipped"] = source.shipped
        test_rows.append(_strip(row))
        if source.shipped:
            pictures[source.name] = pred.astype(np.float32)
    for case in job["cases"]:
        try:
            row, pred = stability.run_case(ckpt, case, steps if case.case != "long_3x" else job["long_steps"])
        except evaluate.EvaluationError as err:
            errors.append(str(err))
            continue
        stab_rows.append(_strip(row))
    return {"name": job["name"], "test": test_rows, "stability": stab_rows, "pictures": pictures, "errors": errors}

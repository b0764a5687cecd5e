"""benchmark busy: rollout and training-step time on an idle machine and with one core
kept busy by a background process, at 1 torch thread and at torch's default, side by side.

    benchmark busy [--steps 40] [--train-steps 8] [--threads 1,0]

Why: OpenMP worker threads wait for each other at every parallel region; when one of
them shares its core with another process the whole step waits for the scheduler
(the shipped RiceGrip model ran at ~390 ms/step instead of 9 next to a niced job of this
package). One thread has nobody to wait for, so it only loses the share of the core it
gives away. The busy process is what a background job of this package looks like: a
niced (10) loop of 1-thread torch matmuls and plain Python.

Cases: `tie_ros.sim.rollout.rollout` of the shipped rice_grip checkpoint on bags/rice_grip
(what evaluate times) and one TIE+ small training step (forward, backward, Adam) on the
1024-particle BoxBath bag. Target: busy/idle at most 2x with 1 thread.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numba
import numpy as np
import torch

from tie_ros.core.configs import ConfigError, from_dict, read_mapping
from tie_ros.data.bags import BagError, read_episode
from tie_ros.data.dataset import EpisodeStats
from tie_ros.models import ModelConfig, build_model
from tie_ros.sim.checkpoint import Checkpoint, CheckpointError, cpu_model
from tie_ros.sim.rollout import rollout
from tie_ros.tools.train_samples import FrameSampler, batch_loss, model_stats

ROOT = Path(__file__).resolve().parents[2]
BUSY = """import os, sys
os.nice(10)
import torch
torch.set_num_threads(1)
a = torch.randn(192, 192)
print("busy", flush=True)
while True:
    for _ in range(20):
        a = torch.tanh(a @ a * 0.05)
    x = 0
    for i in range(100000):
        x += i
"""


def set_threads(threads: int) -> int:
    """torch (and its BLAS) and numba threads; 0 = torch's default at start-up. Returns the count."""
    count = threads or DEFAULT_THREADS
    torch.set_num_threads(count)
    numba.set_num_threads(min(count, numba.config.NUMBA_NUM_THREADS))
    return count


def _default_threads() -> int:
    return torch.get_num_threads()   # before anyone sets it: what a tool gets without --threads


DEFAULT_THREADS = _default_threads()


class BusyCore:
    """A background process keeping one core busy; stopped (SIGSTOP) between busy phases so
    one process serves every measurement."""

    def __enter__(self):
        self.proc = subprocess.Popen([sys.executable, "-c", BUSY], stdout=subprocess.PIPE, text=True)
        self.proc.stdout.readline()   # "busy": torch imported, the loop starts
        self.pause()
        return self

    def pause(self):
        self.proc.send_signal(signal.SIGSTOP)
        stat = Path(f"/proc/{self.proc.pid}/stat")
        for _ in range(200):   # the stop is asynchronous: idle timings start once it has taken
            if not stat.exists() or stat.read_text().rsplit(")", 1)[1].split()[0] == "T":
                break
            time.sleep(0.005)

    def resume(self):
        self.proc.send_signal(signal.SIGCONT)
        time.sleep(0.2)   # let the scheduler settle it on a core

    def __exit__(self, *exc):
        self.proc.kill()
        self.proc.wait()


def rollout_case(checkpoint_name: str, bag: str, steps: int):
    """-> a callable that times one rollout and returns its median ms/step."""
    episode, _ = read_episode(bag)
    sim = Checkpoint.load(checkpoint_name).simulator(episode.container_walls, episode.gripper_shapes)

    def run() -> float:
        stamps = [time.perf_counter()]
        rollout(sim, episode, steps=steps, on_step=lambda _k: stamps.append(time.perf_counter()))
        return 1000 * float(np.median(np.diff(stamps)))
    return run


class _OneEpisode:
    """What FrameSampler asks of a dataset, for one bag's episode."""

    def __init__(self, episode):
        self._episode = episode

    def episode(self, _name):
        return self._episode


@dataclasses.dataclass
class BagTraining:
    """What a training step needs, from one bag's episode: the config's model with the
    bag's radius, statistics from the bag alone, and a FrameSampler over its frames."""
    episode: object
    model_config: object
    stats: dict
    sampler: object

    @classmethod
    def from_files(cls, config: str, bag: str) -> "BagTraining":
        episode, _ = read_episode(bag)
        model_config = from_dict(ModelConfig, read_mapping(config).get("model"), "model.")
        radius = float(model_config.radius or episode.meta.get("radius") or 1.8 * episode.spacing)
        model_config = dataclasses.replace(model_config, radius=radius)
        counts = EpisodeStats()
        counts.add(episode)
        sampler = FrameSampler(_OneEpisode(episode), ["bag"], model_config, radius, model_config.input_noise)
        return cls(episode, model_config, model_stats(counts.result(), episode.dt), sampler)

    def model(self):
        return build_model(self.model_config, [m.name for m in self.episode.materials])


def train_case(config: str, bag: str, steps: int):
    """-> a callable that runs `steps` training steps at batch 1 and returns the median ms/step."""
    data = BagTraining.from_files(config, bag)
    episode, model_config, stats, sampler = data.episode, data.model_config, data.stats, data.sampler
    model = data.model()
    optimiser = torch.optim.Adam(model.parameters(), lr=1e-4)
    rng = np.random.default_rng(0)

    def run() -> float:
        times = []
        for k in range(steps):
            start = time.perf_counter()
            loss = batch_loss(model, sampler, [k % len(sampler)], stats, model_config, len(episode.materials),
                              "cpu", rng)
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
            times.append(time.perf_counter() - start)
        return 1000 * float(np.median(times))
    return run


def measure(cases: dict, thread_settings: list[int], repeats: int = 3) -> list[dict]:
    """Every case at every thread setting, idle and busy alternating `repeats` times; the
    median of each (the machine's other load comes and goes)."""
    rows = []
    with BusyCore() as busy_core:
        for name, run in cases.items():
            for threads in thread_settings:
                count = set_threads(threads)
                run()   # warm-up: numba compiles, allocator, caches
                idle, busy = [], []
                for _ in range(repeats):
                    idle.append(run())
                    busy_core.resume()
                    try:
                        busy.append(run())
                    finally:
                        busy_core.pause()
                rows.append({"case": name, "threads": count, "default": threads == 0,
                             "idle_ms": float(np.median(idle)), "busy_ms": float(np.median(busy))})
    return rows


def table(rows: list[dict]) -> list[str]:
    lines = [f"{'case':<34} {'threads':>12} {'idle ms':>9} {'busy ms':>9} {'busy/idle':>10}"]
    for r in rows:
        label = f"{r['threads']} (default)" if r["default"] else str(r["threads"])
        lines.append(f"{r['case']:<34} {label:>12} {r['idle_ms']:9.1f} {r['busy_ms']:9.1f} "
                     f"{r['busy_ms'] / r['idle_ms']:9.2f}x")
    return lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="benchmark busy", description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=30, help="rollout steps per measurement (default 30)")
    ap.add_argument("--train-steps", type=int, default=8, help="training steps per measurement (default 8)")
    ap.add_argument("--threads", default="1,0", help="thread settings to compare, 0 = torch's default (default 1,0)")
    ap.add_argument("--repeats", type=int, default=3, help="idle/busy pairs per setting, medians kept (default 3)")
    ap.add_argument("--checkpoint", default="rice_grip_tie_plus")
    ap.add_argument("--bag", default=str(ROOT / "bags" / "rice_grip"), help="bag the rollout runs on")
    ap.add_argument("--train-bag", default=str(ROOT / "bags" / "box_bath"), help="bag the training step samples")
    ap.add_argument("--config", default=str(ROOT / "config" / "models" / "tie_plus_small.yaml"))
    args = ap.parse_args(argv)
    try:
        settings = [int(t) for t in args.threads.split(",")]
    except ValueError:
        ap.error(f"--threads takes comma-separated integers, got {args.threads!r}")
    if min(settings) < 0 or min(args.steps, args.train_steps, args.repeats) < 1:
        ap.error("--threads must be >= 0 and --steps, --train-steps, --repeats >= 1")
    try:
        cases = {f"rollout {args.checkpoint}": rollout_case(args.checkpoint, args.bag, args.steps),
                 f"train step {Path(args.config).stem}": train_case(args.config, args.train_bag, args.train_steps)}
    except (BagError, CheckpointError, ConfigError, OSError) as err:
        print(f"benchmark busy: {err}", file=sys.stderr)
        return 2
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"{cpu_model()}, {os.cpu_count()} CPUs, torch default {DEFAULT_THREADS} threads, load average "
          f"{load:.2f} before; busy = one nice-10 process (1-thread torch matmuls + a Python loop)")
    rows = measure(cases, settings, args.repeats)
    for line in table(rows):
        print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())

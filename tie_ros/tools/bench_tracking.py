"""benchmark tracking: the live twin's cost per 1/60 s with and without observations.

    benchmark tracking [--checkpoint box_bath_tie_plus] [--scene box_bath] [--rate 10] [--repeats 2]

Steps the shipped checkpoint's Twin on the bundled bag (BoxBath: 1024 particles) for the
whole episode, once plain and once with a synthetic observation (30 % of the true
particles, 2 mm noise, the far half hidden) queued at --rate Hz, as the node queues
~/observed_particles. Prints ms per step (the correction included in the step that
applies it), the correction's own ms, the rate that leaves, and the ratio, in one run.
"""
from __future__ import annotations

import argparse
import platform
import time

import numpy as np
import torch

from tie_ros.sim import checkpoint
from tie_ros.sim.tracking import SyntheticCamera
from tie_ros.runtime.twin_build import episode_for_scene, twin_from_episode


def run_twin(ckpt: checkpoint.Checkpoint, episode, every: int | None, seed: int = 0) -> dict:
    """Per-step seconds of one pass over the episode (every: observation period in steps)."""
    twin = twin_from_episode(ckpt, episode, options=checkpoint.RuntimeOptions(precision="fp32"))
    camera = None
    if every:
        camera = SyntheticCamera(episode.positions.astype(np.float64), twin.sim.material_index(episode), every,
                                 seed=seed)
    twin.tick(1.0)
    seconds = []
    for k in range(1, episode.num_frames):
        start = time.perf_counter()
        obs = camera.observe(k) if camera is not None else None
        if obs is not None:
            twin.observe(obs.positions, obs.material, stamp=twin.state.time, arrival=twin.state.time)
        twin.tick(twin.state.time + twin.dt)
        seconds.append(time.perf_counter() - start)
    return {"seconds": np.array(seconds), "tracking": np.array(twin.tracking_time.window),
            "corrections": twin.tracker.corrections}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="benchmark tracking", description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", default="box_bath_tie_plus")
    parser.add_argument("--scene", default="box_bath", help="a bag (its truth is what the camera sees)")
    parser.add_argument("--rate", type=float, default=10.0, help="observations per second (10)")
    parser.add_argument("--repeats", type=int, default=2, help="passes per variant, alternating")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    if args.rate <= 0 or args.repeats < 1 or args.threads < 1:
        parser.error("--rate must be > 0, --repeats and --threads >= 1")
    torch.set_num_threads(args.threads)
    ckpt = checkpoint.Checkpoint.load(args.checkpoint)
    episode, label = episode_for_scene(args.scene)
    every = max(1, int(round(1.0 / (args.rate * episode.dt))))
    print(f"{args.checkpoint} on {label}: {episode.num_particles} particles, {episode.num_frames - 1} steps of "
          f"{1000 * episode.dt:.2f} ms; {platform.processor() or platform.machine()}, {args.threads} torch thread(s)")
    runs: dict[str, list] = {"plain": [], f"tracking {args.rate:g} Hz": []}
    for repeat in range(args.repeats):
        for name, period in (("plain", None), (f"tracking {args.rate:g} Hz", every)):
            runs[name].append(run_twin(ckpt, episode, period, seed=repeat))
    base = None
    print("| twin | ms/step mean | ms/step p95 | correction ms median | corrections | rate it allows | ratio |")
    print("|---|---|---|---|---|---|---|")
    for name, results in runs.items():
        seconds = np.concatenate([r["seconds"] for r in results])
        tracking = np.concatenate([r["tracking"] for r in results])
        mean = 1000 * float(seconds.mean())
        base = base or mean
        corr = f"{1000 * float(np.median(tracking)):.1f}" if len(tracking) else "-"
        print(f"| {name} | {mean:.2f} | {1000 * float(np.percentile(seconds, 95)):.2f} | {corr} | "
              f"{sum(r['corrections'] for r in results)} | {1000 / mean:.0f} Hz | {mean / base:.2f}x |")
    print("(the node keeps 60 Hz while the mean stays under 16.7 ms: a correction's step runs late by its "
          "own ms, the steps after it catch up)")
    return 0

"""Tracking variants side by side: full-length M3SE of tracked rollouts of a shipped
checkpoint (or -c another), split into the hidden and the seen half, for TrackingConfig overrides.

    PYTHONPATH=. python scripts/tracking_variants.py box_bath --split valid -n 3 \\
        none default: wide:support_spacings=12,coarse_spacings=6,iterations=8

A variant is NAME:key=value,... (TrackingConfig fields; "none" rolls out without
tracking). The camera is evaluate --observe's: 10 Hz, 30 % of the particles, 2 mm noise,
the far half (y above the frame-0 median) hidden unless --whole. Data: data_now/<domain>
(--data to change).
"""
from __future__ import annotations

import argparse
import dataclasses

import numpy as np

from tie_ros.core import metrics
from tie_ros.sim import checkpoint
from tie_ros.sim.rollout import timed_rollout
from tie_ros.sim.tracking import SyntheticCamera, TrackedSteps, Tracker, TrackingConfig
from tie_ros.tools.evaluate import load_sources


def parse_variant(spec: str) -> tuple[str, TrackingConfig | None]:
    name, _, pairs = spec.partition(":")
    if name == "none":
        return name, None
    fields = {f.name: f.type for f in dataclasses.fields(TrackingConfig)}
    values = {}
    for pair in filter(None, pairs.split(",")):
        key, _, value = pair.partition("=")
        if key not in fields:
            raise SystemExit(f"tracking_variants: {key!r} is not a TrackingConfig field ({', '.join(fields)})")
        values[key] = int(value) if fields[key] in (int, "int") else float(value)
    return name, TrackingConfig(**values)


def errors(ckpt, episode, config, whole: bool) -> tuple[float, float, float]:
    """(all, hidden half, seen half) M3SE (evaluate's: the mean over materials) of one
    rollout; a half is the particles on that side of the frame-0 median of y at each frame."""
    sim = ckpt.simulator(episode.container_walls, episode.gripper_shapes, checkpoint.RuntimeOptions())
    hook = None
    if config is not None:
        camera = SyntheticCamera(episode.positions.astype(np.float64), sim.material_index(episode), 6,
                                 occlude=not whole, seed=0)
        hook = TrackedSteps(sim, Tracker(config, ckpt.spacing), camera)
    positions, _, _ = timed_rollout(sim, episode, None, correct=hook)
    predicted = np.asarray(positions)[1:]   # as evaluate's score: frames after the first
    truth = episode.positions[1: len(predicted) + 1]
    squared = metrics.squared_error(predicted, truth)
    material = np.broadcast_to(episode.particle_material, squared.shape)
    hidden = truth[..., 1] > np.median(episode.positions[0][:, 1])   # in the camera's hidden half-space now
    return tuple(float(np.mean([squared[part & (material == k)].mean() for k in np.unique(material[part])]))
                 for part in (np.ones_like(hidden), hidden, ~hidden))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("domain")
    parser.add_argument("variants", nargs="+", help="NAME:key=value,... or none")
    parser.add_argument("--split", default="valid")
    parser.add_argument("-n", type=int, default=3, help="episodes (the split's first n)")
    parser.add_argument("--whole", action="store_true", help="observe the whole scene")
    parser.add_argument("--data", default="data_now")
    parser.add_argument("-c", "--checkpoint", help="checkpoint name or .pt path (default: the shipped <domain>_tie_plus)")
    args = parser.parse_args()
    variants = [parse_variant(v) for v in args.variants]
    ckpt = checkpoint.Checkpoint.load(checkpoint.resolve(args.checkpoint or f"{args.domain}_tie_plus"))
    sources, _ = load_sources([f"{args.data}/{args.domain}"], args.split)
    table = {name: [errors(ckpt, s.episode, config, args.whole) for s in sources[: args.n]]
             for name, config in variants}
    print(f"{args.domain}, {args.split} episodes 1-{args.n}, {'whole view' if args.whole else 'far half hidden'}")
    for name, rows in table.items():
        every, hidden, seen = np.mean(rows, axis=0)
        print(f"{name:24s} M3SE {every:.6f}   hidden half {hidden:.6f}   seen half {seen:.6f}")


if __name__ == "__main__":
    main()

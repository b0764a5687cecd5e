"""Where a tracked rollout's error sits: per frame, the hidden and the seen half, the
error that no relabelling of the particles removes, the mean offset and how densely the
predicted and the true water pack.

    PYTHONPATH=. python scripts/tracking_diagnosis.py fluid_shake --split valid --episode 0

The shipped checkpoint of the domain, evaluate --observe's camera (10 Hz, 30 % of the
particles, 2 mm noise, the far half hidden), the default TrackingConfig.
"""
from __future__ import annotations

import argparse

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree

from tie_ros.sim import checkpoint
from tie_ros.sim.rollout import timed_rollout
from tie_ros.sim.tracking import SyntheticCamera, TrackedSteps, Tracker, TrackingConfig
from tie_ros.tools.evaluate import load_sources


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("domain")
    parser.add_argument("--split", default="valid")
    parser.add_argument("--episode", type=int, default=0, help="index in the split")
    parser.add_argument("--data", default="data_now")
    args = parser.parse_args()
    ckpt = checkpoint.Checkpoint.load(checkpoint.resolve(f"{args.domain}_tie_plus"))
    sources, _ = load_sources([f"{args.data}/{args.domain}"], args.split)
    episode = sources[args.episode].episode
    sim = ckpt.simulator(episode.container_walls, episode.gripper_shapes, checkpoint.RuntimeOptions())
    camera = SyntheticCamera(episode.positions.astype(np.float64), sim.material_index(episode), 6, seed=0)
    positions, _, _ = timed_rollout(sim, episode, None, correct=TrackedSteps(sim, Tracker(TrackingConfig(),
                                                                                          ckpt.spacing), camera))
    predicted = np.asarray(positions)
    truth = episode.positions[: len(predicted)]
    hidden = truth[..., 1] > camera.hidden_above_y
    squared = ((predicted - truth) ** 2).sum(-1)
    print(f"{args.domain} {args.split} episode {args.episode}: M3SE {squared.mean():.3g} "
          f"(hidden half {squared[hidden].mean():.3g}, seen half {squared[~hidden].mean():.3g}); "
          f"lengths in model spacings ({ckpt.spacing} m), offsets in mm")
    print("frame | M3SE hidden / seen | best relabelling | mean offset seen (x y z) | hidden | "
          "nearest-neighbour distance predicted / true")
    spacing = ckpt.spacing
    for f in range(30, len(predicted), 30):
        p, q, h = predicted[f], truth[f], hidden[f]
        cost = ((p[:, None] - q[None]) ** 2).sum(-1)
        rows, cols = linear_sum_assignment(cost)
        offset = 1000 * (p - q)
        near = [cKDTree(x).query(x, k=2)[0][:, 1].mean() / spacing for x in (p, q)]
        print(f"{f:5d} | {squared[f][h].mean():.2e} / {squared[f][~h].mean():.2e} | {cost[rows, cols].mean():.2e} "
              f"(index-matched {squared[f].mean():.2e}) | {np.round(offset[~h].mean(0), 1)} | "
              f"{np.round(offset[h].mean(0), 1)} | {near[0]:.3f} / {near[1]:.3f}")


if __name__ == "__main__":
    main()

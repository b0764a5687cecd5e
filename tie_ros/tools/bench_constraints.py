"""What the physical constraints cost a model step, side by side in one run.

    python -m tie_ros.tools.bench_constraints [--domains rice_grip,box_bath] [--repeats 3]

For each shipped checkpoint on its bundled bag: one model step from every true state of
the episode with constraints none and with project, the two alternating call by call on
the same state (this VM's speed drifts within minutes, and rollouts with and without
constraints visit other states), median ms per step of each and their ratio; and, per
step, the projection and the boundary features alone.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]


def rollout_step_ms(sim, episode) -> list[float]:
    # torch and the models (rollout, checkpoint) only when measuring: `benchmark constraints --help` stays fast
    from tie_ros.sim.rollout import rollout
    times, last = [], [time.perf_counter()]

    def tick(_k):
        now = time.perf_counter()
        times.append(1000 * (now - last[0]))
        last[0] = now
    last[0] = time.perf_counter()
    rollout(sim, episode, on_step=tick)
    return times


def stage_us(fn, repeats: int = 200) -> float:
    fn()
    times = []
    for _ in range(repeats):
        began = time.perf_counter()
        fn()
        times.append(time.perf_counter() - began)
    return 1e6 * float(np.median(times))


def measure(domain: str, repeats: int, precision: str) -> dict:
    # see rollout_step_ms
    from tie_ros.data.bags import read_episode
    from tie_ros.sim.checkpoint import Checkpoint, RuntimeOptions
    ckpt = Checkpoint.load(f"{domain}_tie_plus")
    episode, _ = read_episode(REPO / "bags" / domain)
    sims = {c: ckpt.simulator(episode.container_walls, episode.gripper_shapes, RuntimeOptions(precision=precision),
                              constraints=c) for c in ("none", "project")}
    rollout_step_ms(sims["project"], episode)          # warm-up: kernels, GEMM shapes
    steps = {c: [] for c in sims}
    for c, sim in sims.items():
        sim.set_rest_shapes(sim.initial_state(episode, 0))
    for _ in range(repeats):   # the same true states through both, call by call
        for t in range(episode.num_frames - 1):
            state = sims["none"].initial_state(episode, t)
            for c, sim in sims.items():
                began = time.perf_counter()
                sim.step(state, episode.container_poses[t + 1], episode.gripper_poses[t + 1])
                steps[c].append(1000 * (time.perf_counter() - began))
    sim = sims["project"]
    state = sim.initial_state(episode, 10)
    rigid = [k for k, kind in enumerate(sim.material_kinds) if kind == "rigid"]
    solids = sim.geometry.solids
    project = stage_us(lambda: solids.project(state.positions, state.material, rigid, episode.container_poses[11],
                                              episode.gripper_poses[11]))
    features = stage_us(lambda: solids.boundary_features(state.positions, state.container_pose,
                                                         state.gripper_poses, sim.radius))
    none, proj = (float(np.median(steps[c])) for c in ("none", "project"))
    return {"domain": domain, "particles": episode.num_particles, "none_ms": none, "project_ms": proj,
            "ratio": proj / none, "projection_us": project, "features_us": features}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="bench_constraints", description=__doc__.split("\n\n")[0])
    parser.add_argument("--domains", default="rice_grip,fluid_fall,fluid_shake,box_bath")
    parser.add_argument("--repeats", type=int, default=3, help="passes over the episode's true states")
    parser.add_argument("--precision", default="fp32", choices=("auto", "fp32", "bf16"))
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    import torch   # after parsing: see rollout_step_ms
    torch.set_num_threads(args.threads)
    print(f"model step with constraints none vs project, shipped checkpoints on the bundled bags, "
          f"{args.precision}, {args.threads} thread(s), {args.repeats} passes over every true state, interleaved call by call")
    print(f"{'domain':12s} {'particles':>9s} {'none ms':>8s} {'project ms':>10s} {'ratio':>6s} "
          f"{'projection us':>13s} {'features us':>11s}")
    for domain in args.domains.split(","):
        r = measure(domain, args.repeats, args.precision)
        print(f"{r['domain']:12s} {r['particles']:9d} {r['none_ms']:8.2f} {r['project_ms']:10.2f} "
              f"{r['ratio']:6.3f} {r['projection_us']:13.0f} {r['features_us']:11.0f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

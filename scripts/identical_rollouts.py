"""Bit-identity check for refactors: roll every shipped checkpoint 30 steps on its
bundled sample scene and hash the predicted float arrays.

    .venv/bin/python scripts/identical_rollouts.py                 # print the hashes
    .venv/bin/python scripts/identical_rollouts.py --write FILE    # store them (before a change)
    .venv/bin/python scripts/identical_rollouts.py --check FILE    # compare (after it); exit 1 on a difference

The hash covers dtype, shape and raw bytes of the positions and velocities that
rollout.rollout returns, so any change in a single bit shows. Runs on one torch
thread in fp32 (--precision bf16: the bfloat16 GEMM path), so the numbers do not
depend on the thread count or on what `auto` would pick on this CPU.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import re
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing
from tie_ros.sim.checkpoint import Checkpoint, RuntimeOptions, shipped_names  # noqa: E402
from tie_ros.sim.rollout import rollout  # noqa: E402
from tie_ros.runtime.twin_build import episode_for_scene  # noqa: E402

STEPS = 30


def array_digest(array: np.ndarray) -> str:
    array = np.ascontiguousarray(array)
    digest = hashlib.sha256(f"{array.dtype.str}{array.shape}".encode())
    digest.update(array.tobytes())
    return digest.hexdigest()


def scene_of(ckpt: Checkpoint) -> str:
    """The shipped bag a checkpoint comes with: its domain in snake case (RiceGrip -> rice_grip)."""
    return re.sub(r"(?<!^)(?=[A-Z])", "_", ckpt.domain).lower()


def hashes_for(name: str, precision: str) -> dict:
    ckpt = Checkpoint.load(name)
    scene = scene_of(ckpt)
    episode, label = episode_for_scene(scene)
    sim = ckpt.simulator(episode.container_walls, episode.gripper_shapes, RuntimeOptions(precision=precision))
    positions, velocities = rollout(sim, episode, steps=STEPS)
    return {"scene": Path(label).name, "steps": int(positions.shape[0] - 1),
            "positions": array_digest(positions), "velocities": array_digest(velocities)}


def collect(precision: str = "fp32") -> dict:
    torch.set_num_threads(1)
    return {name: hashes_for(name, precision) for name in shipped_names()}


def differences(before: dict, after: dict) -> list[str]:
    problems = []
    for name in sorted(set(before) | set(after)):
        if name not in after:
            problems.append(f"{name}: in the stored file, not shipped now")
        elif name not in before:
            problems.append(f"{name}: shipped now, not in the stored file")
        else:
            changed = [key for key in before[name] if before[name][key] != after[name].get(key)]
            if changed:
                problems.append(f"{name}: {', '.join(changed)} differ")
    return problems


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--write", metavar="FILE", help="store the hashes in FILE")
    mode.add_argument("--check", metavar="FILE", help="compare with the hashes stored in FILE")
    parser.add_argument("--precision", choices=("fp32", "bf16"), default="fp32", help="GEMM precision (default fp32)")
    args = parser.parse_args(argv)
    current = collect(args.precision)
    print(json.dumps(current, indent=2))
    if args.write:
        Path(args.write).parent.mkdir(parents=True, exist_ok=True)
        Path(args.write).write_text(json.dumps(current, indent=2) + "\n")
        print(f"wrote {args.write}")
    if args.check:
        problems = differences(json.loads(Path(args.check).read_text()), current)
        for line in problems:
            print(f"DIFFERS {line}", file=sys.stderr)
        if problems:
            return 1
        print(f"identical to {args.check}: {len(current)} checkpoint(s), {STEPS} steps each ({args.precision})")
    return 0


if __name__ == "__main__":
    sys.exit(main())

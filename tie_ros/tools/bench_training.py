"""benchmark training: training throughput (samples per second) on this machine's cores,
side by side in one run: one process at 1 thread and at 2 threads, two independent runs
at once (1 thread each), and one DDP run of 2 ranks (gloo, 1 thread each); and one thread
with a row of v per kinematic token, as training ran before it shared one row per distinct
wall or gripper motion (TIE.shared_rows).

    benchmark training [--steps 20] [--batch 4] [--bag bags/box_bath] [--config tie_plus_small.yaml]

A sample is one (scene, frame) pair; a step is `--batch` of them: forward, backward,
gradient clip, Adam, as `train` runs it (TIE+ small on the 1024-particle BoxBath bag by
default). Every case runs in fresh processes (their own thread settings), warms up for 3
steps, then times `--steps` steps. Each line's ratio is against one process at 1 thread;
the last line names the best way to use all the cores.
"""
from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
WARM_UP_STEPS = 3


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def worker(args) -> None:
    """One process of a case: times the steps and prints {"samples", "seconds"} as JSON."""
    # numpy, torch and the training stack only in the worker processes
    import numpy as np
    import torch

    from tie_ros.tools.bench_busy import BagTraining
    from tie_ros.tools.train_samples import batch_loss

    torch.set_num_threads(args.threads)
    if args.row_per_token:   # the training forward before kinematic rows were shared
        from tie_ros.models.tie import TIE
        TIE.share_kinematic_rows = False
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1:
        torch.distributed.init_process_group("gloo")
    data = BagTraining.from_files(args.config, args.bag)
    episode, model_config, stats, sampler = data.episode, data.model_config, data.stats, data.sampler
    torch.manual_seed(0)
    model = data.model()
    trained = model
    if world > 1:
        trained = torch.nn.parallel.DistributedDataParallel(model, find_unused_parameters=True)
    optimiser = torch.optim.Adam(model.parameters(), lr=1e-4)
    rng = np.random.default_rng(int(os.environ.get("RANK", "0")))

    def step() -> None:
        frames = rng.integers(0, len(sampler), size=args.batch)
        loss = batch_loss(trained, sampler, frames, stats, model_config, len(episode.materials), "cpu", rng)
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        optimiser.step()

    for _ in range(WARM_UP_STEPS):
        step()
    if world > 1:
        torch.distributed.barrier()
    start = time.perf_counter()
    for _ in range(args.steps):
        step()
    seconds = time.perf_counter() - start
    print(json.dumps({"samples": args.steps * args.batch, "seconds": seconds}), flush=True)
    if world > 1:
        torch.distributed.destroy_process_group()


def run_case(args, threads: int, processes: int, ddp: bool, row_per_token: bool = False) -> float:
    """Samples per second of `processes` workers started together (all of them counted)."""
    command = [sys.executable, "-m", "tie_ros.tools.bench_training", "--worker", "--threads", str(threads),
               "--steps", str(args.steps), "--batch", str(args.batch), "--bag", args.bag, "--config", args.config] \
        + (["--row-per-token"] if row_per_token else [])
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "PYTHONPATH": str(ROOT)}
    if ddp:
        env.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(_free_port()), WORLD_SIZE=str(processes))
    procs = [subprocess.Popen(command, env={**env, "RANK": str(rank)} if ddp else env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for rank in range(processes)]
    results = []
    for proc in procs:
        out, err = proc.communicate()
        if proc.returncode != 0:
            raise RuntimeError(f"worker failed ({proc.returncode}): {err.strip().splitlines()[-1:]}")
        results.append(json.loads(out.strip().splitlines()[-1]))
    return sum(r["samples"] for r in results) / max(r["seconds"] for r in results)


CASES = [  # label, threads per process, processes, DDP, a row of v per kinematic token (as before)
    ("one process, 1 thread", 1, 1, False, False),
    ("1 thread, a row per kinematic token", 1, 1, False, True),
    ("one process, 2 threads", 2, 1, False, False),
    ("two runs at once, 1 thread each", 1, 2, False, False),
    ("DDP, 2 ranks of 1 thread", 1, 2, True, False),
]


def main(argv=None) -> int:
    # checkpoint loads torch: the parent process only starts the workers, so it waits until here
    from tie_ros.sim.checkpoint import cpu_model
    ap = argparse.ArgumentParser(prog="benchmark training", description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=20, help="timed steps per process (default 20)")
    ap.add_argument("--batch", type=int, default=4, help="scenes per step and process (default 4, as train)")
    ap.add_argument("--bag", default=str(ROOT / "bags" / "box_bath"), help="bag the samples come from")
    ap.add_argument("--config", default=str(ROOT / "config" / "models" / "tie_plus_small.yaml"))
    ap.add_argument("--threads", type=int, default=1, help=argparse.SUPPRESS)
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--row-per-token", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if min(args.steps, args.batch, args.threads) < 1:
        ap.error("--steps and --batch must be at least 1")
    for path, what in ((args.bag, "--bag"), (args.config, "--config")):
        if not Path(path).exists():
            ap.error(f"{what} {path}: no such file or folder")
    if args.worker:
        worker(args)
        return 0
    load = os.getloadavg()[0]
    print(f"{cpu_model()}, {os.cpu_count()} CPUs, load average {load:.2f} before; {Path(args.config).stem} on "
          f"{Path(args.bag).name}, batch {args.batch}, {args.steps} timed steps per process")
    print(f"{'case':<34} {'samples/s':>10} {'vs 1 thread':>12}")
    rates = {}
    for label, threads, processes, ddp, row_per_token in CASES:
        try:
            rates[label] = run_case(args, threads, processes, ddp, row_per_token)
        except RuntimeError as err:
            print(f"{label:<34} failed: {err}")
            continue
        base = rates.get(CASES[0][0])
        print(f"{label:<34} {rates[label]:10.2f} {rates[label] / base:11.2f}x" if base else f"{label:<34} failed")
    both = {k: v for k, v in rates.items() if k not in (CASES[0][0], CASES[1][0])}
    if both:
        best = max(both, key=both.get)
        print(f"best use of the cores: {best} ({both[best]:.2f} samples/s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

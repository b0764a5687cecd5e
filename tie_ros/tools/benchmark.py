"""benchmark: speed and memory numbers, printed side by side in one run.

    benchmark models    ms/step of TIE+, TIE, Transformer, GNS and the dense-mask reference
                        on a 1024-particle BoxBath-like scene; peak memory at 1k/4k/16k
    benchmark scaling   cost vs interactions (paper Fig. 3): training ms/iter at batch 1 and 4 and
                        inference ms/step at 1k..16k particles, TIE+ vs GNS vs the dense reference;
                        writes docs/cost_vs_interactions.{png,csv} (options: benchmark scaling --help)
    benchmark precision fp32 vs bf16 GEMMs for the shipped checkpoints: rollout error and ms/step
                        (options: benchmark precision --help; --out docs/precision.md)
    benchmark node      the predictor process over DDS: pose->cloud latency, achieved rate,
                        step time at 250/1000/4000 particles, and a 100-step preview (beside
                        the same rollout in the benchmark process with no node running)
    benchmark constraints  model step with the physical constraints none vs project on the same
                        states, shipped checkpoints on the bundled bags, and the projection and
                        boundary-feature stages alone (options: benchmark constraints --help)
    benchmark busy      rollout (shipped rice_grip) and training step (TIE+ small, BoxBath) idle
                        vs with one core kept busy by a niced background process, at 1 torch
                        thread and at torch's default: the busy/idle ratios side by side
                        (options: benchmark busy --help)
    benchmark training  training throughput (samples/s, TIE+ small, 1024-particle BoxBath): one process
                        at 1 and 2 threads, two runs at once, DDP over 2 ranks (options: benchmark training --help)
    benchmark tracking  the live twin (shipped BoxBath, 1024 particles) plain vs with a synthetic
                        10 Hz observation: ms/step, correction ms, the rate that leaves, the ratio
                        (options: benchmark tracking --help)

Threads: every subcommand sets torch's (and so its BLAS's) threads itself, --threads where
it has the option; 1 by default except `models` (2). One thread keeps its speed when
another process shares the CPU (see `benchmark busy`); more threads only pay on an idle
machine with cores to spare.

Timings depend on the machine and its load: compare numbers from one run only.
"""
from __future__ import annotations

import argparse
import importlib
import subprocess
import sys


# SCHED_IDLE, not just nice 19: the scheduler then places a waking task on this loop's
# CPU as on an idle one (a nice-19 loop kept a core to itself while the node and the
# preview worker shared the other: the worker got 70 % of a core during a preview)
KEEP_AWAKE = """import os
try:
    os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
except (AttributeError, OSError):
    os.nice(19)
while True:
    pass
"""


SUBTOOLS = {"models": "bench_models", "scaling": "bench_scaling", "precision": "bench_precision",
            "busy": "bench_busy", "constraints": "bench_constraints", "tracking": "bench_tracking",
            "training": "bench_training"}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="benchmark", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    sub = parser.add_subparsers(dest="what", required=True)
    sub.add_parser("models", help="model cost side by side (extra options: benchmark models -- --help)",
                   add_help=False)
    sub.add_parser("scaling", help="cost vs interactions, up to 16k particles (options: benchmark scaling --help)",
                   add_help=False)
    sub.add_parser("precision", help="fp32 vs bf16 for the shipped checkpoints (options: benchmark precision --help)",
                   add_help=False)
    sub.add_parser("constraints", help="model step with constraints none vs project, same states "
                                       "(options: benchmark constraints --help)", add_help=False)
    sub.add_parser("tracking", help="live twin ms/step plain vs with 10 Hz observations "
                                    "(options: benchmark tracking --help)", add_help=False)
    sub.add_parser("training", help="training samples/s: 1 vs 2 threads, two runs at once, DDP "
                                    "(options: benchmark training --help)", add_help=False)
    sub.add_parser("busy", help="idle vs one busy core, 1 thread vs torch's default (options: benchmark busy --help)",
                   add_help=False)
    node = sub.add_parser("node", help="predictor node end to end over DDS")
    node.add_argument("--checkpoint", default="rice_grip_tie_plus")
    node.add_argument("--sizes", default="250,1000,4000", help="particle counts, comma-separated")
    node.add_argument("--seconds", type=float, default=4.0, help="real-time streaming per size")
    node.add_argument("--preview-steps", type=int, default=100)
    node.add_argument("--previews", type=int, default=3, help="plans per size, one after the other")
    node.add_argument("--precision", default="auto", choices=("auto", "fp32", "bf16"))
    node.add_argument("--threads", type=int, default=1, help="the node's torch_threads")
    node.add_argument("--keep-awake", action="store_true",
                      help="run a lowest-priority (SCHED_IDLE) busy loop meanwhile: on a VM whose idle vCPUs halt (this one), "
                           "timer wake-ups otherwise take milliseconds and dominate latency and rate")
    args, rest = parser.parse_known_args(argv)
    if args.what in SUBTOOLS:   # each parses its own options
        return importlib.import_module(f"tie_ros.tools.{SUBTOOLS[args.what]}").main([a for a in rest if a != "--"]) or 0
    if rest:
        parser.error(f"unrecognised arguments: {' '.join(rest)}")
    if args.previews < 1:
        parser.error(f"--previews must be at least 1 (got {args.previews})")
    # bench_node loads torch, the models and rclpy: benchmark --help stays fast (the subtools load on dispatch too)
    from tie_ros.tools import bench_node
    print(f"predictor node, checkpoint {args.checkpoint}, {args.seconds:.0f} s of 60 Hz poses per size, "
          f"precision {args.precision}, {args.threads} torch thread(s):")
    spinner = None
    if args.keep_awake:
        spinner = subprocess.Popen([sys.executable, "-c", KEEP_AWAKE])
        print("keep-awake: a SCHED_IDLE busy loop runs during the measurement")
    try:
        bench_node.run([int(s) for s in args.sizes.split(",")], args.checkpoint, seconds=args.seconds,
                       preview_steps=args.preview_steps, previews=args.previews,
                       params={"precision": args.precision, "torch_threads": args.threads})
    finally:
        if spinner is not None:
            spinner.kill()
    return 0


if __name__ == "__main__":
    sys.exit(main())

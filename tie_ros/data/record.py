"""record_scenes: run teacher scenes (newton MPM) and write one rosbag2 MCAP bag per
episode. Episode i of a run with --seed S uses seed S + i, so any single episode can
be re-recorded on its own and comes out byte-identical."""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from tqdm import tqdm


def parse_args(argv):
    parser = argparse.ArgumentParser(
        prog="record_scenes",
        description="Simulate teacher scenes and record each episode as a rosbag2 MCAP bag.")
    parser.add_argument("scenes", nargs="+",
                        help="scene names (fluid_shake, rice_grip, ...) or paths to config/scenes/*.yaml")
    parser.add_argument("-o", "--output", required=True, type=Path, help="folder that receives one bag per episode")
    parser.add_argument("-n", "--episodes", type=int, default=1, help="episodes per scene (default 1)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the first episode (default 0)")
    parser.add_argument("--frames", type=int, default=None, help="frames per episode (default: the scene's)")
    parser.add_argument("--overwrite", action="store_true", help="replace bags that already exist")
    parser.add_argument("--threads", type=int, default=1,
                        help="OpenMP/BLAS/numba/torch threads of this process (default 1: record_datasets.sh runs "
                             "one process per core, and a second thread only waits for a busy core)")
    return parser.parse_args(argv)


def limit_threads(threads: int) -> None:
    """Set before the simulator's libraries load (environment), and on those already loaded."""
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = str(threads)
    if "numba" not in sys.modules:
        os.environ["NUMBA_NUM_THREADS"] = str(threads)
    else:
        numba = sys.modules["numba"]
        numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(threads)


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.episodes < 1 or (args.frames is not None and args.frames < 2) or args.threads < 1:
        print("record_scenes: --episodes and --threads must be >= 1 and --frames >= 2", file=sys.stderr)
        return 2
    limit_threads(args.threads)
    # after limit_threads: these load numpy (and with it OpenBLAS), which read the thread
    # variables once, when they load; record_scenes --help stays fast too
    from tie_ros.data import scenes
    from tie_ros.data.bags import BagError, write_episode_bag
    from tie_ros.core.configs import ConfigError

    try:
        configs = [(Path(name).stem, scenes.load_scene(name)) for name in args.scenes]
    except (ConfigError, FileNotFoundError) as err:
        print(f"record_scenes: {err}", file=sys.stderr)
        return 2
    args.output.mkdir(parents=True, exist_ok=True)
    timings = []
    for scene_name, cfg in configs:
        frames = args.frames or cfg.num_frames
        for i in range(args.episodes):
            seed = args.seed + i
            bag = args.output / f"{scene_name}_{seed:05d}"
            if bag.exists() and not args.overwrite:
                print(f"record_scenes: {bag} exists, skipped (use --overwrite to replace it)", file=sys.stderr)
                continue
            bar = tqdm(total=frames, desc=f"{scene_name} seed {seed}", unit="frame", leave=False)
            start = time.perf_counter()
            episode = scenes.simulate(cfg, seed=seed, num_frames=frames, progress=lambda _k: bar.update(1))
            bar.close()
            try:
                write_episode_bag(episode, bag, overwrite=args.overwrite)
            except BagError as err:
                print(f"record_scenes: {err}", file=sys.stderr)
                return 1
            seconds = time.perf_counter() - start
            timings.append((bag.name, episode.num_particles, episode.num_frames, seconds))
    for name, particles, frames, seconds in timings:
        print(f"{name}: {particles} particles, {frames} frames, {seconds:.1f} s "
              f"({1000 * seconds / frames:.0f} ms/frame)")
    if timings:
        total = sum(t[3] for t in timings)
        print(f"recorded {len(timings)} episode(s) in {total:.1f} s, {total / len(timings):.1f} s per episode")
    return 0


if __name__ == "__main__":
    sys.exit(main())

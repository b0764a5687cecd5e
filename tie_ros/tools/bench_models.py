"""Cost benchmark of the models on a synthetic BoxBath-like scene (CPU).

    .venv/bin/python -m tie_ros.tools.bench_models [--threads 2] [--radius-factor 2.0] [--repeats 20]

A block of particles on a jittered grid (spacing s; a 4x4x4 "rigid cube" material
inside, the rest "fluid"), in a box container whose walls are sampled at spacing s
(kinematic tokens; only those within R of a particle enter). Prints ms/step
(median after warm-up, forward only, torch.inference_mode), the minimum, the process
CPU time, and the peak RSS of one forward in a fresh process at 1k/4k/16k particles.
On a shared CPU, --threads 1 gives the steadiest numbers (two OpenMP threads spin
when the other core is busy).
"""
from __future__ import annotations

import argparse
import gc
import resource
import statistics
import subprocess
import sys
import threading
import time

import numpy as np
import torch

from tie_ros.core.kinematics import sample_box_surface
from tie_ros.models import ModelConfig, SceneInput, build_model, count_parameters, kernels, make_batch
from tie_ros.core.neighbours import radius_graph

S = 0.05
MATERIALS = ["fluid", "cube"]
STATS = {"velocity_mean": [0.0] * 3, "velocity_std": [0.3] * 3,
         "acceleration_mean": [0.0] * 3, "acceleration_std": [0.01] * 3,
         "position_mean": [0.3] * 3, "position_std": [0.2] * 3}


def boxbath_scene(n: int = 1024, seed: int = 0) -> SceneInput:
    rng = np.random.default_rng(seed)
    nz = max(4, round((n / 2) ** (1 / 3)))
    nxy = int(np.ceil(np.sqrt(n / nz)))
    g = np.stack(np.meshgrid(np.arange(nxy), np.arange(nxy), np.arange(nz), indexing="ij"), -1).reshape(-1, 3)[:n]
    p = (g + 0.5) * S + rng.normal(0, 0.05 * S, g.shape)
    mat = np.zeros(n, dtype=np.int64)
    mat[np.all((g >= 2) & (g < 6), axis=1)] = 1           # a 4x4x4 cube
    vh = rng.normal(0, 0.1, (3, n, 3))
    ext = np.array([nxy, nxy, nz]) * S
    half = ext / 2
    kin = []
    for ax in range(3):
        for side in (0, 1) if ax < 2 else (0,):
            h = half.copy()
            h[ax] = 0.0
            c = half.copy()
            c[ax] = -0.5 * S if side == 0 else ext[ax] + 0.5 * S
            kin.append(sample_box_surface(h, S) + c)
    kp = np.concatenate(kin)
    return SceneInput(p, vh, mat, kp, np.zeros_like(kp))


def timeit(fn, repeats: int, warmup: int = 3) -> float:
    """Median wall ms; also stores median process-CPU ms in timeit.cpu (all threads)."""
    for _ in range(warmup):
        fn()
    ts, cs = [], []
    for _ in range(repeats):
        c = time.process_time()
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
        cs.append(time.process_time() - c)
    timeit.cpu = statistics.median(cs) * 1e3
    timeit.min = min(ts) * 1e3
    return statistics.median(ts) * 1e3


def _peak_child(name: str, n: int, radius: float, threads: int) -> None:
    """Child process: peak RSS growth (MiB) of one forward, printed as 'PEAK <mib> <ms>'."""
    torch.set_num_threads(threads)
    cfg = configs(radius)[name.removesuffix(" bf16")]
    torch.manual_seed(0)
    model = build_model(cfg, MATERIALS, bf16=name.endswith(" bf16")).eval()
    bb = make_batch([boxbath_scene(n)], cfg, STATS, len(MATERIALS))

    def rss() -> int:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * resource.getpagesize()

    gc.collect()
    base = rss()
    peak = [base]
    done = threading.Event()

    def sample():
        while not done.is_set():
            peak[0] = max(peak[0], rss())
            time.sleep(0.0005)

    th = threading.Thread(target=sample, daemon=True)
    th.start()
    with torch.inference_mode():
        t = time.perf_counter()
        model(bb)
        t = (time.perf_counter() - t) * 1e3
    done.set()
    th.join()
    print(f"PEAK {(max(peak[0], rss()) - base) / 2 ** 20:.1f} {t:.1f}")


def configs(radius: float) -> dict[str, ModelConfig]:
    """Every model at paper size (hidden 128, 4 blocks / 4 GNS steps), float32 GEMMs;
    main() also times each with bf16=True."""
    return {
        "TIE+ (D)": ModelConfig(radius=radius),
        "TIE (C)": ModelConfig(radius=radius, abstract_particles=False),
        "Implicit (B)": ModelConfig(radius=radius, attention="implicit", abstract_particles=False),
        "Transformer (A)": ModelConfig(radius=radius, attention="transformer", abstract_particles=False),
        "TIE+ paper mode": ModelConfig.paper(radius=radius),
        "GNS-4-128": ModelConfig(kind="gns", radius=radius),
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--radius-factor", type=float, default=2.0, help="R / particle spacing")
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--particles", type=int, default=1024)
    ap.add_argument("--memory-sizes", default="1024,4096,16384")
    ap.add_argument("--no-dense", action="store_true")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    radius = args.radius_factor * S
    sc = boxbath_scene(args.particles)
    cfgs = configs(radius)
    b = make_batch([sc], cfgs["TIE+ (D)"], STATS, len(MATERIALS))
    N = len(sc.positions)
    K = int((b.token_kind == 1).sum())
    deg = torch.bincount(b.receivers[b.receivers < N], minlength=N).float()
    print(f"scene: {N} particles, {K} kinematic tokens within R, 2 abstract; R = {args.radius_factor} s; "
          f"{len(b.receivers)} edges; in-degree of particles mean {deg.mean():.1f} "
          f"(min {deg.min():.0f}, max {deg.max():.0f}, incl. self, kinematic and abstract); "
          f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    print(f"inference kernels: {'numba (fused)' if kernels.available() else 'torch ops only'}")
    t_nb = timeit(lambda: radius_graph(sc.positions, radius), args.repeats)
    t_mb = timeit(lambda: make_batch([sc], cfgs["TIE+ (D)"], STATS, len(MATERIALS)), args.repeats)
    print(f"per step outside the model: neighbour search (cell grid) {t_nb:.2f} ms, make_batch {t_mb:.2f} ms (incl. it)")
    print(f"\n{'model':34s} {'params':>9s} {'fp32 ms':>9s} {'(min)':>8s} {'bf16 ms':>9s} {'(min)':>8s}   "
          "(median and min wall time of one forward, torch.inference_mode)")
    times = {}
    with torch.inference_mode():
        for name, cfg in cfgs.items():
            torch.manual_seed(0)
            model = build_model(cfg, MATERIALS).eval()
            bb = make_batch([sc], cfg, STATS, len(MATERIALS))
            cells = []
            for bf16 in (False, True):
                m = build_model(cfg, MATERIALS, bf16=bf16).eval()
                m.load_state_dict(model.state_dict())
                times[name, bf16] = timeit(lambda: m(bb), args.repeats)
                cells.append(f"{times[name, bf16]:9.2f} {timeit.min:8.2f}")
            print(f"{name:34s} {count_parameters(model):9d} " + " ".join(cells), flush=True)
        if not args.no_dense:
            torch.manual_seed(0)
            model = build_model(cfgs["TIE+ (D)"], MATERIALS).eval()
            times["dense"] = timeit(lambda: model(b, dense=True), max(3, args.repeats // 5), warmup=1)
            print(f"{'TIE+ dense N x N mask (reference)':34s} {count_parameters(model):9d} {times['dense']:9.2f} "
                  f"{timeit.min:8.2f}")
    g, t = "GNS-4-128", "TIE+ (D)"
    print(f"\nGNS / TIE+: fp32 {times[g, False] / times[t, False]:.2f}x, bf16 {times[g, True] / times[t, True]:.2f}x, "
          f"GNS at its fastest / TIE+ at its fastest "
          f"{min(times[g, False], times[g, True]) / min(times[t, False], times[t, True]):.2f}x")
    print(f"TIE+ at 1024 particles: {min(times[t, False], times[t, True]):.1f} ms/step (target <= 17 ms)")
    if "dense" in times:
        print(f"dense reference / TIE+ fp32 = {times['dense'] / times[t, False]:.1f}x")
    # memory scaling: one fresh process per cell; RSS sampled every 0.5 ms during one forward
    sizes = [int(x) for x in args.memory_sizes.split(",") if x]
    print(f"\n{'peak RSS above pre-forward level (MiB)':44s}" + "".join(f"{n:>10d}" for n in sizes))
    for name in ("TIE+ (D)", "TIE+ (D) bf16", "GNS-4-128"):
        cells, tcells = [], []
        for n in sizes:
            code = (f"from tie_ros.tools.bench_models import _peak_child; "
                    f"_peak_child({name!r}, {n}, {radius!r}, {args.threads})")
            out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
            line = [ln for ln in out.stdout.splitlines() if ln.startswith("PEAK")]
            mib, ms = line[0].split()[1:] if line else ("err", "err")
            cells.append(f"{mib:>10s}")
            tcells.append(f"{ms:>10s}")
        print(f"{name:44s}" + "".join(cells))
        print(f"{'  (ms, first forward in that process)':44s}" + "".join(tcells))


if __name__ == "__main__":
    main()

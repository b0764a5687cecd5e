"""Cost benchmark of the models on a synthetic BoxBath-like scene (CPU).

    .venv/bin/python -m tie_ros.bench_models [--threads 2] [--radius-factor 2.0] [--repeats 20]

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
import time

import numpy as np
import torch

from tie_ros.kinematics import sample_box_surface
from tie_ros.models import ModelConfig, SceneInput, build_model, count_parameters, make_batch
from tie_ros.neighbours import radius_graph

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
    cfg = configs(radius)[name]
    torch.manual_seed(0)
    model = build_model(cfg, MATERIALS).eval()
    bb = make_batch([boxbath_scene(n)], cfg, STATS, len(MATERIALS))
    import threading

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
    return {
        "TIE+ (D) fp32": ModelConfig(radius=radius),
        "TIE+ (D) bf16": ModelConfig(radius=radius, bf16=True),
        "TIE (C)": ModelConfig(radius=radius, abstract_particles=False),
        "Implicit (B)": ModelConfig(radius=radius, attention="implicit", abstract_particles=False),
        "Transformer (A)": ModelConfig(radius=radius, attention="transformer", abstract_particles=False),
        "TIE+ paper mode": ModelConfig.paper(radius=radius),
        "GNS-4-128 fp32": ModelConfig(kind="gns", radius=radius),
        "GNS-4-128 bf16": ModelConfig(kind="gns", radius=radius, bf16=True),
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
    b = make_batch([sc], cfgs["TIE+ (D) fp32"], STATS, len(MATERIALS))
    N = len(sc.positions)
    K = int((b.token_kind == 1).sum())
    deg = torch.bincount(b.receivers[b.receivers < N], minlength=N).float()
    print(f"scene: {N} particles, {K} kinematic tokens within R, 2 abstract; R = {args.radius_factor} s; "
          f"{len(b.receivers)} edges; in-degree of particles mean {deg.mean():.1f} "
          f"(min {deg.min():.0f}, max {deg.max():.0f}, incl. self, kinematic and abstract); "
          f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    rows = []
    t_nb = timeit(lambda: radius_graph(sc.positions, radius), args.repeats)
    rows.append(("neighbour search (cKDTree)", "-", t_nb, timeit.cpu, timeit.min))
    t_mb = timeit(lambda: make_batch([sc], cfgs["TIE+ (D) fp32"], STATS, len(MATERIALS)), args.repeats)
    rows.append(("make_batch (graph+tokens)", "-", t_mb, timeit.cpu, timeit.min))
    times = {}
    with torch.inference_mode():
        for name, cfg in cfgs.items():
            torch.manual_seed(0)
            model = build_model(cfg, MATERIALS).eval()
            bb = make_batch([sc], cfg, STATS, len(MATERIALS))
            times[name] = timeit(lambda: model(bb), args.repeats)
            rows.append((name, count_parameters(model), times[name], timeit.cpu, timeit.min))
        if not args.no_dense:
            torch.manual_seed(0)
            model = build_model(cfgs["TIE+ (D) fp32"], MATERIALS).eval()
            times["dense"] = timeit(lambda: model(b, dense=True), max(3, args.repeats // 5), warmup=1)
            rows.append(("TIE+ dense N x N mask (reference)", count_parameters(model), times["dense"],
                         timeit.cpu, timeit.min))
    print(f"\n{'model':36s} {'params':>9s} {'ms/step':>9s} {'min ms':>9s} {'cpu ms':>9s}   "
          "(median wall, min wall, median process CPU time over all threads)")
    for name, n, t, c, mn in rows:
        print(f"{name:36s} {str(n):>9s} {t:9.2f} {mn:9.2f} {c:9.2f}")
    print(f"\nGNS fp32 / TIE+ fp32 = {times['GNS-4-128 fp32'] / times['TIE+ (D) fp32']:.2f}x   "
          f"GNS fp32 / TIE+ bf16 = {times['GNS-4-128 fp32'] / times['TIE+ (D) bf16']:.2f}x   "
          f"GNS bf16 / TIE+ bf16 = {times['GNS-4-128 bf16'] / times['TIE+ (D) bf16']:.2f}x")
    if "dense" in times:
        print(f"dense reference / TIE+ fp32 = {times['dense'] / times['TIE+ (D) fp32']:.1f}x")
    # memory scaling: one fresh process per cell; RSS sampled every 0.5 ms during one forward
    import subprocess
    import sys
    sizes = [int(x) for x in args.memory_sizes.split(",") if x]
    print(f"\n{'peak RSS above pre-forward level (MiB)':44s}" + "".join(f"{n:>10d}" for n in sizes))
    for name in ("TIE+ (D) fp32", "TIE+ (D) bf16", "GNS-4-128 fp32"):
        cells, tcells = [], []
        for n in sizes:
            code = (f"from tie_ros.bench_models import _peak_child; "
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

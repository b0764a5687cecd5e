"""Cost vs interactions (the paper's Fig. 3 on our code): training ms/iter at batch 1
and batch 4 and inference ms/step as the number of interactions grows.

    benchmark scaling [--sizes 1024,2048,4096,8192,16384] [--out docs] [--threads 1]
    .venv/bin/python -m tie_ros.tools.bench_scaling --sizes 256,512 --out /tmp/scaling   (tiny)

Scene: bench_models' synthetic BoxBath-like block (spacing s, R = --radius-factor x s,
box walls as kinematic tokens) at each particle count; "interactions" = the edges of
one scene's radius graph (dynamic <- dynamic incl. self loops, dynamic <- kinematic,
abstract <-> particles), the same for every model at a size. Models, with the widths
of `benchmark models` (ModelConfig defaults): TIE+ (sparse implicit-edge attention),
GNS (edge MLPs, the baseline), and the TIE+ weights run in the authors' dense N x N
masked formulation (reference; it scores all M^2 token pairs).

Measures: "inference ms/step" (one scene, torch.inference_mode), "training ms/iter,
batch 1" and "training ms/iter, batch 4" (forward, MSE loss, backward, Adam step;
batch 4 = four different scenes of that size concatenated; the dense reference
accumulates them one scene at a time, as batched B x N x N masks would). Each cell: one warm-up
call, then the median of up to --repeats calls; its peak RSS growth is sampled every
0.5 ms by a thread. A model stops growing in a measure once the next size is predicted
(from the measured cell, linearly in tokens for sparse models, quadratically for the
dense reference, and for the dense reference also from the size of its score tensors)
to need more than --memory-limit-gb or a call longer than --time-limit; those cells are
recorded as ms = None with the reason ("stopped: ..."), as is a cell that raises an
out-of-memory error. Writes <out>/cost_vs_interactions.csv and .png.
"""
from __future__ import annotations

import argparse
import csv
import datetime
import gc
import json
import resource
import statistics
import sys
import threading
import time
from pathlib import Path

import torch

from tie_ros.models import ModelConfig, build_model, count_parameters, make_batch
from tie_ros.tools import charts
from tie_ros.tools.bench_models import MATERIALS, S, STATS, boxbath_scene

MEASURES = ("inference ms/step", "training ms/iter, batch 1", "training ms/iter, batch 4")
DENSE = "TIE+ dense N x N (reference)"


def model_specs(radius: float) -> dict[str, tuple[ModelConfig, bool]]:
    """name -> (config, dense)."""
    tie = ModelConfig(radius=radius)
    return {"TIE+": (tie, False), "GNS": (ModelConfig(kind="gns", radius=radius), False), DENSE: (tie, True)}


def _rss() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize()


class PeakRSS:
    """Peak resident-set growth (bytes) over a block, sampled by a thread."""

    def __enter__(self):
        gc.collect()
        self.base = _rss()
        self.peak = self.base
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._sample, daemon=True)
        self._thread.start()
        return self

    def _sample(self):
        while not self._done.is_set():
            self.peak = max(self.peak, _rss())
            time.sleep(0.0005)

    def __exit__(self, *exc):
        self._done.set()
        self._thread.join()
        self.peak = max(self.peak, _rss())
        self.growth = self.peak - self.base
        return False


def dense_estimate_bytes(cfg: ModelConfig, tokens: int, training: bool) -> float:
    """Rough lower bound on the dense reference's memory for one scene of `tokens` tokens:
    (heads, M, M) float32 score tensors, about 8 live at once in a block; autograd keeps
    about 10 per block for the backward pass."""
    per = 4.0 * cfg.heads * tokens ** 2
    return per * (8 + (10 * cfg.blocks if training else 0))


def measure_cell(model, batch, dense: bool, training: bool, repeats: int, time_limit: float):
    """(median ms, min ms, peak MiB, calls) of one model call (inference) or training iteration.
    `batch` is a StepBatch, or for the dense reference a list of one-scene batches (the
    authors' batched B x N x N masks: scenes never attend across each other, so the
    iteration accumulates one forward/backward per scene, then steps once)."""
    optimiser = torch.optim.Adam(model.parameters(), lr=1e-4) if training else None
    parts = batch if isinstance(batch, list) else [batch]

    def call():
        if training:
            optimiser.zero_grad(set_to_none=True)
            for part in parts:
                loss = model(part, dense=dense).pow(2).mean() / len(parts)
                loss.backward()
            optimiser.step()
        else:
            with torch.inference_mode():
                for part in parts:
                    model(part, dense=dense)

    with PeakRSS() as peak:
        start = time.perf_counter()
        call()                                           # warm-up (allocations, caches)
        first = time.perf_counter() - start
        times = []
        budget = max(3 * first, 1.0)                     # timed calls stop after about this long
        spent = 0.0
        while len(times) < repeats and (not times or spent < budget) and first < time_limit:
            start = time.perf_counter()
            call()
            times.append(time.perf_counter() - start)
            spent += times[-1]
    times = times or [first]
    return 1e3 * statistics.median(times), 1e3 * min(times), peak.growth / 2 ** 20, len(times)


def run(sizes: list[int], out: Path | None, repeats: int = 3, time_limit: float = 20.0,
        memory_limit_gb: float = 6.0, radius_factor: float = 2.0, measures=MEASURES, models=None,
        log=print, meta: dict | None = None) -> list[dict]:
    radius = radius_factor * S
    specs = model_specs(radius)
    names = models or list(specs)
    limit_bytes = memory_limit_gb * 2 ** 30
    scenes = {n: [boxbath_scene(n, seed=k) for k in range(4)] for n in sizes}
    rows = []
    for name in names:
        cfg, dense = specs[name]
        torch.manual_seed(0)
        model = build_model(cfg, MATERIALS)
        params = count_parameters(model)
        for measure in measures:
            training = measure.startswith("training")
            b = 4 if measure.endswith("batch 4") else 1
            model.train(training)
            stop = ""
            prev = None   # (tokens, ms, peak bytes) of the last measured size
            for n in sizes:
                batch1 = make_batch(scenes[n][:1], cfg, STATS, len(MATERIALS))
                interactions = int(len(batch1.receivers))
                if b == 1:
                    batch = batch1
                elif dense:
                    batch = [make_batch([sc], cfg, STATS, len(MATERIALS)) for sc in scenes[n][:b]]
                else:
                    batch = make_batch(scenes[n][:b], cfg, STATS, len(MATERIALS))
                tokens = batch1.num_tokens * (b if not dense else 1)   # what memory grows with
                row = {"model": name, "measure": measure, "particles": n, "batch": b, "tokens": tokens,
                       "interactions": interactions, "parameters": params, "ms": None, "ms_min": None,
                       "peak_mib": None, "calls": 0, "status": ""}
                if not stop and prev is not None:
                    ratio = tokens / prev[0]
                    grow = ratio ** 2 if dense else ratio   # dense time grows ~ b M^2, memory ~ M^2
                    if prev[2] * grow > limit_bytes:
                        stop = (f"stopped: over memory limit (predicted {prev[2] * grow / 2 ** 30:.1f} GiB "
                                f"> {memory_limit_gb:g} GiB)")
                    elif prev[1] * grow / 1e3 > time_limit:
                        stop = (f"stopped: over time limit (predicted {prev[1] * grow / 1e3:.0f} s per call "
                                f"> {time_limit:g} s)")
                if not stop and dense and dense_estimate_bytes(cfg, tokens, training) > limit_bytes:
                    stop = (f"stopped: over memory limit (dense score tensors need at least "
                            f"{dense_estimate_bytes(cfg, tokens, training) / 2 ** 30:.1f} GiB > {memory_limit_gb:g} GiB)")
                if stop:
                    row["status"] = stop
                    rows.append(row)
                    log(f"{name:30s} {measure:28s} {n:6d} particles {interactions:9d} interactions  {stop}")
                    continue
                try:
                    ms, ms_min, mib, calls = measure_cell(model, batch, dense, training, repeats, time_limit)
                except (RuntimeError, MemoryError) as err:   # torch reports allocation failures as RuntimeError
                    stop = f"stopped: out of memory ({type(err).__name__})"
                    row["status"] = stop
                    rows.append(row)
                    log(f"{name:30s} {measure:28s} {n:6d} particles  {stop}")
                    gc.collect()
                    continue
                row.update(ms=round(ms, 3), ms_min=round(ms_min, 3), peak_mib=round(mib, 1), calls=calls,
                           status="ok")
                rows.append(row)
                prev = (tokens, ms, max(mib, 1.0) * 2 ** 20)
                log(f"{name:30s} {measure:28s} {n:6d} particles {interactions:9d} interactions  "
                    f"{ms:10.1f} ms  peak +{mib:7.0f} MiB")
                if ms / 1e3 > time_limit:
                    stop = f"stopped: over time limit ({ms / 1e3:.0f} s per call at {n} particles > {time_limit:g} s)"
                del batch, batch1
                gc.collect()
        if out is not None:   # after every model: an interrupted run still leaves its numbers
            write(out, rows, {**(meta or {}), "complete": False})
    if out is not None:
        write(out, rows, {**(meta or {}), "complete": True})
    return rows


def write(out: Path, rows: list[dict], meta: dict) -> tuple[Path, Path]:
    """<out>/cost_vs_interactions.csv (every cell), .png (charts.cost_vs_interactions) and
    .json (how the run was made: command, date, threads, limits)."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "cost_vs_interactions.json").write_text(json.dumps(meta, indent=1))
    csv_path = out / "cost_vs_interactions.csv"
    with csv_path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    png = charts.cost_vs_interactions(out / "cost_vs_interactions.png", rows)
    return csv_path, png


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="benchmark scaling", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("--sizes", default="1024,2048,4096,8192,16384", help="particle counts, comma-separated")
    ap.add_argument("--out", type=Path, default=Path("docs"), help="folder for the CSV and PNG (default docs)")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1: steadiest on a shared CPU)")
    ap.add_argument("--repeats", type=int, default=3, help="timed calls per cell after the warm-up (at most)")
    ap.add_argument("--time-limit", type=float, default=20.0, help="seconds per call beyond which a model stops")
    ap.add_argument("--memory-limit-gb", type=float, default=6.0, help="peak memory beyond which a model stops")
    ap.add_argument("--radius-factor", type=float, default=2.0, help="R / particle spacing")
    ap.add_argument("--models", default=None, help=f"comma-separated subset of: TIE+, GNS, {DENSE!r}")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    sizes = [int(s) for s in args.sizes.split(",") if s]
    models = args.models.split(",") if args.models else None
    started = time.perf_counter()
    print(f"cost vs interactions: sizes {sizes}, {args.threads} thread(s), limits {args.time_limit:g} s/call, "
          f"{args.memory_limit_gb:g} GiB; torch {torch.__version__}")
    meta = {"command": "benchmark scaling " + " ".join(argv if argv is not None else sys.argv[1:]),
            "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
            "threads": args.threads, "time_limit": args.time_limit, "memory_limit_gb": args.memory_limit_gb,
            "sizes": sizes, "torch": torch.__version__}
    rows = run(sizes, args.out, args.repeats, args.time_limit, args.memory_limit_gb, args.radius_factor,
               models=models, meta=meta)
    stopped = [r for r in rows if r["ms"] is None]
    for r in stopped:
        print(f"  {r['model']} / {r['measure']} at {r['particles']} particles: {r['status']}")
    print(f"wrote {args.out / 'cost_vs_interactions.csv'} and .png in {time.perf_counter() - started:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""evaluate: replay bags (or a dataset split) through trained models and score the rollouts.

    evaluate -c rice_grip_tie_plus bags/rice_grip -o out/eval
    evaluate -c runs/a/best.pt -c runs/b/best.pt data/fluid_shake --split test -o out/eval

Offline mode replays each episode's kinematic inputs in-process through the same
rollout code the predictor node runs. Every number goes to metrics.json and
metrics.csv, a markdown table to summary.md, and error-vs-step curves to PNG.
"""
from __future__ import annotations

import argparse
import csv
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from tie_ros.core import metrics
from tie_ros.sim import checkpoint
from tie_ros.tools import charts
from tie_ros.core.constraints import SceneConstraints, container_inside
from tie_ros.core.episode import Episode
from tie_ros.data.dataset import load_dataset
from tie_ros.ros.live import LiveError, replay
from tie_ros.sim.rollout import timed_rollout
from tie_ros.sim.tracking import ObserveOptions, SyntheticCamera, TrackedSteps, Tracker, TrackingConfig


class EvaluationError(ValueError):
    pass


@dataclass
class EpisodeSource:
    name: str
    episode: Episode
    bag: str | None = None   # where it came from, when it is a bag (live mode replays it)


def load_sources(inputs: list[str], split: str) -> tuple[list[EpisodeSource], list[str]]:
    """Episodes from bags (folders, .mcap files, folders of bags) or dataset folders."""
    # the bag reader (rosbags with lz4, zstd, ruamel.yaml, apsw: ~0.2 s) only when sources
    # are read, as before: evaluate --help does not pay for it
    from tie_ros.data.bags import BagError, find_bags, read_episode
    sources, problems = [], []
    for item in inputs:
        path = Path(item)
        if (path / "dataset.json").is_file():
            dataset = load_dataset(path)
            names = dataset.split(split)
            if not names:
                problems.append(f"{path}: split {split!r} is empty")
            sources += [EpisodeSource(f"{path.name}/{n}", dataset.episode(n)) for n in names]
            continue
        try:
            bags = find_bags([item])
        except BagError as err:
            problems.append(str(err))
            continue
        for bag in bags:
            try:
                episode, _report = read_episode(bag)
                sources.append(EpisodeSource(Path(bag).name, episode, str(bag)))
            except BagError as err:
                problems.append(str(err))
    return sources, problems


SCENE_FIX = "bag2data --scene FILE again (template: bag2data --scene-template)"


def _named(pairs) -> str:
    """(name, kind) pairs -> "['rigid', 'water'] (rigid, fluid)" """
    pairs = sorted(pairs)
    return f"{[n for n, _ in pairs]} ({', '.join(k for _, k in pairs)})"


def check_compatible(model_ckpt: checkpoint.Checkpoint, episode: Episode, where: str) -> None:
    """The episode's materials (names and kinds), dt and spacing against the checkpoint's:
    an EvaluationError saying what differs and how to fix it (a small spacing difference
    only warns on stderr)."""
    model = {m.name: m.kind for m in model_ckpt.materials}
    ckpt = Path(model_ckpt.path).name
    present = [episode.materials[k] for k in np.unique(episode.particle_material)]
    unknown = [m for m in present if m.name not in model]
    if unknown:
        raise EvaluationError(
            f"{where}: checkpoint {ckpt} knows materials {_named(model.items())}, the episode has "
            f"{_named((m.name, m.kind) for m in present)}: if they are the same stuff, name them (and give "
            f"their kinds) as the checkpoint does with materials[].name/kind in a scene file and run {SCENE_FIX}; "
            f"else use a checkpoint trained on these materials")
    for m in present:
        if model[m.name] != m.kind:
            raise EvaluationError(f"{where}: material {m.name} is {m.kind} in the episode but {model[m.name]} in "
                                  f"checkpoint {ckpt}; fix materials[].kind in the scene file and run {SCENE_FIX}")
    if abs(model_ckpt.dt - episode.dt) > 1e-6:
        raise EvaluationError(f"{where}: checkpoint {ckpt} steps dt {model_ckpt.dt:.6g} s, the episode's frames are "
                              f"{episode.dt:.6g} s apart; if the stamps are wrong set dt in the scene file and run "
                              f"{SCENE_FIX}, else use a checkpoint trained at this dt")
    warning = check_spacing(model_ckpt, episode, where)
    if warning and (model_ckpt.path, episode.spacing) not in _SPACING_WARNED:
        _SPACING_WARNED.add((model_ckpt.path, episode.spacing))
        print(f"evaluate: warning: {warning}", file=sys.stderr)


SPACING_WARN, SPACING_FAIL = 1.1, 1.5   # data/checkpoint spacing ratio (either way) that warns, that fails
_SPACING_WARNED: set = set()


def check_spacing(ckpt: checkpoint.Checkpoint, episode: Episode, where: str) -> str | None:
    """A warning line when the particle spacings differ a little; EvaluationError when
    they differ so much that the checkpoint's radius (in metres) sees other neighbours."""
    trained = ckpt.spacing
    if not trained or not episode.spacing:
        return None
    ratio = episode.spacing / trained
    if max(ratio, 1 / ratio) <= SPACING_WARN:
        return None
    line = (f"{where}: the data's particle spacing {episode.spacing:.4g} m is {ratio:.2g}x checkpoint "
            f"{Path(ckpt.path).name}'s {trained:.4g} m")
    if max(ratio, 1 / ratio) > SPACING_FAIL:
        raise EvaluationError(f"{line}: its interaction radius {ckpt.radius:.4g} m would "
                              f"see other neighbours; if the data is in other units set scale (and spacing) in the "
                              f"scene file and run {SCENE_FIX}, else train a checkpoint on this data")
    return line + "; expect larger errors"


def leaks(positions: np.ndarray, episode: Episode) -> dict:
    """Per frame, the particles outside the container, inside a wall, inside a gripper
    (the scene's boxes as they are; a non-finite particle counts as outside), and the
    maximum of each over the rollout."""
    solids = SceneConstraints(episode.container_walls, episode.gripper_shapes, margin=0.0)
    counts = [solids.violations(frame, episode.container_poses[t], episode.gripper_poses[t])
              for t, frame in enumerate(positions)]
    out = {}
    for key in ("outside_container", "inside_wall", "inside_gripper"):
        series = [c[key] for c in counts]
        out[f"{key}_per_frame"] = series
        out[f"{key}_max"] = int(max(series))
    out["leak_frames"] = int(sum(any(c.values()) for c in counts))
    return out


FRONT_FRAMES = (25, 50, 150)


def fluid_shape(pred_p: np.ndarray, true_p: np.ndarray, episode: Episode) -> dict:
    """For scenes with a fluid and a rigid body (BoxBath): the fluid's front (largest x,
    from the container's -x inside face) and mean height above the floor, per frame for
    prediction and truth, and the front's ratio to the truth's at FRONT_FRAMES. Container
    rotation is ignored (BoxBath's box does not move)."""
    kinds = [m.kind for m in episode.materials]
    fluid = [k for k, kind in enumerate(kinds) if kind == "fluid" and (episode.particle_material == k).any()]
    if not fluid or "rigid" not in kinds:
        return {}
    members = episode.particle_material == fluid[0]
    # distances from the container's -x inside face (where BoxBath's dam stands) and floor
    back = container_inside(episode.container_walls)[0]
    origin = episode.container_poses[: len(pred_p), None, :3] + np.where(np.isfinite(back), back, 0.0)
    pred, true = pred_p[:, members] - origin, true_p[:, members] - origin
    out = {"fluid_front_pred": pred[..., 0].max(1).tolist(), "fluid_front_true": true[..., 0].max(1).tolist(),
           "fluid_height_pred": pred[..., 2].mean(1).tolist(), "fluid_height_true": true[..., 2].mean(1).tolist()}
    for t in FRONT_FRAMES:
        t = min(t, len(pred_p) - 1)
        out[f"fluid_front_ratio_f{t}"] = float(out["fluid_front_pred"][t] / max(out["fluid_front_true"][t], 1e-9))
    out["fluid_height_error"] = float(np.mean(np.abs(np.subtract(out["fluid_height_pred"][1:],
                                                                 out["fluid_height_true"][1:]))))
    return out


def score(pred_p, pred_v, episode: Episode, step_seconds: list[float], spacing: float) -> dict:
    true_p = episode.positions[: len(pred_p)].astype(np.float64)
    true_v = episode.velocities[: len(pred_v)].astype(np.float64)
    material = episode.particle_material
    names = [m.name for m in episode.materials]
    per_step = metrics.m3se_per_step(pred_p, true_p, material)
    lower, upper = true_p.min(axis=(0, 1)), true_p.max(axis=(0, 1))
    threshold = (10 * spacing) ** 2   # mean particle off by 10 spacings: the twin is no longer useful
    fail_step, fail_why = metrics.failure_step(pred_p, true_p, material, (lower, upper), spacing, threshold)
    # a projection keeps particles in the box but not right: this one fires inside the box too
    strict_step, strict_why = metrics.failure_step(pred_p, true_p, material, (lower, upper), spacing,
                                                   (STRICT_SPACINGS * spacing) ** 2)
    last_finite = bool(np.isfinite(pred_p[-1]).all())
    out = {
        "frames": len(pred_p),
        "particles": episode.num_particles,
        "position_m3se": metrics.m3se(pred_p[1:], true_p[1:], material),
        "velocity_m3se": metrics.m3se(pred_v[1:], true_v[1:], material),
        "position_mse_per_material": metrics.per_material_mse(pred_p[1:], true_p[1:], material, names),
        **{f"position_{k}": v for k, v in metrics.horizon_errors(per_step).items()},
        # distances need a finite last frame (a diverged rollout has none: None)
        "chamfer_last": metrics.chamfer(pred_p[-1], true_p[-1]) if last_finite else None,
        "emd_last": metrics.emd(pred_p[-1], true_p[-1]) if last_finite and episode.num_particles <= 3000 else None,
        "kinetic_energy_error": metrics.kinetic_energy_error(pred_v, true_v),
        "finite": bool(np.isfinite(pred_p).all()),
        "failure_step": fail_step,
        "failure_reason": fail_why,
        "strict_failure_step": strict_step,
        "strict_failure_reason": strict_why,
        "ms_per_step_median": 1000 * float(np.median(step_seconds)) if step_seconds else None,
        "ms_per_step_p95": 1000 * float(np.percentile(step_seconds, 95)) if step_seconds else None,
        "particle_steps_per_s": episode.num_particles / float(np.mean(step_seconds)) if step_seconds else None,
    }
    rigid = [k for k, m in enumerate(episode.materials) if m.kind == "rigid" and (material == k).any()]
    if rigid:
        members = material == rigid[0]
        ok = np.isfinite(pred_p[:, members]).all(axis=(1, 2))   # the rigid fit needs finite frames
        out["rigid_shape_error"] = (metrics.rigid_shape_error(pred_p[ok][:, members], true_p[0, members])
                                    if ok.any() else None)
        out["rigid_centre_error"] = float(np.mean(np.linalg.norm(
            pred_p[1:, members].mean(1) - true_p[1:, members].mean(1), axis=-1)))
    out.update(leaks(pred_p, episode))
    out.update(fluid_shape(pred_p, true_p, episode))
    out["per_step_m3se"] = per_step.tolist()
    return out


def save_rollout(folder: Path, name: str, pred_p, pred_v, episode: Episode) -> Path:
    """folder/<name>.npz: positions, velocities, truth (frames x particles x 3, float32,
    frame 0 first, the bag's frame) and materials (int32 per particle)."""
    path = folder / f"{name}.npz"
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, positions=np.asarray(pred_p, np.float32), velocities=np.asarray(pred_v, np.float32),
                        truth=episode.positions[: len(pred_p)].astype(np.float32),
                        materials=episode.particle_material.astype(np.int32))
    return path


def evaluate_offline(ckpt: checkpoint.Checkpoint, source: EpisodeSource, steps: int | None, device: str = "cpu",
                     precision: str = "fp32", constraints: str | None = None, observe: ObserveOptions | None = None):
    """-> (scores, predicted positions, predicted velocities); with `observe`, the rollout
    is corrected by synthetic observations of the truth (tie_ros.sim.tracking)."""
    episode = source.episode
    check_compatible(ckpt, episode, source.name)
    sim = ckpt.simulator(episode.container_walls, episode.gripper_shapes,
                         checkpoint.RuntimeOptions(device=device, precision=precision), constraints)
    hook = None
    if observe is not None:
        camera = SyntheticCamera(episode.positions.astype(np.float64), sim.material_index(episode),
                                 observe.every(episode.dt), observe.fraction, observe.noise_m, observe.occlude)
        hook = TrackedSteps(sim, Tracker(TrackingConfig(), ckpt.spacing), camera)
    pred_p, pred_v, stamps = timed_rollout(sim, episode, steps, correct=hook)
    out = score(pred_p, pred_v, episode, stamps, ckpt.spacing)
    out["constraints"] = sim.physics.constraints
    if hook is not None:
        out["tracking"] = {"observations": len(hook.reports), "every_frames": camera.every,
                           "reinitialisations": sum(r.reinitialised for r in hook.reports),
                           "discrepancy_before_mean_m": float(np.mean([r.discrepancy_before for r in hook.reports]))
                           if hook.reports else None,
                           "discrepancy_after_mean_m": float(np.mean([r.discrepancy_after for r in hook.reports]))
                           if hook.reports else None}
    return out, pred_p, pred_v


def evaluate_live(ckpt: checkpoint.Checkpoint, source: EpisodeSource, steps: int | None, device: str = "cpu",
                  precision: str = "fp32", constraints: str | None = None):
    """Replay the bag into a running predictor node over ROS 2 topics and score what it published."""
    if source.bag is None:
        raise EvaluationError(f"{source.name}: live mode replays bags, not dataset episodes")
    if constraints is not None:
        raise EvaluationError("--constraints applies to in-process rollouts; the node uses the checkpoint's")
    check_compatible(ckpt, source.episode, source.name)
    result = replay(source.bag, ckpt.path, steps=steps, extra_params={"device": device, "precision": precision})
    out = score(result.positions, result.velocities, source.episode, [], ckpt.spacing)
    out.update({
        "latency_ms_median": 1000 * float(np.median(result.latency_s)),
        "latency_ms_p95": 1000 * float(np.percentile(result.latency_s, 95)),
        "replay_rate_hz": len(result.latency_s) / result.wall_s,
        "node_diagnostics": result.diagnostics,
    })
    step_ms = result.diagnostics.get("step_time_ms_median") or result.diagnostics.get("step_time_ms_mean")
    if step_ms is not None:
        out["ms_per_step_median"] = float(step_ms)
    return out, result.positions, result.velocities


STRICT_SPACINGS = 5   # strict failure: a frame's M3SE above (5 spacings)^2
SUMMARY_KEYS = ["position_m3se", "velocity_m3se", "position_h1", "position_h10", "position_full",
                "chamfer_last", "emd_last", "kinetic_energy_error", "failure_step", "strict_failure_step",
                "outside_container_max", "inside_gripper_max", "ms_per_step_median"]


def tracking_picture(folder: Path, model_name: str, source: EpisodeSource, untracked, tracked,
                     observe: ObserveOptions) -> Path:
    """folder/tracking_<model>_<episode>.png: truth, untracked and tracked rollouts."""
    episode = source.episode
    truth = episode.positions[: len(tracked)]
    hidden = float(np.median(episode.positions[0][:, 1])) if observe.occlude else None
    stem = f"{model_name}_{Path(source.name).name}".replace("/", "_")
    seen = f"{observe.fraction:.0%} of the particles at {observe.rate_hz:g} Hz" + (", far half hidden" if hidden else "")
    return charts.tracking_snapshots(folder / f"tracking_{stem}.png", truth, untracked, tracked,
                                     episode.particle_material, episode, hidden,
                                     title=f"{model_name} on {source.name}: tracking ({seen}) vs none")


def model_names(paths: list[str]) -> list[str]:
    """File stems, with as many parent folders as it takes to tell repeated stems apart
    (runs/a/best.pt, runs/b/best.pt -> a/best, b/best)."""
    parts = [Path(p).with_suffix("").parts for p in paths]
    names = []
    for own in parts:
        depth = 1
        while depth < len(own) and sum(p[-depth:] == own[-depth:] for p in parts) > 1:
            depth += 1
        names.append("/".join(own[-depth:]))
    return names


def write_outputs(out: Path, rows: list[dict]) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "metrics.json").write_text(json.dumps(rows, indent=1))
    flat = [{k: v for k, v in r.items() if not isinstance(v, (list, dict))} for r in rows]
    keys = sorted({k for r in flat for k in r}, key=lambda k: (k not in ("model", "episode"), k))
    with (out / "metrics.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=keys)
        writer.writeheader()
        writer.writerows(flat)
    lines = ["| model | episodes | params | " + " | ".join(SUMMARY_KEYS) + " |",
             "|---" * (len(SUMMARY_KEYS) + 3) + "|"]
    for model in dict.fromkeys(r["model"] for r in rows):
        group = [r for r in rows if r["model"] == model]
        cells = []
        for key in SUMMARY_KEYS:
            values = [r[key] for r in group if r.get(key) is not None]
            if key in ("failure_step", "strict_failure_step"):
                cells.append(f"{sum(v is not None for v in (r[key] for r in group))}/{len(group)} failed")
            else:
                cells.append(f"{np.mean(values):.4g}" if values else "n/a")
        lines.append(f"| {model} | {len(group)} | {group[0].get('parameters', '')} | " + " | ".join(cells) + " |")
    (out / "summary.md").write_text("\n".join(lines) + "\n")
    plot_error_curves(out / "error_vs_step.png", rows)
    if any("fluid_front_pred" in r for r in rows):
        charts.fluid_front(out / "fluid_front.png", rows)


def plot_error_curves(path: Path, rows: list[dict]) -> None:
    # matplotlib only when drawing, Agg chosen before pyplot loads (as charts._plt)
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7, 4.5))
    colours: dict[str, str] = {}
    for r in rows:
        first = r["model"] not in colours
        colour = colours.setdefault(r["model"], f"C{len(colours) % 10}")
        curve = np.maximum(np.asarray(r["per_step_m3se"]), 1e-12)
        ax.plot(np.arange(1, len(curve)), curve[1:], color=colour, alpha=0.6, label=r["model"] if first else None)
        if r["failure_step"] is not None:
            t = min(r["failure_step"], len(curve) - 1)
            ax.plot([t], [curve[t]], "x", color=colour, markersize=9)
    ax.legend(fontsize=8)
    ax.set_yscale("log")
    ax.set_xlabel("rollout step")
    ax.set_ylabel("position M3SE (m²)")
    ax.set_title("Error vs rollout step (x: failure)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def make_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="evaluate", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("inputs", nargs="+", help="bags (rosbag2 folders or .mcap), folders of bags, or datasets")
    parser.add_argument("-c", "--checkpoint", action="append", required=True,
                        help="shipped checkpoint name or .pt path (repeat to compare models)")
    parser.add_argument("-o", "--output", type=Path, required=True, help="folder for metrics and charts")
    parser.add_argument("--split", default="test", help="dataset split to evaluate (default test)")
    parser.add_argument("--steps", type=int, default=None, help="rollout steps (default: the whole episode)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--precision", default="fp32", choices=checkpoint.PRECISIONS,
                        help="GEMM precision (default fp32, as trained; the node's default is auto: bf16 "
                             "on CPUs with AMX/AVX512-BF16)")
    parser.add_argument("--pictures", type=int, default=1,
                        help="snapshot figures (truth vs prediction) of the first this many episodes per model "
                             "(default 1); with --observe, tracked vs untracked in one figure")
    parser.add_argument("--live", action="store_true",
                        help="replay bags over ROS 2 topics into a running predictor node instead of in-process")
    parser.add_argument("--constraints", choices=["none", "project"], default=None,
                        help="override the checkpoint's hard wall/gripper constraints for in-process rollouts "
                             "(default: the checkpoint's, project for checkpoints that predate the setting)")
    parser.add_argument("--save-rollouts", type=Path, default=None, metavar="DIR",
                        help="write DIR/<episode>.npz per evaluated episode (positions, velocities, truth: "
                             "float32 frames x particles x 3, frame 0 first; materials); with several "
                             "checkpoints DIR/<model>/<episode>.npz")
    parser.add_argument("--observe", action="store_true",
                        help="also roll out with tracking: synthetic observations of the truth correct the twin "
                             "(rows <model>+tracking beside the plain ones)")
    parser.add_argument("--observe-rate", type=float, default=10.0, metavar="HZ", help="observations per second (10)")
    parser.add_argument("--observe-fraction", type=float, default=0.3, metavar="F",
                        help="fraction of the particles each observation sees, at random (0.3)")
    parser.add_argument("--observe-noise", type=float, default=0.002, metavar="M", help="position noise, m (0.002)")
    parser.add_argument("--no-occlusion", action="store_true",
                        help="observe the whole scene (default: the half with y above the frame-0 median is hidden)")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch CPU threads (default 1: fast on a busy machine; 0 = torch's default)")
    return parser


def run_models(args, ckpts, sources, variants):
    """Every (checkpoint, variant) on every episode -> (rows, {(model, episode): positions}
    of the first --pictures episodes per model); EvaluationError / LiveError stop it."""
    rows, pictures = [], {}
    names = model_names([c.path for c in ckpts])
    runs = [(ckpt, name + suffix, variant) for ckpt, name in zip(ckpts, names) for suffix, variant in variants]
    for ckpt, model_name, variant in runs:
        parameters = ckpt.parameters
        for index, source in enumerate(tqdm(sources, desc=model_name, unit="episode", file=sys.stderr)):
            if args.live:
                result, pred_p, pred_v = evaluate_live(ckpt, source, args.steps, args.device, args.precision,
                                                       args.constraints)
            else:
                result, pred_p, pred_v = evaluate_offline(ckpt, source, args.steps, args.device,
                                                          args.precision, args.constraints, variant)
            if args.save_rollouts is not None:
                folder = args.save_rollouts / model_name if len(runs) > 1 else args.save_rollouts
                save_rollout(folder, source.name, pred_p, pred_v, source.episode)
            rows.append({"model": model_name, "episode": source.name, "parameters": parameters, **result})
            if index < args.pictures:
                pictures[(model_name, source.name)] = pred_p
    return rows, pictures


def draw_pictures(folder: Path, pictures: dict, sources, observe: ObserveOptions) -> None:
    """Snapshots per (model, episode); a tracked rollout beside its untracked one in one figure."""
    for (model_name, episode_name), pred_p in pictures.items():
        source = next(s for s in sources if s.name == episode_name)
        if model_name.endswith("+tracking") and (model_name[:-9], episode_name) in pictures:
            tracking_picture(folder, model_name[:-9], source, pictures[(model_name[:-9], episode_name)], pred_p,
                             observe)
            continue
        true_p = source.episode.positions[: len(pred_p)]
        stem = f"{model_name}_{Path(episode_name).name}".replace("/", "_")   # model names may hold folders
        charts.snapshots(folder / f"snapshots_{stem}.png", true_p, pred_p,
                         source.episode.particle_material, title=f"{model_name} on {episode_name}: truth vs prediction",
                         episode=source.episode)


def main(argv=None) -> int:
    parser = make_parser()
    args = parser.parse_args(argv)
    if args.threads < 0:
        parser.error("--threads must be >= 0")
    if not (args.observe_rate > 0 and 0 < args.observe_fraction <= 1 and args.observe_noise >= 0):
        parser.error("--observe-rate must be > 0, --observe-fraction in (0, 1], --observe-noise >= 0")
    if args.observe and args.live:
        parser.error("--observe rolls out in-process; it does not combine with --live")
    if checkpoint.device_problem(args.device):
        parser.error(checkpoint.device_problem(args.device))
    observe = ObserveOptions(args.observe_rate, args.observe_fraction, args.observe_noise, not args.no_occlusion)
    variants = [("", None)] + ([("+tracking", observe)] if args.observe else [])
    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        ckpts = [checkpoint.Checkpoint.load(c) for c in args.checkpoint]
    except checkpoint.CheckpointError as err:
        print(f"evaluate: {err}", file=sys.stderr)
        return 2
    sources, problems = load_sources(args.inputs, args.split)
    for line in problems:
        print(f"evaluate: skipped {line}", file=sys.stderr)
    if not sources:
        print("evaluate: no episodes to evaluate", file=sys.stderr)
        return 2
    try:
        rows, pictures = run_models(args, ckpts, sources, variants)
    except (EvaluationError, LiveError) as err:
        print(f"evaluate: {err}", file=sys.stderr)
        return 2
    args.output.mkdir(parents=True, exist_ok=True)
    draw_pictures(args.output, pictures, sources, observe)
    write_outputs(args.output, rows)
    print((args.output / "summary.md").read_text(), end="")
    print(f"wrote {args.output}/: metrics.json, metrics.csv, summary.md, error_vs_step.png"
          + (", snapshots_*.png" if pictures else "") + (", tracking_*.png" if pictures and args.observe else "")
          + (f"; rollouts in {args.save_rollouts}/" if args.save_rollouts is not None else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())

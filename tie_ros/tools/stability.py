"""Stability suite: where learned simulators fail.

Each case is an episode to roll out (its kinematic inputs may be perturbed; the truth
is always the clean teacher run) and one rule for the result: the rollout is scored
by ``evaluate.score`` (position M3SE over the frames, ``metrics.failure_step``: first
frame that is non-finite, out of the truth's bounds by 2 spacings, whose density leaves
[0.25, 4] x the truth's, or whose M3SE exceeds (10 spacings)^2) and reported as
error, time to failure and whether the run stayed finite.

Cases (``CASES``):

- ``long_3x``      3x the training episode length (teacher run for one held-out seed,
                   same scene config: the scripted motion ends at the usual frame, the
                   rest is the scene coming to rest or, for FluidShake, continued shaking);
- ``variant``      the generalisation variants (shipped bags bags/<variant>/, rolled out
                   with the base domain's checkpoint);
- ``fast_container`` FluidShake with the shaking frequency range scaled (default x2: the
                   container moves twice as fast at the same amplitude), teacher-recorded;
- ``gripper_out_of_range`` RiceGrip squeezed deeper (closed gap 30-40 % of the block width;
                   training 50-75 %) and faster (closing ends at 15-20 % of the episode;
                   training 30-40 %), teacher-recorded;
- ``pose_noise``   Gaussian noise on every streamed container/gripper pose after frame 0
                   (default 1 mm per axis, 0.5 deg rotation about a random axis);
- ``dropped_inputs`` a fraction (default 30 %) of the pose frames after frame 0 never
                   arrive; the twin holds the last received pose ("hold"), or follows the
                   predictor node's own input policy ("node": tie_ros.runtime.twin_inputs.PoseTrack,
                   interpolation, extrapolation up to max_extrapolation_s, then hold).

Teacher-recorded cases are cached as bags under data/stability/ (with a case.json
naming the scene, overrides, seed and frames); a cached bag is reused only when
those match.

    python -m tie_ros.tools.stability -c runs/fluid_shake_tie_plus_small/best.pt --domain fluid_shake -o out/stab
"""
from __future__ import annotations

import argparse
import copy
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from tie_ros.core import metrics
from tie_ros.core.episode import Episode
from tie_ros.core.kinematics import quat_multiply
from tie_ros.data import scenes
from tie_ros.data.bags import read_episode, write_episode_bag
from tie_ros.runtime import twin, twin_inputs
from tie_ros.sim.checkpoint import Checkpoint, RuntimeOptions
from tie_ros.tools import evaluate

REPO = Path(__file__).resolve().parents[2]
CACHE = REPO / "data" / "stability"
HELD_OUT_SEED = 9000
VARIANTS = {
    "fluid_shake": ["fluid_shake_large"],
    "rice_grip": ["rice_grip_large"],
    "box_bath": ["box_bath_lfluid", "box_bath_lcube", "box_bath_ball", "box_bath_nonconvex"],
    "fluid_fall": [],
}
CASES = ("long_3x", "variant", "fast_container", "gripper_out_of_range", "pose_noise", "dropped_inputs")
BLOWUP_M = 1.0e3   # a particle this far from the origin (1 km): the rollout has diverged, stop stepping it


@dataclass
class Case:
    """One stability case: the episode to roll out and where it came from."""

    case: str            # one of CASES
    domain: str          # base domain (selects the checkpoint), e.g. "fluid_shake"
    label: str           # short human-readable name of this instance
    episode: Episode
    source: str          # bag path or teacher description
    detail: dict = field(default_factory=dict)


# ----------------------------------------------------------------- episode transforms

def _noisy(poses: np.ndarray, rng: np.random.Generator, std_position: float, std_angle: float) -> np.ndarray:
    """poses (..., 7) with N(0, std_position^2) per axis added to the position and the
    orientation rotated by N(0, std_angle^2) radians about a uniformly random axis."""
    out = np.array(poses, dtype=np.float64, copy=True)
    if out.size == 0:
        return out
    shape = out.shape[:-1]
    out[..., :3] += rng.normal(0.0, std_position, size=shape + (3,))
    axis = rng.normal(size=shape + (3,))
    axis /= np.maximum(np.linalg.norm(axis, axis=-1, keepdims=True), 1e-12)
    angle = rng.normal(0.0, std_angle, size=shape + (1,))
    dq = np.concatenate([axis * np.sin(angle / 2), np.cos(angle / 2)], axis=-1)
    q = quat_multiply(dq, out[..., 3:])
    out[..., 3:] = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return out


def add_pose_noise(episode: Episode, std_position: float = 1e-3, std_angle_deg: float = 0.5,
                   seed: int = 0) -> Episode:
    """A copy whose container and gripper poses after frame 0 carry Gaussian noise;
    particles (the truth) and frame 0 (the initial state) are untouched."""
    rng = np.random.default_rng(seed)
    out = copy.deepcopy(episode)
    std_angle = np.deg2rad(std_angle_deg)
    out.container_poses[1:] = _noisy(episode.container_poses[1:], rng, std_position, std_angle)
    out.gripper_poses[1:] = _noisy(episode.gripper_poses[1:], rng, std_position, std_angle)
    out.meta = {**episode.meta, "stability": {"case": "pose_noise", "std_position_m": std_position,
                                              "std_angle_deg": std_angle_deg, "seed": seed}}
    return out


def drop_mask(num_frames: int, fraction: float, seed: int = 0) -> np.ndarray:
    """(T,) bool, True = the frame's pose messages arrive. Frame 0 always arrives; exactly
    round(fraction * (T - 1)) of the other frames are dropped, chosen at random."""
    if not 0.0 <= fraction < 1.0:
        raise ValueError(f"drop fraction must be in [0, 1), got {fraction}")
    rng = np.random.default_rng(seed)
    kept = np.ones(num_frames, dtype=bool)
    dropped = rng.choice(np.arange(1, num_frames), size=int(round(fraction * (num_frames - 1))), replace=False)
    kept[dropped] = False
    return kept


def _poses_seen(stamps: np.ndarray, poses: np.ndarray, kept: np.ndarray, policy: str) -> np.ndarray:
    """The poses the twin uses at each frame when only the `kept` frames arrive."""
    out = np.array(poses, dtype=np.float64, copy=True)
    if policy == "hold":
        last = 0
        for t in range(len(out)):
            if kept[t]:
                last = t
            else:
                out[t] = poses[last]
        return out
    if policy != "node":
        raise ValueError(f"unknown drop policy {policy!r} (hold | node)")
    track = twin_inputs.PoseTrack("input")
    timeout, extrapolation = twin.DEFAULT_INPUT_TIMEOUT_S, twin_inputs.DEFAULT_MAX_EXTRAPOLATION_S
    single = out.ndim == 2   # (T, 7) container vs (T, G, 7) grippers
    for t in range(len(out)):
        if kept[t]:
            track.push(float(stamps[t]), np.asarray(poses[t]).reshape(-1, 7), float(stamps[t]), timeout)
            continue   # a received frame is used as is
        seen = track.at(float(stamps[t]), float(stamps[t]), timeout, extrapolation)
        out[t] = seen[0] if single else seen
    return out


def drop_pose_messages(episode: Episode, fraction: float = 0.3, seed: int = 0, policy: str = "hold") -> Episode:
    """A copy in which a `fraction` of the pose frames (after frame 0) never arrive and
    the twin uses what `policy` gives instead: "hold" = the last received pose, "node" =
    the predictor's PoseTrack policy. The truth is untouched."""
    kept = drop_mask(episode.num_frames, fraction, seed)
    out = copy.deepcopy(episode)
    stamps = episode.stamps()
    out.container_poses = _poses_seen(stamps, episode.container_poses, kept, policy)
    if episode.gripper_poses.shape[1]:
        out.gripper_poses = _poses_seen(stamps, episode.gripper_poses, kept, policy)
    out.meta = {**episode.meta, "stability": {"case": "dropped_inputs", "fraction": fraction, "seed": seed,
                                              "policy": policy, "dropped": int((~kept).sum())}}
    return out


# ----------------------------------------------------------------- teacher-recorded cases

def long_frames(cfg, factor: int = 3) -> int:
    """Frames of a rollout `factor` times the training episode (same dt)."""
    return factor * (int(cfg.num_frames) - 1) + 1


def fast_container_overrides(cfg, factor: float = 2.0) -> dict:
    """FluidShake: the shaking frequencies scaled by `factor` (container velocity x factor)."""
    if cfg.domain != "FluidShake":
        raise ValueError("fast container motion is a FluidShake case")
    return {"frequency_range": [float(f) * factor for f in cfg.frequency_range]}


def gripper_out_of_range_overrides(cfg) -> dict:
    """RiceGrip: a deeper (closed gap 30-40 % of the block width) and faster (closed by
    15-20 % of the episode) squeeze than any in the training range."""
    if cfg.domain != "RiceGrip":
        raise ValueError("gripper trajectories out of range are a RiceGrip case")
    return {"closed_fraction_range": [0.3, 0.4], "close_end_range": [0.15, 0.2]}


def teacher_episode(scene: str, overrides: dict | None, seed: int, frames: int | None, tag: str,
                    cache: Path = CACHE, progress=None) -> tuple[Episode, str]:
    """A teacher run, cached as a bag under cache/<scene>_<tag>_<seed>/; returns the episode
    and the bag path. The cache is reused only for the same scene, overrides, seed, frames."""
    cfg = scenes.load_scene(scene, overrides)
    frames = int(frames or cfg.num_frames)
    key = {"scene": scene, "overrides": overrides or {}, "seed": int(seed), "frames": frames}
    folder = Path(cache) / f"{scene}_{tag}_{seed:05d}"
    bag, stamp = folder / "bag", folder / "case.json"
    if bag.exists() and stamp.is_file() and json.loads(stamp.read_text()) == key:
        return read_episode(bag)[0], str(bag)
    folder.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    episode = scenes.simulate(cfg, seed=seed, num_frames=frames, progress=progress)
    write_episode_bag(episode, bag, overwrite=True)
    stamp.write_text(json.dumps(key, indent=1))   # the match key only; the timing goes beside it
    (folder / "timing.json").write_text(json.dumps({"teacher_seconds": round(time.perf_counter() - started, 1)}))
    return episode, str(bag)


# ----------------------------------------------------------------- building the suite

def inputs_static(episode: Episode) -> bool:
    """True when no container or gripper pose changes over the episode (dropping such
    messages cannot change what the twin sees)."""
    return bool(np.ptp(episode.container_poses, axis=0).max() == 0
                and (episode.gripper_poses.size == 0 or np.ptp(episode.gripper_poses, axis=0).max() == 0))


def build_cases(domain: str, cases=CASES, bag: Episode | None = None, bag_path: str = "",
                bags_root: Path = REPO / "bags", cache: Path = CACHE, seed: int = HELD_OUT_SEED,
                noise_position: float = 1e-3, noise_angle_deg: float = 0.5, drop_fraction: float = 0.3,
                drop_policies=("hold", "node"), fast_factor: float = 2.0, fast_frames: int = 121,
                long_factor: int = 3, log=None) -> list[Case]:
    """The cases that apply to `domain` (base scene name). `bag` is the episode that the
    input-perturbation cases perturb (default: the shipped bag of the domain)."""
    say = log or (lambda _m: None)
    out: list[Case] = []
    if bag is None and ("pose_noise" in cases or "dropped_inputs" in cases):
        bag_path = str(bags_root / domain)
        bag = read_episode(bag_path)[0]
    cfg = scenes.load_scene(domain)
    if "long_3x" in cases:
        frames = long_frames(cfg, long_factor)
        say(f"{domain}: teacher run of {frames} frames for the {long_factor}x rollout (cached under {cache})")
        episode, path = teacher_episode(domain, None, seed, frames, f"long{long_factor}x", cache)
        out.append(Case("long_3x", domain, f"{long_factor}x length ({frames} frames)", episode, path,
                        {"frames": frames, "training_frames": int(cfg.num_frames), "seed": seed}))
    if "variant" in cases:
        for variant in VARIANTS.get(domain, []):
            path = bags_root / variant
            if not path.exists():
                say(f"{domain}: variant bag {path} missing, skipped")
                continue
            out.append(Case("variant", domain, variant, read_episode(path)[0], str(path), {"variant": variant}))
    if "fast_container" in cases and cfg.domain == "FluidShake":
        overrides = fast_container_overrides(cfg, fast_factor)
        say(f"{domain}: teacher run with container motion x{fast_factor:g} ({fast_frames} frames)")
        episode, path = teacher_episode(domain, overrides, seed, fast_frames, f"fast{fast_factor:g}x", cache)
        out.append(Case("fast_container", domain, f"container x{fast_factor:g} faster", episode, path,
                        {"overrides": overrides}))
    if "gripper_out_of_range" in cases and cfg.domain == "RiceGrip":
        overrides = gripper_out_of_range_overrides(cfg)
        say(f"{domain}: teacher run with a deeper, faster squeeze")
        episode, path = teacher_episode(domain, overrides, seed, None, "grip_out_of_range", cache)
        out.append(Case("gripper_out_of_range", domain, "deeper + faster squeeze", episode, path,
                        {"overrides": overrides}))
    if "pose_noise" in cases:
        noisy = add_pose_noise(bag, noise_position, noise_angle_deg, seed=1)
        out.append(Case("pose_noise", domain, f"pose noise {1000 * noise_position:g} mm / {noise_angle_deg:g} deg",
                        noisy, bag_path, {"std_position_m": noise_position, "std_angle_deg": noise_angle_deg}))
    if "dropped_inputs" in cases:
        static = inputs_static(bag)
        for policy in drop_policies:
            dropped = drop_pose_messages(bag, drop_fraction, seed=2, policy=policy)
            out.append(Case("dropped_inputs", domain, f"{100 * drop_fraction:g}% poses dropped ({policy})"
                            + (", static poses" if static else ""),
                            dropped, bag_path, {"fraction": drop_fraction, "policy": policy, "static": static}))
    return out


# ----------------------------------------------------------------- rolling out and judging

def safe_rollout(sim, episode: Episode, steps: int | None = None, on_step=None):
    """rollout.rollout, except that a diverging model does not crash the suite: stepping
    stops at the first non-finite state (the rest of the frames are NaN) or once a
    particle is more than BLOWUP_M from the origin (the rest repeat that frame).
    Returns positions, velocities (steps + 1, N, 3) and why stepping stopped ("" if it ran)."""
    last = episode.num_frames - 1 if steps is None else min(steps, episode.num_frames - 1)
    state = sim.initial_state(episode, 0)
    sim.set_rest_shapes(state)
    positions, velocities = [state.positions], [state.velocities]
    stopped, t = "", 0
    states = sim.unroll(state, episode.container_poses[1:last + 1], episode.gripper_poses[1:last + 1])
    while t < last:
        try:
            with np.errstate(all="ignore"):
                state = next(states)
        except (ValueError, FloatingPointError, np.linalg.LinAlgError, RuntimeError) as err:
            stopped = f"step {t + 1} raised {type(err).__name__}"
            break
        t += 1
        positions.append(state.positions)
        velocities.append(state.velocities)
        if on_step is not None:
            on_step(t)
        if not state.is_finite():
            stopped = f"non-finite at step {t}"
            break
        if np.abs(state.positions).max() > BLOWUP_M:
            stopped = f"diverged beyond {BLOWUP_M:g} m at step {t}"
            break
    n = last + 1
    p, v = np.stack(positions), np.stack(velocities)
    if len(p) < n:
        fill = np.nan if not np.isfinite(p[-1]).all() or stopped.startswith("step") else None
        extra = n - len(p)
        if fill is None:
            p = np.concatenate([p, np.repeat(p[-1:], extra, 0)])
            v = np.concatenate([v, np.zeros((extra,) + v.shape[1:])])
        else:
            p = np.concatenate([p, np.full((extra,) + p.shape[1:], np.nan)])
            v = np.concatenate([v, np.full((extra,) + v.shape[1:], np.nan)])
    return p, v, stopped


def judge(pred_p: np.ndarray, pred_v: np.ndarray, episode: Episode, spacing: float,
          step_seconds=(), stopped: str = "") -> dict:
    """The suite's rule for a result: evaluate.score's metrics plus error, time to failure
    and finiteness in one place. `position_m3se` is NaN for a non-finite rollout; then
    `m3se_finite_frames` is the error over the frames before the first non-finite one."""
    result = evaluate.score(pred_p, pred_v, episode, list(step_seconds), spacing)
    finite_frames = np.isfinite(pred_p).all(axis=(1, 2))
    upto = int(np.argmin(finite_frames)) if not finite_frames.all() else len(pred_p)
    truth = episode.positions[:len(pred_p)].astype(np.float64)
    result["m3se_finite_frames"] = (metrics.m3se(pred_p[1:upto], truth[1:upto], episode.particle_material)
                                    if upto > 1 else None)
    result["finite_frames"] = upto
    result["stopped"] = stopped
    result["failed"] = result["failure_step"] is not None
    return result


def run_case(ckpt, case: Case, steps: int | None = None, device: str = "cpu") -> tuple[dict, np.ndarray]:
    """Roll the checkpoint (a checkpoint.Checkpoint) out on the case and judge it; returns
    the row and predictions."""
    episode = case.episode
    evaluate.check_compatible(ckpt, episode, case.label)
    sim = ckpt.simulator(episode.container_walls, episode.gripper_shapes, RuntimeOptions(device=device))
    stamps, last = [], [time.perf_counter()]

    def tick(_k):
        now = time.perf_counter()
        stamps.append(now - last[0])
        last[0] = now

    last[0] = time.perf_counter()
    pred_p, pred_v, stopped = safe_rollout(sim, episode, steps, tick)
    result = judge(pred_p, pred_v, episode, ckpt.spacing, stamps, stopped)
    row = {"case": case.case, "domain": case.domain, "label": case.label, "source": case.source,
           "detail": case.detail, **result}
    return row, pred_p


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="stability", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("-c", "--checkpoint", action="append", required=True, help="checkpoint(s) for the domain")
    parser.add_argument("--domain", required=True, help="base scene name (fluid_shake, rice_grip, box_bath, fluid_fall)")
    parser.add_argument("-o", "--output", type=Path, required=True)
    parser.add_argument("--cases", default=",".join(CASES), help=f"comma-separated subset of {','.join(CASES)}")
    parser.add_argument("--steps", type=int, default=None, help="limit every rollout to this many steps")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    unknown = set(args.cases.split(",")) - set(CASES)
    if unknown:
        parser.error(f"unknown case(s) {sorted(unknown)}; known: {', '.join(CASES)}")
    cases = build_cases(args.domain, args.cases.split(","), log=lambda m: print(m, file=sys.stderr))
    rows = []
    for c in args.checkpoint:
        ckpt = Checkpoint.load(c)
        for case in cases:
            row, _ = run_case(ckpt, case, args.steps)
            row["model"] = Path(ckpt.path).parent.name
            rows.append(row)
            print(f"{row['model']:32s} {case.label:34s} M3SE {row['position_m3se']:.3g}  "
                  f"failure {row['failure_step']} {row['failure_reason']}  strict {row['strict_failure_step']}  "
                  f"outside {row['outside_container_max']}  in gripper {row['inside_gripper_max']}  "
                  f"finite {row['finite']}")
    args.output.mkdir(parents=True, exist_ok=True)
    (args.output / "stability.json").write_text(json.dumps(rows, indent=1, default=float))
    print(f"wrote {args.output / 'stability.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""train: fit a learned simulator to a bag2data dataset.

    train --config config/models/tie_plus.yaml --data data/fluid_shake out=runs/fs_tie_plus
    torchrun --nproc-per-node 2 -m tie_ros.tools.train --config ... --data ...   (DDP)

One TrainConfig (defaults here, unknown keys rejected, `key=value` and
`model.key=value` overrides) is stored in every checkpoint with the model config,
weights, statistics and materials. Samples are (episode, frame t) pairs: the true
state at t (with velocity history) and the poses at t and t+1 predict v_{t+1}.
Scenes in a batch are concatenated, never padded.
"""
from __future__ import annotations

import argparse
import copy
import dataclasses
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from tie_ros.sim import checkpoint
from tie_ros.core.configs import ConfigError, from_dict, parse_overrides, read_mapping
from tie_ros.models import ModelConfig, SceneInput, build_model, make_batch, normalise_target
from tie_ros.core.metrics import m3se
from tie_ros.sim.rollout import (KinematicGeometry, PhysicsConfig, Simulator, history_length, rollout, scene_input,
                             state_from_episode)


@dataclass
class TrainConfig:
    data: str = ""                    # dataset folder written by bag2data
    out: str = "runs/train"           # best.pt, last.pt and train_log.csv go here
    model: ModelConfig = field(default_factory=ModelConfig)
    physics: PhysicsConfig = field(default_factory=PhysicsConfig)   # pushforward and validation rollouts step with it
    epochs: int = 5                   # passes (or steps_per_epoch chunks) over the training frames
    max_steps: int = 0                # stop after this many optimiser steps (0: no limit)
    max_minutes: float = 0.0          # stop after this wall time (0: no limit); same budget for every method
    batch_size: int = 4               # scenes per step
    lr: float = 8e-4                  # Adam, as the paper
    lr_factor: float = 0.8            # ReduceLROnPlateau on validation loss, as the paper
    lr_patience: int = 3              # epochs without a better validation loss before the lr drops
    schedule: str = "plateau"         # "plateau" (lr_factor/lr_patience) | "cosine" (warm-up, then to min_lr at max_steps)
    warmup_steps: int = 0             # cosine: steps of linear warm-up from lr/100
    min_lr: float = 1e-6              # cosine: the lr at max_steps
    grad_clip: float = 1.0            # gradient norm clip (0: off)
    ema_decay: float = 0.0            # weight average per step (0.999; 0: off): validated, selected and saved
    valid_samples: int = 256          # validation frames per epoch (fixed subset)
    steps_per_epoch: int = 0          # 0: one pass over the training frames
    seed: int = 0                     # weights, data order and noise
    device: str = "cpu"               # "cpu" or "cuda[:N]"
    threads: int = 1                  # torch CPU threads (0: all cores; 1 keeps its speed on a busy CPU)
    resume: str = ""                  # path to a last.pt to continue from
    log_every: int = 20               # progress-bar loss every this many steps
    valid_rollouts: int = 2           # validation episodes rolled out each epoch (0: off)
    valid_rollout_steps: int = 60     # steps per validation rollout; best_rollout.pt keeps the best
    # pushforward (Brandstetter et al. 2022, LagrangeBench): a share of the samples start
    # 1..pushforward_steps frames earlier and are stepped by the model itself (no
    # gradient) up to frame t, so the trained step sees the model's own drift and learns
    # to steer back to the true frame t+1. 0: off (input noise only).
    pushforward_steps: int = 0        # up to this many model steps before a sample (0: off)
    pushforward_share: float = 0.5    # share of the samples that are pushed forward


class FrameSampler:
    """Builds model inputs and normalised targets for (episode, frame) pairs."""

    def __init__(self, dataset, names: list[str], model_config, radius: float, noise_std: float,
                 pushforward_steps: int = 0, pushforward_share: float = 0.0):
        self.episodes = [dataset.episode(n) for n in names]
        self.geometry = [KinematicGeometry.from_shapes(e.container_walls, e.gripper_shapes, e.spacing)
                         for e in self.episodes]
        self.boundary = bool(model_config.boundary_features)
        self.index = [(i, t) for i, e in enumerate(self.episodes) for t in range(e.num_frames - 1)]
        self.model_config = model_config
        self.history = history_length(model_config)
        self.radius = radius
        self.noise_std = noise_std
        self.pushforward_steps = pushforward_steps
        self.pushforward_share = pushforward_share

    def __len__(self):
        return len(self.index)

    def sample(self, k: int, rng: np.random.Generator | None, push=None) -> tuple[SceneInput, np.ndarray]:
        """Input scene and true next velocities for sample k; with rng, input noise and
        (given push(i, state, frame, steps) -> state) pushforward."""
        i, t = self.index[k]
        episode = self.episodes[i]
        state = state_from_episode(episode, t, self.history)
        if push is not None and rng is not None and self.pushforward_steps and t > 0 \
                and rng.random() < self.pushforward_share:
            steps = min(t, int(rng.integers(1, self.pushforward_steps + 1)))
            pushed = push(i, state_from_episode(episode, t - steps, self.history), t - steps, steps)
            if pushed.is_finite():   # an untrained model can blow up: keep the true state then
                state = pushed
        if rng is not None and self.noise_std > 0:
            # Random walk over the velocity history whose last step has std noise_std (m/s);
            # the position carries the walk's integrated offset, so the target below asks
            # the model to steer back onto the true trajectory (GNS-style correction).
            step_std = self.noise_std / math.sqrt(self.history)
            walk = np.cumsum(rng.normal(0.0, step_std, size=state.velocity_history.shape), axis=0)
            state.velocity_history = state.velocity_history + walk
            state.positions = state.positions + walk.sum(axis=0) * episode.dt
        scene = scene_input(self.geometry[i], state, episode.container_poses[t + 1], episode.gripper_poses[t + 1],
                            episode.dt, self.radius, self.boundary)
        next_velocity = (episode.positions[t + 1] - state.positions) / episode.dt
        return scene, next_velocity


def model_stats(dataset_stats: dict, dt: float) -> dict:
    """The statistics the models normalise with. Datasets give accelerations in m/s^2;
    the models' acceleration target is the velocity change over one frame (m/s), so
    those statistics are scaled by dt (stored in this form in every checkpoint)."""
    stats = {k: list(v) for k, v in dataset_stats.items()}
    for key in ("acceleration_mean", "acceleration_std"):
        stats[key] = [float(x) * dt for x in dataset_stats[key]]
    return stats


class Pusher:
    """push(i, state, frame, steps): the model steps episode i's state from `frame` on,
    without gradient (the fast inference path), with the episode's true poses."""

    def __init__(self, model, sampler: FrameSampler, stats, model_config, materials, physics, device):
        self.sims = [episode_simulator(model, model_config, stats, materials, e, physics, device)
                     for e in sampler.episodes]
        self.sampler = sampler

    def __call__(self, i: int, state, frame: int, steps: int):
        sim, episode = self.sims[i], self.sampler.episodes[i]
        sim.set_rest_shapes(state)
        span = slice(frame + 1, frame + steps + 1)
        with torch.no_grad():
            for state in sim.unroll(state, episode.container_poses[span], episode.gripper_poses[span]):
                pass
        return state


def episode_simulator(model, model_config, stats, materials, episode, physics, device) -> Simulator:
    return Simulator.create(model, model_config, stats, materials, episode.container_walls, episode.gripper_shapes,
                            dt=episode.dt, spacing=episode.spacing, physics=physics, device=device)


def batch_loss(model, sampler: FrameSampler, indices, stats, model_config, num_materials, device, rng, push=None):
    """MSE of the normalised target over the dynamic particles of the concatenated scenes."""
    scenes, next_velocities = zip(*(sampler.sample(int(k), rng, push) for k in indices))
    batch = make_batch(list(scenes), model_config, stats, num_materials=num_materials).to(device)
    next_velocity = torch.as_tensor(np.concatenate(next_velocities), dtype=torch.float32, device=device)
    target = normalise_target(next_velocity, batch.current_velocity, stats, model_config)
    prediction = model(batch)
    return torch.mean((prediction - target) ** 2)


def rollout_error(model, sampler: FrameSampler, stats, model_config, materials, physics, steps, count) -> float:
    """Mean position M3SE of rollouts from frame 0 of the first `count` episodes: one-step
    loss alone picks models that drift, so checkpoints are also ranked by this."""
    errors = []
    device = str(next(model.parameters()).device)
    for episode in sampler.episodes[:count]:
        sim = episode_simulator(model, model_config, stats, materials, episode, physics, device)
        positions, _ = rollout(sim, episode, steps=steps)
        true = episode.positions[: len(positions)]
        errors.append(m3se(np.nan_to_num(positions[1:], nan=1e3), true[1:], episode.particle_material))
    return float(np.mean(errors)) if errors else math.nan


def cosine_factor(step: int, warmup: int, total: int, floor: float) -> float:
    """lr multiplier at `step`: linear from 1/100 to 1 over `warmup` steps, then a half
    cosine down to `floor` (min_lr / lr) at `total`, and `floor` after it."""
    if step < warmup:
        return 0.01 + 0.99 * step / warmup
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    return floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * progress))


def make_scheduler(cfg: TrainConfig, optimiser):
    """The learning-rate schedule; its state goes into last.pt, so a resume continues it."""
    if cfg.schedule == "plateau":
        return torch.optim.lr_scheduler.ReduceLROnPlateau(optimiser, factor=cfg.lr_factor, patience=cfg.lr_patience)
    if cfg.schedule != "cosine":
        raise ConfigError(f"schedule must be plateau or cosine, got {cfg.schedule!r}")
    if cfg.max_steps <= 0:
        raise ConfigError("schedule=cosine decays to min_lr at max_steps: set max_steps")
    if not 0 <= cfg.warmup_steps < cfg.max_steps or not 0 < cfg.min_lr <= cfg.lr:
        raise ConfigError("schedule=cosine needs 0 <= warmup_steps < max_steps and 0 < min_lr <= lr")
    floor = cfg.min_lr / cfg.lr
    return torch.optim.lr_scheduler.LambdaLR(
        optimiser, lambda step: cosine_factor(step, cfg.warmup_steps, cfg.max_steps, floor))


def apply_overrides(raw: dict) -> dict:
    """`model.hidden=64` → {"model": {"hidden": 64}}."""
    nested: dict = {}
    for key, value in raw.items():
        parts = key.split(".")
        node = nested
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        node[parts[-1]] = value
    return nested


def merge(base: dict, extra: dict) -> dict:
    out = dict(base)
    for key, value in extra.items():
        out[key] = merge(out.get(key) or {}, value) if isinstance(value, dict) else value
    return out


def load_config(config_path: str | None, data: str | None, overrides: list[str]) -> TrainConfig:
    raw = read_mapping(config_path) if config_path else {}
    raw = merge(raw, apply_overrides(parse_overrides(overrides)))
    if data:
        raw["data"] = data
    cfg = from_dict(TrainConfig, raw)
    if not cfg.data:
        raise ConfigError("no dataset given: pass --data DATASET (a folder written by bag2data)")
    return cfg


CHECK_ENV = "TIE_ROS_DDP_CHECK"


class Distributed:
    """torchrun sets RANK/WORLD_SIZE; without them this is a single process.

    With TIE_ROS_DDP_CHECK=FOLDER in the environment each rank also writes
    FOLDER/rank<k>.pt at the end ({"state_dict", "samples": the training sample indices
    of each of its steps}), so a test can check that the ranks ended with the same
    weights and trained on disjoint samples."""

    def __init__(self, device: str):
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        self.check_dir = os.environ.get(CHECK_ENV, "")
        self.samples: list[list[int]] = []
        if self.world > 1:
            import torch.distributed as dist
            dist.init_process_group("nccl" if device.startswith("cuda") else "gloo")
            if device.startswith("cuda"):
                torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))

    @property
    def main(self) -> bool:
        return self.rank == 0

    def wrap(self, model):
        if self.world == 1:
            return model
        from torch.nn.parallel import DistributedDataParallel
        return DistributedDataParallel(model, find_unused_parameters=True)

    def mean(self, value: float) -> float:
        if self.world == 1:
            return value
        import torch.distributed as dist
        tensor = torch.tensor([value], dtype=torch.float64)
        dist.all_reduce(tensor)
        return float(tensor.item()) / self.world

    def record(self, indices) -> None:
        if self.check_dir:
            self.samples.append([int(k) for k in indices])

    def write_check(self, model) -> None:
        if self.check_dir:
            state = {k: v.detach().cpu() for k, v in model.state_dict().items()}
            Path(self.check_dir).mkdir(parents=True, exist_ok=True)
            torch.save({"state_dict": state, "samples": self.samples}, Path(self.check_dir) / f"rank{self.rank}.pt")

    def close(self):
        if self.world > 1:
            import torch.distributed as dist
            dist.destroy_process_group()


def epoch_generators(seed: int, epoch: int, rank: int, world: int):
    """The epoch's data order (one permutation for all ranks, each takes its own slice,
    so the ranks train on disjoint samples) and this rank's noise and pushforward
    generator. Both depend on (seed, epoch, rank) alone, so a run resumed at an epoch
    draws exactly what the uninterrupted run would have, with no state to store."""
    order_seed, *rank_seeds = np.random.SeedSequence([seed, epoch]).spawn(1 + world)
    return np.random.default_rng(order_seed), np.random.default_rng(rank_seeds[rank])


class WeightAverage:
    """An exponential moving average of a model's weights (Polyak averaging): a copy
    whose parameters follow the trained ones with `decay` per step."""

    def __init__(self, model: torch.nn.Module, decay: float):
        self.decay = float(decay)
        self.model = copy.deepcopy(model).requires_grad_(False)

    @torch.no_grad()
    def update(self, model: torch.nn.Module) -> None:
        for mine, theirs in zip(self.model.parameters(), model.parameters()):
            mine.lerp_(theirs, 1.0 - self.decay)
        for mine, theirs in zip(self.model.buffers(), model.buffers()):
            mine.copy_(theirs)


def train(cfg: TrainConfig) -> dict:
    from tqdm import tqdm

    from tie_ros.data.dataset import load_dataset

    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    dist = Distributed(cfg.device)
    device = cfg.device
    if device.startswith("cuda") and dist.world > 1:
        device = f"cuda:{int(os.environ.get('LOCAL_RANK', '0'))}"

    dataset = load_dataset(cfg.data)
    info = dataset.info
    # the dataset's radius unless the config sets one on purpose (data_summary says which)
    radius_source = "config" if cfg.model.radius is not None else "dataset" if info.get("radius") else "1.8 spacings"
    radius = float(cfg.model.radius or info.get("radius") or 1.8 * info["spacing"])
    model_config = dataclasses.replace(cfg.model, radius=radius)
    stats = model_stats(dataset.stats, info["dt"])
    materials = dataset.materials
    if cfg.pushforward_steps < 0 or not 0.0 <= cfg.pushforward_share <= 1.0:
        raise ConfigError("pushforward_steps must be >= 0 and pushforward_share in [0, 1]")
    train_set = FrameSampler(dataset, dataset.split("train"), model_config, radius, model_config.input_noise,
                             cfg.pushforward_steps, cfg.pushforward_share)
    valid_names = dataset.split("valid") or dataset.split("train")[:1]
    valid_set = FrameSampler(dataset, valid_names, model_config, radius, 0.0)
    valid_rng = np.random.default_rng(cfg.seed + 1)
    valid_indices = valid_rng.choice(len(valid_set), size=min(cfg.valid_samples, len(valid_set)), replace=False)

    model = build_model(model_config, [m.name for m in materials]).to(device)
    ddp_model = dist.wrap(model)
    push = Pusher(model, train_set, stats, model_config, materials, cfg.physics, device) if cfg.pushforward_steps \
        else None
    if not 0.0 <= cfg.ema_decay < 1.0:
        raise ConfigError(f"ema_decay must be in [0, 1), got {cfg.ema_decay}")
    average = WeightAverage(model, cfg.ema_decay) if cfg.ema_decay else None
    evaluated = average.model if average else model   # what validation sees and the checkpoints hold
    optimiser = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    scheduler = make_scheduler(cfg, optimiser)
    epoch, step, best, best_rollout, elapsed_before = 0, 0, math.inf, math.inf, 0.0
    if cfg.resume:
        saved = checkpoint.Checkpoint.load(cfg.resume)
        state = saved.training
        if average is not None and "trained_state_dict" not in state:
            raise ConfigError(f"resume: {cfg.resume} was trained without ema_decay; resume it with ema_decay=0")
        model.load_state_dict(state["trained_state_dict"] if average else saved.state_dict)
        if average is not None:
            average.model.load_state_dict(saved.state_dict)
        optimiser.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        epoch, step, best = state["epoch"], state["step"], state["best_valid"]
        best_rollout = state.get("best_rollout", math.inf)
        elapsed_before = state.get("train_seconds", 0.0)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    log_path = out / "train_log.csv"
    if dist.main and not log_path.exists():
        log_path.write_text("epoch,step,seconds,train_loss,valid_loss,lr,valid_rollout_m3se\n")
    summary = {
        "dataset": str(cfg.data),
        "train_episodes": len(train_set.episodes), "valid_episodes": len(valid_set.episodes),
        "train_frames": len(train_set), "radius": radius, "radius_source": radius_source,
        "particles": [min(e.num_particles for e in train_set.episodes), max(e.num_particles for e in train_set.episodes)],
    }
    started = time.perf_counter() - elapsed_before
    budget_hit = False

    def save(name: str, valid_loss: float, train_loss: float, valid_rollout: float):
        checkpoint.Checkpoint.of_model(
            evaluated, model_config, materials=materials, domain=info.get("domain", ""), dt=info["dt"],
            radius=radius, spacing=info["spacing"], stats=stats, physics=cfg.physics, train_config=cfg,
            data_summary=summary,
            metrics={"valid_loss": valid_loss, "train_loss": train_loss, "epoch": epoch, "step": step,
                     "valid_rollout_m3se": valid_rollout, "valid_rollout_steps": cfg.valid_rollout_steps},
            training={"optimizer": optimiser.state_dict(), "scheduler": scheduler.state_dict(),
                      "epoch": epoch, "step": step, "best_valid": best, "best_rollout": best_rollout,
                      "train_seconds": time.perf_counter() - started,
                      # with averaging, the trained weights themselves (to resume from)
                      **({"trained_state_dict": model.state_dict()} if average else {})}).save(out / name)

    while epoch < cfg.epochs and not budget_hit:
        ddp_model.train()
        order_rng, rng = epoch_generators(cfg.seed, epoch, dist.rank, dist.world)
        order = order_rng.permutation(len(train_set))[dist.rank::dist.world]
        # from the shortest rank's slice: every rank must take as many steps (DDP syncs each one)
        per_epoch = cfg.steps_per_epoch or max(1, len(train_set) // dist.world // cfg.batch_size)
        bar = tqdm(range(per_epoch), desc=f"epoch {epoch + 1}/{cfg.epochs}", disable=not dist.main,
                   unit="it", file=sys.stderr, dynamic_ncols=True)
        losses = []
        for i in bar:
            chunk = order[(i * cfg.batch_size) % len(order):][:cfg.batch_size]
            dist.record(chunk)
            loss = batch_loss(ddp_model, train_set, chunk, stats, model_config, len(materials), device, rng, push)
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.grad_clip:
                torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            optimiser.step()
            if average is not None:
                average.update(model)
            step += 1
            if cfg.schedule == "cosine":
                scheduler.step()
            losses.append(float(loss.item()))
            if i % cfg.log_every == 0:
                bar.set_postfix(loss=f"{np.mean(losses[-cfg.log_every:]):.4f}")
            if (cfg.max_steps and step >= cfg.max_steps) or \
                    (cfg.max_minutes and time.perf_counter() - started >= 60 * cfg.max_minutes):
                budget_hit = True
                break
        bar.close()
        ddp_model.eval()
        with torch.no_grad():
            valid_losses = [float(batch_loss(evaluated, valid_set, valid_indices[j:j + cfg.batch_size], stats,
                                             model_config, len(materials), device, None).item())
                            for j in range(0, len(valid_indices), cfg.batch_size)]
            valid_rollout = (rollout_error(evaluated, valid_set, stats, model_config, materials, cfg.physics,
                                           cfg.valid_rollout_steps, cfg.valid_rollouts)
                             if cfg.valid_rollouts and dist.main else math.nan)
        valid_loss = dist.mean(float(np.mean(valid_losses)))
        train_loss = dist.mean(float(np.mean(losses)) if losses else math.nan)
        if cfg.schedule == "plateau":
            scheduler.step(valid_loss)
        epoch += 1
        if dist.main:
            seconds = time.perf_counter() - started
            lr = optimiser.param_groups[0]["lr"]
            with log_path.open("a") as log:
                log.write(f"{epoch},{step},{seconds:.1f},{train_loss:.6g},{valid_loss:.6g},{lr:.3g},"
                          f"{valid_rollout:.6g}\n")
            print(f"epoch {epoch}: train {train_loss:.5f}  valid {valid_loss:.5f}  "
                  f"valid rollout M3SE {valid_rollout:.3g}  lr {lr:.2e}  {step} steps  {seconds / 60:.1f} min",
                  file=sys.stderr)
            if valid_loss < best:
                best = valid_loss
                save("best.pt", valid_loss, train_loss, valid_rollout)
            if valid_rollout < best_rollout:
                best_rollout = valid_rollout
                save("best_rollout.pt", valid_loss, train_loss, valid_rollout)
            save("last.pt", valid_loss, train_loss, valid_rollout)
    dist.write_check(model)
    dist.close()
    return {"best_valid": best, "steps": step, "epochs": epoch, "seconds": time.perf_counter() - started}


def main(argv=None) -> int:
    from tie_ros.core.configs import describe
    parser = argparse.ArgumentParser(prog="train", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog="Overrides: key=value for the keys below (model.key=value, "
                                            "physics.key=value for the sections), converted to the key's type "
                                            "and checked; a --config YAML file sets the same keys "
                                            "(config/models/*.yaml). Keys and defaults:\n"
                                            + "\n".join(describe(TrainConfig)))
    parser.add_argument("--config", help="YAML file with TrainConfig fields (model: nested)")
    parser.add_argument("--data", help="dataset folder written by bag2data")
    parser.add_argument("overrides", nargs="*", help="key=value overrides")
    args = parser.parse_args(argv)
    try:
        cfg = load_config(args.config, args.data, args.overrides)
        result = train(cfg)
    except (ConfigError, checkpoint.CheckpointError, FileNotFoundError) as err:
        print(f"train: {err}", file=sys.stderr)
        return 2
    except Exception as err:  # dataset errors carry their own one-line message
        if type(err).__name__ in {"DatasetError"}:
            print(f"train: {err}", file=sys.stderr)
            return 2
        raise
    print(f"trained {result['steps']} steps, {result['epochs']} epochs in {result['seconds'] / 60:.1f} min; "
          f"best valid loss {result['best_valid']:.5f}; checkpoints in {cfg.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

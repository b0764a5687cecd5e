"""train: fit a learned simulator to a bag2data dataset.

    train --config config/models/tie_plus.yaml --data data/fluid_shake out=runs/fs_tie_plus
    torchrun --nproc-per-node 2 -m tie_ros.tools.train --config ... --data ...   (DDP)

One TrainConfig (defaults here, unknown keys rejected, `key=value` and
`model.key=value` overrides) is stored in every checkpoint with the model config,
weights, statistics and materials. Samples are (episode, frame t) pairs: the true
state at t (with velocity history) and the poses at t and t+1 predict v_{t+1}.
Scenes in a batch are concatenated, never padded (samples and losses: train_samples).

train() is the loop: load_training_data (the dataset's samplers, statistics, radius),
a Trainer (model, optimiser, schedule, weight average; resume from a last.pt), then per
epoch Trainer.train_epoch (the steps), validate, and end_epoch (log, best.pt,
best_rollout.pt, last.pt: checkpoint.Checkpoint with the resume state).
"""
from __future__ import annotations

import argparse
import copy
import dataclasses
import math
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from tie_ros.core.configs import ConfigError, describe, from_dict, parse_overrides, read_mapping
from tie_ros.core.symmetry import AUGMENTS
from tie_ros.data.dataset import load_dataset
from tie_ros.models import ModelConfig, build_model
from tie_ros.sim import checkpoint
from tie_ros.sim.rollout import PhysicsConfig
from tie_ros.tools.train_dist import Distributed, epoch_generators
from tie_ros.tools.train_samples import (FrameSampler, Pusher, batch_loss, episode_simulators, model_stats,
                                        rollout_error, unrolled_loss)


# train_log.csv, a row per epoch: seconds is wall time, train_cpu_seconds this process's CPU
# time in training steps (validation not counted: what budget_clock=cpu counts)
LOG_COLUMNS = ("epoch", "step", "seconds", "train_loss", "valid_loss", "lr", "valid_rollout_m3se",
               "train_cpu_seconds")


@dataclass
class TrainConfig:
    data: str = ""                    # dataset folder written by bag2data
    out: str = "runs/train"           # best.pt, last.pt and train_log.csv go here
    model: ModelConfig = field(default_factory=ModelConfig)
    physics: PhysicsConfig = field(default_factory=PhysicsConfig)   # pushforward and validation rollouts step with it
    epochs: int = 5                   # passes (or steps_per_epoch chunks) over the training frames
    max_steps: int = 0                # stop after this many optimiser steps (0: no limit)
    max_minutes: float = 0.0          # stop after this much time (0: no limit); same budget for every method
    snapshot_minutes: float = 0.0     # also keep what a run of this smaller budget would have selected: there
                                      # the epoch ends early and is validated, and best_rollout.pt is copied
                                      # to best_rollout_<N>min.pt (one long run gives the short point too)
    budget_clock: str = "wall"        # what max_minutes counts: "wall" (everything) | "cpu" (this process's CPU
                                      # time in training steps: equal budgets on a shared machine, and a model
                                      # that is slow to validate is not charged for its validation)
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
    # unrolled loss (backpropagation through time): each sample is stepped this many times
    # by the model, the state advanced as in a rollout (constraints, rigid bodies), and the
    # position error of every step counts, its gradient reaching the earlier steps. 1: the
    # one-step loss. Combines with pushforward (the unroll starts from the pushed state).
    unroll_steps: int = 1             # model steps per sample in the loss (1: one-step loss; else unrolled)
    augment: str = "none"             # symmetry of each training sample about gravity (core.symmetry): "none",
                                      # "mirror" (x -> -x, y -> -y at random) or "dihedral" (also x <-> y)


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
    problem = checkpoint.device_problem(cfg.device)
    if problem:
        raise ConfigError(problem)
    return cfg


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


@dataclass
class TrainingData:
    """What a run reads from its dataset: the model config with the radius it trains
    with, the statistics it normalises with, the materials, the training and validation
    samplers and the fixed validation frames."""

    info: dict                  # the dataset's scene facts (domain, dt, spacing, radius)
    model_config: ModelConfig
    radius_source: str          # "config" | "dataset" | "1.8 spacings"
    stats: dict
    materials: list
    train_set: FrameSampler
    valid_set: FrameSampler
    valid_indices: np.ndarray

    @property
    def radius(self) -> float:
        return float(self.model_config.radius)

    def summary(self, cfg: TrainConfig) -> dict:
        """data_summary of every checkpoint."""
        sizes = [e.num_particles for e in self.train_set.episodes]
        return {"dataset": str(cfg.data), "train_episodes": len(self.train_set.episodes),
                "valid_episodes": len(self.valid_set.episodes), "train_frames": len(self.train_set),
                "radius": self.radius, "radius_source": self.radius_source, "particles": [min(sizes), max(sizes)]}


def load_training_data(cfg: TrainConfig) -> TrainingData:
    dataset = load_dataset(cfg.data)
    info = dataset.info
    # the dataset's radius unless the config sets one on purpose (data_summary says which)
    radius_source = "config" if cfg.model.radius is not None else "dataset" if info.get("radius") else "1.8 spacings"
    radius = float(cfg.model.radius or info.get("radius") or 1.8 * info["spacing"])
    model_config = dataclasses.replace(cfg.model, radius=radius)
    stats = model_stats(dataset.stats, info["dt"])
    if cfg.pushforward_steps < 0 or not 0.0 <= cfg.pushforward_share <= 1.0:
        raise ConfigError("pushforward_steps must be >= 0 and pushforward_share in [0, 1]")
    if cfg.augment not in AUGMENTS:
        raise ConfigError(f"augment must be one of {', '.join(AUGMENTS)}, got {cfg.augment!r}")
    if not 1 <= cfg.unroll_steps <= 20:
        raise ConfigError(f"unroll_steps must be in [1, 20] (1: the one-step loss), got {cfg.unroll_steps}")
    if cfg.unroll_steps > 1 and cfg.augment != "none":
        raise ConfigError("unroll_steps > 1 steps the episode's own scene: set augment=none")
    train_set = FrameSampler(dataset, dataset.split("train"), model_config, radius, model_config.input_noise,
                             cfg.pushforward_steps, cfg.pushforward_share, cfg.augment)
    valid_names = dataset.split("valid") or dataset.split("train")[:1]
    valid_set = FrameSampler(dataset, valid_names, model_config, radius, 0.0)
    valid_rng = np.random.default_rng(cfg.seed + 1)
    valid_indices = valid_rng.choice(len(valid_set), size=min(cfg.valid_samples, len(valid_set)), replace=False)
    return TrainingData(info, model_config, radius_source, stats, dataset.materials, train_set, valid_set,
                        valid_indices)


@dataclass
class Progress:
    """Where a run stands; last.pt keeps it (checkpoint.Checkpoint.training) to resume."""

    epoch: int = 0
    step: int = 0
    best_valid: float = math.inf
    best_rollout: float = math.inf
    seconds_before: float = 0.0     # training seconds of the run(s) this one resumes
    cpu_seconds_before: float = 0.0  # and their CPU seconds
    validation_cpu_before: float = 0.0  # of which validating


class Trainer:
    """One run: the model, its optimiser, learning-rate schedule and weight average,
    the progress counters and the run folder (checkpoints, train_log.csv)."""

    def __init__(self, cfg: TrainConfig, data: TrainingData, dist: Distributed, device: str):
        self.cfg, self.data, self.dist, self.device = cfg, data, dist, device
        self.model = build_model(data.model_config, [m.name for m in data.materials]).to(device)
        self.ddp_model = dist.wrap(self.model, ddp=cfg.unroll_steps == 1)
        self.sims = episode_simulators(self.model, data.train_set, data.stats, data.model_config, data.materials,
                                       cfg.physics, device) if cfg.pushforward_steps or cfg.unroll_steps > 1 else []
        self.push = Pusher(self.sims, data.train_set) if cfg.pushforward_steps else None
        if not 0.0 <= cfg.ema_decay < 1.0:
            raise ConfigError(f"ema_decay must be in [0, 1), got {cfg.ema_decay}")
        self.average = WeightAverage(self.model, cfg.ema_decay) if cfg.ema_decay else None
        self.evaluated = self.average.model if self.average else self.model   # what validation sees and the checkpoints hold
        self.optimiser = torch.optim.Adam(self.model.parameters(), lr=cfg.lr)
        self.scheduler = make_scheduler(cfg, self.optimiser)
        self.progress = Progress()
        self.out = Path(cfg.out)
        self.log_path = self.out / "train_log.csv"
        self.summary = data.summary(cfg)
        if cfg.snapshot_minutes and not cfg.valid_rollouts:
            raise ConfigError("snapshot_minutes keeps a best_rollout.pt: it needs valid_rollouts > 0")
        if cfg.budget_clock not in ("wall", "cpu"):
            raise ConfigError(f"budget_clock must be wall or cpu, got {cfg.budget_clock!r}")
        self.started, self.cpu_started = time.perf_counter(), time.process_time()

    def resume(self, path: str) -> None:
        """Weights, optimiser, schedule and progress from a last.pt this trainer wrote."""
        saved = checkpoint.Checkpoint.load(path)
        state = saved.training
        if self.average is not None and "trained_state_dict" not in state:
            raise ConfigError(f"resume: {path} was trained without ema_decay; resume it with ema_decay=0")
        self.model.load_state_dict(state["trained_state_dict"] if self.average else saved.state_dict)
        if self.average is not None:
            self.average.model.load_state_dict(saved.state_dict)
        self.optimiser.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.progress = Progress(state["epoch"], state["step"], state["best_valid"],
                                 state.get("best_rollout", math.inf), state.get("train_seconds", 0.0),
                                 state.get("train_cpu_seconds", 0.0), state.get("validation_cpu_seconds", 0.0))

    def start(self) -> None:
        """The run folder and its log (kept and appended to by a resumed run); the clock."""
        self.out.mkdir(parents=True, exist_ok=True)
        if self.dist.main and not self.log_path.exists():
            self.log_path.write_text(",".join(LOG_COLUMNS) + "\n")
        # a log begun before train_cpu_seconds was a column keeps its columns
        self.log_cpu = True
        if self.log_path.exists():
            with self.log_path.open() as log:
                self.log_cpu = "train_cpu_seconds" in log.readline()
        self.started = time.perf_counter() - self.progress.seconds_before
        self.cpu_started = time.process_time() - self.progress.cpu_seconds_before
        self.validation_cpu = self.progress.validation_cpu_before
        self.snapshot_kept, self.snapshot_now = self.snapshot_path().is_file(), False

    def seconds(self) -> float:
        return time.perf_counter() - self.started

    def cpu_seconds(self) -> float:
        return time.process_time() - self.cpu_started

    def train_cpu_seconds(self) -> float:
        """CPU time in training steps: this process's, less its validation's."""
        return self.cpu_seconds() - self.validation_cpu

    def budget_seconds(self) -> float:
        return self.train_cpu_seconds() if self.cfg.budget_clock == "cpu" else self.seconds()

    def snapshot_path(self) -> Path:
        return self.out / f"best_rollout_{self.cfg.snapshot_minutes:g}min.pt"

    def snapshot_due(self) -> bool:
        """The budget clock has passed snapshot_minutes and the snapshot is not kept yet."""
        return bool(self.cfg.snapshot_minutes and not self.snapshot_kept
                    and self.budget_seconds() >= 60 * self.cfg.snapshot_minutes)

    def keep_snapshot(self) -> None:
        """After the validation of an epoch that the snapshot ended (on every rank alike)."""
        if not self.snapshot_now:
            return
        if self.dist.main:
            shutil.copyfile(self.out / "best_rollout.pt", self.snapshot_path())
        self.snapshot_kept, self.snapshot_now = True, False

    def out_of_budget(self) -> bool:
        cfg = self.cfg
        return bool((cfg.max_steps and self.progress.step >= cfg.max_steps)
                    or (cfg.max_minutes and self.budget_seconds() >= 60 * cfg.max_minutes))

    def train_step(self, chunk, rng) -> float:
        """One optimiser step on the samples `chunk` -> its loss."""
        cfg, data = self.cfg, self.data
        self.dist.record(chunk)
        self.optimiser.zero_grad(set_to_none=True)
        if cfg.unroll_steps > 1:
            # several forwards before one backward: the gradients are averaged over the
            # ranks by hand (DDP's hooks expect one forward per backward)
            loss = unrolled_loss(self.model, data.train_set, chunk, data.stats, data.model_config,
                                 len(data.materials), self.device, rng, self.sims, cfg.unroll_steps, self.push).mean()
            loss.backward()
            self.dist.average_gradients(self.model)
        else:
            loss = batch_loss(self.ddp_model, data.train_set, chunk, data.stats, data.model_config,
                              len(data.materials), self.device, rng, self.push)
            loss.backward()
        if cfg.grad_clip:
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), cfg.grad_clip)
        self.optimiser.step()
        if self.average is not None:
            self.average.update(self.model)
        self.progress.step += 1
        if cfg.schedule == "cosine":
            self.scheduler.step()
        return float(loss.item())

    def train_epoch(self) -> tuple[list[float], bool]:
        """One epoch of steps -> (their losses, whether the step or time budget ran out)."""
        cfg, dist, train_set = self.cfg, self.dist, self.data.train_set
        self.ddp_model.train()
        order_rng, rng = epoch_generators(cfg.seed, self.progress.epoch, dist.rank, dist.world)
        order = order_rng.permutation(len(train_set))[dist.rank::dist.world]
        # from the shortest rank's slice: every rank must take as many steps (DDP syncs each one)
        per_epoch = cfg.steps_per_epoch or max(1, len(train_set) // dist.world // cfg.batch_size)
        bar = tqdm(range(per_epoch), desc=f"epoch {self.progress.epoch + 1}/{cfg.epochs}", disable=not dist.main,
                   unit="it", file=sys.stderr, dynamic_ncols=True)
        losses, budget_hit = [], False
        for i in bar:
            losses.append(self.train_step(order[(i * cfg.batch_size) % len(order):][:cfg.batch_size], rng))
            if i % cfg.log_every == 0:
                bar.set_postfix(loss=f"{np.mean(losses[-cfg.log_every:]):.4f}")
            budget_hit, self.snapshot_now = self.dist.any(self.out_of_budget(), self.snapshot_due())
            if budget_hit or self.snapshot_now:   # a snapshot: validated, then kept by keep_snapshot
                break
        bar.close()
        return losses, budget_hit

    def validate(self) -> tuple[float, float]:
        """The one-step loss on the fixed validation frames (mean over the ranks) and the
        validation rollouts' M3SE (the main rank's; NaN on the others or when off)."""
        cfg, data = self.cfg, self.data
        started = time.process_time()
        self.ddp_model.eval()
        with torch.no_grad():
            losses = [float(batch_loss(self.evaluated, data.valid_set, data.valid_indices[j:j + cfg.batch_size],
                                       data.stats, data.model_config, len(data.materials), self.device, None).item())
                      for j in range(0, len(data.valid_indices), cfg.batch_size)]
            rollout_m3se = (rollout_error(self.evaluated, data.valid_set, data.stats, data.model_config,
                                          data.materials, cfg.physics, cfg.valid_rollout_steps, cfg.valid_rollouts)
                            if cfg.valid_rollouts and self.dist.main else math.nan)
        self.validation_cpu += time.process_time() - started
        return self.dist.mean(float(np.mean(losses))), rollout_m3se

    def end_epoch(self, losses: list[float], valid_loss: float, valid_rollout: float) -> None:
        """The plateau schedule's step, then (main rank) the log line and the checkpoints."""
        train_loss = self.dist.mean(float(np.mean(losses)) if losses else math.nan)
        if self.cfg.schedule == "plateau":
            self.scheduler.step(valid_loss)
        self.progress.epoch += 1
        if not self.dist.main:
            return
        self.log(train_loss, valid_loss, valid_rollout)
        p = self.progress
        metrics = {"valid_loss": valid_loss, "train_loss": train_loss, "epoch": p.epoch, "step": p.step,
                   "valid_rollout_m3se": valid_rollout, "valid_rollout_steps": self.cfg.valid_rollout_steps}
        if valid_loss < p.best_valid:
            p.best_valid = valid_loss
            self.save("best.pt", metrics)
        if valid_rollout < p.best_rollout:
            p.best_rollout = valid_rollout
            self.save("best_rollout.pt", metrics)
        self.save("last.pt", metrics)

    def log(self, train_loss: float, valid_loss: float, valid_rollout: float) -> None:
        seconds, step = self.seconds(), self.progress.step
        lr = self.optimiser.param_groups[0]["lr"]
        # to the ms: a tiny run's epoch takes tens of ms
        cpu = f",{self.train_cpu_seconds():.3f}" if self.log_cpu else ""
        with self.log_path.open("a") as log:
            log.write(f"{self.progress.epoch},{step},{seconds:.3f},{train_loss:.6g},{valid_loss:.6g},{lr:.3g},"
                      f"{valid_rollout:.6g}{cpu}\n")
        print(f"epoch {self.progress.epoch}: train {train_loss:.5f}  valid {valid_loss:.5f}  "
              f"valid rollout M3SE {valid_rollout:.3g}  lr {lr:.2e}  {step} steps  {seconds / 60:.1f} min",
              file=sys.stderr)

    def save(self, name: str, metrics: dict) -> None:
        """The evaluated weights with everything to run them, and the state to resume from."""
        cfg, data, p = self.cfg, self.data, self.progress
        training = {"optimizer": self.optimiser.state_dict(), "scheduler": self.scheduler.state_dict(),
                    "epoch": p.epoch, "step": p.step, "best_valid": p.best_valid, "best_rollout": p.best_rollout,
                    "train_seconds": self.seconds(), "train_cpu_seconds": self.cpu_seconds(),
                    "validation_cpu_seconds": self.validation_cpu, "cpu": checkpoint.cpu_model(),
                    # with averaging, the trained weights themselves (to resume from)
                    **({"trained_state_dict": self.model.state_dict()} if self.average else {})}
        checkpoint.Checkpoint.of_model(
            self.evaluated, data.model_config, materials=data.materials, domain=data.info.get("domain", ""),
            dt=data.info["dt"], radius=data.radius, spacing=data.info["spacing"], stats=data.stats,
            physics=cfg.physics, train_config=cfg, data_summary=self.summary, metrics=dict(metrics),
            training=training).save(self.out / name)


def train(cfg: TrainConfig) -> dict:
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    dist = Distributed(cfg.device)
    device = dist.device(cfg.device)
    trainer = Trainer(cfg, load_training_data(cfg), dist, device)
    if cfg.resume:
        trainer.resume(cfg.resume)
    trainer.start()
    budget_hit = False
    while trainer.progress.epoch < cfg.epochs and not budget_hit:
        losses, budget_hit = trainer.train_epoch()
        trainer.end_epoch(losses, *trainer.validate())
        trainer.keep_snapshot()
    dist.write_check(trainer.model)
    dist.close()
    p = trainer.progress
    return {"best_valid": p.best_valid, "steps": p.step, "epochs": p.epoch, "seconds": trainer.seconds()}


def main(argv=None) -> int:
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

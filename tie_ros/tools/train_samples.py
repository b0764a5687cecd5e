"""Training samples and losses for tools.train: (episode, frame) pairs as model inputs
and targets (with input noise and pushforward), the model's own steps for pushforward,
the one-step loss of a batch and the validation rollouts' error."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch

from tie_ros.core import symmetry
from tie_ros.core.metrics import m3se
from tie_ros.models import SceneInput, denormalise, make_batch, normalise_target
from tie_ros.sim.rollout import (KinematicGeometry, Simulator, history_length, rollout, scene_input,
                                 state_from_episode)


class FrameSampler:
    """Builds model inputs and normalised targets for (episode, frame) pairs."""

    def __init__(self, dataset, names: list[str], model_config, radius: float, noise_std: float,
                 pushforward_steps: int = 0, pushforward_share: float = 0.0, augment: str = "none"):
        self.episodes = [dataset.episode(n) for n in names]
        self.geometry = [KinematicGeometry.from_shapes(e.container_walls, e.gripper_shapes, e.spacing)
                         for e in self.episodes]
        self.maps = symmetry.AUGMENTS[augment]
        self.mapped_geometry: dict[tuple[int, int], KinematicGeometry] = {}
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
        _, _, geometry, state, poses, next_velocity = self.start(k, rng, push)
        episode = self.episodes[self.index[k][0]]
        return scene_input(geometry, state, *poses, episode.dt, self.radius, self.boundary), next_velocity

    def start(self, k: int, rng: np.random.Generator | None, push=None):
        """Sample k before the model: (episode index, frame, kinematic geometry, input state,
        next poses, true next velocities), with sample()'s noise, pushforward and symmetry."""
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
        next_velocity = (episode.positions[t + 1] - state.positions) / episode.dt
        poses = episode.container_poses[t + 1], episode.gripper_poses[t + 1]
        geometry = self.geometry[i]
        if rng is not None and len(self.maps) > 1:
            k = int(rng.integers(len(self.maps)))
            if k:
                geometry, state, poses, next_velocity = self._mapped(i, k, state, poses, next_velocity)
        return i, t, geometry, state, poses, next_velocity

    def _mapped(self, i: int, k: int, state, poses, next_velocity):
        """The sample under symmetry map k (core.symmetry): the same physics, another scene."""
        a = self.maps[k]
        if (i, k) not in self.mapped_geometry:
            e = self.episodes[i]
            self.mapped_geometry[i, k] = KinematicGeometry.from_shapes(
                symmetry.map_shapes(a, e.container_walls), symmetry.map_shapes(a, e.gripper_shapes), e.spacing)
        state = dataclasses.replace(state, positions=symmetry.map_points(a, state.positions),
                                    velocity_history=symmetry.map_points(a, state.velocity_history),
                                    container_pose=symmetry.map_poses(a, state.container_pose),
                                    gripper_poses=symmetry.map_poses(a, state.gripper_poses))
        poses = tuple(symmetry.map_poses(a, pose) for pose in poses)
        return self.mapped_geometry[i, k], state, poses, symmetry.map_points(a, next_velocity)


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

    def __init__(self, sims: list[Simulator], sampler: FrameSampler):
        self.sims, self.sampler = sims, sampler

    def __call__(self, i: int, state, frame: int, steps: int):
        sim, episode = self.sims[i], self.sampler.episodes[i]
        sim.set_rest_shapes(state)
        span = slice(frame + 1, frame + steps + 1)
        with torch.no_grad():
            for state in sim.unroll(state, episode.container_poses[span], episode.gripper_poses[span]):
                pass
        return state


def episode_simulators(model, sampler: FrameSampler, stats, model_config, materials, physics, device):
    """One Simulator per training episode (pushforward and the unrolled loss step with them)."""
    return [episode_simulator(model, model_config, stats, materials, e, physics, device) for e in sampler.episodes]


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


@dataclasses.dataclass
class Unrolled:
    """One sample of the unrolled loss: its episode, start frame and current state, with
    the state's dependence on the earlier predictions (dp, dvh: numerically zero, they
    carry the gradient of the positions and velocity history)."""

    i: int
    t: int
    state: object
    dp: torch.Tensor
    dvh: torch.Tensor

    def poses(self, episode, step: int):
        return episode.container_poses[self.t + step], episode.gripper_poses[self.t + step]


def unrolled_loss(model, sampler: FrameSampler, indices, stats, model_config, num_materials, device, rng,
                  sims: list[Simulator], steps: int, push=None) -> torch.Tensor:
    """batch_loss through `steps` model steps from each sample (backpropagation through
    time) -> the loss of each step (steps,); the trainer takes their mean.

    After a step the model's velocities advance the state as a rollout does
    (Simulator.advance: rigid bodies, constraints, whose moves pass the gradient
    unchanged), and the next step's input is that state, its positions and velocities
    still functions of the earlier predictions. A step's loss is its position error
    against the true frame in units of the one-step target (dt times the acceleration
    std), so step 1 is batch_loss's loss. A sample stops at its episode's end or when its
    state is not finite (an untrained model can blow up)."""
    live = []
    for k in indices:
        i, t, _, state, _, _ = sampler.start(int(k), rng, push)
        sims[i].set_rest_shapes(state)
        n = len(state.positions)
        live.append(Unrolled(i, t, state, torch.zeros(n, 3, device=device),
                             torch.zeros(len(state.velocity_history), n, 3, device=device)))
    scale = torch.as_tensor(np.asarray(stats["acceleration_std"], np.float32).reshape(3), device=device)
    losses = []
    for step in range(1, steps + 1):
        live = [x for x in live if x.t + step < sampler.episodes[x.i].num_frames and x.state.is_finite()]
        if not live:
            break
        velocity = _unrolled_step(model, sampler, live, step, stats, model_config, num_materials, device, sims)
        # the state's offset from the true frame, in float64 before the cast (a few mm
        # between positions of tenths of a metre)
        gap = np.concatenate([x.state.positions - sampler.episodes[x.i].positions[x.t + step] for x in live])
        gap = torch.as_tensor(gap, dtype=torch.float32, device=device) + torch.cat([x.dp for x in live])
        dt = float(sims[live[0].i].dt)
        losses.append(torch.mean(((gap + velocity * dt) / (dt * scale)) ** 2))
        if step < steps:
            _advance(sampler, live, step, velocity, sims)
    return torch.stack(losses)


def _unrolled_step(model, sampler, live, step, stats, cfg, num_materials, device, sims) -> torch.Tensor:
    """The model's next velocities (m/s) for the live samples' states, a function of the
    earlier steps' predictions through the positions and velocity history it reads."""
    scenes = []
    for x in live:
        sim = sims[x.i]
        poses = x.poses(sampler.episodes[x.i], step)
        scenes.append(scene_input(sim.geometry, x.state, *poses, sim.dt, sim.radius, sampler.boundary))
    batch = make_batch(scenes, cfg, stats, num_materials=num_materials).to(device)
    dynamic = torch.nonzero(batch.dynamic).flatten()   # each scene's particles, scene after scene
    dp = torch.cat([x.dp for x in live])
    dvh = torch.cat([x.dvh[-cfg.history:] for x in live], 1)
    std = {key: torch.as_tensor(np.asarray(stats[key], np.float32).reshape(3), device=device)
           for key in ("position_std", "velocity_std")}
    batch.rel_positions = batch.rel_positions.index_add(0, dynamic, dp / float(cfg.radius))
    batch.positions_z = batch.positions_z.index_add(0, dynamic, dp / std["position_std"])
    batch.velocity_history = batch.velocity_history.index_add(1, dynamic, dvh / std["velocity_std"])
    return denormalise(model(batch), stats, cfg, batch.current_velocity + dvh[-1])


def _advance(sampler, live, step, velocity, sims) -> None:
    """Each live sample's state one step on, by its simulator, with the model's velocities."""
    numeric = velocity.detach().cpu().numpy().astype(np.float64)
    change = velocity - velocity.detach()
    offset = 0
    for x in live:
        n = len(x.state.positions)
        sim = sims[x.i]
        x.state = sim.advance(x.state, numeric[offset:offset + n], *x.poses(sampler.episodes[x.i], step))
        x.dp = x.dp + change[offset:offset + n] * sim.dt
        x.dvh = torch.cat([x.dvh[1:], change[offset:offset + n][None]], 0)
        offset += n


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

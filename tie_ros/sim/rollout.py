"""Stepping a learned simulator through a scene: kinematic objects from poses, one
model step, rigid projection, the scene's hard constraints, integration.
Simulator.step is the one step function: the trainer (pushforward, validation
rollouts), evaluate, the stability suite, the report, the twin and the preview
worker all step through it (Simulator.unroll is the one loop over a pose sequence),
so a change to the physics happens here and nowhere else.

A step maps the state at frame t and the kinematic poses at t and t+1 to the
state at t+1: v_{t+1} from the model, p_{t+1} = p_t + v_{t+1} dt (the teacher
records backward-difference velocities, so this integration is exact on truth);
then rigid bodies are fitted, and with PhysicsConfig.constraints == "project" every
particle that ended inside a wall or gripper, or outside the container, is moved to
the nearest allowed point (tie_ros.core.constraints) and its velocity set to the one that
the corrected position implies: the normal velocity into a wall goes, the
tangential one stays (the teacher's walls are frictionless for water).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch
from scipy.spatial import cKDTree

from tie_ros.core.constraints import SceneConstraints
from tie_ros.core.episode import BoxShape, Episode
from tie_ros.core.kinematics import compose, sample_box_surface, transform_points
from tie_ros.models import SceneInput, denormalise, make_batch
from tie_ros.core.neighbours import grid_neighbours, near_points
from tie_ros.core.rigid import project_rigid


CONSTRAINTS = ("none", "project")


@dataclass
class PhysicsConfig:
    """What the step does around the model (stored in every checkpoint)."""

    constraints: str = "project"      # "project": hard wall/floor/gripper constraints after each step; "none"
    margin_spacings: float = 0.5      # allowed distance of a particle centre from a surface, in spacings
                                      # (the teacher's collider margin)

    def __post_init__(self):
        if self.constraints not in CONSTRAINTS:
            raise ValueError(f"constraints must be one of {', '.join(CONSTRAINTS)}, got {self.constraints!r}")
        if not 0.0 <= self.margin_spacings <= 2.0:
            raise ValueError(f"margin_spacings must be in [0, 2], got {self.margin_spacings}")


@dataclass
class KinematicGeometry:
    """Surface samples of the container walls and grippers, in their local frames, and
    the solid boxes themselves (constraints, leak counts, boundary features)."""

    wall_points: list[np.ndarray]
    wall_offsets: list[list[float]]
    gripper_points: list[np.ndarray]
    gripper_offsets: list[list[float]]
    solids: SceneConstraints | None = None

    @classmethod
    def from_shapes(cls, walls: list[BoxShape], grippers: list[BoxShape], spacing: float,
                    margin_spacings: float = 0.5) -> "KinematicGeometry":
        def sample(shape):
            return sample_box_surface(np.asarray(shape.half_extents, dtype=np.float64), spacing)
        return cls([sample(w) for w in walls], [list(w.offset) for w in walls],
                   [sample(g) for g in grippers], [list(g.offset) for g in grippers],
                   SceneConstraints(walls, grippers, margin_spacings * spacing))

    @property
    def num_grippers(self) -> int:
        return len(self.gripper_points)

    def points(self, container_pose: np.ndarray, gripper_poses: np.ndarray) -> np.ndarray:
        """World positions of every surface sample for the given poses, (K, 3), read-only.
        The last two results are kept: each step asks for this step's and the next
        step's poses, and the next step asks for the same ones again."""
        key = np.asarray(container_pose, np.float64).tobytes() + np.asarray(gripper_poses, np.float64).tobytes()
        recent = self.__dict__.get("_recent_points", ())   # ((key, points), ...), replaced atomically
        for k, pts in recent:
            if k == key:
                return pts
        parts = [transform_points(pts, compose(container_pose, off)) for pts, off in zip(self.wall_points, self.wall_offsets)]
        parts += [transform_points(pts, compose(pose, off))
                  for pts, pose, off in zip(self.gripper_points, gripper_poses, self.gripper_offsets)]
        out = np.concatenate(parts, axis=0) if parts else np.zeros((0, 3))
        out.flags.writeable = False
        self.__dict__["_recent_points"] = recent[-1:] + ((key, out),)   # threads (preview, live) may share it
        return out


@dataclass
class TwinState:
    """State of the particles at one frame; velocity_history is oldest first, last = v_t."""

    positions: np.ndarray          # (N, 3)
    velocity_history: np.ndarray   # (H, N, 3)
    material: np.ndarray           # (N,) int
    container_pose: np.ndarray     # (7,)
    gripper_poses: np.ndarray      # (G, 7)
    time: float = 0.0

    @property
    def velocities(self) -> np.ndarray:
        return self.velocity_history[-1]

    def copy(self) -> "TwinState":
        return TwinState(self.positions.copy(), self.velocity_history.copy(), self.material.copy(),
                         self.container_pose.copy(), self.gripper_poses.copy(), self.time)

    def is_finite(self) -> bool:
        return bool(np.isfinite(self.positions).all() and np.isfinite(self.velocity_history).all())


def kinematic_near(geometry: KinematicGeometry, state: TwinState, container_next: np.ndarray,
                   grippers_next: np.ndarray, dt: float, radius: float):
    """Kinematic tokens that can interact this step: samples within `radius` of a particle,
    with the velocity that carries them from the current poses to the next ones, and the
    particle <- token edges the search found (SceneInput.kin_edges; None when the KD-tree
    fallback ran)."""
    now = geometry.points(state.container_pose, state.gripper_poses)
    if len(now) == 0 or len(state.positions) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3)), None
    nxt = geometry.points(container_next, grippers_next)
    particles = np.ascontiguousarray(state.positions, dtype=np.float64)
    csr = grid_neighbours(now, particles, radius)
    if csr is not None:
        kin_pos, kin_vel, receivers, senders = near_points(*csr, now, nxt, dt, len(particles))
        return kin_pos, kin_vel, (float(radius), receivers, senders)
    distance, _ = cKDTree(state.positions).query(now, k=1, distance_upper_bound=radius)
    near = np.isfinite(distance)
    return now[near], (nxt[near] - now[near]) / dt, None


def scene_input(geometry: KinematicGeometry, state: TwinState, container_next, grippers_next, dt: float,
                radius: float, boundary: bool) -> SceneInput:
    """The model's input for one step of `state` (the trainer and Simulator both build it here)."""
    kin_pos, kin_vel, kin_edges = kinematic_near(geometry, state, container_next, grippers_next, dt, radius)
    features = (geometry.solids.boundary_features(state.positions, state.container_pose, state.gripper_poses,
                                                  radius) if boundary else None)
    return SceneInput(positions=state.positions, velocity_history=state.velocity_history,
                      material=state.material, kin_positions=kin_pos, kin_velocities=kin_vel,
                      kin_edges=kin_edges, boundary=features)


@dataclass
class Simulator:
    """A trained model bound to one scene's materials, geometry and time step."""

    model: torch.nn.Module
    model_config: object
    stats: dict
    material_names: list[str]
    material_kinds: list[str]
    geometry: KinematicGeometry
    dt: float
    radius: float
    device: str = "cpu"
    rigid_rest: dict = field(default_factory=dict)  # material index -> rest shape (n_k, 3)
    physics: PhysicsConfig = field(default_factory=PhysicsConfig)
    spacing: float = 0.0   # the dataset's particle spacing (m): constraint margins, tracking lengths

    @classmethod
    def create(cls, model, model_config, stats: dict, materials: list, walls: list, grippers: list, *, dt: float,
               spacing: float, physics: PhysicsConfig | None = None, device: str = "cpu") -> "Simulator":
        """The one way to bind a model to a scene (materials: dicts or episode.Material;
        walls, grippers: episode.BoxShape lists). The radius is the model config's."""
        physics = physics or PhysicsConfig()
        names = [m["name"] if isinstance(m, dict) else m.name for m in materials]
        kinds = [m["kind"] if isinstance(m, dict) else m.kind for m in materials]
        geometry = KinematicGeometry.from_shapes(walls, grippers, spacing, physics.margin_spacings)
        return cls(model=model, model_config=model_config, stats=stats, material_names=names, material_kinds=kinds,
                   geometry=geometry, dt=float(dt), radius=float(model_config.radius), device=device,
                   physics=physics, spacing=float(spacing))

    def set_rest_shapes(self, state: TwinState) -> None:
        """Rigid bodies keep the shape they have in this state (one body per rigid material)."""
        self.rigid_rest = {k: state.positions[state.material == k].copy()
                           for k, kind in enumerate(self.material_kinds)
                           if kind == "rigid" and (state.material == k).any()}

    @torch.no_grad()
    def predict_velocities(self, state: TwinState, container_next: np.ndarray, grippers_next: np.ndarray) -> np.ndarray:
        scene = scene_input(self.geometry, state, container_next, grippers_next, self.dt, self.radius,
                            bool(getattr(self.model_config, "boundary_features", False)))
        batch = make_batch([scene], self.model_config, self.stats, num_materials=len(self.material_names))
        batch = batch.to(self.device)
        pred = self.model(batch)
        return denormalise(pred, self.stats, self.model_config,
                           batch.current_velocity).cpu().numpy().astype(np.float64)

    def step(self, state: TwinState, container_next: np.ndarray, grippers_next: np.ndarray) -> TwinState:
        return self.advance(state, self.predict_velocities(state, container_next, grippers_next),
                            container_next, grippers_next)

    def advance(self, state: TwinState, velocity: np.ndarray, container_next: np.ndarray,
                grippers_next: np.ndarray) -> TwinState:
        """The state after one step with the model's next velocities (N, 3): integrated,
        rigid bodies kept rigid and the scene's constraints applied (what `step` does
        after the model; training's unrolled loss steps through it too)."""
        velocity = np.array(velocity, dtype=np.float64)
        positions = state.positions + velocity * self.dt
        for k, rest in self.rigid_rest.items():
            members = state.material == k
            positions[members] = project_rigid(rest, positions[members])
            velocity[members] = (positions[members] - state.positions[members]) / self.dt
        if self.physics.constraints == "project" and np.isfinite(positions).all():
            positions, moved = self.geometry.solids.project(positions, state.material, list(self.rigid_rest),
                                                            container_next, grippers_next)
            velocity[moved] = (positions[moved] - state.positions[moved]) / self.dt
        history = np.concatenate([state.velocity_history[1:], velocity[None]], axis=0)
        return TwinState(positions, history, state.material, np.asarray(container_next, dtype=np.float64),
                         np.asarray(grippers_next, dtype=np.float64), state.time + self.dt)


    def material_index(self, episode: Episode) -> np.ndarray:
        """The episode's particle materials as indices into this model's materials (matched
        by name: a dataset may list them in another order); ValueError naming unknown ones."""
        unknown = [m.name for m in episode.materials if m.name not in self.material_names]
        if unknown:
            raise ValueError(f"material(s) {', '.join(unknown)} unknown to the model "
                             f"(it knows {', '.join(self.material_names)})")
        remap = np.array([self.material_names.index(m.name) for m in episode.materials], dtype=np.int64)
        return remap[episode.particle_material]

    def initial_state(self, episode: Episode, frame: int = 0) -> TwinState:
        """The episode's true state at `frame`, materials in this model's order."""
        state = state_from_episode(episode, frame, history_length(self.model_config))
        state.material = self.material_index(episode)
        return state

    def unroll(self, state: TwinState, containers, grippers, stop_on_non_finite: bool = False, correct=None):
        """The states after each step of a pose sequence (containers (T, 7), grippers
        (T, G, 7)): the one rollout loop; optionally stop after a non-finite state.
        `correct(k, state) -> state` may replace the state after step k (1-based)."""
        for k, (container, gripper) in enumerate(zip(containers, grippers), start=1):
            state = self.step(state, container, gripper)
            if correct is not None:
                state = correct(k, state)
            yield state
            if stop_on_non_finite and not state.is_finite():
                return

    def violations(self, state: TwinState) -> dict:
        """Particles of `state` outside the container or inside a wall or gripper."""
        return self.geometry.solids.violations(state.positions, state.container_pose, state.gripper_poses)


def history_length(model_config) -> int:
    return int(getattr(model_config, "history", 1))


def state_from_episode(episode: Episode, frame: int, history: int) -> TwinState:
    """The true state at `frame`, with `history` velocities (repeating frame 0's when short)."""
    frames = [max(frame - h, 0) for h in range(history - 1, -1, -1)]
    return TwinState(
        positions=episode.positions[frame].astype(np.float64),
        velocity_history=episode.velocities[frames].astype(np.float64),
        material=episode.particle_material.astype(np.int64),
        container_pose=episode.container_poses[frame].astype(np.float64),
        gripper_poses=episode.gripper_poses[frame].astype(np.float64),
        time=float(episode.stamps()[frame]),
    )


def rollout(sim: Simulator, episode: Episode, start: int = 0, steps: int | None = None,
            on_step=None, correct=None) -> tuple[np.ndarray, np.ndarray]:
    """Roll the model out from the true state at `start`, driven by the episode's poses.
    Returns predicted positions and velocities (steps + 1, N, 3), frame `start` first.
    `correct(k, state) -> state`, if given, may change the state after step k before it is kept
    and stepped on (tracking observations)."""
    last = episode.num_frames - 1 if steps is None else min(start + steps, episode.num_frames - 1)
    state = sim.initial_state(episode, start)
    sim.set_rest_shapes(state)
    positions, velocities = [state.positions], [state.velocities]
    poses = episode.container_poses[start + 1:last + 1], episode.gripper_poses[start + 1:last + 1]
    for k, state in enumerate(sim.unroll(state, *poses, correct=correct), start=1):
        positions.append(state.positions)
        velocities.append(state.velocities)
        if on_step is not None:
            on_step(k)
    return np.stack(positions), np.stack(velocities)


def timed_rollout(sim: Simulator, episode: Episode, steps: int | None = None, correct=None):
    """rollout() from frame 0 plus the wall seconds of every step -> (positions, velocities, seconds)."""
    seconds: list[float] = []
    last = [time.perf_counter()]

    def tick(_k):
        now = time.perf_counter()
        seconds.append(now - last[0])
        last[0] = now

    last[0] = time.perf_counter()
    positions, velocities = rollout(sim, episode, steps=steps, on_step=tick, correct=correct)
    return positions, velocities, seconds

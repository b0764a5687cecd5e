"""In-memory form of one recorded episode: what the teacher produces, what a bag
holds, and what bag2data stores. Every other module converts to or from this.

Conventions (REP 103): SI units, z up, world frame "world". A pose is
[x, y, z, qx, qy, qz, qw] (the geometry_msgs order). Frame k is at time
start_time + k * dt.
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field

import numpy as np

MATERIAL_KINDS = ("fluid", "plastic", "rigid")


@dataclass
class Material:
    name: str  # e.g. "water", "dough", "rigid_cube"; the label in clouds is its index
    kind: str  # one of MATERIAL_KINDS; "rigid" particles move as one body


@dataclass
class BoxShape:
    """A kinematic box: a container wall (pose relative to the container frame)
    or a gripper finger (pose relative to its gripper pose, usually identity)."""

    name: str
    half_extents: list[float]
    offset: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])


@dataclass
class Episode:
    domain: str                       # "FluidFall" | "FluidShake" | "RiceGrip" | "BoxBath"
    dt: float                         # seconds per frame
    materials: list[Material]
    particle_material: np.ndarray     # (N,) int32, index into materials
    positions: np.ndarray             # (T, N, 3) float32
    velocities: np.ndarray            # (T, N, 3) float32
    container_poses: np.ndarray       # (T, 7) float64, pose of the container frame in world
    container_walls: list[BoxShape]   # walls, offsets relative to the container frame
    gripper_poses: np.ndarray         # (T, G, 7) float64; G may be 0
    gripper_shapes: list[BoxShape]    # one per gripper, offset relative to the gripper pose
    spacing: float                    # particle spacing in metres (sets the interaction radius)
    start_time: float = 1.0           # stamp of frame 0 (not 0: sim time 0 means "no clock yet")
    meta: dict = field(default_factory=dict)  # seed, scene parameters, simulator, versions, ...

    @property
    def num_frames(self) -> int:
        return int(self.positions.shape[0])

    @property
    def num_particles(self) -> int:
        return int(self.positions.shape[1])

    def stamps(self) -> np.ndarray:
        return self.start_time + self.dt * np.arange(self.num_frames)

    def validate(self) -> None:
        """Raise ValueError naming the first inconsistency."""
        t, n = self.num_frames, self.num_particles
        checks = [
            (self.positions.shape == (t, n, 3), f"positions shape {self.positions.shape}"),
            (self.velocities.shape == (t, n, 3), f"velocities shape {self.velocities.shape} != {(t, n, 3)}"),
            (self.particle_material.shape == (n,), f"particle_material shape {self.particle_material.shape} != {(n,)}"),
            (self.container_poses.shape == (t, 7), f"container_poses shape {self.container_poses.shape} != {(t, 7)}"),
            (self.gripper_poses.ndim == 3 and self.gripper_poses.shape[0] == t and self.gripper_poses.shape[2] == 7,
             f"gripper_poses shape {self.gripper_poses.shape} != ({t}, G, 7)"),
            (self.gripper_poses.shape[1] == len(self.gripper_shapes),
             f"{self.gripper_poses.shape[1]} gripper poses but {len(self.gripper_shapes)} gripper shapes"),
            (all(m.kind in MATERIAL_KINDS for m in self.materials), "unknown material kind"),
            (n == 0 or (0 <= self.particle_material.min() and self.particle_material.max() < len(self.materials)),
             "particle material label out of range"),
            (bool(np.isfinite(self.positions).all() and np.isfinite(self.velocities).all()), "non-finite particle state"),
            (self.dt > 0, f"dt must be positive, got {self.dt}"),
        ]
        for ok, what in checks:
            if not ok:
                raise ValueError(f"invalid episode: {what}")

    def info(self) -> dict:
        """Everything but the per-frame arrays, as JSON-safe data (travels in the bag)."""
        return {
            "domain": self.domain,
            "dt": self.dt,
            "materials": [dataclasses.asdict(m) for m in self.materials],
            "particle_material": self.particle_material.astype(int).tolist(),
            "container_walls": [dataclasses.asdict(w) for w in self.container_walls],
            "gripper_shapes": [dataclasses.asdict(g) for g in self.gripper_shapes],
            "spacing": self.spacing,
            "start_time": self.start_time,
            "num_frames": self.num_frames,
            "num_particles": self.num_particles,
            "meta": self.meta,
        }


def info_to_json(info: dict) -> str:
    return json.dumps(info, sort_keys=True, separators=(",", ":"))


def shapes_from_info(items: list[dict]) -> list[BoxShape]:
    return [BoxShape(name=i["name"], half_extents=list(i["half_extents"]), offset=list(i["offset"])) for i in items]


def materials_from_info(items: list[dict]) -> list[Material]:
    return [Material(name=i["name"], kind=i["kind"]) for i in items]

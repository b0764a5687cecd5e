"""Shared machinery of the teacher scenes: warp/newton setup, particle lattices,
kinematic boxes, the MPM stepping loop, rigid projection and Episode assembly.

A domain module builds a `Setup` (initial particles, their materials, the
container walls and grippers with pose functions of time, randomised params);
`run_setup` simulates it with newton's SolverImplicitMPM on the CPU and records
an Episode (this module builds the newton model; the substep loop is
tie_ros.data.scenes.mpm_stepping).

Per substep (h = dt / substeps), at sim time t:
  1. every kinematic box gets its pose at t and the velocity (pose(t+h)-pose(t))/h
     written into state.body_q / body_qd (one newton body per box: several boxes on
     one body merge into one leaky collider);
  2. solver.step(state, state) in place, then solver.project_outside (which pushes
     particles out of the colliders at their t+h poses). Colliders carry a margin of
     half a spacing, so particle centres keep that distance from box surfaces;
  3. particles are clamped into the container's inner box shrunk by the collider
     margin m = 0.5 spacing (floor z >= m and, for boxed scenes, |x| <= hx - m,
     |y| <= hy - m in the container frame), the clamped normal
     velocity made non-penetrating relative to the container — a safety net against
     seam leaks, as in newton's dam-break example (the x-y clamp also applies above
     the wall tops; walls are tall enough that water never gets there);
  4. rigid particles (BoxBath) are replaced by the best rigid fit of their rest
     shape (Kabsch), velocities by the fitted rigid motion (shape matching).
Frames are recorded every `substeps` substeps; velocities are backward
differences of the recorded positions.

Solver choice (measured): with newton's defaults for water (P0 strain, APIC
transfer) a resting column in a box loses ~35-50 % of its height within a few
seconds (particles compact at the bottom; colliders without margin also let
centres reach wall surfaces). P1d strain + PIC transfer + a half-spacing collider
margin keep it (height within ~1 %, mean height ~10 % lower after 200 frames), at
the cost of some numerical viscosity and ~1.5-2x the step time.
Container motion is translation-only (the clamp ignores container rotation).
"""
from __future__ import annotations

import dataclasses
import functools
import os
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from tie_ros.core.episode import BoxShape, Episode, Material
from tie_ros.core.kinematics import quat_multiply, quat_rotate
from tie_ros.data.scenes.mpm_stepping import RigidShape, Substepper, solver_config

PACKAGE_DIR = Path(__file__).resolve().parents[2]
REPO_ROOT = PACKAGE_DIR.parent
IDENTITY_POSE = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
# MPMMaterial fields set per particle on newton's model.mpm
_MPM_FIELDS = ("young_modulus", "poisson_ratio", "friction", "yield_pressure", "yield_stress",
               "tensile_yield_ratio", "hardening", "viscosity", "damping", "dilatancy")

_WARP = None


def cache_dir() -> Path:
    """Project-local kernel cache: <repo>/.cache/warp in a source tree, else ./.cache/warp."""
    if (REPO_ROOT / "package.xml").is_file() or (REPO_ROOT / ".git").exists():
        return REPO_ROOT / ".cache" / "warp"
    return Path.cwd() / ".cache" / "warp"


def init_warp():
    """Import warp and newton lazily, quietly, on the CPU. Returns (wp, newton, SolverImplicitMPM)."""
    global _WARP
    if _WARP is None:
        os.environ.setdefault("WARP_CACHE_PATH", str(cache_dir()))
        # warp and newton (seconds to load) only when the teacher runs: importing the
        # scenes stays cheap
        import warp as wp

        wp.config.log_level = wp.LOG_ERROR
        wp.config.quiet = True  # older warp spelling; harmless otherwise
        _quiet_init(wp)
        # newton once warp is initialised (lazy too, as warp)
        import newton
        from newton.solvers import SolverImplicitMPM

        wp.set_device("cpu")
        _WARP = (wp, newton, SolverImplicitMPM)
    return _WARP


def _quiet_init(wp) -> None:
    """wp.init() with the native library's stderr banner (e.g. "CUDA driver not
    found" on CPU-only machines) captured; re-emitted only if init fails."""
    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError):
        wp.init()
        return
    with tempfile.TemporaryFile() as tmp:
        os.dup2(tmp.fileno(), 2)
        try:
            wp.init()
        except Exception:
            os.dup2(saved, 2)
            tmp.seek(0)
            sys.stderr.write(tmp.read().decode(errors="replace"))
            raise
        finally:
            os.dup2(saved, 2)
            os.close(saved)


# ----------------------------------------------------------------- geometry


def compose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pose a * b for [x, y, z, qx, qy, qz, qw] poses."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    return np.concatenate([a[..., :3] + quat_rotate(a[..., 3:], b[..., :3]), quat_multiply(a[..., 3:], b[..., 3:])], axis=-1)


def yaw_quat(theta: float) -> list[float]:
    return [0.0, 0.0, float(np.sin(0.5 * theta)), float(np.cos(0.5 * theta))]


def rotation_from_quat(q) -> np.ndarray:
    return quat_rotate(np.asarray(q, float)[None, :], np.eye(3)).T


def lattice(dims, spacing: float) -> np.ndarray:
    """(nx*ny*nz, 3) cell-centred lattice points in [0, n*s]^3, x slowest."""
    nx, ny, nz = (int(d) for d in dims)
    idx = np.stack(np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij"), -1).reshape(-1, 3)
    return (idx + 0.5) * spacing


def sample_dims(rng: np.random.Generator, lo, hi, count_range, tries: int = 1000) -> list[int]:
    """Random block dims in [lo, hi] (inclusive, per axis) with a product in count_range."""
    for _ in range(tries):
        dims = [int(rng.integers(int(a), int(b) + 1)) for a, b in zip(lo, hi)]
        if count_range[0] <= int(np.prod(dims)) <= count_range[1]:
            return dims
    raise ValueError(f"no block dims in {lo}..{hi} give a particle count in {count_range}")


def uniform(rng: np.random.Generator, r) -> float:
    return float(rng.uniform(float(r[0]), float(r[1])))


def box_walls(hx: float, hy: float, height: float, t: float) -> list[BoxShape]:
    """Open-top box, container frame at the inner floor centre (floor top at z=0).
    The side walls reach below the floor top and the floor spans under them, so
    the pieces overlap (no seam); each wall is its own kinematic body."""
    hz = 0.5 * (height + t)
    zc = 0.5 * (height - t)
    return [
        BoxShape("floor", [hx + t, hy + t, 0.5 * t], [0.0, 0.0, -0.5 * t, 0.0, 0.0, 0.0, 1.0]),
        BoxShape("wall_x_neg", [0.5 * t, hy + t, hz], [-hx - 0.5 * t, 0.0, zc, 0.0, 0.0, 0.0, 1.0]),
        BoxShape("wall_x_pos", [0.5 * t, hy + t, hz], [hx + 0.5 * t, 0.0, zc, 0.0, 0.0, 0.0, 1.0]),
        BoxShape("wall_y_neg", [hx + t, 0.5 * t, hz], [0.0, -hy - 0.5 * t, zc, 0.0, 0.0, 0.0, 1.0]),
        BoxShape("wall_y_pos", [hx + t, 0.5 * t, hz], [0.0, hy + 0.5 * t, zc, 0.0, 0.0, 0.0, 1.0]),
    ]


# -------------------------------------------------------------------- setup


def _static_pose(t: float) -> np.ndarray:
    return IDENTITY_POSE.copy()


@dataclass
class Setup:
    """What a domain module hands to run_setup."""

    positions: np.ndarray                    # (N, 3) initial positions, world
    labels: np.ndarray                       # (N,) int32 index into materials
    materials: list[Material]
    mpm_materials: list                      # MPMMaterial per material index
    container_walls: list[BoxShape]
    params: dict
    container_pose: Callable[[float], np.ndarray] = _static_pose     # t -> (7,), translation-only motion
    gripper_shapes: list[BoxShape] = field(default_factory=list)
    gripper_pose: Callable[[float], np.ndarray] | None = None          # t -> (G, 7)
    inner_half_xy: tuple[float, float] | None = None                   # clamp box, container frame
    rigid_label: int | None = None
    wall_friction: float = 0.0
    gripper_friction: float = 0.0


def water_in_box(pos: np.ndarray, cfg, hx: float, hy: float, params: dict, **extra) -> Setup:
    """The Setup of a water-only scene in an open box of inner half extents hx, hy
    (FluidFall, FluidShake); `extra` e.g. container_pose."""
    return Setup(positions=pos, labels=np.zeros(len(pos), np.int32), materials=[Material("water", "fluid")],
                 mpm_materials=[cfg.water],
                 container_walls=box_walls(hx, hy, float(cfg.box_height), float(cfg.wall_thickness)),
                 inner_half_xy=(hx, hy), params=params, wall_friction=float(cfg.wall_friction), **extra)


def _gripper_poses(setup: Setup, t: float) -> np.ndarray:
    if setup.gripper_pose is None or not setup.gripper_shapes:
        return np.zeros((0, 7))
    return np.asarray(setup.gripper_pose(t), float).reshape(len(setup.gripper_shapes), 7)


def _body_poses(setup: Setup, t: float) -> np.ndarray:
    """World poses of all kinematic boxes (walls first, then grippers) at time t."""
    c = np.asarray(setup.container_pose(t), float)
    walls = [compose(c, np.asarray(w.offset, float)) for w in setup.container_walls]
    g = _gripper_poses(setup, t)
    grips = [compose(g[i], np.asarray(s.offset, float)) for i, s in enumerate(setup.gripper_shapes)]
    return np.array(walls + grips, dtype=float).reshape(-1, 7)


# ---------------------------------------------------------------------- run


def _add_particles(builder, setup: Setup, labels: np.ndarray, s: float) -> None:
    """One particle per initial position, at rest, with the mass of its s^3 cube of material."""
    n = len(setup.positions)
    density = np.array([setup.mpm_materials[k].density for k in labels], float)
    builder.add_particles(
        pos=[tuple(map(float, p)) for p in setup.positions],
        vel=[(0.0, 0.0, 0.0)] * n,
        mass=list(map(float, density * s**3)),
        radius=[0.5 * s] * n,
    )


def _add_kinematic_boxes(wp, newton, builder, setup: Setup, margin: float) -> None:
    """One kinematic body per wall and gripper box (walls first), at its t = 0 pose;
    the collider margin keeps particle centres that far from the box surface."""
    poses0 = _body_poses(setup, 0.0)
    num_walls = len(setup.container_walls)
    for i, shape in enumerate(_boxes(setup)):
        mu = setup.wall_friction if i < num_walls else setup.gripper_friction
        body = builder.add_body(
            xform=wp.transform(wp.vec3(*poses0[i, :3]), wp.quat(*poses0[i, 3:])), is_kinematic=True, label=shape.name)
        hx, hy, hz = (float(v) for v in shape.half_extents)
        shape_cfg = newton.ModelBuilder.ShapeConfig(density=0.0, mu=float(mu), margin=margin)
        builder.add_shape_box(body, hx=hx, hy=hy, hz=hz, cfg=shape_cfg)


def _assign_materials(model, setup: Setup, labels: np.ndarray) -> None:
    """Per-particle MPM parameters from each particle's material."""
    for name in _MPM_FIELDS:
        values = np.array([getattr(setup.mpm_materials[k], name) for k in labels], np.float32)
        getattr(model.mpm, name).assign(values)


def _build_model(cfg, setup: Setup, labels: np.ndarray, margin: float):
    """The finalised newton model of the setup: particles, kinematic boxes, gravity, materials."""
    wp, newton, SolverImplicitMPM = init_warp()
    builder = newton.ModelBuilder()
    SolverImplicitMPM.register_custom_attributes(builder)
    _add_particles(builder, setup, labels, float(cfg.spacing))
    _add_kinematic_boxes(wp, newton, builder, setup, margin)
    model = builder.finalize(device="cpu")
    model.set_gravity((0.0, 0.0, float(cfg.gravity)))
    _assign_materials(model, setup, labels)
    return model


def _boxes(setup: Setup) -> list[BoxShape]:
    """Every kinematic box in body order: container walls, then grippers."""
    return list(setup.container_walls) + list(setup.gripper_shapes)


def _episode(cfg, setup: Setup, seed: int, labels: np.ndarray, positions: np.ndarray, v0: np.ndarray) -> Episode:
    """The recorded frames as an Episode: velocities are backward differences of the
    positions (frame 0 keeps the solver's), container and gripper poses at the frame times."""
    num_frames = len(positions)
    velocities = np.empty_like(positions)
    velocities[0] = v0
    velocities[1:] = (positions[1:] - positions[:-1]) / np.float32(cfg.dt)
    stamps = [k * cfg.dt for k in range(num_frames)]
    container = np.array([setup.container_pose(tk) for tk in stamps], np.float64).reshape(num_frames, 7)
    grippers = np.array([_gripper_poses(setup, tk) for tk in stamps], np.float64).reshape(
        num_frames, len(setup.gripper_shapes), 7)
    return Episode(
        domain=cfg.domain,
        dt=float(cfg.dt),
        materials=list(setup.materials),
        particle_material=labels,
        positions=positions,
        velocities=velocities,
        container_poses=container,
        container_walls=list(setup.container_walls),
        gripper_poses=grippers,
        gripper_shapes=list(setup.gripper_shapes),
        spacing=float(cfg.spacing),
        start_time=float(cfg.start_time),
        meta=_episode_meta(cfg, setup, seed),
    )


def _episode_meta(cfg, setup: Setup, seed: int) -> dict:
    """How the episode was made: seed, the whole scene config, simulator and versions."""
    wp, newton, _ = init_warp()
    return {
        "seed": int(seed),
        "scene": dataclasses.asdict(cfg),
        "simulator": "newton",
        "solver": "SolverImplicitMPM",
        "device": "cpu",
        "newton_version": str(newton.__version__),
        "warp_version": str(wp.config.version),
        "radius": float(cfg.radius),
        "params": setup.params,
    }


def run_setup(cfg, setup: Setup, seed: int, num_frames: int | None = None, progress=None) -> Episode:
    """Simulate `setup` (substeps as in the module docstring): cfg.settle_frames unrecorded
    frames, then `num_frames` recorded ones (default cfg.num_frames); `progress(k)` after
    each recorded frame k."""
    _, _, SolverImplicitMPM = init_warp()
    num_frames = int(cfg.num_frames if num_frames is None else num_frames)
    if num_frames < 1:
        raise ValueError(f"num_frames must be >= 1, got {num_frames}")
    sub = int(cfg.substeps)
    h = float(cfg.dt) / sub
    labels = np.asarray(setup.labels, np.int32)
    margin = float(cfg.solver.collider_margin) * float(cfg.spacing)
    model = _build_model(cfg, setup, labels, margin)
    solver = SolverImplicitMPM(model, config=solver_config(SolverImplicitMPM, cfg.solver, float(cfg.spacing)))
    stepper = Substepper(
        model, solver, h, margin,
        body_poses=functools.partial(_body_poses, setup) if _boxes(setup) else None,
        container_pose=setup.container_pose, inner_half_xy=setup.inner_half_xy,
        rigid=RigidShape.of(labels, setup.rigid_label, setup.positions),
        project_outside=cfg.solver.project_outside, rigid_writeback=bool(getattr(cfg, "rigid_writeback", True)))
    stepper.settle(cfg.settle_frames, cfg.dt, sub)
    positions, v0 = stepper.record(num_frames, cfg.dt, sub, progress)
    episode = _episode(cfg, setup, seed, labels, positions, v0)
    episode.validate()
    return episode

"""Scene-config dataclasses for the teacher simulator (one per domain).

Defaults live here; config/scenes/*.yaml override them. Unknown keys are
rejected by tie_ros.core.configs.from_dict with a message naming the key.
Lengths in metres, times in seconds, stresses in Pa, densities in kg/m^3.
A "range" is [low, high], sampled uniformly per episode from the seed.
"""
from __future__ import annotations

from dataclasses import dataclass, field

DOMAINS = ("FluidFall", "FluidShake", "RiceGrip", "BoxBath")


@dataclass
class SolverSettings:
    """SolverImplicitMPM.Config fields we set (see newton's docs)."""

    voxel_factor: float = 2.0          # grid voxel size = voxel_factor * spacing
    max_iterations: int = 50
    tolerance: float = 1.0e-3
    strain_basis: str = "P1d"          # P1d + PIC transfer keep water volume (P0/APIC compacts it)
    collider_basis: str = "pic"
    velocity_basis: str = "Q1"
    warmstart_mode: str = "particles"
    transfer_scheme: str = "pic"
    integration_scheme: str = "pic"
    carry_residual_strain: str = "none"
    solver: str = "auto"
    air_drag: float = 1.0
    project_outside: bool = True       # solver.project_outside after every substep
    collider_margin: float = 0.5       # collider surface offset in spacings: particle centres stay this far
                                       # from walls/grippers (a particle fills a cube of side `spacing`)


@dataclass
class MPMMaterial:
    """Per-particle MPM parameters (newton's model.mpm.* attributes)."""

    density: float = 1000.0
    young_modulus: float = 1.0e15
    poisson_ratio: float = 0.3
    friction: float = 0.0
    yield_pressure: float = 1.0e15
    yield_stress: float = 0.0
    tensile_yield_ratio: float = 1.0
    hardening: float = 0.0
    viscosity: float = 0.0
    damping: float = 0.0
    dilatancy: float = 0.0


@dataclass
class SceneConfig:
    """Fields shared by every domain."""

    domain: str = ""
    dt: float = 1.0 / 60.0             # seconds per recorded frame
    num_frames: int = 100
    spacing: float = 0.025             # particle lattice spacing [m]
    radius: float = 0.045              # interaction radius of the learned model (1.6-2 spacings)
    substeps: int = 2                  # MPM steps per recorded frame
    start_time: float = 1.0            # stamp of frame 0
    settle_frames: int = 0             # frames simulated before frame 0 (kinematics frozen), not recorded
    gravity: float = -9.81
    jitter: float = 0.0                # lattice jitter, fraction of spacing (from the seed)
    wall_thickness: float = 0.05
    wall_friction: float = 0.0
    solver: SolverSettings = field(default_factory=SolverSettings)


@dataclass
class FluidFallConfig(SceneConfig):
    domain: str = "FluidFall"
    num_frames: int = 121
    water: MPMMaterial = field(default_factory=MPMMaterial)
    box_half_extents: list = field(default_factory=lambda: [0.1, 0.1])     # inner half size x, y
    box_height: float = 0.4
    count_range: list = field(default_factory=lambda: [170, 210])           # total particles
    drop_radius_range: list = field(default_factory=lambda: [2.55, 2.95])   # in spacings
    low_drop_height_range: list = field(default_factory=lambda: [0.08, 0.14])   # centre height of the lower drop
    height_gap_range: list = field(default_factory=lambda: [0.12, 0.2])        # extra height of the upper drop
    drop_xy_range: list = field(default_factory=lambda: [-0.015, 0.015])       # horizontal centre offsets


@dataclass
class FluidShakeConfig(SceneConfig):
    domain: str = "FluidShake"
    num_frames: int = 301
    water: MPMMaterial = field(default_factory=MPMMaterial)
    block_dims_min: list = field(default_factory=lambda: [7, 7, 7])   # water block size in particles
    block_dims_max: list = field(default_factory=lambda: [10, 9, 9])
    count_range: list = field(default_factory=lambda: [450, 630])
    box_half_x_range: list = field(default_factory=lambda: [0.16, 0.2])   # inner half size
    box_half_y_range: list = field(default_factory=lambda: [0.13, 0.16])
    box_height: float = 0.4
    modes: int = 2                                                     # sinusoid modes per axis
    amplitude_range: list = field(default_factory=lambda: [0.01, 0.04])   # per mode [m]
    frequency_range: list = field(default_factory=lambda: [0.4, 1.2])     # per mode [Hz]


@dataclass
class RiceGripConfig(SceneConfig):
    domain: str = "RiceGrip"
    num_frames: int = 61
    settle_frames: int = 10
    dough: MPMMaterial = field(default_factory=lambda: MPMMaterial(
        density=1000.0, young_modulus=4.0e4, poisson_ratio=0.3, friction=0.0, yield_pressure=1.0e15,
        yield_stress=800.0, tensile_yield_ratio=1.0))
    young_modulus_range: list = field(default_factory=lambda: [3.0e4, 6.0e4])   # stiffness
    yield_stress_range: list = field(default_factory=lambda: [500.0, 1200.0])   # plasticity
    block_dims_min: list = field(default_factory=lambda: [8, 8, 8])
    block_dims_max: list = field(default_factory=lambda: [11, 11, 9])
    count_range: list = field(default_factory=lambda: [570, 980])
    floor_half_extents: list = field(default_factory=lambda: [0.5, 0.5])
    gripper_half_extents: list = field(default_factory=lambda: [0.025, 0.2, 0.12])   # finger box, x = squeeze axis
    gripper_clearance: float = 0.005          # gripper bottom above the floor
    gripper_friction: float = 0.5
    start_gap_margin: float = 0.02            # finger inner face to block side at frame 0
    closed_fraction_range: list = field(default_factory=lambda: [0.5, 0.75])   # closed gap / block width
    yaw_range: list = field(default_factory=lambda: [-3.14159265, 3.14159265])  # grip axis about z
    centre_offset_range: list = field(default_factory=lambda: [-0.02, 0.02])   # grip centre vs block centre
    close_end_range: list = field(default_factory=lambda: [0.3, 0.4])    # fractions of the episode
    hold_end_range: list = field(default_factory=lambda: [0.45, 0.55])
    open_end_range: list = field(default_factory=lambda: [0.7, 0.8])


@dataclass
class BoxBathConfig(SceneConfig):
    domain: str = "BoxBath"
    num_frames: int = 151
    water: MPMMaterial = field(default_factory=MPMMaterial)
    rigid: MPMMaterial = field(default_factory=lambda: MPMMaterial(
        density=500.0, young_modulus=1.0e15, poisson_ratio=0.3, friction=0.5, yield_pressure=1.0e15,
        yield_stress=1.0e15, tensile_yield_ratio=1.0))
    rigid_density_range: list = field(default_factory=lambda: [400.0, 800.0])
    box_half_extents: list = field(default_factory=lambda: [0.3, 0.1])
    box_height: float = 0.4
    water_dims: list = field(default_factory=lambda: [12, 8, 10])   # dam-break block, at the -x wall
    rigid_shape: str = "cube"            # cube | ball | lshape | ring
    rigid_dims: list = field(default_factory=lambda: [4, 4, 4])     # lattice box the shape is cut from
    rigid_x_range: list = field(default_factory=lambda: [0.12, 0.2])    # rigid centre x (box frame)
    rigid_y_range: list = field(default_factory=lambda: [-0.02, 0.02])
    rigid_yaw_range: list = field(default_factory=lambda: [-0.3, 0.3])
    rigid_writeback: bool = True         # project the MPM rigid particles onto a rigid fit each substep


CONFIG_CLASSES = {
    "FluidFall": FluidFallConfig,
    "FluidShake": FluidShakeConfig,
    "RiceGrip": RiceGripConfig,
    "BoxBath": BoxBathConfig,
}

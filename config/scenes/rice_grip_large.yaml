# RiceGrip, large variant: 1062-1642 particles (generalisation).
# An elasto-plastic block squeezed by two box grippers (close, hold, open). 61 frames.
domain: RiceGrip
dt: 0.016666666666666666
num_frames: 61
settle_frames: 10
spacing: 0.025
radius: 0.045
substeps: 2
wall_thickness: 0.05
wall_friction: 0.5
solver:
  voxel_factor: 2.0
  max_iterations: 20
  tolerance: 1.0e-3
  strain_basis: P1d
  transfer_scheme: pic
  collider_basis: pic
  collider_margin: 0.5
dough:
  density: 1000.0
  young_modulus: 4.0e+4      # replaced per episode from young_modulus_range
  poisson_ratio: 0.3
  friction: 0.0
  yield_pressure: 1.0e+15
  yield_stress: 800.0        # replaced per episode from yield_stress_range
  tensile_yield_ratio: 1.0
young_modulus_range: [3.0e+4, 6.0e+4]
yield_stress_range: [500.0, 1200.0]
block_dims_min: [10, 10, 9]
block_dims_max: [13, 13, 10]
count_range: [1062, 1642]
floor_half_extents: [0.5, 0.5]
gripper_half_extents: [0.025, 0.25, 0.13]
gripper_clearance: 0.005
gripper_friction: 0.5
start_gap_margin: 0.02
closed_fraction_range: [0.5, 0.75]
yaw_range: [-3.14159265, 3.14159265]
centre_offset_range: [-0.02, 0.02]
close_end_range: [0.3, 0.4]
hold_end_range: [0.45, 0.55]
open_end_range: [0.7, 0.8]

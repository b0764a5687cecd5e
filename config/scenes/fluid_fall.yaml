# FluidFall (TIE / DPI-Net): two drops of water (~190 particles) fall and merge
# in a static open-top box. 121 frames at 60 Hz.
domain: FluidFall
dt: 0.016666666666666666
num_frames: 121
spacing: 0.025
radius: 0.045
substeps: 2
wall_thickness: 0.05
wall_friction: 0.0
solver:
  voxel_factor: 2.0
  max_iterations: 50
  tolerance: 1.0e-3
  strain_basis: P1d
  transfer_scheme: pic
  collider_basis: pic
  collider_margin: 0.5
water:
  density: 1000.0
  friction: 0.0
  yield_stress: 0.0
  tensile_yield_ratio: 1.0
box_half_extents: [0.1, 0.1]
box_height: 0.4
count_range: [170, 210]
drop_radius_range: [2.55, 2.95]
low_drop_height_range: [0.08, 0.14]
height_gap_range: [0.12, 0.2]
drop_xy_range: [-0.015, 0.015]

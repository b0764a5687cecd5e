# FluidShake, large variant: 720-1368 water particles (generalisation).
# Same box motion model; bigger box so the water depth stays comparable.
domain: FluidShake
dt: 0.016666666666666666
num_frames: 301
spacing: 0.025
radius: 0.045          # interaction radius for the learned model (1.8 spacings)
substeps: 2
jitter: 0.0
wall_thickness: 0.05
wall_friction: 0.0
solver:
  voxel_factor: 2.0
  max_iterations: 50
  tolerance: 1.0e-3
  strain_basis: P1d
  transfer_scheme: pic
  collider_margin: 0.5
  collider_basis: pic
water:
  density: 1000.0
  friction: 0.0
  yield_stress: 0.0
  tensile_yield_ratio: 1.0
  viscosity: 0.0
block_dims_min: [9, 8, 8]
block_dims_max: [12, 12, 10]
count_range: [720, 1368]
box_half_x_range: [0.2, 0.24]
box_half_y_range: [0.16, 0.19]
box_height: 0.4
modes: 2
amplitude_range: [0.01, 0.04]
frequency_range: [0.4, 1.2]

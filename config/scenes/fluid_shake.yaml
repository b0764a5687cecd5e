# FluidShake (TIE / DPI-Net): 450-630 water particles in an open-top box shaken
# along a random smooth horizontal trajectory. 301 frames at 60 Hz.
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
block_dims_min: [7, 7, 7]
block_dims_max: [10, 9, 9]
count_range: [450, 630]
box_half_x_range: [0.16, 0.2]
box_half_y_range: [0.13, 0.16]
box_height: 0.4
modes: 2
amplitude_range: [0.01, 0.04]
frequency_range: [0.4, 1.2]

# BoxBath, ball variant: a rigid ball (136 lattice points in a 6-spacing sphere), 960 water.
# Water released dam-break style from the -x side of a fixed box. 151 frames.
domain: BoxBath
dt: 0.016666666666666666
num_frames: 151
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
rigid:
  density: 600.0            # replaced per episode from rigid_density_range
  young_modulus: 1.0e+15
  friction: 0.5
  yield_pressure: 1.0e+15
  yield_stress: 1.0e+15
  tensile_yield_ratio: 1.0
rigid_density_range: [400.0, 800.0]
box_half_extents: [0.3, 0.1]
box_height: 0.4
water_dims: [12, 8, 10]
rigid_shape: ball
rigid_dims: [6, 6, 6]
rigid_x_range: [0.15, 0.2]
rigid_y_range: [-0.01, 0.01]
rigid_yaw_range: [-0.3, 0.3]
rigid_writeback: true

# Parameters of the tie_ros predictor node (the defaults; every key is optional).
#   ros2 run tie_ros predictor --ros-args --params-file config/predictor.yaml
# Floating-point parameters must be written with a decimal point (rclpy types are strict).
predictor:
  ros__parameters:
    checkpoint: rice_grip_tie_plus   # shipped checkpoint name, or a path to a .pt file
    scene: rice_grip                 # shipped bag name, a rosbag2 folder / .mcap, or a config/scenes name
    rate_hz: 60.0                    # timer rate; the twin steps in the model's dt up to the clock (on the wall clock also when a step falls due)
    frame_id: world                  # frame of published clouds (inputs in another frame are rejected)
    device: cpu                      # cpu | cuda
    precision: auto                  # auto (bf16 on AMX / AVX512-BF16 CPUs, else fp32) | fp32 | bf16
    torch_threads: 1                 # 0 = torch's default; 1 is fastest for small scenes / busy CPUs
    max_particles: 20000             # largest scene or observed cloud accepted
    publish_velocities: true         # vx vy vz fields in published clouds
    input_timeout_s: 0.5             # inputs older than this are held still (stale in diagnostics)
    max_lag_s: 0.5                   # a twin further behind the clock (model slower than real time) jumps to it
    preview_max_steps: 600           # longest preview plan, in model steps
    preview_worker: true             # previews in a worker process (another core), else on a node thread
    voxelise_initial_state: false    # ~/initial_state is a sensor's cloud: one particle per voxel of the model's spacing
    tracking: true                   # correct the twin with clouds on ~/observed_particles
    observed_material: ""            # material of observed clouds without a material field ("" = any)
    tracking_gain: 1.0               # fraction of the registered move applied per observation
    tracking_iterations: 4           # registration iterations per observation, coarse to fine
    tracking_coarse_spacings: 3.0    # length scale of the first iteration (particle spacings)
    tracking_support_spacings: 2.0   # only particles this near an observed point move: occluded parts keep the prediction
    tracking_reach_spacings: 8.0     # an observed point with no particle near pulls its nearest one from this far
    tracking_max_correction_spacings: 2.0   # largest move of a particle per observation
    tracking_velocity_gain: 0.3      # fraction of move / time since the last correction added to the velocities
    tracking_reinit_spacings: 4.0    # observed points this far (mean) from the particles count toward a re-initialisation
    tracking_reinit_after: 3         # that many in a row re-initialise from the observation (0: never)

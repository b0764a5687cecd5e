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

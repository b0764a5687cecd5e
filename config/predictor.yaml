# Parameters of the tie_ros predictor node (the defaults; every key is optional).
#   ros2 run tie_ros predictor --ros-args --params-file config/predictor.yaml
# Floating-point parameters must be written with a decimal point (rclpy types are strict).
# Generated from tie_ros/ros/node_params.py: .venv/bin/python -m tie_ros.ros.node_params --write
predictor:
  ros__parameters:
    # shipped checkpoint name or path to a .pt file
    checkpoint: rice_grip_tie_plus
    # initial state and geometry: a rosbag2 folder or .mcap (frame 0), a shipped bag name, or a
    #   config/scenes name/file (simulated by the teacher: slow)
    scene: rice_grip
    # timer rate: each tick steps the twin (in steps of the model's dt) up to the clock; on the wall
    #   clock it also steps as soon as a step falls due or a pose arrives
    rate_hz: 60.0   # range 0.1..1000.0
    # frame of published clouds; inputs with another non-empty frame_id are rejected
    frame_id: world
    # torch device for the model
    device: cpu   # one of: cpu, cuda
    # GEMM precision: auto = bf16 on a CPU with AMX/AVX512-BF16, else fp32
    precision: auto   # one of: auto, fp32, bf16
    # torch intra-op threads (0 = torch's default); 1 is fastest for small scenes and on a busy CPU
    torch_threads: 1   # range 0..256
    # largest scene / observed cloud accepted
    max_particles: 20000   # range 1..10000000
    # add vx vy vz fields to published clouds
    publish_velocities: true
    # inputs older than this are held still (reported as stale)
    input_timeout_s: 0.5   # range 0.001..3600.0
    # a twin further behind the clock than this (a model slower than real time) jumps to the clock:
    #   lower = fresher clouds, more jumps
    max_lag_s: 0.5   # range 0.05..3600.0
    # longest preview plan accepted, in model steps
    preview_max_steps: 600   # range 1..100000
    # roll previews out in a worker process (another core; the live twin keeps its pace); false, or
    #   until the worker is up: on a node thread
    preview_worker: true
    # ~/initial_state clouds are a sensor's: one particle per occupied voxel of the model's spacing
    #   (false: one point per particle)
    voxelise_initial_state: false
    # correct the twin with the clouds on ~/observed_particles (false: ignore them)
    tracking: true
    # material name of observed clouds without a material field ('' = any)
    observed_material: ""
    # fraction of the registered move applied per observation
    tracking_gain: 1.0   # range 1e-06..1.0
    # global fits per observation before the local ones: each body's vertical move, linear in height
    #   (a lift and a stretch), moves its occluded particles too (0: off)
    tracking_height_passes: 3   # range 0..10
    # registration iterations per observation (coarse to fine)
    tracking_iterations: 6   # range 1..20
    # length scale of the first iteration, in particle spacings
    tracking_coarse_spacings: 5.0   # range 1.0..10.0
    # only particles this near an observed point move (spacings), less the farther they are;
    #   occluded parts beyond it keep the prediction
    tracking_support_spacings: 10.0   # range 0.5..100.0
    # an observed point farther than this from every particle is ignored as an outlier (spacings)
    tracking_reach_spacings: 10.0   # range 0.0..100.0
    # largest move of a particle per observation (spacings)
    tracking_max_correction_spacings: 2.0   # range 0.0..100.0
    # fraction of move / time since the last correction added to the velocities
    tracking_velocity_gain: 0.3   # range 0.0..1.0
    # observed points this far (mean, spacings) from the particles count toward a re-initialisation
    tracking_reinit_spacings: 4.0   # range 0.1..1000.0
    # that many such observations in a row re-initialise the twin from the observation (0: never)
    tracking_reinit_after: 3   # range 0..1000

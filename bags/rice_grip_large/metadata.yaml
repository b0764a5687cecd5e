rosbag2_bagfile_information:
  compression_format: ''
  compression_mode: ''
  custom_data:
    tie_ros/scene_info: '{"container_walls":[{"half_extents":[0.5,0.5,0.025],"name":"floor","offset":[0.0,0.0,-0.025,0.0,0.0,0.0,1.0]}],"domain":"RiceGrip","dt":0.016666666666666666,"gripper_shapes":[{"half_extents":[0.025,0.25,0.13],"name":"gripper_0","offset":[0.0,0.0,0.0,0.0,0.0,0.0,1.0]},{"half_extents":[0.025,0.25,0.13],"name":"gripper_1","offset":[0.0,0.0,0.0,0.0,0.0,0.0,1.0]}],"materials":[{"kind":"plastic","name":"dough"}],"meta":{"device":"cpu","newton_version":"1.8.0","params":{"block_dims":[12,10,9],"block_width_along_grip":0.32246943651840804,"gap_closed":0.22224638941465347,"gap_open":0.362469436518408,"grip_centre":[-8.998497394327618e-05,-0.0009394877195731749,0.0],"grip_yaw":-0.0954895986811346,"num_particles":1080,"t_close_end":0.35831620427774724,"t_hold_end":0.4650385721696608,"t_open_end":0.7572031076022433,"yield_stress":927.5377993759109,"young_modulus":49210.0647628453},"radius":0.045,"scene":{"block_dims_max":[13,13,10],"block_dims_min":[10,10,9],"centre_offset_range":[-0.02,0.02],"close_end_range":[0.3,0.4],"closed_fraction_range":[0.5,0.75],"count_range":[1062,1642],"domain":"RiceGrip","dough":{"damping":0.0,"density":1000.0,"dilatancy":0.0,"friction":0.0,"hardening":0.0,"poisson_ratio":0.3,"tensile_yield_ratio":1.0,"viscosity":0.0,"yield_pressure":1000000000000000.0,"yield_stress":800.0,"young_modulus":40000.0},"dt":0.016666666666666666,"floor_half_extents":[0.5,0.5],"gravity":-9.81,"gripper_clearance":0.005,"gripper_friction":0.5,"gripper_half_extents":[0.025,0.25,0.13],"hold_end_range":[0.45,0.55],"jitter":0.0,"num_frames":61,"open_end_range":[0.7,0.8],"radius":0.045,"settle_frames":10,"solver":{"air_drag":1.0,"carry_residual_strain":"none","collider_basis":"pic","collider_margin":0.5,"integration_scheme":"pic","max_iterations":20,"project_outside":true,"solver":"auto","strain_basis":"P1d","tolerance":0.001,"transfer_scheme":"pic","velocity_basis":"Q1","voxel_factor":2.0,"warmstart_mode":"particles"},"spacing":0.025,"start_gap_margin":0.02,"start_time":1.0,"substeps":2,"wall_friction":0.5,"wall_thickness":0.05,"yaw_range":[-3.14159265,3.14159265],"yield_stress_range":[500.0,1200.0],"young_modulus_range":[30000.0,60000.0]},"seed":9000,"simulator":"newton","solver":"SolverImplicitMPM","warp_version":"1.19.0"},"num_frames":31,"num_particles":1080,"particle_material":[0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0],"spacing":0.025,"start_time":1.0}'
  duration:
    nanoseconds: 500000000
  files:
  - duration:
      nanoseconds: 500000000
    message_count: 125
    path: rice_grip_large_09000.mcap
    starting_time:
      nanoseconds_since_epoch: 1000000000
  message_count: 125
  relative_file_paths:
  - rice_grip_large_09000.mcap
  ros_distro: rosbags
  starting_time:
    nanoseconds_since_epoch: 1000000000
  storage_identifier: mcap
  topics_with_message_count:
  - message_count: 1
    topic_metadata:
      name: /tie_ros/scene_info
      offered_qos_profiles: []
      serialization_format: cdr
      type: std_msgs/msg/String
      type_description_hash: 
        RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18
  - message_count: 31
    topic_metadata:
      name: /clock
      offered_qos_profiles: []
      serialization_format: cdr
      type: rosgraph_msgs/msg/Clock
      type_description_hash: 
        RIHS01_692f7a66e93a3c83e71765d033b60349ba68023a8c689a79e48078bcb5c58564
  - message_count: 31
    topic_metadata:
      name: /container_pose
      offered_qos_profiles: []
      serialization_format: cdr
      type: geometry_msgs/msg/PoseStamped
      type_description_hash: 
        RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8
  - message_count: 31
    topic_metadata:
      name: /gripper_poses
      offered_qos_profiles: []
      serialization_format: cdr
      type: geometry_msgs/msg/PoseArray
      type_description_hash: 
        RIHS01_af0cc36d190e104d546d168d6b39df04fa4b4ccecf59cb4c9ed328d3d5004aa0
  - message_count: 31
    topic_metadata:
      name: /particles_gt
      offered_qos_profiles: []
      serialization_format: cdr
      type: sensor_msgs/msg/PointCloud2
      type_description_hash: 
        RIHS01_9198cabf7da3796ae6fe19c4cb3bdd3525492988c70522628af5daa124bae2b5
  version: 9

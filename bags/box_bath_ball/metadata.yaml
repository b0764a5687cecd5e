rosbag2_bagfile_information:
  compression_format: ''
  compression_mode: ''
  custom_data:
    tie_ros/scene_info: '{"container_walls":[{"half_extents":[0.35,0.15000000000000002,0.025],"name":"floor","offset":[0.0,0.0,-0.025,0.0,0.0,0.0,1.0]},{"half_extents":[0.025,0.15000000000000002,0.225],"name":"wall_x_neg","offset":[-0.325,0.0,0.17500000000000002,0.0,0.0,0.0,1.0]},{"half_extents":[0.025,0.15000000000000002,0.225],"name":"wall_x_pos","offset":[0.325,0.0,0.17500000000000002,0.0,0.0,0.0,1.0]},{"half_extents":[0.35,0.025,0.225],"name":"wall_y_neg","offset":[0.0,-0.125,0.17500000000000002,0.0,0.0,0.0,1.0]},{"half_extents":[0.35,0.025,0.225],"name":"wall_y_pos","offset":[0.0,0.125,0.17500000000000002,0.0,0.0,0.0,1.0]}],"domain":"BoxBath","dt":0.016666666666666666,"gripper_shapes":[],"materials":[{"kind":"fluid","name":"water"},{"kind":"rigid","name":"rigid"}],"meta":{"device":"cpu","newton_version":"1.8.0","params":{"box_half_extents":[0.3,0.1],"num_rigid":136,"num_water":960,"rigid_centre":[0.15688349942512933,0.002806709841896869],"rigid_density":644.307313929092,"rigid_shape":"ball","rigid_yaw":-0.15480472934457948,"water_dims":[12,8,10]},"radius":0.045,"scene":{"box_half_extents":[0.3,0.1],"box_height":0.4,"domain":"BoxBath","dt":0.016666666666666666,"gravity":-9.81,"jitter":0.0,"num_frames":151,"radius":0.045,"rigid":{"damping":0.0,"density":600.0,"dilatancy":0.0,"friction":0.5,"hardening":0.0,"poisson_ratio":0.3,"tensile_yield_ratio":1.0,"viscosity":0.0,"yield_pressure":1000000000000000.0,"yield_stress":1000000000000000.0,"young_modulus":1000000000000000.0},"rigid_density_range":[400.0,800.0],"rigid_dims":[6,6,6],"rigid_shape":"ball","rigid_writeback":true,"rigid_x_range":[0.15,0.2],"rigid_y_range":[-0.01,0.01],"rigid_yaw_range":[-0.3,0.3],"settle_frames":0,"solver":{"air_drag":1.0,"carry_residual_strain":"none","collider_basis":"pic","collider_margin":0.5,"integration_scheme":"pic","max_iterations":50,"project_outside":true,"solver":"auto","strain_basis":"P1d","tolerance":0.001,"transfer_scheme":"pic","velocity_basis":"Q1","voxel_factor":2.0,"warmstart_mode":"particles"},"spacing":0.025,"start_time":1.0,"substeps":2,"wall_friction":0.0,"wall_thickness":0.05,"water":{"damping":0.0,"density":1000.0,"dilatancy":0.0,"friction":0.0,"hardening":0.0,"poisson_ratio":0.3,"tensile_yield_ratio":1.0,"viscosity":0.0,"yield_pressure":1000000000000000.0,"yield_stress":0.0,"young_modulus":1000000000000000.0},"water_dims":[12,8,10]},"seed":9000,"simulator":"newton","solver":"SolverImplicitMPM","warp_version":"1.19.0"},"num_frames":31,"num_particles":1096,"particle_material":[0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1,1],"spacing":0.025,"start_time":1.0}'
  duration:
    nanoseconds: 500000000
  files:
  - duration:
      nanoseconds: 500000000
    message_count: 125
    path: box_bath_ball_09000.mcap
    starting_time:
      nanoseconds_since_epoch: 1000000000
  message_count: 125
  relative_file_paths:
  - box_bath_ball_09000.mcap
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

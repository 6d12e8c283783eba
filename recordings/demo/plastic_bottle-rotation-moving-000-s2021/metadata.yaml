rosbag2_bagfile_information:
  compression_format: ''
  compression_mode: ''
  custom_data: null
  duration:
    nanoseconds: 5634000000
  files:
  - duration:
      nanoseconds: 5634000000
    message_count: 1072
    path: plastic_bottle-rotation-moving-000-s2021.mcap
    starting_time:
      nanoseconds_since_epoch: 1600000420000000000
  message_count: 1072
  relative_file_paths:
  - plastic_bottle-rotation-moving-000-s2021.mcap
  ros_distro: rosbags
  starting_time:
    nanoseconds_since_epoch: 1600000420000000000
  storage_identifier: mcap
  topics_with_message_count:
  - message_count: 1
    topic_metadata:
      name: /slipviz/trial_info
      offered_qos_profiles: []
      serialization_format: cdr
      type: std_msgs/msg/String
      type_description_hash: 
        RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18
  - message_count: 557
    topic_metadata:
      name: /hsrb/wrist_wrench/raw
      offered_qos_profiles: []
      serialization_format: cdr
      type: geometry_msgs/msg/WrenchStamped
      type_description_hash: 
        RIHS01_8dc3deaf06b2ab281f9f9a742a8961c328ca7cec16e3fd6586d3a5c83fa78f77
  - message_count: 278
    topic_metadata:
      name: /hsrb/joint_states
      offered_qos_profiles: []
      serialization_format: cdr
      type: sensor_msgs/msg/JointState
      type_description_hash: 
        RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e
  - message_count: 1
    topic_metadata:
      name: /hsrb/gripper_controller/command
      offered_qos_profiles: []
      serialization_format: cdr
      type: trajectory_msgs/msg/JointTrajectory
      type_description_hash: 
        RIHS01_179b33eba59d676f6d967ac71fe35e7ca2f64b2f3928f4a018cec115e213796e
  - message_count: 1
    topic_metadata:
      name: /audio/audio_info
      offered_qos_profiles: []
      serialization_format: cdr
      type: audio_common_msgs/msg/AudioInfo
      type_description_hash: 
        RIHS01_b3494d204e513d2cceefae1888e5be3da7c8c8ca31eb277f7b5b62f364bcb1fb
  - message_count: 88
    topic_metadata:
      name: /audio/audio_stamped
      offered_qos_profiles: []
      serialization_format: cdr
      type: audio_common_msgs/msg/AudioDataStamped
      type_description_hash: 
        RIHS01_6fc679d5a868ed68e4d301f1ef42abecc86140afb57d255656ff2d9e476ea9e3
  - message_count: 56
    topic_metadata:
      name: /hsrb/hand_camera/image_raw/compressed
      offered_qos_profiles: []
      serialization_format: cdr
      type: sensor_msgs/msg/CompressedImage
      type_description_hash: 
        RIHS01_15640771531571185e2efc8a100baf923961a4d15d5569652e6cb6691e8e371a
  - message_count: 45
    topic_metadata:
      name: /hsrb/head_rgbd_sensor/rgb/image_rect_color/compressed
      offered_qos_profiles: []
      serialization_format: cdr
      type: sensor_msgs/msg/CompressedImage
      type_description_hash: 
        RIHS01_15640771531571185e2efc8a100baf923961a4d15d5569652e6cb6691e8e371a
  - message_count: 45
    topic_metadata:
      name: 
        /hsrb/head_rgbd_sensor/depth_registered/image_rect_raw/compressedDepth
      offered_qos_profiles: []
      serialization_format: cdr
      type: sensor_msgs/msg/CompressedImage
      type_description_hash: 
        RIHS01_15640771531571185e2efc8a100baf923961a4d15d5569652e6cb6691e8e371a
  version: 9

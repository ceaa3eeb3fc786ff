# ROS parameters of the kinect_slam nodes, in the form `ros2 param dump` writes: nested keys are
# the dotted names (features: type: orb is features.type). Every key of the library's config
# (`kinect-slam run --config`) is a parameter of the same dotted name; these are the ones a robot
# usually sets. `/**/` matches the nodes in any namespace. Start from a dump of a running node:
#   ros2 param dump /rgbd_slam > my.yaml
#   ros2 launch kinect_slam rgbd_slam.launch.py params_file:=my.yaml
/**/rgbd_slam:
  ros__parameters:
    base_frame: base_link
    odom_frame: odom
    map_frame: map
    # camera optical frame in base_frame, x y z qx qy qz qw: used when TF has no
    # base_frame -> camera frame by the first image (mount_from_tf)
    base_to_camera: [0.0, 0.0, 0.0, -0.5, 0.5, -0.5, 0.5]
    mount_from_tf: true
    publish_map_tf: true
    publish_odom_tf: true
    odom_from_tf: false        # true: wheel odometry owns odom -> base_link in TF
    reliable: false            # image QoS; true for lockstep replays across processes
    queue_size: 2
    image_transport: raw       # or compressed (rgb_topic/compressed)
    depth_transport: raw       # or compressedDepth (depth_topic/compressedDepth)
    map_period: 1.0
    map_dir: kinect_slam_map
    save_on_shutdown: false    # true: save into map_dir when stopped, after the final optimization
    publish_octomap: true
    octomap_period: 2.0
    data:
      depth_scale: null        # 16UC1 depth units per metre; null: millimetres
    features:
      type: orb
      max_features: 1000
    loop_closure:
      enabled: true
    mapping:
      keep_images: false
    octree:
      resolution: 0.05
      max_range: 4.0
    grid:
      robot_height: 1.0
      robot_radius: 0.2
/**/rgbd_odometry:
  ros__parameters:
    base_frame: base_link
    odom_frame: odom
    base_to_camera: [0.0, 0.0, 0.0, -0.5, 0.5, -0.5, 0.5]
    mount_from_tf: true
    publish_odom_tf: true
    reliable: false
    queue_size: 2
    image_transport: raw
    depth_transport: raw
    path_max_poses: 2000
    data:
      depth_scale: null
    features:
      type: orb
      max_features: 1000

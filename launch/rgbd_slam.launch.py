"""SLAM (odometry, loop closure, OctoMap map) on a camera's topics, optionally with RViz:
`ros2 launch kinect_slam rgbd_slam.launch.py rgb_topic:=... rviz:=true` (see `--show-args`)."""
from launch import LaunchDescription

from kinect_slam_ros.launching import node_arguments, rviz_arguments, rviz_node, tracking_node


def generate_launch_description() -> LaunchDescription:
    return LaunchDescription([*node_arguments(), *rviz_arguments(), tracking_node('rgbd_slam'),
                              rviz_node()])

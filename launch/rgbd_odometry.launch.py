"""Visual odometry on a camera's topics: `ros2 launch kinect_slam rgbd_odometry.launch.py
rgb_topic:=/camera/color/image_raw depth_topic:=... info_topic:=...` (see `--show-args`)."""
from launch import LaunchDescription

from kinect_slam_ros.launching import node_arguments, tracking_node


def generate_launch_description() -> LaunchDescription:
    return LaunchDescription([*node_arguments(), tracking_node('rgbd_odometry')])

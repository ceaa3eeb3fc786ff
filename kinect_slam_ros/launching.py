"""What the launch files in share/kinect_slam/launch share: their arguments and node actions.

Imported by the launch files only (launch and launch_ros come with a ROS 2 install, or the
underlay of ../shared/ros2); the nodes do not need it.
"""
from __future__ import annotations

from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.substitutions import FindPackageShare

from kinect_slam_ros.tracker import DEFAULT_TOPICS

PACKAGE = 'kinect_slam'


def share_path(*parts: str) -> PathJoinSubstitution:
    """A file installed in share/kinect_slam (config/kinect_slam.yaml, rviz/kinect_slam.rviz)."""
    return PathJoinSubstitution([FindPackageShare(PACKAGE), *parts])


def node_arguments(use_sim_time: str = 'false') -> list[DeclareLaunchArgument]:
    """namespace, params_file, use_sim_time (default `use_sim_time`), shutdown_timeout and the
    camera topics."""
    return [
        DeclareLaunchArgument('namespace', default_value='',
                              description='namespace of the nodes and their topics'),
        DeclareLaunchArgument('params_file',
                              default_value=share_path('config', 'kinect_slam.yaml'),
                              description='ROS parameters file (`node: ros__parameters:` form, '
                                          'e.g. a `ros2 param dump`)'),
        DeclareLaunchArgument('use_sim_time', default_value=use_sim_time,
                              description='follow /clock (a bag or rgbd_player with '
                                          'publish_clock:=true)'),
        DeclareLaunchArgument('shutdown_timeout', default_value='120.0',
                              description='seconds the tracking node gets to stop before '
                                          'launch sends SIGTERM (rgbd_slam with '
                                          'save_on_shutdown: the final optimization and the '
                                          'saves)'),
        *[DeclareLaunchArgument(name, default_value=topic, description=f'{name.split("_")[0]} '
                                f'topic' + ('' if name == 'info_topic' else
                                            ' (image_transport base name for compressed input)'))
          for name, topic in DEFAULT_TOPICS.items()],
    ]


def rviz_arguments() -> list[DeclareLaunchArgument]:
    return [DeclareLaunchArgument('rviz', default_value='false', description='start RViz'),
            DeclareLaunchArgument('rviz_config',
                                  default_value=share_path('rviz', 'kinect_slam.rviz'),
                                  description='RViz configuration')]


def tracking_node(executable: str, **parameters) -> Node:
    """rgbd_odometry or rgbd_slam with the arguments of node_arguments(); `parameters` are set
    after the params file, so they win over it. It gets shutdown_timeout seconds between
    launch's SIGINT and its SIGTERM (launch's default, 5 s, is shorter than a final
    optimization)."""
    topics = {name: LaunchConfiguration(name) for name in DEFAULT_TOPICS}
    return Node(package=PACKAGE, executable=executable, name=executable,
                namespace=LaunchConfiguration('namespace'), output='screen', emulate_tty=True,
                sigterm_timeout=LaunchConfiguration('shutdown_timeout'),
                parameters=[LaunchConfiguration('params_file'),
                            {'use_sim_time': LaunchConfiguration('use_sim_time'), **topics,
                             **parameters}])


def rviz_node() -> Node:
    return Node(package='rviz2', executable='rviz2', name='rviz2', output='screen',
                arguments=['-d', LaunchConfiguration('rviz_config')],
                parameters=[{'use_sim_time': LaunchConfiguration('use_sim_time')}],
                condition=IfCondition(LaunchConfiguration('rviz')))

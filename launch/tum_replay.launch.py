"""rgbd_player + rgbd_slam on a TUM folder or a ROS 1/2 bag:
`ros2 launch kinect_slam tum_replay.launch.py source:=/data/teddy.bag lockstep:=true`.

lockstep: the player waits for each frame's odometry (as fast as the SLAM goes, nothing
dropped); otherwise it plays at `rate` times real time. The player publishes /clock and the
nodes follow it (use_sim_time), so timers and TF run on the recording's time at any rate.
The launch ends when the player has played the sequence (exit_when_done); with
save_on_shutdown:=true rgbd_slam then saves the map (map_dir) as `kinect-slam run` would.
"""
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, EmitEvent, RegisterEventHandler
from launch.conditions import IfCondition
from launch.event_handlers import OnProcessExit
from launch.events import Shutdown
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from kinect_slam_ros.launching import (PACKAGE, node_arguments, rviz_arguments, rviz_node,
                                       tracking_node)


def generate_launch_description() -> LaunchDescription:
    arguments = [
        DeclareLaunchArgument('source', description='TUM folder, .bag / ROS 2 bag, or synthetic'),
        DeclareLaunchArgument('lockstep', default_value='false',
                              description='wait for each frame\'s odometry'),
        DeclareLaunchArgument('rate', default_value='1.0',
                              description='speed factor (0: as fast as possible)'),
        DeclareLaunchArgument('delay', default_value='0.0',
                              description='seconds between finding the SLAM node and playing'),
        DeclareLaunchArgument('exit_when_done', default_value='true',
                              description='shut the launch down when the player is done'),
        DeclareLaunchArgument('save_on_shutdown', default_value='false',
                              description='rgbd_slam saves the map into its map_dir when the '
                                          'launch ends, after the final optimization'),
    ]
    # rgbd_player's own defaults for the topics are the nodes' defaults; the arguments keep them
    # together when they are changed
    topics = {name: LaunchConfiguration(name) for name in ('rgb_topic', 'depth_topic',
                                                           'info_topic')}
    player = Node(package=PACKAGE, executable='rgbd_player', name='rgbd_player',
                  namespace=LaunchConfiguration('namespace'), output='screen', emulate_tty=True,
                  parameters=[{'source': LaunchConfiguration('source'),
                               'lockstep': LaunchConfiguration('lockstep'),
                               'rate': LaunchConfiguration('rate'),
                               'delay': LaunchConfiguration('delay'),
                               'publish_clock': LaunchConfiguration('use_sim_time'),
                               'wait_for_subscribers': 60.0, **topics}])
    shutdown = RegisterEventHandler(
        OnProcessExit(target_action=player, on_exit=[EmitEvent(event=Shutdown(
            reason='rgbd_player played the sequence'))]),
        condition=IfCondition(LaunchConfiguration('exit_when_done')))
    # between processes best-effort images can be lost, and lockstep would then wait for them;
    # the player's images are the source's raw ones and its CameraInfo carries their lens
    # distortion (TUM fr1/fr2), which the CLI applies too. A replay has no robot description
    # to take the camera mounting from: the first frame does not wait mount_wait for it in TF
    # (the 2 s of frames the player sent meanwhile were dropped without lockstep)
    return LaunchDescription([
        *arguments, *node_arguments(use_sim_time='true'), *rviz_arguments(),
        tracking_node('rgbd_slam', reliable=True,
                      save_on_shutdown=LaunchConfiguration('save_on_shutdown'),
                      mount_from_tf=False, **{'data.camera_info_distortion': True}),
        player, shutdown, rviz_node()])

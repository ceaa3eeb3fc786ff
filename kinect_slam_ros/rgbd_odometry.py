"""rgbd_odometry: colour + depth + CameraInfo in, nav_msgs/Odometry and Path out.

Subscribes (sensor-data QoS, or reliable with `reliable:=true`):
  camera/rgb/image_color, camera/depth/image, camera/rgb/camera_info (parameters rgb_topic,
  depth_topic, info_topic, or remap them).
Publishes: odom (nav_msgs/Odometry, frame odom_frame -> child base_frame or the camera frame,
  pose covariance from the registration), path (nav_msgs/Path of the last path_max_poses poses),
  TF odom -> child when tf2_ros is installed (publish_odom_tf), /diagnostics (one
  diagnostic_msgs/DiagnosticStatus per frame: the tracking diagnostics, and depth_offset_m,
  the depth geometry's offset from the colour camera as GICP's lever measures it so far).
The camera mounting (base_frame -> camera frame) comes from TF when it is there by the first
  frame (mount_from_tf), else from base_to_camera. Colour and depth may come compressed
  (image_transport:=compressed, depth_transport:=compressedDepth).
Service: ~/reset (std_srvs/Trigger): the next frame becomes the origin again.
Every kinect_slam config key is a parameter of the same dotted name (loop closure and mapping
  are off here: rgbd_slam runs the back-end and builds the map; odometry.keep_keyframes is 30,
  which bounds the memory of long runs).

    python -m kinect_slam_ros.rgbd_odometry --ros-args -p features.type:=sift
"""
from __future__ import annotations

import collections
import sys
import threading

from nav_msgs.msg import Odometry, Path
from std_msgs.msg import Header
from std_srvs.srv import Trigger

from kinect_slam.config import Config
from kinect_slam.errors import ConfigError
from kinect_slam.frontend.odometry import TrackingResult
from kinect_slam.types import RgbdFrame
from kinect_slam_ros.messages import odometry_msg, path_msg, transform_stamped
from kinect_slam_ros.params import node_parameter, positive
from kinect_slam_ros.runner import run_node
from kinect_slam_ros.tf import TfBroadcaster
from kinect_slam_ros.tracker import RgbdTrackerNode, steady_clock

NAME = 'rgbd_odometry'


class RgbdOdometryNode(RgbdTrackerNode):
    """Frame-to-keyframe visual odometry on ROS topics."""

    CONFIG_DEFAULTS = {
        'odometry.keep_keyframes': (30, 'rgbd_odometry defaults it to 30 (the library to 0, '
                                        'all): only the last 30 keyframes keep their features '
                                        'and cloud, so memory stays bounded on long runs'),
    }

    def __init__(self, node_name: str = NAME, **kwargs):
        super().__init__(node_name, **kwargs)
        self.odom_pub = self.create_publisher(Odometry, 'odom', 10)
        self.path_pub = self.create_publisher(Path, 'path', 1)
        self.tf = TfBroadcaster(self, self.publish_odom_tf)
        self._path = collections.deque(maxlen=self.path_max_poses or None)
        self._path_lock = threading.Lock()
        self._path_header: Header | None = None  # set when poses were added since publishing
        if self.path_period > 0:
            # wall time: publication cadence, also while a replay's /clock stands still
            self.create_timer(self.path_period, self._publish_path, clock=steady_clock())
        self.create_service(Trigger, '~/reset', self._on_reset)

    def declare_node_parameters(self) -> None:
        self.path_max_poses = node_parameter(self, 'path_max_poses', 2000,
                                             'poses kept in the published path (0: all)')
        if self.path_max_poses < 0:
            raise ConfigError(f'parameter path_max_poses must be >= 0, got {self.path_max_poses}')
        self.path_period = positive('path_period', node_parameter(
            self, 'path_period', 0.5, 'seconds between path messages (0: with every frame)'),
            allow_zero=True)

    def configure(self, config: Config) -> None:
        # the back-end and the occupancy map (which would also keep keyframe images) are
        # rgbd_slam's; here they would only cost time and memory
        enabled = [name for name, section in (('loop_closure', config.loop_closure),
                                              ('mapping', config.mapping)) if section.enabled]
        if enabled:
            self.get_logger().info(f'{" and ".join(enabled)} off in rgbd_odometry (rgbd_slam '
                                   f'runs them)')
        for name in enabled:
            config.set(f'{name}.enabled', False)

    def on_result(self, frame: RgbdFrame, result: TrackingResult, header: Header) -> None:
        T_odom_child = self.frames.child_pose(result.T_world_cam)
        covariance = self.frames.covariance(result.status, result.information,
                                            result.T_world_cam, result.T_keyframe_cam)
        odom_header = Header(stamp=header.stamp, frame_id=self.odom_frame)
        child = self.child_frame(header)
        self.odom_pub.publish(odometry_msg(odom_header, child, T_odom_child, covariance))
        self.tf.send([transform_stamped(odom_header, child, T_odom_child)])
        with self._path_lock:
            self._path.append((header.stamp, T_odom_child))  # the input stamp, exactly
            self._path_header = odom_header
        if self.path_period == 0:
            self._publish_path()

    def _publish_path(self) -> None:
        """Publish the path if it grew (timer on the executor, or per frame)."""
        with self._path_lock:
            if self._path_header is None:
                return
            stamps, poses = zip(*self._path)
            header, self._path_header = self._path_header, None
        self.path_pub.publish(path_msg(header, stamps, poses))

    def _on_reset(self, request, response):
        self.reset()
        response.success, response.message = True, 'odometry reset: the next frame is the origin'
        return response

    def clear_outputs(self, stamp=None) -> None:
        with self._path_lock:
            self._path.clear()
            self._path_header = None


def main(args: list[str] | None = None) -> None:
    sys.exit(run_node(NAME, RgbdOdometryNode, args))


if __name__ == '__main__':
    main()

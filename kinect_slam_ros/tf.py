"""TF through tf2_ros when it is installed (a real ROS install); otherwise no-ops, said once."""
from __future__ import annotations

import numpy as np
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.time import Time

from kinect_slam.geometry import make_pose, quat_to_rotation

NO_TF2 = 'tf2_ros is not installed'


class TfBroadcaster:
    """sendTransform() through tf2_ros, or nothing when tf2_ros cannot be imported."""

    def __init__(self, node: Node, enabled: bool = True):
        self._broadcaster = None
        if not enabled:
            return
        try:
            from tf2_ros import TransformBroadcaster
        except ImportError:
            node.get_logger().info(f'{NO_TF2}: TF is not broadcast (the odometry and pose '
                                   f'topics carry the same poses)')
            return
        self._broadcaster = TransformBroadcaster(node)

    @property
    def active(self) -> bool:
        return self._broadcaster is not None

    def send(self, transforms) -> None:
        transforms = list(transforms)
        if self._broadcaster is not None and transforms:
            self._broadcaster.sendTransform(transforms)


class TfListener:
    """Transforms from TF (a tf2 Buffer fed by the node's own /tf and /tf_static subscriptions,
    served by the node's executor); lookups are meant for other threads (the tracking worker)
    and block at most their timeout. Without tf2_ros every lookup is None."""

    def __init__(self, node: Node):
        self.buffer = None
        try:
            from tf2_ros import Buffer, TransformListener
        except ImportError:
            return
        self.buffer = Buffer()
        self._listener = TransformListener(self.buffer, node, spin_thread=False)

    @property
    def active(self) -> bool:
        return self.buffer is not None

    def lookup(self, target_frame: str, source_frame: str, stamp=None,
               timeout_s: float = 0.0) -> tuple[np.ndarray | None, str]:
        """(T_target_source 4x4, '') at stamp (a builtin_interfaces Time; None: the latest),
        or (None, why) when TF has no such transform within timeout_s seconds."""
        if self.buffer is None:
            return None, NO_TF2
        from tf2_ros import TransformException
        when = Time.from_msg(stamp) if stamp is not None else Time()
        try:
            transform = self.buffer.lookup_transform(
                target_frame, source_frame, when, Duration(nanoseconds=int(timeout_s * 1e9)))
        except TransformException as error:
            return None, str(error).splitlines()[0] if str(error) else type(error).__name__
        t, q = transform.transform.translation, transform.transform.rotation
        return make_pose(quat_to_rotation([q.x, q.y, q.z, q.w]), [t.x, t.y, t.z]), ''

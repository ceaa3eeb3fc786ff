"""Frame bookkeeping for the nodes, pure numpy (no ROS imports): REP 105 frames and covariances.

The library's world frame is the first camera's optical frame (z forward, y down). The nodes'
`odom` (and `map`) frame is the first *base* pose, so it is z-up when the camera starts level:

    T_odom_world = T_base_cam            (the base-to-camera mounting, `base_to_camera`)
    T_odom_child = T_odom_world @ T_world_cam @ T_cam_child

where the child is the base frame (T_cam_child = T_base_cam^-1) or the camera frame itself
(T_cam_child = identity).
"""
from __future__ import annotations

import numpy as np

from kinect_slam.errors import ConfigError
from kinect_slam.geometry import invert, make_pose, quat_to_rotation, skew
from kinect_slam.types import TrackingStatus

# base (x forward, y left, z up) -> camera optical frame (z forward, x right, y down), REP 103:
# x y z qx qy qz qw, as `static_transform_publisher` takes it for base -> *_optical_frame.
OPTICAL_MOUNT = (0.0, 0.0, 0.0, -0.5, 0.5, -0.5, 0.5)

# Covariance published when the pose comes from the motion prior (tracking lost): "unknown".
UNKNOWN_VARIANCE = 1e6


def pose_from_xyz_quat(values, name: str = 'base_to_camera') -> np.ndarray:
    """4x4 pose from (x, y, z, qx, qy, qz, qw); ConfigError naming `name` if malformed."""
    values = np.asarray(list(values), dtype=float)
    if values.shape != (7,) or not np.all(np.isfinite(values)):
        raise ConfigError(f'{name} must be 7 numbers x y z qx qy qz qw, got '
                          f'{values.tolist()}')
    if not 0.5 < np.linalg.norm(values[3:]) < 2.0:
        raise ConfigError(f'{name}: quaternion {values[3:].tolist()} is not close to unit '
                          f'length')
    return make_pose(quat_to_rotation(values[3:]), values[:3])


def registration_covariance(information: np.ndarray, T_parent_keyframe: np.ndarray,
                            T_keyframe_child: np.ndarray) -> np.ndarray:
    """6x6 ROS pose covariance (x, y, z, rot x, rot y, rot z) in the parent frame.

    information: 6x6 information of T_keyframe_cam from the registration, rotation first
    (rx, ry, rz, tx, ty, tz), left perturbation in the keyframe frame:
    T_keyframe_cam' = [exp(w) | v] @ T_keyframe_cam with (w, v) ~ N(0, information^-1).
    The child pose T_parent_child = A @ [exp(w) | v] @ B, with A = T_parent_keyframe and
    B = T_keyframe_child (translation t_B), moves to first order by
        d_rotation = R_A w,   d_position = R_A v - R_A [t_B]x w
    (both in the parent frame, as ROS reads a pose covariance), so the covariance is J S J^T
    with S = information^-1 and J = [[-R_A [t_B]x, R_A], [R_A, 0]] on (w, v).

    It describes this frame's registration against its keyframe only; drift accumulated by the
    keyframe chain is not included.
    """
    information = np.asarray(information, dtype=float)
    try:
        covariance_rot_first = np.linalg.inv(information)
    except np.linalg.LinAlgError:
        return np.diag([UNKNOWN_VARIANCE] * 6)
    if not np.all(np.isfinite(covariance_rot_first)):
        return np.diag([UNKNOWN_VARIANCE] * 6)
    R_A = T_parent_keyframe[:3, :3]
    t_B = T_keyframe_child[:3, 3]
    J = np.zeros((6, 6))
    J[:3, :3] = -R_A @ skew(t_B)
    J[:3, 3:] = R_A
    J[3:, :3] = R_A
    covariance = J @ covariance_rot_first @ J.T
    return (covariance + covariance.T) / 2


class FrameTree:
    """Poses of the library's results in the nodes' frames (see the module docstring).

    T_base_cam: the camera mounting on the base; child_is_base: whether the published child
    frame is the base (else the camera frame itself).
    """

    def __init__(self, T_base_cam: np.ndarray, child_is_base: bool):
        self.T_base_cam = np.asarray(T_base_cam, dtype=float)
        self.T_odom_world = self.T_base_cam
        self.T_cam_child = invert(self.T_base_cam) if child_is_base else np.eye(4)

    def child_pose(self, T_world_cam: np.ndarray) -> np.ndarray:
        """T_odom_child (or T_map_child) of a camera pose in the library's world frame."""
        return self.T_odom_world @ T_world_cam @ self.T_cam_child

    def camera_pose(self, T_odom_child: np.ndarray) -> np.ndarray:
        """Inverse of child_pose: T_world_cam."""
        return invert(self.T_odom_world) @ T_odom_child @ invert(self.T_cam_child)

    def covariance(self, status: TrackingStatus, information: np.ndarray, T_world_cam: np.ndarray,
                   T_keyframe_cam: np.ndarray) -> np.ndarray:
        """6x6 ROS covariance of T_odom_child for one tracking result.

        FIRST: zeros (the origin by definition); LOST: UNKNOWN_VARIANCE on the diagonal
        (motion prior); otherwise from the registration's information matrix.
        """
        if status == TrackingStatus.FIRST:
            return np.zeros((6, 6))
        if status == TrackingStatus.LOST:
            return np.diag([UNKNOWN_VARIANCE] * 6)
        T_world_keyframe = T_world_cam @ invert(T_keyframe_cam)
        return registration_covariance(information, self.T_odom_world @ T_world_keyframe,
                                       T_keyframe_cam @ self.T_cam_child)


class OdometryChain:
    """A continuous odometry pose next to the SLAM pose that jumps at loop closures.

    Each frame adds the motion since the previous frame as measured against their common
    keyframe (anchor), so the chain never jumps; map -> odom absorbs the corrections:
    T_map_odom = T_world_cam(corrected) @ T_odom_cam^-1 (both in the library's world frame).
    """

    def __init__(self):
        self.T_odom_cam: np.ndarray | None = None
        self._anchor: tuple[int, np.ndarray] | None = None  # (keyframe id, T_keyframe_cam)
        self._last_corrected: np.ndarray | None = None

    def update(self, keyframe_id: int, T_keyframe_cam: np.ndarray, T_world_cam: np.ndarray,
               is_keyframe: bool, new_keyframe_id: int | None = None) -> np.ndarray:
        """Advance with one result; returns T_odom_cam (library world axes).

        keyframe_id, T_keyframe_cam: the result's reference keyframe and pose relative to it.
        T_world_cam: the corrected pose. When the frame became keyframe `new_keyframe_id` it is
        the anchor of the next frame with the identity.
        """
        if self.T_odom_cam is None:
            self.T_odom_cam = np.array(T_world_cam, dtype=float)
        elif self._anchor is not None and self._anchor[0] == keyframe_id:
            T_prev_curr = invert(self._anchor[1]) @ T_keyframe_cam
            self.T_odom_cam = self.T_odom_cam @ T_prev_curr
        else:  # relocalized against another keyframe: only the corrected poses relate them
            self.T_odom_cam = self.T_odom_cam @ (invert(self._last_corrected) @ T_world_cam)
        if is_keyframe and new_keyframe_id is not None:
            self._anchor = (new_keyframe_id, np.eye(4))
        else:
            self._anchor = (keyframe_id, np.array(T_keyframe_cam, dtype=float))
        self._last_corrected = np.array(T_world_cam, dtype=float)
        return self.T_odom_cam

    def rebase(self, keyframe_id: int) -> None:
        """The last frame became keyframe `keyframe_id` after its update (one frame late,
        odometry.keyframe_from_previous): the next frame's motion is measured from it."""
        if self._anchor is not None:
            self._anchor = (keyframe_id, np.eye(4))

    def T_world_odom(self) -> np.ndarray:
        """The correction map -> odom in the library's world axes (identity before any jump)."""
        if self.T_odom_cam is None:
            return np.eye(4)
        return self._last_corrected @ invert(self.T_odom_cam)

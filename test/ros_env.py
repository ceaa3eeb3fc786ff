"""Shared set-up of the ROS tests: an isolated DDS domain, rclpy helpers, small frame sources.

Importing this module sets ROS_DOMAIN_ID (derived from the pid) and
ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST before rclpy starts, so parallel test runs on one
machine never hear each other; processes started by the tests inherit both. Test modules that
need rclpy call `require_rclpy()` at import (skips the module when the wheels are missing).
"""
from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
import pytest

from kinect_slam.datasets.base import Sequence

os.environ['ROS_DOMAIN_ID'] = str(1 + os.getpid() % 100)
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.pop('ROS_STATIC_PEERS', None)

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(__file__).resolve().parents[2] / 'shared' / 'data'
TEDDY_BAG = SHARED_DATA / 'rgbd_dataset_freiburg3_teddy_0-39.bag'


def require_rclpy() -> None:
    pytest.importorskip('rclpy', reason='ROS 2 wheels not installed (pip install -e .[ros])')
    pytest.importorskip('nav_msgs.msg', reason='ROS 2 message wheels not installed')


def spin_until(executor, condition: Callable[[], bool], timeout: float) -> bool:
    """Spin `executor` until condition() holds or timeout seconds pass; the final condition."""
    deadline = time.monotonic() + timeout
    while not condition() and time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.05)
    return condition()


def wait_for_match(executor, publishers, timeout: float = 10.0) -> None:
    """Spin until every publisher has matched at least one subscription."""
    assert spin_until(executor, lambda: all(p.get_subscription_count() > 0 for p in publishers),
                      timeout), 'subscriptions never matched'


class FrameList(Sequence):
    """A Sequence over frames already in memory (read once, replayed by player and pipeline)."""

    def __init__(self, frames, intrinsics, name='frames', groundtruth=None):
        super().__init__()
        self.frames, self.intrinsics = list(frames), intrinsics
        self.name, self.groundtruth = name, groundtruth

    def __len__(self) -> int:
        return len(self.frames)

    def __iter__(self) -> Iterator:
        return iter(self.frames)


def odometry_config():
    """The config rgbd_odometry runs with by default: the library defaults, no loop closure."""
    from kinect_slam.config import Config
    config = Config()
    config.set('loop_closure.enabled', False)
    return config


def camera_poses_from_odometry(messages) -> tuple[np.ndarray, np.ndarray]:
    """(stamps, T_world_cam) of rgbd_odometry messages with the default frames (child
    base_link, the camera at the default base_to_camera)."""
    from kinect_slam.io.messages import stamp_to_sec
    from kinect_slam_ros.frames import OPTICAL_MOUNT, FrameTree, pose_from_xyz_quat
    from kinect_slam_ros.messages import pose_matrix
    tree = FrameTree(pose_from_xyz_quat(OPTICAL_MOUNT), child_is_base=True)
    stamps = np.array([stamp_to_sec(m.header.stamp) for m in messages])
    poses = np.array([tree.camera_pose(pose_matrix(m.pose.pose)) for m in messages])
    return stamps, poses


def assert_same_trajectory(stamps, poses, trajectory, tolerance_m=1e-3, tolerance_deg=0.05):
    """Every offline pose has a message at its stamp, equal within the tolerances."""
    from kinect_slam.geometry import invert, rotation_angle
    assert len(stamps) == len(trajectory), (len(stamps), len(trajectory))
    for stamp, expected in zip(trajectory.stamps, trajectory.poses):
        index = int(np.argmin(np.abs(stamps - stamp)))
        assert abs(stamps[index] - stamp) < 1e-6, f'no odometry at {stamp:.6f}'
        delta = invert(expected) @ poses[index]
        assert np.linalg.norm(delta[:3, 3]) < tolerance_m, (stamp, delta[:3, 3])
        assert np.degrees(rotation_angle(delta[:3, :3])) < tolerance_deg, stamp


def rss_bytes() -> int:
    """Resident memory of this process."""
    with open('/proc/self/statm') as statm:
        return int(statm.read().split()[1]) * os.sysconf('SC_PAGE_SIZE')

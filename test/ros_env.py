"""Shared set-up of the ROS tests: an isolated DDS domain, rclpy helpers, small frame sources.

Importing this module sets ROS_DOMAIN_ID (derived from the pid) and
ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST before rclpy starts, so parallel test runs on one
machine never hear each other; processes started by the tests inherit both. Test modules that
need rclpy call `require_rclpy()` at import (skips the module when the wheels are missing).
"""
from __future__ import annotations

import contextlib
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


@contextlib.contextmanager
def own_context():
    """A SingleThreadedExecutor in a context of its own (`.ros_context`), shut down after."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    context = rclpy.context.Context()
    rclpy.init(context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.ros_context = context
    try:
        yield executor
    finally:
        executor.shutdown()
        rclpy.shutdown(context=context)


@contextlib.contextmanager
def running(executor, *nodes):
    """The nodes spun by executor inside the block, destroyed after it."""
    for node in nodes:
        executor.add_node(node)
    try:
        yield nodes
    finally:
        for node in nodes:
            executor.remove_node(node)
            node.destroy_node()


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


# ---- the real ROS 2 tools (colcon, ros2, launch, tf2, octomap_msgs) ------------------------

SHARED_ROS2 = Path(__file__).resolve().parents[2] / 'shared' / 'ros2'
ROS_TOOLS = ('colcon', 'ros2')
ROS_MODULES = ('tf2_ros', 'launch_ros', 'octomap_msgs.msg')


def require_ros_tools(tools=ROS_TOOLS, modules=ROS_MODULES) -> None:
    """Skip the module (or the test calling it) unless a ROS 2 environment is sourced
    (./run.sh test sources /opt/ros/jazzy or the underlay it builds from ../shared/ros2); fail
    when run.sh sourced one and `tools` or `modules` are still missing."""
    import importlib.util
    import shutil
    missing = [tool for tool in tools if shutil.which(tool) is None]
    missing += [name for name in modules if importlib.util.find_spec(name.split('.')[0])
                is None]
    if not missing:
        return
    sourced = os.environ.get('KINECT_SLAM_ROS_SETUP')
    if sourced:
        pytest.fail(f'{sourced} is sourced but {", ".join(missing)} missing', pytrace=False)
    where = ('/opt/ros/jazzy' if Path('/opt/ros/jazzy').is_dir() else
             SHARED_ROS2 if SHARED_ROS2.is_dir() else None)
    pytest.skip(f'no ROS 2 environment sourced ({", ".join(missing)} missing)'
                + (f'; ./run.sh test sources {where}' if where else ''), allow_module_level=True)


class RosProcess:
    """A command (`ros2 run`, `ros2 launch`, ...) in its own process group, output to a log
    file. stop() sends SIGINT to the whole group, as Ctrl-C in a terminal does (`ros2 run`
    forwards no signal to the node), and returns the exit code."""

    def __init__(self, command, log: Path, env=None, cwd: Path | None = None):
        """cwd: default the log's folder (a node's relative paths, e.g. map_dir, land there)."""
        import subprocess
        self.log = log
        with open(log, 'w') as out:
            self.process = subprocess.Popen(command, stdout=out, stderr=subprocess.STDOUT,
                                            env=env, cwd=cwd or log.parent,
                                            start_new_session=True)

    def text(self) -> str:
        return self.log.read_text()

    def running(self) -> bool:
        return self.process.poll() is None

    def wait(self, timeout: float) -> int:
        return self.process.wait(timeout)

    def stop(self, timeout: float = 30.0) -> int:
        import signal
        import subprocess
        if self.process.poll() is None:
            os.killpg(self.process.pid, signal.SIGINT)
            try:
                return self.process.wait(timeout)
            except subprocess.TimeoutExpired:
                os.killpg(self.process.pid, signal.SIGKILL)
                self.process.wait(10)
                raise AssertionError(f'{self.process.args} did not stop on SIGINT:\n'
                                     f'{self.text()[-2000:]}') from None
        return self.process.returncode

    def __enter__(self) -> 'RosProcess':
        return self

    def __exit__(self, *exc) -> None:
        if self.process.poll() is None:
            self.stop()


def ros2(*args: str, env=None, timeout: float = 60.0, check: bool = True,
         discovery: float = 30.0):
    """`ros2 ARGS` (the CLI of the sourced environment); CompletedProcess with text output.
    A `Node not found` is asked again for up to `discovery` seconds: the daemon a `ros2 param`
    starts may not have discovered a node that `ros2 node list --no-daemon` already saw."""
    import subprocess
    deadline = time.monotonic() + discovery
    while True:
        done = subprocess.run(['ros2', *args], env=env, capture_output=True, text=True,
                              timeout=timeout)
        if 'Node not found' not in done.stderr or time.monotonic() > deadline:
            break
        time.sleep(0.5)
    if check:
        assert done.returncode == 0, (args, done.stdout[-2000:], done.stderr[-2000:])
    return done


def wait_until(condition: Callable[[], bool], timeout: float, period: float = 0.2) -> bool:
    """True as soon as condition() holds (asked once per try: discovery answers may flicker),
    False after timeout seconds."""
    deadline = time.monotonic() + timeout
    while True:
        if condition():
            return True
        if time.monotonic() > deadline:
            return False
        time.sleep(period)

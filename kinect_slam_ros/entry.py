"""The nodes' console scripts (`ros2 run kinect_slam <node>`, setup.py): a Ctrl-C during a
node's start-up ends it quietly.

A node's imports (numpy, OpenCV, GTSAM, rclpy, the library) take about two seconds, and a
terminal's Ctrl-C, which reaches the whole process group of `ros2 launch`, landed in them as a
25-line KeyboardInterrupt traceback and `process has died [exit code -2]`. Before the node
exists there is nothing to save or say: the process ends with 0, as a node stopped by Ctrl-C
does once it runs (runner.run_node). This module imports nothing heavy itself.
"""
from __future__ import annotations

import importlib
import signal
import sys


class _Interrupted:
    """SIGINT until run_node takes over: noted, and raised as KeyboardInterrupt as Python's
    own handler does. A native module's initialisation (pybind11's, GTSAM's) turns that into
    `ImportError: initialization failed`, which the note tells from a real import error."""

    def __init__(self):
        self.seen = False

    def __call__(self, signum, frame):
        self.seen = True
        raise KeyboardInterrupt


def start(node: str, args: list[str] | None = None) -> None:
    """Import kinect_slam_ros.<node> and run its main(args); a Ctrl-C before run_node handles
    the signals itself ends the process with 0."""
    interrupted = _Interrupted()
    signal.signal(signal.SIGINT, interrupted)
    try:
        module = importlib.import_module(f'kinect_slam_ros.{node}')
        module.main(args)
    except KeyboardInterrupt:
        sys.exit(0)
    except ImportError:
        if interrupted.seen:  # the Ctrl-C landed in a native module's initialisation
            sys.exit(0)
        raise


def rgbd_odometry() -> None:
    start('rgbd_odometry')


def rgbd_slam() -> None:
    start('rgbd_slam')


def rgbd_player() -> None:
    start('rgbd_player')

"""`python -m kinect_slam_ros <node> [--ros-args ...]`: run a node without `ros2 run`.

Nodes: rgbd_odometry, rgbd_slam, rgbd_player (also `python -m kinect_slam_ros.<node>`).
"""
from __future__ import annotations

import sys

from kinect_slam_ros.entry import start

NODES = ('rgbd_odometry', 'rgbd_slam', 'rgbd_player')


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] not in NODES:
        print(f'usage: python -m kinect_slam_ros {{{",".join(NODES)}}} [--ros-args ...]',
              file=sys.stderr)
        sys.exit(2)
    start(argv[0], [f'kinect_slam_ros.{argv[0]}'] + argv[1:])  # quiet on an early Ctrl-C


if __name__ == '__main__':
    main()

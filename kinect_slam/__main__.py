"""`python -m kinect_slam` and the `kinect-slam` console script: the signal handlers first
(kinect_slam/interrupts.py), then the command line, whose imports take a while."""
import sys

from kinect_slam import interrupts


def main() -> int:
    interrupts.install()
    from kinect_slam.cli import main as cli_main
    return cli_main()


if __name__ == '__main__':
    sys.exit(main())

"""main() for the nodes: start-up errors as one line, clean shutdown on Ctrl-C or SIGTERM."""
from __future__ import annotations

import os
import signal
import sys
import time
from typing import Callable

import rclpy
from rclpy.exceptions import NameValidationException, ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions

from kinect_slam.errors import KinectSlamError
from kinect_slam_ros.transport import use_large_data_profile

SPIN_PERIOD_S = 0.2  # how often the main thread looks for Ctrl-C between callbacks
# A Ctrl-C in the terminal of `ros2 launch` reaches the node twice: from the terminal (the
# process group) and forwarded by launch right after. SIGINTs this soon after the first are
# that echo; a later one is a second Ctrl-C by hand and ends the process at once.
REPEATED_INTERRUPT_S = 2.0


def _terminate(signum, frame):
    raise KeyboardInterrupt


class _Interrupts:
    """SIGINT handler: the first one stops the node (KeyboardInterrupt in the spin loop), its
    echo within REPEATED_INTERRUPT_S is ignored, a later one ends the process at once."""

    def __init__(self):
        self.first: float | None = None

    def __call__(self, signum, frame):
        now = time.monotonic()
        if self.first is None:
            self.first = now
            raise KeyboardInterrupt
        if now - self.first > REPEATED_INTERRUPT_S:
            signal.signal(signal.SIGINT, signal.SIG_DFL)
            os.kill(os.getpid(), signal.SIGINT)

    def cleaning_up(self) -> None:
        """From now on no KeyboardInterrupt (the clean-up must not be cut half-way)."""
        if self.first is None:
            self.first = time.monotonic()


def run_node(name: str, factory: Callable[[], Node], args: list[str] | None = None) -> int:
    """Init rclpy, build the node, spin until Ctrl-C / SIGTERM or the node says it is done.

    A node says it is done through an optional `done` attribute (an rclpy Future). Returns the
    exit code: 0, or 1 when the node cannot start (the reason printed as one line on stderr).

    Signals are handled here rather than by rclpy so that the node is destroyed (workers
    stopped, summary logged) while its context is still valid, then rclpy is shut down.
    Images travel through shared memory (transport.use_large_data_profile).
    """
    use_large_data_profile()
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    interrupts = _Interrupts()
    signal.signal(signal.SIGINT, interrupts)
    signal.signal(signal.SIGTERM, _terminate)
    node = None
    try:
        try:
            node = factory()
        except (KinectSlamError, ParameterException, NameValidationException,
                ValueError) as error:  # e.g. a topic parameter that is not a valid name
            print(f'{name}: error: {error}', file=sys.stderr, flush=True)
            return 1
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        done = getattr(node, 'done', None)
        while rclpy.ok() and not (done is not None and done.done()):
            executor.spin_once(timeout_sec=SPIN_PERIOD_S)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except ImportError:  # a Ctrl-C in a native module's initialisation, which pybind11 (GTSAM's,
        if interrupts.first is None:  # imported as the node is built) turns into this error
            raise
    finally:
        # a second Ctrl-C (not launch's echo of the first), or launch escalating to SIGTERM
        # while the node shuts down, ends the process at once instead of raising inside the
        # clean-up
        interrupts.cleaning_up()
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0

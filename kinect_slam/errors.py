"""One exception hierarchy for the library, and how the errors and warnings of its libraries
reach a user.

Messages name the file, topic, field or config key at fault, so the CLI and the ROS nodes can
print them as one line.
"""
import logging

# libraries whose debug messages are about themselves (matplotlib's font search: 270 lines of
# a -vv run): at most their information, even at -vv
QUIET_LIBRARIES = ('matplotlib', 'PIL')


def quiet_libraries(level: int) -> None:
    """QUIET_LIBRARIES' loggers at `level`, but never below INFO (the command line's logging
    and the report processes' call it with their root level)."""
    for name in QUIET_LIBRARIES:
        logging.getLogger(name).setLevel(max(level, logging.INFO))


def first_line(error: BaseException) -> str:
    """The first line of an exception's message (GTSAM's and rclpy's run over several)."""
    text = str(error).strip()
    return text.splitlines()[0] if text else ''


def worth_logging(count: int) -> bool:
    """Whether the count-th (1-based) skipped frame gets a warning: the first three, then the
    10th, 100th, 1000th..., so a long run of bad frames logs a few lines, not one per frame
    (they are all counted)."""
    return count <= 3 or (count >= 10 and str(count).rstrip('0') == '1')


class KinectSlamError(Exception):
    """Base class of every error the library raises on purpose."""


class ConfigError(KinectSlamError):
    """A configuration key or value is wrong (the message names the key)."""


class DataError(KinectSlamError):
    """A data source cannot be read: missing file, bad layout, unknown topic or encoding."""


class FrameError(DataError):
    """One frame is unusable (corrupt image, size mismatch, no valid depth).

    Inside a sequence such a frame is skipped with a warning and counted; it does not end the run.
    """


class PlanningError(KinectSlamError):
    """A path cannot be planned: start or goal occupied, unknown or outside the map, or no path.

    The message names the point (start or goal, with its coordinates) and the reason.
    """

"""The interface every data source offers to the pipeline."""
from __future__ import annotations

import abc
import logging
from typing import Iterator

from kinect_slam.errors import worth_logging
from kinect_slam.types import Intrinsics, RgbdFrame, Trajectory

log = logging.getLogger(__name__)


class Sequence(abc.ABC):
    """An ordered source of RgbdFrames with optional ground truth.

    Iterating yields frames in time order. A frame that cannot be read (corrupt image, size
    mismatch, bad encoding) is skipped: the reader logs a warning naming it, appends the message
    to `skipped` and goes on. Errors that make the whole source unusable raise DataError.
    """

    name: str = ''
    intrinsics: Intrinsics
    groundtruth: Trajectory | None = None
    frame_limit: int | None = None  # see limit()

    def __init__(self) -> None:
        self.skipped: list[str] = []
        # (index, stamp, message) of each skipped frame the reader had got to: a row of
        # frames.csv (lines of a list that cannot be parsed have no index and get none)
        self.skipped_frames: list[tuple[int, float, str]] = []
        # how many of `skipped` the source recorded on opening (rows of its lists it dropped,
        # messages it found unreadable): frames no run reads, so every run counts them. Set
        # when the first run starts (pipeline); None before.
        self.opening_skips: int | None = None

    def limit(self, frames: int | None) -> 'Sequence':
        """Read only the source's first `frames` frames (colour/depth pairs, usable or not, as
        `--max-frames` counts them); None: all. Returns self."""
        self.frame_limit = frames
        return self

    def limited(self, available: int) -> int:
        """How many of `available` frames the limit leaves (for __len__)."""
        return available if self.frame_limit is None else min(available, self.frame_limit)

    @abc.abstractmethod
    def __len__(self) -> int:
        """Number of frames the source will try to yield."""

    @abc.abstractmethod
    def __iter__(self) -> Iterator[RgbdFrame]:
        ...

    def skip(self, message: str, index: int | None = None, stamp: float | None = None) -> None:
        """Record one unusable frame (logged as errors.worth_logging says); index and stamp:
        the frame's, where the source knows them (its row in frames.csv)."""
        self.skipped.append(message)
        if index is not None:
            self.skipped_frames.append((index, stamp, message))
        count = len(self.skipped)
        if worth_logging(count):
            log.warning('skipping frame%s: %s', f' ({count} so far)' if count > 3 else '',
                        message, extra={'occurrences': count})

    def log_last_skip(self) -> None:
        """At the end of a run: the last skip, when skip() left it out, so that the count of
        the skips' last warning (and of the command's summary line) is the run's."""
        count = len(self.skipped)
        if count and not worth_logging(count):
            log.warning('skipping frame%s: %s', f' ({count} in all)', self.skipped[-1],
                        extra={'occurrences': count})

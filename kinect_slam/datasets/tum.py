"""TUM RGB-D benchmark folders: rgb.txt / depth.txt lists, PNG or JPEG colour, 16-bit depth
(or 32-bit float depth in metres)."""
from __future__ import annotations

import logging
import re
from collections import Counter
from pathlib import Path
from typing import Iterator

import numpy as np

from kinect_slam.datasets.base import Sequence
from kinect_slam.errors import DataError, FrameError
from kinect_slam.io.association import associate
from kinect_slam.io.images import image_size, read_color, read_raw_depth
from kinect_slam.io.messages import depth_to_metres
from kinect_slam.io.trajectory import read_tum_trajectory
from kinect_slam.types import (CALIBRATED_SIZE, DEFAULT_INTRINSICS, TUM_INTRINSICS, Intrinsics,
                               RgbdFrame)

log = logging.getLogger(__name__)

SIZE_SAMPLE = 5  # readable colour images whose most common size is the sequence's
SIZE_SCAN = 50  # looked at, at most, for them

TUM_DEPTH_SCALE = 5000.0  # depth PNG units per metre


def read_file_list(path: Path) -> tuple[np.ndarray, list[str], list[str]]:
    """(stamps, relative file names, dropped rows) of a TUM `timestamp filename` list.

    Entries are sorted by time, so that rows out of order cost nothing. A row whose stamp was
    seen before is dropped (the first row wins) and described in `dropped`; malformed rows raise
    DataError naming the file and line.
    """
    try:
        lines = path.read_text(encoding='utf-8').splitlines()
    except OSError as error:
        raise DataError(f'{path}: cannot read ({error.strerror})') from None
    except UnicodeDecodeError:
        raise DataError(f'{path}: not a UTF-8 text file') from None
    rows = []
    for number, line in enumerate(lines, 1):
        line = line.strip()
        if not line or line.startswith('#'):
            continue
        parts = re.split(r'[\s,]+', line)
        try:
            stamp = float(parts[0])
            name = parts[1]
        except (ValueError, IndexError):
            raise DataError(f'{path}:{number}: expected "timestamp filename", '
                            f'got {line!r}') from None
        if not np.isfinite(stamp):
            raise DataError(f'{path}:{number}: timestamp {parts[0]!r} is not finite')
        rows.append((stamp, number, name))
    if not rows:
        raise DataError(f'{path}: no entries')
    rows.sort(key=lambda row: row[:2])
    stamps, names, dropped = [], [], []
    for stamp, number, name in rows:
        if stamps and stamp == stamps[-1]:
            dropped.append(f'{path}:{number}: timestamp {stamp:.6f} seen before, row dropped')
            continue
        stamps.append(stamp)
        names.append(name)
    return np.array(stamps), names, dropped


def intrinsics_for_folder(path: Path) -> Intrinsics:
    """The benchmark's calibration for the sensor named in the folder name (freiburg1/2/3, with
    a Kinect's rolling-shutter readout); else the default Kinect intrinsics and no readout (a
    folder in the TUM layout may hold any camera's frames: `kinect-slam synth` writes them so)."""
    match = re.search(r'freiburg(\d)', path.resolve().name)
    if match and f'freiburg{match.group(1)}' in TUM_INTRINSICS:
        return TUM_INTRINSICS[f'freiburg{match.group(1)}']
    log.info('%s: no freiburg1/2/3 in the folder name, using the default Kinect intrinsics', path)
    return DEFAULT_INTRINSICS


class TumSequence(Sequence):
    """A folder in the TUM RGB-D layout (rgb.txt, depth.txt, optional groundtruth.txt)."""

    def __init__(self, path: str | Path, max_diff: float = 0.02, depth_scale: float | None = None,
                 intrinsics: Intrinsics | None = None):
        super().__init__()
        self.path = Path(path)
        if not self.path.is_dir():
            raise DataError(f'{self.path}: not a folder')
        for required in ('rgb.txt', 'depth.txt'):
            if not (self.path / required).is_file():
                raise DataError(f'{self.path / required}: missing (not a TUM RGB-D folder?)')
        self.name = self.path.resolve().name
        self.depth_scale = TUM_DEPTH_SCALE if depth_scale is None else float(depth_scale)
        if self.depth_scale <= 0:
            raise DataError(f'--depth-scale must be positive, got {self.depth_scale}')
        rgb_stamps, rgb_names, dropped = read_file_list(self.path / 'rgb.txt')
        depth_stamps, depth_names, dropped_depth = read_file_list(self.path / 'depth.txt')
        for message in dropped:  # a colour frame that will not be processed
            self.skip(message)
        for message in dropped_depth:  # its colour frame takes the nearest other depth image
            log.warning('%s', message)
        rgb_idx, depth_idx = associate(rgb_stamps, depth_stamps, max_diff)
        if len(rgb_idx) == 0:
            raise DataError(f'{self.path}: no colour/depth pair within {max_diff} s '
                            f'(check --association, or the timestamps of rgb.txt and depth.txt)')
        self._pairs = [(rgb_stamps[i], rgb_names[i], depth_stamps[j], depth_names[j])
                       for i, j in zip(rgb_idx, depth_idx)]
        self.intrinsics = self._intrinsics(intrinsics)
        groundtruth = self.path / 'groundtruth.txt'
        if groundtruth.is_file():
            self.groundtruth = read_tum_trajectory(groundtruth)

    def _intrinsics(self, override: Intrinsics | None) -> Intrinsics:
        base = override or intrinsics_for_folder(self.path)
        width, height = self._image_size()
        if override is None and (width, height) != CALIBRATED_SIZE:
            log.info('%s: %dx%d images, the %dx%d calibration scaled to them', self.path,
                     width, height, *CALIBRATED_SIZE)
            return base.scaled(width, height, CALIBRATED_SIZE).validate(str(self.path))
        return base.with_size(width, height).validate(
            '--intrinsics' if override else str(self.path))

    def _image_size(self) -> tuple[int, int]:
        """The size most of the first SIZE_SAMPLE readable colour images have (among the
        first SIZE_SCAN): one odd image at the start does not decide it for the sequence,
        whose other frames would all be skipped as the wrong size."""
        sizes, first_failure = [], ''
        for _, rgb_name, _, _ in self._pairs[:SIZE_SCAN]:
            try:
                sizes.append(image_size(self.path / rgb_name))
            except DataError as error:
                first_failure = first_failure or str(error)
                continue
            if len(sizes) == SIZE_SAMPLE:
                break
        if not sizes:
            raise DataError(f'{self.path}: none of the first {min(SIZE_SCAN, len(self._pairs))}'
                            f' colour images can be read (the first: {first_failure})')
        counts = Counter(sizes)
        return max(sizes, key=lambda size: counts[size])  # the earliest of the most common

    def __len__(self) -> int:
        return self.limited(len(self._pairs))

    def __iter__(self) -> Iterator[RgbdFrame]:
        for index, pair in enumerate(self._pairs[:len(self)]):
            try:
                yield self.read(index, *pair)
            except FrameError as error:
                self.skip(str(error), index, pair[0])

    def read(self, index: int, rgb_stamp: float, rgb_name: str, depth_stamp: float,
             depth_name: str) -> RgbdFrame:
        """Load one associated pair; FrameError names the file at fault."""
        rgb_path, depth_path = self.path / rgb_name, self.path / depth_name
        rgb = read_color(rgb_path, FrameError)
        if (rgb.shape[1], rgb.shape[0]) != (self.intrinsics.width, self.intrinsics.height):
            raise FrameError(f'{rgb_path}: size {rgb.shape[1]}x{rgb.shape[0]} differs from the '
                             f'sequence ({self.intrinsics.width}x{self.intrinsics.height})')
        raw_depth = read_raw_depth(depth_path, FrameError)
        if raw_depth.shape != rgb.shape[:2]:
            raise FrameError(f'{depth_path}: size '
                             f'{raw_depth.shape[1]}x{raw_depth.shape[0]} differs'
                             f' from colour {rgb_path.name} {rgb.shape[1]}x{rgb.shape[0]}')
        depth_m = depth_to_metres(raw_depth, self.depth_scale)
        if not depth_m.any():  # named here by its own file (RgbdFrame only knows the colour's)
            raise FrameError(f'{depth_path}: depth image has no valid pixel')
        return RgbdFrame(float(rgb_stamp), rgb, depth_m,
                         self.intrinsics, index=index, source=str(rgb_path),
                         depth_stamp=float(depth_stamp))

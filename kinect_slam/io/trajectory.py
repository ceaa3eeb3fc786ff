"""TUM trajectory files: one pose per line, `timestamp tx ty tz qx qy qz qw`.

Each pose is T_world_cam (the camera's optical centre and orientation in the world frame);
quaternions are in TUM order (qx, qy, qz, qw). Readers and writers take a path or a text handle.
"""
from __future__ import annotations

import contextlib
import logging
import math
import os
from typing import IO, Iterator, Union

import numpy as np

from kinect_slam.errors import DataError
from kinect_slam.files import require_regular_file, write_text_atomic
from kinect_slam.geometry import pose_to_tum, quat_to_rotation
from kinect_slam.native import display
from kinect_slam.types import Trajectory

log = logging.getLogger(__name__)

PathOrFile = Union[str, os.PathLike, IO[str]]
TUM_COLUMNS = 'timestamp tx ty tz qx qy qz qw'
MAX_POSITION_M = 1e9  # no camera trajectory goes further; squares and sums stay finite


@contextlib.contextmanager
def open_text(path_or_file: PathOrFile, mode: str = 'r') -> Iterator[tuple[IO[str], str]]:
    """Yield (text handle, name for messages); a path is opened and closed, a handle is not."""
    if isinstance(path_or_file, (str, os.PathLike)):
        name = os.fspath(path_or_file)
        if 'r' in mode:
            require_regular_file(name)
        try:
            handle = open(name, mode, encoding='utf-8')
        except OSError as error:
            raise DataError(f'{name}: cannot open: {error.strerror}') from None
        with handle:
            yield handle, name
    else:
        yield path_or_file, str(getattr(path_or_file, 'name', '<stream>'))


def parse_tum_row(line: str, where: str) -> np.ndarray | None:
    """The 8 floats of one TUM row, or None for a blank or `#` comment line.

    Commas and tabs count as spaces, as in the benchmark's associate.py. `where` ("file:line")
    prefixes the DataError raised for a malformed row.
    """
    text = line.strip()
    if not text or text.startswith('#'):
        return None
    tokens = text.replace(',', ' ').split()
    if len(tokens) != 8:
        raise DataError(f'{where}: expected 8 values, got {len(tokens)} ({TUM_COLUMNS})')
    values = []  # checked in Python: numpy's calls on 8 values cost more than the checks
    for token in tokens:
        try:
            values.append(float(token))
        except ValueError:
            raise DataError(f'{where}: {token!r} is not a number') from None
    if not all(map(math.isfinite, values)):
        raise DataError(f'{where}: non-finite value in {text!r}')
    if max(map(abs, values[1:4])) > MAX_POSITION_M:  # arithmetic on it would overflow
        raise DataError(f'{where}: position beyond {MAX_POSITION_M:g} m in {text[:80]!r}')
    if max(map(abs, values[4:8])) < 1e-9:  # (not its norm: 1e300 components overflow it)
        raise DataError(f'{where}: quaternion (qx qy qz qw) has zero norm')
    return np.array(values)


def read_tum_trajectory(path_or_file: PathOrFile) -> Trajectory:
    """Read a TUM trajectory; rows are sorted by time, quaternions normalized.

    Rows with a stamp seen before are dropped with a warning (the first row wins).
    Raises DataError naming file and line for a malformed row.
    """
    rows = []
    with open_text(path_or_file, 'r') as (handle, name):
        try:
            for line_number, line in enumerate(handle, start=1):
                values = parse_tum_row(line, f'{name}:{line_number}')
                if values is not None:
                    rows.append(values)
        except UnicodeDecodeError:
            raise DataError(f'{name}: not a UTF-8 text file') from None
    table = np.array(rows).reshape(-1, 8)
    table = table[np.argsort(table[:, 0], kind='stable')]
    unique = np.concatenate([[True], np.diff(table[:, 0]) != 0])
    if not np.all(unique):
        log.warning('%s: dropped %d rows with a duplicate timestamp (first: %.6f)', name,
                    np.count_nonzero(~unique), table[~unique][0, 0])
        table = table[unique]
    poses = np.tile(np.eye(4), (len(table), 1, 1))
    poses[:, :3, :3] = quat_to_rotation(table[:, 4:8])
    poses[:, :3, 3] = table[:, 1:4]
    return Trajectory(table[:, 0], poses)


def format_tum_row(stamp: float, T_world_cam: np.ndarray) -> str:
    """`timestamp tx ty tz qx qy qz qw`: stamp to the microsecond, pose to 1e-9 (m, unit quat)."""
    return f'{stamp:.6f} ' + ' '.join(f'{v:.9f}' for v in pose_to_tum(T_world_cam))


def write_tum_trajectory(path_or_file: PathOrFile, trajectory: Trajectory,
                         header: str | None = None) -> None:
    """Write a TUM trajectory (qw >= 0), in the trajectory's row order; a path is written
    atomically (the file is the new one whole, or the previous one).

    header: comment text, each of its lines written as `# line`; None writes the column names,
    '' writes no comment.
    """
    header = TUM_COLUMNS if header is None else header
    lines = [f'# {line}' for line in header.splitlines()]
    lines += [format_tum_row(s, T) for s, T in zip(trajectory.stamps, trajectory.poses)]
    text = ''.join(line + '\n' for line in lines)
    if not isinstance(path_or_file, (str, os.PathLike)):
        path_or_file.write(text)
        return
    try:
        write_text_atomic(path_or_file, text)
    except OSError as error:
        raise DataError(f'{display(path_or_file)}: cannot write: {error.strerror}') from None

"""Colour and depth image files.

Files are read as bytes and decoded in memory, so any path the OS accepts works, also one that
is not valid UTF-8 (cv2.imread crashes on those). The PNGs of RGB-D datasets (8-bit RGB colour,
16-bit depth) go to the native decoder first (png_native: the same pixels in about half the
time); every other file, and any it declines, to cv2.imdecode.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from kinect_slam.errors import DataError
from kinect_slam.files import require_regular_file
from kinect_slam.io import png_native
from kinect_slam.io.messages import depth_to_metres
from kinect_slam.native import captured_stderr, display, noise_text


def read_image(path: str | Path, flags: int, error: type[DataError] = DataError,
               native_channels: int | None = None) -> np.ndarray:
    """The decoded image (OpenCV's channel order, as cv2.imdecode(data, flags) returns it);
    `error` (naming the file, with what the decoder said) when it is missing or cannot be
    decoded. What OpenCV and libpng print about a damaged file goes into that message, not onto
    stderr. native_channels: 3 or 1 when `flags` asks for RGB colour or the file's own values,
    for which the native decoder's image (when it takes the file and finds that many channels)
    is OpenCV's."""
    data = _file_bytes(path, error)
    png_native.refuse_impossible_header(data, display(path), error)
    if native_channels is not None:
        try:
            image = png_native.decoded(data, native_channels)
        except MemoryError:
            raise error(f'{display(path)}: out of memory decoding it') from None
        if image is not None:
            return image
    image, said = None, []
    if data.size:
        with captured_stderr() as said:
            try:
                image = cv2.imdecode(data, flags)
            except cv2.error:  # a decoder that throws instead of returning None
                image = None
    if image is None:
        raise error(f'{display(path)}: not a readable image{noise_text(said)}')
    return image


def _file_bytes(path: str | Path, error: type[DataError]) -> np.ndarray:
    require_regular_file(path, error)
    try:
        return np.fromfile(path, dtype=np.uint8)
    except OSError as failure:
        raise error(f'{display(path)}: cannot read ({failure.strerror or failure})') from None


def image_size(path: str | Path, error: type[DataError] = DataError) -> tuple[int, int]:
    """(width, height) of an image file: a PNG's from its header (nothing decoded), any other
    from decoding it; `error` as read_image raises it."""
    data = _file_bytes(path, error)
    png_native.refuse_impossible_header(data, display(path), error)
    size = png_native.png_size(data)
    if size is not None:
        return size
    height, width = read_image(path, cv2.IMREAD_UNCHANGED, error).shape[:2]
    return width, height


def read_color(path: str | Path, error: type[DataError] = DataError) -> np.ndarray:
    """HxWx3 uint8 RGB of a colour image file (PNG, JPEG, ...)."""
    if hasattr(cv2, 'IMREAD_COLOR_RGB'):  # OpenCV >= 4.10 decodes into RGB order
        return read_image(path, cv2.IMREAD_COLOR_RGB, error, native_channels=3)
    return cv2.cvtColor(read_image(path, cv2.IMREAD_COLOR, error), cv2.COLOR_BGR2RGB)


def read_raw_depth(path: str | Path, error: type[DataError] = DataError) -> np.ndarray:
    """The stored values of a depth image: single-channel uint16 (units) or float32 (metres)."""
    raw = read_image(path, cv2.IMREAD_UNCHANGED, error, native_channels=1)
    if raw.ndim != 2 or raw.dtype not in (np.uint16, np.float32):
        raise error(f'{display(path)}: depth must be a single-channel 16-bit (or 32-bit '
                    f'float, metres) image, got {raw.dtype} with shape {raw.shape}')
    return raw


def read_depth(path: str | Path, units_per_metre: float, size: tuple[int, int] | None = None,
               error: type[DataError] = DataError) -> np.ndarray:
    """HxW float32 metres (0 = invalid) of a depth image file: 16-bit images hold
    `units_per_metre` units per metre (TUM: 5000), float images metres. size: the (width,
    height) it must have (the colour image's)."""
    raw = read_raw_depth(path, error)
    if size is not None and (raw.shape[1], raw.shape[0]) != tuple(size):
        raise error(f'{display(path)}: depth {raw.shape[1]}x{raw.shape[0]} does not match the '
                    f'colour image {size[0]}x{size[1]}')
    return depth_to_metres(raw, units_per_metre)

"""Converters from ROS message fields (and raw depth images) to library arrays.

They read only plain fields (`height`, `width`, `encoding`, `step`, `is_bigendian`, `data`,
`k`/`K`, `header.stamp`), so the same code serves rosbags' deserialized messages (ROS 1 and
ROS 2) and rclpy's. Errors name the topic and the field at fault. Pixel buffers are wrapped
with numpy without copying where the layout allows it; such arrays may be read-only views of
the message data.
"""
from __future__ import annotations

import logging
import struct

import cv2
import numpy as np

from kinect_slam.errors import DataError, FrameError
from kinect_slam.io import png_native
from kinect_slam.types import Intrinsics

log = logging.getLogger(__name__)

# encoding -> (channels, dtype, cv2 conversion to RGB or None when already RGB)
COLOR_ENCODINGS = {
    'rgb8': (3, np.uint8, None),
    'bgr8': (3, np.uint8, cv2.COLOR_BGR2RGB),
    'mono8': (1, np.uint8, cv2.COLOR_GRAY2RGB),
    'rgba8': (4, np.uint8, cv2.COLOR_RGBA2RGB),
    'bgra8': (4, np.uint8, cv2.COLOR_BGRA2RGB),
}
# encoding -> element dtype (little-endian; `is_bigendian` swaps it)
DEPTH_ENCODINGS = {'16uc1': np.dtype('<u2'), '32fc1': np.dtype('<f4')}
# image_transport's compressedDepth messages start with its ConfigHeader: the compression format
# (int32) and two float32 inverse-depth quantization parameters, then the PNG
COMPRESSED_DEPTH_HEADER = struct.Struct('<iff')


def encoding_kind(encoding: str | None) -> str | None:
    """'colour', 'depth' or None for an image encoding this module cannot convert."""
    encoding = (encoding or '').lower()
    if encoding in COLOR_ENCODINGS:
        return 'colour'
    if encoding in DEPTH_ENCODINGS:
        return 'depth'
    return None


def stamp_to_sec(stamp) -> float:
    """Seconds of a header stamp (`sec`/`nanosec` as in ROS 2 and rosbags, or `secs`/`nsecs`)."""
    sec = getattr(stamp, 'sec', None)
    if sec is None:
        return stamp.secs + stamp.nsecs * 1e-9
    return sec + stamp.nanosec * 1e-9


def _pixels(msg, topic: str, channels: int, dtype: np.dtype) -> np.ndarray:
    """HxWxC view of `msg.data` honouring `step` (row padding) and `is_bigendian`."""
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    row_bytes = width * channels * dtype.itemsize
    if height <= 0 or width <= 0:
        raise FrameError(f'{topic}: empty image, height={height} width={width}')
    if step < row_bytes:
        raise FrameError(f'{topic}: step {step} is shorter than a row of {width} '
                         f'{msg.encoding} pixels ({row_bytes} bytes)')
    data = np.frombuffer(msg.data, dtype=np.uint8)
    if data.size != height * step:
        raise FrameError(f'{topic}: data has {data.size} bytes but height*step = '
                         f'{height}*{step} = {height * step}')
    if msg.is_bigendian:
        dtype = dtype.newbyteorder('>')
    return np.ndarray((height, width, channels), dtype=dtype, buffer=data,
                      strides=(step, channels * dtype.itemsize, dtype.itemsize))


def image_to_rgb(msg, topic: str) -> np.ndarray:
    """HxWx3 uint8 RGB of a sensor_msgs/Image (rgb8, bgr8, mono8, rgba8, bgra8).

    rgb8 without row padding comes back as a zero-copy, read-only view of `msg.data`.
    """
    spec = COLOR_ENCODINGS.get(msg.encoding.lower())
    if spec is None:
        raise FrameError(f'{topic}: unsupported encoding {msg.encoding!r} for a colour image '
                         f'(expected one of {", ".join(COLOR_ENCODINGS)})')
    channels, dtype, conversion = spec
    pixels = np.ascontiguousarray(_pixels(msg, topic, channels, np.dtype(dtype)))
    if conversion is None:
        return pixels
    return cv2.cvtColor(pixels, conversion)


def depth_to_metres(raw: np.ndarray, units_per_metre: float) -> np.ndarray:
    """A depth image as RgbdFrame.depth_m: integer images hold `units_per_metre` units per
    metre; float images hold metres already. Zero, negative and non-finite depths become 0.
    DataError when units_per_metre is not a positive number."""
    if not (isinstance(units_per_metre, (int, float, np.number)) and not isinstance(
            units_per_metre, bool) and 0 < units_per_metre < np.inf):
        raise DataError(f'depth scale must be a positive number of units per metre, got '
                        f'{units_per_metre}')
    depth = raw.astype(np.float32)  # a native-endian copy we may write into
    if raw.dtype.kind in 'ui':
        depth /= np.float32(units_per_metre)  # correctly rounded, as TUM's 32FC1 bags hold it
    if raw.dtype.kind != 'u':  # unsigned units are finite and not negative already
        depth[~((depth > 0) & (depth < np.inf))] = 0.0
    return depth


def image_to_depth(msg, topic: str, depth_scale_16u: float = 1000.0) -> np.ndarray:
    """HxW float32 metres, 0 = invalid, of a sensor_msgs/Image.

    16UC1: integer units, `depth_scale_16u` units per metre (1000: millimetres), 0 invalid.
    32FC1: metres; NaN, inf, zero and negative values become 0.
    """
    dtype = DEPTH_ENCODINGS.get(msg.encoding.lower())
    if dtype is None:
        raise FrameError(f'{topic}: unsupported encoding {msg.encoding!r} for a depth image '
                         f'(expected 16UC1 or 32FC1)')
    return depth_to_metres(_pixels(msg, topic, 1, dtype)[:, :, 0], depth_scale_16u)


def _decode(msg, topic: str, data: np.ndarray, what: str) -> np.ndarray:
    image = None
    if data.size:
        try:
            image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
        except cv2.error:  # e.g. a header whose size OpenCV refuses to allocate
            image = None
    if image is None:
        raise FrameError(f'{topic}: cannot decode the {what} (format {msg.format!r}, '
                         f'{data.size} bytes)')
    return image


def compressed_to_rgb(msg, topic: str) -> np.ndarray:
    """HxWx3 uint8 RGB of a sensor_msgs/CompressedImage of image_transport's `compressed`
    transport (JPEG or PNG of a bgr8, rgb8 or mono8 image; `format` e.g. 'rgb8; jpeg
    compressed bgr8': OpenCV decodes to BGR whatever the source order was)."""
    data = np.frombuffer(msg.data, dtype=np.uint8)
    png_native.refuse_impossible_header(data, topic, FrameError)
    image = png_native.decoded(data, 3)  # a PNG of 8-bit colour: RGB already
    if image is not None:
        return image
    image = _decode(msg, topic, data, 'compressed image')
    if image.dtype != np.uint8:
        raise FrameError(f'{topic}: compressed image of {image.dtype} pixels, expected 8-bit '
                         f'colour')
    if image.ndim == 2:
        return cv2.cvtColor(image, cv2.COLOR_GRAY2RGB)
    return cv2.cvtColor(image, cv2.COLOR_BGRA2RGB if image.shape[2] == 4 else cv2.COLOR_BGR2RGB)


def compressed_depth_to_metres(msg, topic: str, depth_scale_16u: float = 1000.0) -> np.ndarray:
    """HxW float32 metres (0 = invalid) of a sensor_msgs/CompressedImage of image_transport's
    `compressedDepth` transport: `format` '16UC1; compressedDepth png' (the 16-bit depth as PNG,
    `depth_scale_16u` units per metre) or '32FC1; compressedDepth png' (inverse depth q quantized
    to 16 bits: depth = A / (q - B) with A, B from the 12-byte header, q = 0 invalid)."""
    encoding, _, compression = (part.strip() for part in msg.format.partition(';'))
    if compression and compression not in ('compressedDepth', 'compressedDepth png'):
        raise FrameError(f'{topic}: unsupported compressedDepth format {msg.format!r} '
                         f'(expected png)')
    data = np.frombuffer(msg.data, dtype=np.uint8)
    if data.size <= COMPRESSED_DEPTH_HEADER.size:
        raise FrameError(f'{topic}: compressedDepth message of {data.size} bytes has no image '
                         f'after its {COMPRESSED_DEPTH_HEADER.size}-byte header')
    _, quant_a, quant_b = COMPRESSED_DEPTH_HEADER.unpack_from(data)
    png = data[COMPRESSED_DEPTH_HEADER.size:]
    png_native.refuse_impossible_header(png, topic, FrameError)
    image = png_native.decoded(png, 1)  # 16-bit grey, as compressed_depth_image_transport's
    if image is None:
        image = _decode(msg, topic, png, 'compressedDepth PNG')
    if image.dtype != np.uint16 or image.ndim != 2:
        raise FrameError(f'{topic}: compressedDepth PNG must be 16-bit single-channel')
    if encoding.lower() == '16uc1':
        return depth_to_metres(image, depth_scale_16u)
    if encoding.lower() == '32fc1':
        depth = np.zeros(image.shape, np.float32)
        valid = image > 0
        depth[valid] = np.float32(quant_a) / (image[valid].astype(np.float32)
                                              - np.float32(quant_b))
        return depth_to_metres(depth, 1.0)
    raise FrameError(f'{topic}: unsupported compressedDepth encoding {encoding!r} (expected '
                     f'16UC1 or 32FC1)')


def camera_info_to_intrinsics(msg, topic: str, distortion: bool = False) -> Intrinsics:
    """Intrinsics of a sensor_msgs/CameraInfo (`k` in ROS 2, `K` in ROS 1; row-major 3x3).

    Raises DataError naming the topic when the values cannot describe a camera. distortion:
    keep a plumb_bob `d` (4 or 5 coefficients; the images are raw); otherwise the images are
    taken as rectified and a non-zero `d` is logged (`data.camera_info_distortion`).
    """
    K = getattr(msg, 'k', None)
    if K is None:
        K = getattr(msg, 'K', None)
    if K is None or len(K) != 9:
        raise DataError(f'{topic}: CameraInfo needs a 9-element K matrix, got {K!r}')
    d = getattr(msg, 'd', None)
    if d is None:
        d = getattr(msg, 'D', ())
    try:
        coefficients = tuple(float(v) for v in d)
    except (TypeError, ValueError):
        raise DataError(f'{topic}: CameraInfo d must be numbers, got {d!r}') from None
    model = getattr(msg, 'distortion_model', 'plumb_bob') or 'plumb_bob'
    kept = ()
    if any(coefficients):
        if not distortion:
            log.warning('%s: distortion %s is ignored; images are assumed rectified (set '
                        'data.camera_info_distortion for raw images)', topic, list(coefficients))
        elif model != 'plumb_bob' or len(coefficients) not in (4, 5):
            log.warning('%s: %s distortion with %d coefficients is not modelled (plumb_bob '
                        'with 4 or 5 is); it is ignored', topic, model, len(coefficients))
        else:
            kept = coefficients
    intrinsics = Intrinsics(float(K[0]), float(K[4]), float(K[2]), float(K[5]),
                            int(msg.width), int(msg.height), kept)
    return intrinsics.validate(topic)

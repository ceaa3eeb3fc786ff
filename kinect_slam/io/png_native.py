"""The native PNG decoder `_png_native.cpp`, through ctypes: the colour (8-bit RGB) and depth
(16-bit grey) PNGs of RGB-D datasets decoded with libdeflate's inflate, about twice as fast as
OpenCV's libpng and zlib (a teddy pair, colour and depth: about 10 -> 5.6 ms; see the C++ file
for which files it takes).

setup.py builds it as an optional extension next to this module; it opens libdeflate
(libdeflate.so.0, Debian's libdeflate0) when loaded. `helper()` loads it on first use and checks
it against OpenCV on images it encodes; when it is not built, libdeflate is missing or the check
fails it says why once and returns None, and images.py decodes every file with OpenCV. A file
it does not take (another format, a damaged one) it declines, and OpenCV decodes or reports it:
the pixels and the messages are OpenCV's either way (test_tum holds them together).
"""
from __future__ import annotations

import ctypes
import struct
from pathlib import Path

import numpy as np

from kinect_slam.native import HelperUnavailable, helper_path, load_helper, loaded_once

LIBRARY = '_png_native'
ABI = 1  # ks_png_abi() of a build whose interface matches this module
DECODED, DECLINED, TOO_SMALL = 0, 1, 2


class NativePng:
    def __init__(self, library: ctypes.CDLL):
        self._decode = library.ks_png_decode
        self._decode.restype = ctypes.c_int
        self._decode.argtypes = [ctypes.c_void_p, ctypes.c_int64, ctypes.c_void_p,
                                 ctypes.c_int64, ctypes.c_void_p]

    def decode(self, data: np.ndarray) -> np.ndarray | None:
        """The image of the PNG file bytes `data` (uint8): HxWx3 uint8 RGB or HxW uint16; None
        when it is not such a file or is damaged (OpenCV's to decode or report)."""
        data = np.ascontiguousarray(data, dtype=np.uint8)
        shape = np.zeros(4, dtype=np.int64)
        status = self._decode(data.ctypes.data, data.size, None, 0, shape.ctypes.data)
        if status != TOO_SMALL:
            return None
        height, width, channels, sample = (int(value) for value in shape)
        image = np.empty((height, width, channels) if channels > 1 else (height, width),
                         dtype=np.uint8 if sample == 1 else np.uint16)
        status = self._decode(data.ctypes.data, data.size, image.ctypes.data, image.nbytes,
                              shape.ctypes.data)
        if status == -1:
            raise MemoryError('PNG decoding: out of memory')
        return image if status == DECODED else None


def _load() -> NativePng:
    native = NativePng(load_helper(
        Path(__file__).parent, LIBRARY, 'ks_png_abi', ABI,
        supported=('ks_png_available', 'libdeflate.so.0 cannot be opened (Debian: libdeflate0)')))
    _check(native)
    return native


helper = loaded_once(_load, 'PNG decoding: native helper unavailable (%s); using OpenCV')


def decoded(data: np.ndarray, channels: int) -> np.ndarray | None:
    """The helper's image of encoded bytes `data` (uint8) when it is built, takes them and
    finds `channels` channels: 3, HxWx3 uint8 RGB; 1, HxW uint16, the file's own values
    (OpenCV's pixels either way); None otherwise, for OpenCV to decode or report."""
    decoder = helper() if data.size else None
    image = decoder.decode(data) if decoder is not None else None
    if image is not None and (image.shape[2] if image.ndim == 3 else 1) == channels:
        return image
    return None


PNG_SIGNATURE = b'\x89PNG\r\n\x1a\n'
# deflate's largest compression ratio (258-byte matches in 2-bit codes): no stream of n bytes
# inflates to more than about 1032 n
DEFLATE_MAX_RATIO = 1032
_PNG_CHANNELS = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}  # colour type -> samples per pixel


def png_size(data: np.ndarray) -> tuple[int, int] | None:
    """(width, height) in a PNG file's header, None when `data` does not start like one."""
    if data.size < 33 or bytes(data[:8]) != PNG_SIGNATURE or bytes(data[12:16]) != b'IHDR':
        return None
    return struct.unpack('>II', bytes(data[16:24]))


def refuse_impossible_header(data: np.ndarray, name: str, error: type[Exception]) -> None:
    """`error` ('{name}: PNG header says ...') when `data` is a PNG whose header claims an
    image more than the rest of the file can inflate to, before any decoder sees it: such a
    header (a damaged or hostile file) would have a decoder allocate it first, 768 MB for
    16384x16384 RGB in a 428 KB file. Data that is no PNG passes."""
    size = png_size(data)
    if size is None:
        return
    width, height = size
    bit_depth, colour_type = int(data[24]), int(data[25])
    row = 1 + (width * _PNG_CHANNELS.get(colour_type, 4) * max(bit_depth, 1) + 7) // 8
    if height * row > DEFLATE_MAX_RATIO * data.size + 1024:
        raise error(f'{name}: PNG header says {width}x{height}, more than its {data.size} '
                    f'bytes can hold (a damaged file)')


def library_path() -> Path | None:
    """The built helper next to this module, or None."""
    return helper_path(Path(__file__).parent, LIBRARY)


def encode_png(image: np.ndarray, filters) -> bytes:
    """A PNG file of an HxWx3 uint8 (RGB) or HxW uint16 image whose row y is filtered with
    filters[y % len(filters)] (0-4: none, sub, up, average, Paeth; PNG section 9). OpenCV's
    encoder uses sub alone; this covers the filters other writers choose (the check, tests)."""
    import zlib
    colour = image.ndim == 3
    height, width = image.shape[:2]
    rows = (image.reshape(height, width * 3) if colour
            else image.astype('>u2').view(np.uint8).reshape(height, width * 2)).astype(np.int64)
    unit = 3 if colour else 2
    above = np.vstack([np.zeros((1, rows.shape[1]), np.int64), rows[:-1]])
    left = np.hstack([np.zeros((height, unit), np.int64), rows[:, :-unit]])
    corner = np.hstack([np.zeros((height, unit), np.int64), above[:, :-unit]])
    estimate = left + above - corner
    pa, pb, pc = (np.abs(estimate - value) for value in (left, above, corner))
    paeth = np.where((pa <= pb) & (pa <= pc), left, np.where(pb <= pc, above, corner))
    predictors = (0, left, above, (left + above) >> 1, paeth)
    raw = bytearray()
    for y in range(height):
        kind = filters[y % len(filters)]
        predictor = predictors[kind]
        row = rows[y] - (predictor[y] if kind else 0)
        raw += bytes([kind]) + (row % 256).astype(np.uint8).tobytes()

    def chunk(kind: bytes, body: bytes) -> bytes:
        return (len(body).to_bytes(4, 'big') + kind + body
                + zlib.crc32(kind + body).to_bytes(4, 'big'))
    header = (width.to_bytes(4, 'big') + height.to_bytes(4, 'big')
              + bytes([8 if colour else 16, 2 if colour else 0, 0, 0, 0]))
    return (b'\x89PNG\r\n\x1a\n' + chunk(b'IHDR', header) + chunk(b'IDAT', zlib.compress(raw))
            + chunk(b'IEND', b''))


def _check(native: NativePng) -> None:
    """Images with every row filter (noise, gradients, flat areas), decoded by OpenCV too: the
    helper must decode them as OpenCV does."""
    import cv2
    rng = np.random.default_rng(3)
    ramp = np.add.outer(np.arange(37), np.arange(53))
    colour = np.stack([ramp * 3 % 256, ramp * 7 % 256, rng.integers(0, 256, ramp.shape)],
                      axis=2).astype(np.uint8)
    colour[5:20, 10:30] = (12, 200, 90)
    depth = (ramp * 397 + rng.integers(0, 40, ramp.shape)).astype(np.uint16)
    depth[:, :7] = 0
    for image, flags in ((colour, cv2.IMREAD_COLOR), (depth, cv2.IMREAD_UNCHANGED)):
        encoded = np.frombuffer(encode_png(image, (0, 1, 2, 3, 4, 4, 3, 2, 1)), dtype=np.uint8)
        expected = cv2.imdecode(encoded, flags)
        found = native.decode(encoded)
        if found is not None and found.ndim == 3:
            found = found[:, :, ::-1]  # OpenCV's reference is BGR
        if found is None or found.shape != expected.shape or not np.array_equal(found,
                                                                                  expected):
            raise HelperUnavailable('its pixels differ from OpenCV\'s (check failed)')

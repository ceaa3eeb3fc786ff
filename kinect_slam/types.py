"""Frames and camera intrinsics: the data every stage passes around."""
from __future__ import annotations

import enum
import functools
from dataclasses import dataclass, field

import numpy as np

from kinect_slam.errors import DataError, FrameError


class TrackingStatus(str, enum.Enum):
    """How a frame's pose was found (a str: it compares with and prints as its value)."""

    FIRST = 'first'  # the first frame, the world origin
    TRACKED = 'tracked'  # registered against the keyframe it is tracked against, verified
    WEAK = 'weak'  # registered, but the evidence does not verify it: never a keyframe
    LOST = 'lost'  # no registration could be trusted: the pose is the motion prior's
    RECOVERED = 'recovered'  # relocalized against the keyframe database after a loss

    def __str__(self) -> str:
        return self.value


@dataclass(frozen=True)
class Intrinsics:
    """Intrinsics of the colour camera (pixels); depth is registered to it.

    distortion: OpenCV's (k1, k2, p1, p2[, k3]) of the colour image, () for an undistorted one.
    A Kinect registers its depth image in the colour camera's pinhole geometry (K only), while
    the colour image itself keeps its lens distortion: keypoints are undistorted with these
    coefficients (FeatureExtractor) and the depth image is used as it is.
    readout_s: a rolling shutter's readout, seconds from the first row's exposure to the last
    row's (0: a global shutter, or unknown). Tracking then moves each row's points to the time
    of the middle row (Odometry, geometry.deskew_points).
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int = 640
    height: int = 480
    distortion: tuple[float, ...] = ()
    readout_s: float = 0.0

    def __post_init__(self):
        # a tuple of floats, () for none: equal (and hashable) however it was given
        coefficients = tuple(float(v) for v in self.distortion)
        object.__setattr__(self, 'distortion', coefficients if any(coefficients) else ())
        object.__setattr__(self, 'readout_s', float(self.readout_s))

    @property
    def distorted(self) -> bool:
        return any(self.distortion)

    def raw_pixels(self, uv: np.ndarray) -> np.ndarray:
        """Nx2 pixels of K's pinhole image -> where they lie in the raw (distorted) colour
        image, to the nearest of its pinhole pixels (for colours and drawing; the same pixels
        without distortion)."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        if not self.distorted:
            return uv
        map_x, map_y = _raw_pixel_map(self)
        u = np.clip(np.rint(uv[:, 0]).astype(int), 0, self.width - 1)
        v = np.clip(np.rint(uv[:, 1]).astype(int), 0, self.height - 1)
        return np.stack([map_x[v, u], map_y[v, u]], axis=-1).astype(np.float64)

    @property
    def K(self) -> np.ndarray:
        """3x3 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def validate(self, source: str = 'intrinsics', image_size: bool = True) -> 'Intrinsics':
        """Raise DataError naming `source` when the values cannot describe a camera.

        image_size=False checks the values only, for intrinsics whose image size is not known yet.
        """
        values = (self.fx, self.fy, self.cx, self.cy)
        if not all(np.isfinite(v) for v in values):
            raise DataError(f'{source}: intrinsics must be finite, got {values}')
        if self.distortion and (len(self.distortion) not in (4, 5)
                                or not all(np.isfinite(v) for v in self.distortion)):
            raise DataError(f'{source}: distortion must be 4 or 5 finite coefficients '
                            f'(k1, k2, p1, p2[, k3]), got {list(self.distortion)}')
        if not 0 <= self.readout_s <= MAX_READOUT_S:
            raise DataError(f'{source}: rolling-shutter readout must be 0-{MAX_READOUT_S} s, '
                            f'got {self.readout_s}')
        if self.fx <= 0 or self.fy <= 0:
            raise DataError(f'{source}: focal lengths must be positive, '
                            f'got fx={self.fx} fy={self.fy}')
        if not image_size:
            if self.cx <= 0 or self.cy <= 0:
                raise DataError(f'{source}: principal point ({self.cx}, {self.cy}) must be '
                                f'positive')
            return self
        if self.width <= 0 or self.height <= 0:
            raise DataError(f'{source}: image size must be positive, '
                            f'got {self.width}x{self.height}')
        if not (0 < self.cx < self.width and 0 < self.cy < self.height):
            raise DataError(f'{source}: principal point ({self.cx}, {self.cy}) lies outside the '
                            f'{self.width}x{self.height} image')
        return self

    def check_size(self, width: int, height: int, source: str = 'intrinsics') -> None:
        """DataError naming `source` when these intrinsics are not for a width x height image,
        as with a resized image and its camera's original intrinsics (a confident, wrong
        motion): a size they were given (not the default VGA) that is not the image's, or a
        principal point outside the image's middle half (a lens's is near its centre)."""
        sized = (self.width, self.height)
        if sized != (width, height) and (sized != DEFAULT_SIZE or not (
                width / 4 < self.cx < 3 * width / 4 and height / 4 < self.cy < 3 * height / 4)):
            raise DataError(f'{source}: image is {width}x{height}, its intrinsics (principal '
                            f'point {self.cx:g}, {self.cy:g}) are for {sized[0]}x{sized[1]} '
                            f'(Intrinsics.scaled({width}, {height}) gives that camera at this '
                            f'size)')

    def with_size(self, width: int, height: int) -> 'Intrinsics':
        return Intrinsics(self.fx, self.fy, self.cx, self.cy, int(width), int(height),
                          self.distortion, self.readout_s)

    def scaled(self, width: int, height: int, from_size: tuple[int, int] = (640, 480)
               ) -> 'Intrinsics':
        """The same camera at another image size (a Kinect in QVGA mode, a downscaled
        dataset): the focal lengths scale with the size, the principal point about the image
        corner (pixel centres at integers). The distortion, a function of normalised image
        coordinates, stays, and so does the readout time."""
        sx, sy = width / from_size[0], height / from_size[1]
        return Intrinsics(self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5,
                          (self.cy + 0.5) * sy - 0.5, int(width), int(height), self.distortion,
                          self.readout_s)

    @classmethod
    def parse(cls, text: str, width: int | None = None, height: int | None = None
              ) -> 'Intrinsics':
        """Parse 'fx,fy,cx,cy' or 'fx,fy,cx,cy,k1,k2,p1,p2[,k3]' (the CLI's --intrinsics).

        Without an image size the principal point is checked against the image later, by the
        source that knows it (`with_size(...).validate()`).
        """
        expected = 'fx,fy,cx,cy or fx,fy,cx,cy,k1,k2,p1,p2[,k3]'
        try:
            values = [float(v) for v in text.split(',')]
        except ValueError:
            raise DataError(f'--intrinsics: expected {expected}, got {text!r}') from None
        if len(values) not in (4, 8, 9):
            raise DataError(f'--intrinsics: expected {expected}, got {text!r}')
        fx, fy, cx, cy = values[:4]
        distortion = tuple(values[4:])
        if width is None or height is None:
            return cls(fx, fy, cx, cy, distortion=distortion).validate('--intrinsics',
                                                                      image_size=False)
        return cls(fx, fy, cx, cy, width, height, distortion).validate('--intrinsics')


@functools.lru_cache(maxsize=8)
def _raw_pixel_map(intrinsics: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """cv2.remap's maps from K's pinhole image to the raw colour image (HxW float32 each)."""
    import cv2  # only for a camera with distortion: types stays numpy-only otherwise
    return cv2.initUndistortRectifyMap(intrinsics.K, np.array(intrinsics.distortion), None,
                                       intrinsics.K, (intrinsics.width, intrinsics.height),
                                       cv2.CV_32FC1)


MAX_READOUT_S = 1.0  # a longer readout is a typo (a frame rate, or milliseconds)
# A Kinect v1 (and an Asus Xtion) colour camera is a rolling shutter read out at VGA timing: at
# 30 Hz, 480 of the frame's 525 line times (the rest is vertical blanking), so the last row is
# exposed 480 / 525 / 30 s = 30.5 ms after the first. Not fitted to any sequence: on fr1/rpy
# the correction helps at 20-40 ms and a readout of the wrong sign wrecks the tracking
# (docs/measurements.md).
KINECT_READOUT_S = 480 / 525 / 30

# Calibrations published with the TUM RGB-D benchmark (colour camera, ROS default for fr3), with
# the Kinect's rolling-shutter readout.
# fr1 and fr2 images are not undistorted: their distortion is published with them (fr3's
# images are).
TUM_INTRINSICS = {
    'freiburg1': Intrinsics(517.3, 516.5, 318.6, 255.3,
                            distortion=(0.2624, -0.9531, -0.0054, 0.0026, 1.1633),
                            readout_s=KINECT_READOUT_S),
    'freiburg2': Intrinsics(520.9, 521.0, 325.1, 249.7,
                            distortion=(0.2312, -0.7849, -0.0033, -0.0001, 0.9172),
                            readout_s=KINECT_READOUT_S),
    'freiburg3': Intrinsics(535.4, 539.2, 320.1, 247.6, readout_s=KINECT_READOUT_S),
}
# The benchmark's default when a folder name names no sensor (ROS's default Kinect calibration).
# These calibrations are for 640x480 images (CALIBRATED_SIZE).
DEFAULT_INTRINSICS = Intrinsics(525.0, 525.0, 319.5, 239.5)
CALIBRATED_SIZE = (640, 480)


DEFAULT_SIZE = (Intrinsics.width, Intrinsics.height)  # when none is given (VGA)
MAX_STAMP_S = 1e12  # seconds; later stamps (year 33658) are garbage, and lose precision


@dataclass
class RgbdFrame:
    """One registered colour + depth pair.

    stamp: colour image time, seconds. rgb: HxWx3 uint8 in RGB order.
    depth_m: HxW float32 metres, 0 = invalid, registered to the colour image.
    """

    stamp: float
    rgb: np.ndarray
    depth_m: np.ndarray
    intrinsics: Intrinsics
    index: int = 0
    source: str = ''
    depth_stamp: float | None = None
    _gray: np.ndarray | None = field(default=None, repr=False, compare=False)

    @property
    def gray(self) -> np.ndarray:
        """HxW uint8 intensity (cached)."""
        if self._gray is None:
            import cv2  # only where a grayscale image is asked for: types stays numpy-only
            self._gray = cv2.cvtColor(self.rgb, cv2.COLOR_RGB2GRAY)
        return self._gray

    def validate(self) -> 'RgbdFrame':
        """Raise FrameError naming the frame when it cannot be used: a stamp that is not a
        finite number (or a float32 too large to resolve a millisecond), colour that is not HxWx3
        uint8, depth that is not HxW float32 metres of the same size (finite, >= 0) or has no
        valid pixel, intrinsics that are not a camera of this image's size. A numpy stamp
        becomes a Python float."""
        name = self.source if isinstance(self.source, str) and self.source else \
            f'frame {self.index}'
        if isinstance(self.stamp, (np.float16, np.float32)) and not abs(float(self.stamp)) < (
                2.0 ** (np.finfo(self.stamp).nmant + 1) * 1e-3):  # a millisecond's resolution
            raise FrameError(f'{name}: stamp is {type(self.stamp).__name__} ({self.stamp!r}): '
                             f'too coarse for seconds of a clock (a float32 holds a Unix time '
                             f'to 128 s); give a Python float or float64')
        if (isinstance(self.stamp, (bool, np.bool_))
                or not isinstance(self.stamp, (int, float, np.integer, np.floating))
                or not -MAX_STAMP_S < self.stamp < MAX_STAMP_S):  # NaN fails too
            raise FrameError(f'{name}: stamp must be a finite number of seconds (below '
                             f'{MAX_STAMP_S:g}), got {self.stamp!r}')
        self.stamp = float(self.stamp)
        for label, array, wanted in (('rgb', self.rgb, 'HxWx3 uint8 colour image'),
                                     ('depth_m', self.depth_m, 'HxW float32 depth in metres')):
            if not isinstance(array, np.ndarray):
                raise FrameError(f'{name}: {label} must be a {wanted}, got '
                                 f'{type(array).__name__}')
        rgb, depth = self.rgb, self.depth_m
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8 or 0 in rgb.shape:
            raise FrameError(f'{name}: colour image must be HxWx3 uint8, got '
                             f'{rgb.shape} {rgb.dtype}')
        if depth.ndim != 2 or depth.dtype != np.float32:
            raise FrameError(f'{name}: depth must be HxW float32 metres, got {depth.shape} '
                             f'{depth.dtype}')
        if depth.shape != rgb.shape[:2]:
            raise FrameError(f'{name}: colour {rgb.shape[1]}x{rgb.shape[0]} and depth '
                             f'{depth.shape[1]}x{depth.shape[0]} sizes differ')
        if not isinstance(self.intrinsics, Intrinsics):
            raise FrameError(f'{name}: intrinsics must be an Intrinsics, got '
                             f'{type(self.intrinsics).__name__}')
        try:
            self.intrinsics.validate(name, image_size=False)
        except DataError as error:
            raise FrameError(str(error)) from None
        try:
            self.intrinsics.check_size(depth.shape[1], depth.shape[0], name)
        except DataError as error:
            raise FrameError(str(error)) from None
        # two reductions instead of three masks (0.7 ms a VGA frame): NaN propagates through
        # min and max, and fails both tests
        low, high = float(depth.min()), float(depth.max())
        if not (low >= 0 and np.isfinite(high)):
            raise FrameError(f'{name}: depth holds NaN, infinite or negative values (0 marks '
                             f'invalid depth)')
        if not high > 0:
            raise FrameError(f'{name}: depth image has no valid pixel')
        return self


@dataclass
class Trajectory:
    """Timestamped poses: stamps (N,) seconds, poses (N, 4, 4) T_world_cam."""

    stamps: np.ndarray
    poses: np.ndarray

    def __post_init__(self):
        self.stamps = np.asarray(self.stamps, dtype=np.float64).reshape(-1)
        self.poses = np.asarray(self.poses, dtype=np.float64).reshape(-1, 4, 4)
        if len(self.stamps) != len(self.poses):
            raise DataError(f'trajectory: {len(self.stamps)} stamps but {len(self.poses)} poses')

    def __len__(self) -> int:
        return len(self.stamps)

    @property
    def positions(self) -> np.ndarray:
        return self.poses[:, :3, 3]

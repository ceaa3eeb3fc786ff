"""SURF keypoints and descriptors, written for this project after Bay, Ess, Tuytelaars and
Van Gool, "Speeded-Up Robust Features (SURF)", CVIU 110(3), 2008.

The OpenCV wheels on PyPI compile the patented `xfeatures2d.SURF` out; `create_surf` uses it
when it is there and this module's `Surf` otherwise. Both offer
`detect_and_compute(gray, mask) -> (keypoints, descriptors)`.

Detector: the paper's Fast-Hessian (box filters on an integral image over octaves and scales,
3x3x3 non-maximum suppression, quadratic sub-sample interpolation). By default (`isotropic`)
det(H) is that of the mean of two box-filter Hessians, the image's and that of the image turned
by 45 degrees (_DiagonalHessian): the paper's filters alone are only 4-fold symmetric, and their
maxima wander when the image turns off the pixel axes. Feature benchmark, 45-degree pairs:
matching score 0.67 instead of 0.48 (0.81 and 0.82 at 0 degrees). `isotropic=False` is the
paper's (and OpenCV's) detector. Filter maps and descriptor chunks run on a small thread pool.

Conventions (shared with OpenCV's SURF and cv2.KeyPoint where stated):
- Pixel coordinates: (x, y) = (column, row), pixel centres at integers, y down.
- Filter size L (pixels) of the box-filter approximation to the Gaussian second derivatives;
  L = 9 approximates sigma = 1.2, so the keypoint scale is s = 1.2 * L / 9.
  `KeyPoint.size` is L (interpolated, not rounded), as in OpenCV's SURF; s = 1.2 * size / 9.
  A Gaussian blob of standard deviation sigma peaks in scale at s ~ 0.72 sigma (size ~ 5.4
  sigma): the box filters are not Gaussian derivatives, which would peak at s = sigma.
- `KeyPoint.angle`: degrees in [0, 360), the direction atan2(dy, dx) of the dominant Haar
  response in image coordinates (x right, y down), i.e. clockwise on screen: content turned
  counter-clockwise on screen by a lowers it by a. This is the cv2.KeyPoint convention of
  SIFT, ORB and OpenCV's SURF. Upright keypoints report 0: their descriptor frame is the
  image frame. The orientation follows the paper's method (Haar responses in a disc of radius
  6s, Gaussian weight 2s, pi/3 sliding window) with finer sampling than its parameters: 2s
  wavelets at s/2 spacing instead of 4s at s, which halves the orientation error at 45 degrees
  of image rotation (see ORIENTATION_STEP); angles therefore differ a little from OpenCV's.
- `KeyPoint.response`: det(H) = Dxx * Dyy - (0.9 * Dxy)^2 with each box-filter response divided
  by the filter area L^2 and intensities in 0..255, times RESPONSE_SCALE = (81/15)^2 ~ 29.2.
  `hessian_threshold` is in the same unit. OpenCV's SURF divides each lobe by its own area
  instead; the constant makes the two agree for the first filter (L = 9); for larger filters
  OpenCV's values for blob-like structure are 0.7 to 0.9 times these. So a threshold means
  about the same to both implementations.
- `KeyPoint.octave`: octave index, 0 for the first octave (filters 9, 15, 21, 27).
- Descriptor: 4x4 sub-regions in row-major order (rows along the keypoint's y axis), each
  (sum dx, sum dy, sum |dx|, sum |dy|) as in the paper; extended (128): per sub-region
  (sum dx, sum |dx|) for dy >= 0, then for dy < 0, then (sum dy, sum |dy|) for dx >= 0, then
  for dx < 0. Unit L2 norm, float32.
"""
from __future__ import annotations

import logging
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np

from kinect_slam.errors import ConfigError, FrameError

log = logging.getLogger(__name__)

# Scale of the first filter: the 9x9 box filters approximate Gaussian derivatives of sigma 1.2.
BASE_SIGMA = 1.2
BASE_FILTER_SIZE = 9
# Relative weight of Dxy in det(H): balances the Frobenius norms of box and Gaussian filters.
DXY_WEIGHT = 0.9
# Unit of the response: det(H) of the area-normalized filters times (81 / 15)^2, which makes the
# first filter's Dxx, Dyy equal to OpenCV's (it divides each 3 x 5 lobe by its area, 15), so
# hessian_threshold means about the same to both implementations.
RESPONSE_SCALE = (81.0 / 15.0) ** 2

# Orientation (Bay et al., section 4.1): Haar responses at samples within radius 6s, Gaussian
# weight sigma 2s, the pi/3 window with the longest summed response. The paper samples at
# spacing s with wavelets of side 4s; here the samples are s/2 apart and the wavelets 2s wide
# (ORIENTATION_STEP, ORIENTATION_WAVELET). Square box wavelets 4s wide blur structure of size s
# anisotropically, so at 45 degrees of image rotation the paper's estimate turns by ~3 degrees
# less or more than the image (median; ~0.1 degree at 0 and 90); the finer wavelets halve that,
# which is what the descriptor's matching at 45 degrees is most sensitive to. The samples are
# denser so that the smaller wavelets still cover the disc.
ORIENTATION_RADIUS = 6.0        # in units of s
ORIENTATION_STEP = 0.5          # sample spacing, in units of s
ORIENTATION_WAVELET = 2.0       # Haar wavelet side length, in units of s
ORIENTATION_SIGMA = 2.0         # Gaussian weight, in units of s
ORIENTATION_WINDOW = np.pi / 3  # sliding window
ORIENTATION_BINS = 72           # window positions: one every 5 degrees
DESCRIPTOR_SIGMA = 3.3          # Gaussian weight over the 20s window, in units of s

# cv2.remap asserts that the map dimensions stay below SHRT_MAX.
_REMAP_MAX_ROWS = 32000
# Keypoints oriented and described per task of the thread pool.
_DESCRIBE_CHUNK = 256
# Threads for the filter maps and the descriptor chunks: numpy's array operations and OpenCV
# release the GIL, so on two cores detection plus description takes ~0.6 of the serial time.
_WORKERS = max(1, min(4, os.cpu_count() or 1))
_POOL: ThreadPoolExecutor | None = None
_POOL_LOCK = threading.Lock()


def _forget_pool() -> None:
    """A forked child has none of the parent's pool threads (nor a lock one of them held): it
    makes its own pool."""
    global _POOL, _POOL_LOCK
    _POOL, _POOL_LOCK = None, threading.Lock()


if hasattr(os, 'register_at_fork'):
    os.register_at_fork(after_in_child=_forget_pool)


def _parallel_map(function, items) -> list:
    """[function(item) for item in items], on a small shared thread pool when it helps."""
    global _POOL
    items = list(items)
    if len(items) < 2 or _WORKERS < 2:
        return [function(item) for item in items]
    with _POOL_LOCK:
        if _POOL is None:
            _POOL = ThreadPoolExecutor(_WORKERS, thread_name_prefix='surf')
    try:
        return list(_POOL.map(function, items))
    except RuntimeError:                 # the interpreter is shutting down: no new threads
        return [function(item) for item in items]


@dataclass
class SurfKeypoints:
    """Keypoints as arrays, N rows each.

    xy: (N, 2) float64 pixels (x, y). size: (N,) filter size L (s = 1.2 * L / 9).
    angle_deg: (N,) degrees in [0, 360), atan2(dy, dx) in image coordinates.
    response: (N,) det(H). octave: (N,) int, 0-based.
    """

    xy: np.ndarray
    size: np.ndarray
    angle_deg: np.ndarray
    response: np.ndarray
    octave: np.ndarray

    def __len__(self) -> int:
        return len(self.response)

    @property
    def scale(self) -> np.ndarray:
        """s = 1.2 * L / 9, the Gaussian sigma the filter size stands for (pixels)."""
        return self.size * (BASE_SIGMA / BASE_FILTER_SIZE)

    def subset(self, index: np.ndarray) -> 'SurfKeypoints':
        return SurfKeypoints(self.xy[index], self.size[index], self.angle_deg[index],
                             self.response[index], self.octave[index])

    def to_cv(self) -> list[cv2.KeyPoint]:
        """The same keypoints as cv2.KeyPoint objects."""
        rows = zip(self.xy[:, 0].tolist(), self.xy[:, 1].tolist(), self.size.tolist(),
                   self.angle_deg.tolist(), self.response.tolist(), self.octave.tolist())
        return [cv2.KeyPoint(x, y, size, angle, response, octave)
                for x, y, size, angle, response, octave in rows]


def filter_size(octave: int, interval: int) -> int:
    """Box-filter size L of one scale: 9, 15, 21, 27 in octave 0; the step doubles per octave.

    L = 3 * (2^(octave+1) * (interval+1) + 1), so octave 1 is 15, 27, 39, 51 and octave 2 is
    27, 51, 75, 99 (Bay et al., section 4.1).
    """
    return 3 * ((2 << octave) * (interval + 1) + 1)


class Surf:
    """SURF detector and descriptor (Fast-Hessian + Haar-wavelet descriptor), no I/O.

    hessian_threshold: minimum det(H) (unit: see the module docstring).
    n_octaves: octaves of the scale space; the sampling step doubles per octave.
    n_scales: filter sizes per octave (>= 3); maxima are sought in the inner n_scales - 2.
      (OpenCV's nOctaveLayers is n_scales - 2.)
    extended: 128-dimensional descriptor instead of 64.
    upright: skip the orientation (U-SURF); descriptors are then not rotation invariant.
    max_features: keep the strongest keypoints by response; 0 or None keeps all.
    isotropic: det(H) from the box filters on the image and on the image turned by 45 degrees
      (averaged Hessians, see _DiagonalHessian), so that keypoints stay put when the image
      turns; False is the paper's (and OpenCV's) upright box filters alone, which takes about
      half the time (feature benchmark: 32 instead of 58 ms per 640x480 frame).
    """

    def __init__(self, hessian_threshold: float = 100.0, n_octaves: int = 4, n_scales: int = 4,
                 extended: bool = False, upright: bool = False,
                 max_features: int | None = 1000, isotropic: bool = True) -> None:
        if not np.isfinite(hessian_threshold) or hessian_threshold < 0:
            raise ConfigError(f'surf.hessian_threshold: must be >= 0, got {hessian_threshold}')
        if int(n_octaves) < 1:
            raise ConfigError(f'surf.n_octaves: must be >= 1, got {n_octaves}')
        if int(n_scales) < 3:
            raise ConfigError(f'surf.n_scales: must be >= 3 (a scale above and below each '
                              f'candidate), got {n_scales}')
        if max_features is not None and int(max_features) < 0:
            raise ConfigError(f'surf.max_features: must be >= 0, got {max_features}')
        self.hessian_threshold = float(hessian_threshold)
        self.n_octaves = int(n_octaves)
        self.n_scales = int(n_scales)
        self.extended = bool(extended)
        self.upright = bool(upright)
        self.max_features = int(max_features) if max_features else 0
        self.isotropic = bool(isotropic)

    @property
    def descriptor_size(self) -> int:
        return 128 if self.extended else 64

    def detect_and_compute(self, gray: np.ndarray, mask: np.ndarray | None = None
                           ) -> tuple[list[cv2.KeyPoint], np.ndarray]:
        """Keypoints (cv2.KeyPoint, strongest first) and N x 64 (or 128) float32 descriptors.

        gray: HxW uint8 (or float in 0..255). mask: optional HxW, keypoints only where != 0.
        """
        keypoints, descriptors = self.detect_and_compute_arrays(gray, mask)
        return keypoints.to_cv(), descriptors

    def detect_and_compute_arrays(self, gray: np.ndarray, mask: np.ndarray | None = None
                                  ) -> tuple[SurfKeypoints, np.ndarray]:
        """As detect_and_compute, with the keypoints as arrays (SurfKeypoints)."""
        gray = _check_image(gray, mask)
        keypoints = self._detect(gray, mask)
        return self.describe(gray, keypoints)

    def detect(self, gray: np.ndarray, mask: np.ndarray | None = None) -> SurfKeypoints:
        """Fast-Hessian keypoints only (angle 0), strongest first."""
        gray = _check_image(gray, mask)
        return self._detect(gray, mask)

    def describe(self, gray: np.ndarray, keypoints: SurfKeypoints
                 ) -> tuple[SurfKeypoints, np.ndarray]:
        """Orientation (unless upright) and descriptors of given keypoints, e.g. a subset of
        detect()'s such as select_grid's choice. Returns the keypoints with their angles set."""
        gray = _check_image(gray, None)
        integral = _centred_integral(gray)
        scale = keypoints.scale

        def chunk(rows: slice) -> tuple[np.ndarray, np.ndarray]:
            if self.upright:
                angle = np.zeros(rows.stop - rows.start)
            else:
                angle = _orientation(integral, keypoints.xy[rows], scale[rows])
            return angle, _descriptor(integral, keypoints.xy[rows], scale[rows], angle,
                                      self.extended)

        n = len(keypoints)
        # Chunks keep the per-keypoint sample arrays in cache, and run on the thread pool.
        parts = _parallel_map(chunk, [slice(i, min(n, i + _DESCRIBE_CHUNK))
                                      for i in range(0, n, _DESCRIBE_CHUNK)])
        described = keypoints.subset(slice(None))
        if not parts:
            described.angle_deg = np.zeros(0)
            return described, np.zeros((0, self.descriptor_size), np.float32)
        described.angle_deg = np.mod(np.degrees(np.concatenate([a for a, _ in parts])), 360.0)
        return described, np.concatenate([d for _, d in parts])

    def _detect(self, gray: np.ndarray, mask: np.ndarray | None) -> SurfKeypoints:
        shape = gray.shape
        height, width = shape
        integral = _integral(gray)
        octaves = []
        for octave in range(self.n_octaves):
            sizes = [filter_size(octave, i) for i in range(self.n_scales)]
            if sizes[2] > min(height, width):
                break
            octaves.append(sizes)
        diagonal = (_DiagonalHessian(gray, 1 << (len(octaves) - 1))
                    if self.isotropic and octaves else None)
        # Each filter size is computed once, at the first octave that has it: octave o+1
        # samples every other point of octave o's grid, so the maps of the sizes two octaves
        # share are subsampled rather than recomputed. The maps are independent: thread pool.
        first_octave: dict[int, int] = {}
        for octave, sizes in enumerate(octaves):
            for size in sizes:
                first_octave.setdefault(size, octave)
        jobs = list(first_octave.items())              # (size, octave)
        computed = _parallel_map(
            lambda job: _hessian_determinant(integral, job[0], 1 << job[1], shape,
                                             diagonal=diagonal), jobs)
        maps = {size: layer for (size, _), layer in zip(jobs, computed)}
        stacks = []
        for octave, sizes in enumerate(octaves):
            layers = []
            for size in sizes:
                layer = maps[size]
                for _ in range(octave - first_octave[size]):
                    layer = layer[::2, ::2]
                layers.append(layer)
            stacks.append(np.stack(layers))
        found = _parallel_map(
            lambda octave: self._maxima(stacks[octave], octaves[octave], octave, 1 << octave,
                                        shape), range(len(octaves)))
        if not found:
            return SurfKeypoints(np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros(0),
                                 np.zeros(0, dtype=int))
        xy, size, response, octave = (np.concatenate(parts) for parts in zip(*found))
        inside = ((xy[:, 0] >= 0) & (xy[:, 0] <= width - 1)
                  & (xy[:, 1] >= 0) & (xy[:, 1] <= height - 1))
        if mask is not None:
            column = np.clip(np.rint(xy[:, 0]), 0, width - 1).astype(np.intp)
            row = np.clip(np.rint(xy[:, 1]), 0, height - 1).astype(np.intp)
            inside &= mask[row, column] != 0
        index = np.flatnonzero(inside)
        # Strongest first; a stable sort keeps the result deterministic under ties.
        index = index[np.argsort(-response[index], kind='stable')]
        if self.max_features:
            index = index[:self.max_features]
        return SurfKeypoints(xy[index], size[index], np.zeros(len(index)), response[index],
                             octave[index])

    def _maxima(self, stack: np.ndarray, sizes: list[int], octave: int, step: int,
                shape: tuple[int, int]):
        """Interpolated 3x3x3 maxima of one octave's det(H) stack (n_scales, rows, cols)."""
        height, width = shape
        dilated = [cv2.dilate(layer, None) for layer in stack]     # 3x3 maxima per layer
        xy_parts, size_parts, response_parts = [], [], []
        for i in range(1, len(sizes) - 1):
            # The candidate and its 3x3 neighbours must be inside the larger filter's support.
            half = (sizes[i + 1] - 1) // 2
            first = -(-half // step) + 1
            last_row = (height - 1 - half) // step - 1
            last_col = (width - 1 - half) // step - 1
            if last_row < first or last_col < first:
                continue
            window = (slice(first, last_row + 1), slice(first, last_col + 1))
            # Above the threshold first (few samples), then no smaller than any 3x3x3 neighbour.
            rows, cols = np.nonzero(stack[i][window] > self.hessian_threshold)
            rows += first
            cols += first
            value = stack[i][rows, cols]
            maximum = ((value >= dilated[i][rows, cols]) & (value >= dilated[i - 1][rows, cols])
                       & (value >= dilated[i + 1][rows, cols]))
            rows, cols = rows[maximum], cols[maximum]
            if len(rows) == 0:
                continue
            offset, ok = _interpolate_maximum(stack, i, rows, cols)
            rows, cols, offset = rows[ok], cols[ok], offset[ok]
            xy_parts.append(np.stack([(cols + offset[:, 0]) * step,
                                      (rows + offset[:, 1]) * step], axis=1))
            size_parts.append(sizes[i] + offset[:, 2] * (sizes[i] - sizes[i - 1]))
            response_parts.append(stack[i][rows, cols].astype(np.float64))
        if not xy_parts:
            return np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros(0, dtype=int)
        response = np.concatenate(response_parts)
        return (np.concatenate(xy_parts), np.concatenate(size_parts), response,
                np.full(len(response), octave))


def create_surf(hessian_threshold: float = 100.0, n_octaves: int = 4, n_scales: int = 4,
                extended: bool = False, upright: bool = False, max_features: int | None = 1000,
                isotropic: bool = True):
    """OpenCV's non-free SURF when the installed build has it, else this module's Surf.

    Both returned objects offer detect_and_compute(gray, mask) -> (keypoints, descriptors)
    with keypoints strongest first and float32 descriptors. hessian_threshold is passed
    through unchanged: the two scale det(H) alike at the first filter and within a factor
    of about 1.5 at larger ones (see the module docstring). `isotropic` is this module's option
    (OpenCV's SURF has the paper's upright filters only).
    """
    try:
        detector = cv2.xfeatures2d.SURF_create(
            hessianThreshold=hessian_threshold, nOctaves=n_octaves,
            nOctaveLayers=n_scales - 2, extended=extended, upright=upright)
    except (cv2.error, AttributeError):
        return Surf(hessian_threshold, n_octaves, n_scales, extended, upright, max_features,
                    isotropic)
    log.debug('using OpenCV non-free SURF')
    return OpenCvSurf(detector, max_features)


class OpenCvSurf:
    """cv2.xfeatures2d.SURF behind the detect_and_compute interface of Surf."""

    def __init__(self, detector, max_features: int | None = 1000) -> None:
        self.detector = detector
        self.max_features = int(max_features) if max_features else 0

    def detect_and_compute(self, gray: np.ndarray, mask: np.ndarray | None = None
                           ) -> tuple[list[cv2.KeyPoint], np.ndarray]:
        keypoints = self.detector.detect(gray, mask)
        keypoints = sorted(keypoints, key=lambda kp: -kp.response)
        if self.max_features:
            keypoints = keypoints[:self.max_features]
        keypoints, descriptors = self.detector.compute(gray, keypoints)
        size = self.detector.getDescriptorSize()
        if descriptors is None:
            descriptors = np.zeros((0, size), np.float32)
        return list(keypoints), descriptors.astype(np.float32, copy=False)


# --- detector ---------------------------------------------------------------------------------

def _check_image(gray: np.ndarray, mask: np.ndarray | None) -> np.ndarray:
    gray = np.asarray(gray)
    if gray.ndim != 2:
        raise FrameError(f'SURF: expected a 2-D grayscale image, got shape {gray.shape}')
    if gray.dtype != np.uint8:
        gray = gray.astype(np.float64, copy=False)
    if mask is not None and np.shape(mask) != gray.shape:
        raise FrameError(f'SURF: mask shape {np.shape(mask)} differs from image {gray.shape}')
    return gray


def _integral(gray: np.ndarray) -> np.ndarray:
    """(H+1) x (W+1) integral image: [y, x] = sum of gray[:y, :x]; int32 for uint8 (exact)."""
    if gray.dtype == np.uint8:
        return cv2.integral(gray, sdepth=cv2.CV_32S)
    return cv2.integral(gray, sdepth=cv2.CV_64F)


def _hessian_components(integral: np.ndarray, size: int, step: int, shape: tuple[int, int],
                        weight: float = 1.0):
    """Box-filter Dxx, Dyy and DXY_WEIGHT * Dxy of filter size L at every step-th pixel.

    Returns (window, dxx, dyy, dxy): `window` is the (rows, cols) slice pair of the sample grid
    ((H - 1) // step + 1, (W - 1) // step + 1) where the filter fits in the image (None if
    nowhere), and the three float32 maps over that window, each divided by the filter area L^2
    and multiplied by sqrt(RESPONSE_SCALE) (and by `weight`), so det(H) = dxx * dyy - dxy^2 in
    the module's unit.
    Grid sample [k, j] belongs to pixel (x, y) = (j * step, k * step). Box sums come from
    integral-image lookups done as whole-array strided slices.
    """
    height, width = shape
    lobe = size // 3                    # l: lobe length; the filters are 3l = L long
    half = (size - 1) // 2
    first = -(-half // step)            # first sample whose filter fits
    last_row = (height - 1 - half) // step
    last_col = (width - 1 - half) // step
    if last_row < first or last_col < first:
        return None, None, None, None
    start = first * step
    n_rows, n_cols = last_row - first + 1, last_col - first + 1

    def rows(a, offset):
        return a[start + offset:start + offset + (n_rows - 1) * step + 1:step]

    def cols(a, offset):
        return a[:, start + offset:start + offset + (n_cols - 1) * step + 1:step]

    def second_derivative(band, along):
        # Lobes +1, -2, +1, each l long: (whole 3l box) - 3 * (middle box). Band sums of a
        # 640x480 image stay below 2^24, exact in float32 (and nearly so for larger images).
        band = band.astype(np.float32)
        whole = along(band, half + 1) - along(band, -half)
        middle = along(band, (lobe + 1) // 2) - along(band, -((lobe - 1) // 2))
        middle *= np.float32(3)
        whole -= middle
        return whole

    norm = np.float32(weight * np.sqrt(RESPONSE_SCALE) / float(size) ** 2)
    # Dyy: column bands 2l - 1 wide, differenced along rows; Dxx the transpose.
    dyy = second_derivative(cols(integral, lobe) - cols(integral, 1 - lobe), rows)
    dyy *= norm
    dxx = second_derivative(rows(integral, lobe) - rows(integral, 1 - lobe), cols)
    dxx *= norm
    # Dxy: four l x l squares around the centre, one pixel apart, signs + - / - +.
    band = ((cols(integral, 0) - cols(integral, -lobe))
            - (cols(integral, lobe + 1) - cols(integral, 1))).astype(np.float32)
    dxy = rows(band, 0) + rows(band, 1)
    dxy -= rows(band, -lobe)
    dxy -= rows(band, lobe + 1)
    dxy *= np.float32(DXY_WEIGHT) * norm
    window = (slice(first, last_row + 1), slice(first, last_col + 1))
    return window, dxx, dyy, dxy


def _hessian_determinant(integral: np.ndarray, size: int, step: int, shape: tuple[int, int],
                         out: np.ndarray | None = None,
                         diagonal: '_DiagonalHessian | None' = None) -> np.ndarray:
    """det(H) of filter size L at every step-th pixel; 0 where the filter leaves the image.

    Result[k, j] belongs to pixel (x, y) = (j * step, k * step); shape
    ((H - 1) // step + 1, (W - 1) // step + 1), float32, written into `out` when given.
    With `diagonal`, H is the mean of the upright box-filter Hessian and the one measured on the
    image turned by 45 degrees (see _DiagonalHessian).
    """
    height, width = shape
    grid = ((height - 1) // step + 1, (width - 1) // step + 1)
    if out is None:
        out = np.empty(grid, np.float32)
    out[...] = 0
    # With the turned estimate each of the two is weighted 1/2: their mean.
    weight = 1.0 if diagonal is None else 0.5
    window, dxx, dyy, dxy = _hessian_components(integral, size, step, shape, weight)
    if window is None:
        return out
    if diagonal is not None:
        turned_xx, turned_yy, turned_xy = diagonal.components(size, step, window, weight)
        dxx += turned_xx
        dyy += turned_yy
        dxy += turned_xy
    det = out[window]
    np.multiply(dxx, dyy, out=det)
    dxy *= dxy
    det -= dxy
    return out


class _DiagonalHessian:
    """The box-filter Hessian measured on the image turned by 45 degrees, in the image's frame.

    The box filters are only 4-fold symmetric, so their det(H) does not turn with the image:
    at 45 degrees of image rotation the maxima move by about half the keypoint scale (median,
    measured on the feature benchmark's pairs), which costs most of the matching score there.
    Here the image is turned by 45 degrees about its centre onto a larger canvas (bilinear,
    border reflected), the same box filters give Hessians H' on that canvas, sampled every
    2 * step canvas pixels, and each is brought back as H = R^T H' R (R the 45-degree
    rotation) at the image's grid by bilinear interpolation. Averaged with the upright
    estimate, the filter set is 8-fold symmetric. The canvas is sampled twice as coarsely as
    the image: that keeps the extra cost near half of the upright filters' and loses little
    (feature benchmark, 45-degree pairs: matching score 0.67 instead of 0.70, at 0.6 of the cost).
    The canvas centre lies on every canvas sample lattice, so a quarter turn of the image maps
    the canvas samples onto themselves; with cubic interpolation of the turned image the
    response then turns exactly with the image at right angles, as the upright one does.
    """

    def __init__(self, gray: np.ndarray, coarsest_step: int) -> None:
        height, width = gray.shape
        # The canvas centre, where the image centre lands, sits on every canvas sample lattice
        # (multiples of the canvas steps, up to 2 * coarsest_step): then a 90-degree turn of
        # the image about its centre turns the canvas samples onto themselves, and the
        # detector keeps the upright filters' exact covariance at right angles.
        period = 2 * (2 * coarsest_step)
        side = int(np.ceil((np.ceil((height + width) / np.sqrt(2.0)) + 4) / period)) * period + 1
        centre = ((width - 1) / 2, (height - 1) / 2)
        M = cv2.getRotationMatrix2D(centre, 45.0, 1.0)
        M[:, 2] += ((side - 1) / 2 - centre[0], (side - 1) / 2 - centre[1])
        self.M = M
        self.shape = (side, side)
        turned = cv2.warpAffine(gray, M, (side, side), flags=cv2.INTER_CUBIC,
                                borderMode=cv2.BORDER_REFLECT_101)
        self.integral = _integral(turned)

    def components(self, size: int, step: int, window: tuple[slice, slice], weight: float = 1.0
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(Hxx, Hyy, Hxy) in the image frame over `window` of the image's step grid, in
        _hessian_components' unit (times `weight`)."""
        canvas_step = 2 * step
        canvas_window, a, b, d = _hessian_components(self.integral, size, canvas_step,
                                                     self.shape, weight)
        rows, cols = window
        if canvas_window is None:
            empty = np.zeros((rows.stop - rows.start, cols.stop - cols.start), np.float32)
            return empty, empty, empty
        # Image grid index (j, k) -> canvas grid index, offset to the canvas window's origin.
        to_canvas = self.M.copy()
        to_canvas[:, :2] *= step
        to_canvas[:, 2] += to_canvas[:, :2] @ np.array([cols.start, rows.start], float)
        to_canvas /= canvas_step
        to_canvas[:, 2] -= (canvas_window[1].start, canvas_window[0].start)
        size_out = (cols.stop - cols.start, rows.stop - rows.start)
        # H = R^T H' R for R = [[c, s], [-s, c]], c = s = 1/sqrt(2):
        # Hxx = (a + b) / 2 - d, Hyy = (a + b) / 2 + d, Hxy = (a - b) / 2, where the d of
        # H' carries the DXY_WEIGHT and Hxy (from Dxx and Dyy lobes) does not need it.
        mean = (a + b) * np.float32(0.5)
        maps = (mean - d, mean + d, (a - b) * np.float32(0.5))
        return tuple(cv2.warpAffine(m, to_canvas, size_out,
                                    flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                    borderMode=cv2.BORDER_CONSTANT, borderValue=0)
                     for m in maps)


def _interpolate_maximum(stack: np.ndarray, layer: int, rows: np.ndarray, cols: np.ndarray):
    """Sub-sample offsets (dx, dy, dscale) of maxima from a 3D quadratic fit (Brown & Lowe).

    Returns (N, 3) offsets in sample units and a mask of fits that are well posed and stay
    within one sample of the discrete maximum.
    """
    def value(ds, dr, dc):
        return stack[layer + ds, rows + dr, cols + dc].astype(np.float64)

    centre = value(0, 0, 0)
    gradient = np.stack([(value(0, 0, 1) - value(0, 0, -1)) / 2,
                         (value(0, 1, 0) - value(0, -1, 0)) / 2,
                         (value(1, 0, 0) - value(-1, 0, 0)) / 2], axis=1)
    hxx = value(0, 0, 1) - 2 * centre + value(0, 0, -1)
    hyy = value(0, 1, 0) - 2 * centre + value(0, -1, 0)
    hss = value(1, 0, 0) - 2 * centre + value(-1, 0, 0)
    hxy = (value(0, 1, 1) - value(0, 1, -1) - value(0, -1, 1) + value(0, -1, -1)) / 4
    hxs = (value(1, 0, 1) - value(1, 0, -1) - value(-1, 0, 1) + value(-1, 0, -1)) / 4
    hys = (value(1, 1, 0) - value(1, -1, 0) - value(-1, 1, 0) + value(-1, -1, 0)) / 4
    hessian = np.stack([np.stack([hxx, hxy, hxs], -1), np.stack([hxy, hyy, hys], -1),
                        np.stack([hxs, hys, hss], -1)], axis=1)
    determinant = np.linalg.det(hessian)
    # A maximum has a negative definite Hessian; near-singular fits are unreliable.
    ok = determinant < -1e-12 * np.abs(centre) ** 3
    hessian[~ok] = np.eye(3)
    offset = -np.linalg.solve(hessian, gradient[:, :, None])[:, :, 0]
    ok &= np.all(np.abs(offset) <= 1.0, axis=1)
    return offset, ok


# --- orientation and descriptor -----------------------------------------------------------------

def _centred_integral(gray: np.ndarray) -> np.ndarray:
    """float32 integral image of (gray - mean(gray)), (H+1) x (W+1).

    Orientation and descriptor only take differences of equal-area boxes, so the mean cancels;
    removing it keeps the integral values small enough for float32 (OpenCV's float32 remap
    interpolates exactly, its float64 remap quantizes coordinates to 1/32 pixel). Outside
    the image the intensity counts as the mean.
    """
    centred = gray.astype(np.float32) - np.float32(gray.mean())
    return cv2.integral(centred, sdepth=cv2.CV_64F).astype(np.float32)


def _sample_integral(integral: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear samples (N, K) of the integral image at integral coordinates x, y (N, K).

    The integral image's index k is the edge between pixels k-1 and k, so pixel-centre
    coordinate p is integral coordinate p + 0.5; callers add the 0.5. Bilinear interpolation of
    an integral image gives exact box sums of the piecewise-constant image for boxes with
    real-valued corners. Beyond the border the integral image is clamped.
    """
    per_call = _REMAP_MAX_ROWS
    parts = [cv2.remap(integral, x[i:i + per_call], y[i:i + per_call], cv2.INTER_LINEAR,
                       borderMode=cv2.BORDER_REPLICATE)
             for i in range(0, len(x), per_call)]
    return parts[0] if len(parts) == 1 else np.concatenate(parts)


def _orientation_pattern():
    """Sample grid of the orientation in units of ORIENTATION_STEP * s: (radius, half wavelet,
    in-disc mask over the (2 radius + 1)^2 grid, Gaussian weights of the in-disc samples)."""
    radius = int(round(ORIENTATION_RADIUS / ORIENTATION_STEP))
    half = int(round(ORIENTATION_WAVELET / 2 / ORIENTATION_STEP))
    offsets = np.arange(-radius, radius + 1) * ORIENTATION_STEP      # in units of s
    j, i = np.meshgrid(offsets, offsets, indexing='ij')             # j: row (y), i: column (x)
    r2 = i ** 2 + j ** 2
    inside = r2 <= ORIENTATION_RADIUS ** 2 + 1e-9
    weight = np.exp(-r2 / (2 * ORIENTATION_SIGMA ** 2)).astype(np.float32)
    return radius, half, inside, weight[inside]


(_ORIENTATION_GRID_RADIUS, _ORIENTATION_HALF_WAVELET, _ORIENTATION_INSIDE,
 _ORIENTATION_WEIGHT) = _orientation_pattern()


def _orientation(integral: np.ndarray, xy: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """Dominant orientation (radians, atan2(dy, dx) in image coordinates) of each keypoint.

    Haar responses (side ORIENTATION_WAVELET * s) at the samples of spacing
    h = ORIENTATION_STEP * s within radius 6s, weighted by a Gaussian of sigma 2s; the pi/3
    window (slid in 5 degree steps) with the longest summed response vector gives the angle of
    that sum. Every Haar box corner lies on the lattice keypoint + h * (k, m),
    |k|, |m| <= radius + half wavelet (in units of h), so that lattice of integral samples
    suffices.
    """
    n = len(xy)
    radius, half = _ORIENTATION_GRID_RADIUS, _ORIENTATION_HALF_WAVELET
    reach = radius + half
    side = 2 * reach + 1
    lattice = np.arange(-reach, reach + 1, dtype=np.float32)
    h = (scale * ORIENTATION_STEP).astype(np.float32)[:, None, None]
    x = (xy[:, 0].astype(np.float32) + 0.5)[:, None, None] + h * lattice[None, None, :]
    y = (xy[:, 1].astype(np.float32) + 0.5)[:, None, None] + h * lattice[None, :, None]
    x, y = np.broadcast_arrays(x, y)
    corner = _sample_integral(integral, x.reshape(n, -1), y.reshape(n, -1))
    corner = corner.reshape(n, side, side)
    inner = 2 * radius + 1
    # Box sums 2 half-wavelets tall (rows) / wide (columns) centred on each lattice point, then
    # dx = right half minus left half of the tall boxes, dy = bottom minus top of the wide ones.
    # (side = inner + 2 half: the outer lattice points are only box corners.)
    tall = corner[:, 2 * half:, :] - corner[:, :side - 2 * half, :]     # (n, inner, side)
    wide = corner[:, :, 2 * half:] - corner[:, :, :side - 2 * half]     # (n, side, inner)
    dx = tall[:, :, 2 * half:] + tall[:, :, :inner]
    dx -= 2 * tall[:, :, half:half + inner]
    dy = wide[:, 2 * half:, :] + wide[:, :inner, :]
    dy -= 2 * wide[:, half:half + inner, :]
    dx = dx[:, _ORIENTATION_INSIDE] * _ORIENTATION_WEIGHT             # (n, samples)
    dy = dy[:, _ORIENTATION_INSIDE] * _ORIENTATION_WEIGHT
    bins = ORIENTATION_BINS
    # cv2.phase: atan2(dy, dx) in [0, 360) degrees (float32, ~0.3 degree accurate).
    angle = cv2.phase(dx, dy, angleInDegrees=True)
    # np.intp: bincount would convert any other index type first, at a cost.
    angle_bin = np.minimum((angle * np.float32(bins / 360.0)).astype(np.intp), bins - 1)
    angle_bin += (np.arange(n, dtype=np.intp) * bins)[:, None]
    flat = angle_bin.reshape(-1)
    sum_x = np.bincount(flat, dx.reshape(-1), n * bins).reshape(n, bins)
    sum_y = np.bincount(flat, dy.reshape(-1), n * bins).reshape(n, bins)
    width = int(round(ORIENTATION_WINDOW / (2 * np.pi) * bins))

    def window_sums(values):
        wrapped = np.concatenate([np.zeros((n, 1)), values, values[:, :width - 1]], axis=1)
        cumulative = np.cumsum(wrapped, axis=1)
        return cumulative[:, width:] - cumulative[:, :-width]    # window k: bins k..k+w-1

    window_x, window_y = window_sums(sum_x), window_sums(sum_y)
    best = np.argmax(window_x ** 2 + window_y ** 2, axis=1)
    rows = np.arange(n)
    return np.arctan2(window_y[rows, best], window_x[rows, best])


def _descriptor_pattern():
    centre = np.arange(20) - 9.5
    weight = np.exp(-(centre[:, None] ** 2 + centre[None, :] ** 2) / (2 * DESCRIPTOR_SIGMA ** 2))
    # Sums over the 5 x 5 samples of each of the 4 x 4 sub-regions: A.T @ X @ A.
    region = np.kron(np.eye(4), np.ones((5, 1)))
    return weight.astype(np.float32), region.astype(np.float32)


_DESCRIPTOR_WEIGHT, _REGION_SUM = _descriptor_pattern()   # (20, 20) at spacing s; (20, 4)
_CELLS = np.arange(-10, 11, dtype=np.float32)             # 21 cell centres along each axis
_CORNER_X = np.array([-1.0, 1.0, -1.0, 1.0], dtype=np.float32)[None, :, None]
_CORNER_Y = np.array([-1.0, -1.0, 1.0, 1.0], dtype=np.float32)[None, :, None]


def _descriptor(integral: np.ndarray, xy: np.ndarray, scale: np.ndarray, angle: np.ndarray,
                extended: bool) -> np.ndarray:
    """SURF descriptors (N x 64 or N x 128 float32, unit norm) in each keypoint's frame.

    The 20s window holds 20 x 20 samples at spacing s. Each Haar response of size 2s along the
    keypoint's axes is a difference of four s x s cells; the cells lie on a 21 x 21 lattice
    rotated with the keypoint, and each cell is an axis-aligned s x s box sum from four bilinear
    integral-image samples.
    """
    n = len(xy)
    length = 128 if extended else 64
    if n == 0:
        return np.zeros((0, length), np.float32)
    s = scale.astype(np.float32)
    cos = np.cos(angle).astype(np.float32) * s
    sin = np.sin(angle).astype(np.float32) * s
    u = _CELLS[None, None, :]        # along the keypoint's x axis (cell column)
    v = _CELLS[None, :, None]        # along the keypoint's y axis (cell row)
    # Cell centres (N, 21 rows, 21 columns), in integral-image coordinates (+0.5).
    centre_x = ((xy[:, 0].astype(np.float32) + 0.5)[:, None, None]
                + cos[:, None, None] * u - sin[:, None, None] * v).reshape(n, 1, 441)
    centre_y = ((xy[:, 1].astype(np.float32) + 0.5)[:, None, None]
                + sin[:, None, None] * u + cos[:, None, None] * v).reshape(n, 1, 441)
    # Corners (N, 4 [top-left, top-right, bottom-left, bottom-right], 441 cells).
    half = (s / 2)[:, None, None]
    corner_x = np.empty((n, 4, 441), np.float32)
    corner_y = np.empty((n, 4, 441), np.float32)
    np.add(centre_x, half * _CORNER_X, out=corner_x)
    np.add(centre_y, half * _CORNER_Y, out=corner_y)
    corner = _sample_integral(integral, corner_x.reshape(n, -1), corner_y.reshape(n, -1))
    corner = corner.reshape(n, 4, 441)
    cell = corner[:, 3] - corner[:, 2]
    cell -= corner[:, 1]
    cell += corner[:, 0]
    cell = cell.reshape(n, 21, 21)
    cell *= (1 / (s * s))[:, None, None]        # box means: the same unit at every scale
    # Haar responses along the keypoint's axes: (N, 20 rows, 20 columns) per component.
    n_parts = 8 if extended else 4
    samples = np.empty((n, n_parts, 20, 20), np.float32)
    dx, dy = samples[:, 0], samples[:, 1]
    np.subtract(cell[:, :-1, 1:], cell[:, :-1, :-1], out=dx)
    dx += cell[:, 1:, 1:]
    dx -= cell[:, 1:, :-1]
    dx *= _DESCRIPTOR_WEIGHT
    np.subtract(cell[:, 1:, :-1], cell[:, :-1, :-1], out=dy)
    dy += cell[:, 1:, 1:]
    dy -= cell[:, :-1, 1:]
    dy *= _DESCRIPTOR_WEIGHT
    if extended:
        dx, dy = dx.copy(), dy.copy()
        zero = np.float32(0)
        abs_dx, abs_dy = np.abs(dx), np.abs(dy)
        dy_positive, dx_positive = dy >= 0, dx >= 0
        for k, part in enumerate([np.where(dy_positive, dx, zero),
                                  np.where(dy_positive, abs_dx, zero),
                                  np.where(dy_positive, zero, dx),
                                  np.where(dy_positive, zero, abs_dx),
                                  np.where(dx_positive, dy, zero),
                                  np.where(dx_positive, abs_dy, zero),
                                  np.where(dx_positive, zero, dy),
                                  np.where(dx_positive, zero, abs_dy)]):
            samples[:, k] = part
    else:
        np.abs(dx, out=samples[:, 2])
        np.abs(dy, out=samples[:, 3])
    sums = _REGION_SUM.T @ samples @ _REGION_SUM               # (N, parts, 4 rows, 4 cols)
    descriptors = np.ascontiguousarray(sums.transpose(0, 2, 3, 1)).reshape(n, length)
    norm = np.sqrt(np.einsum('ij,ij->i', descriptors, descriptors))[:, None]
    descriptors /= np.maximum(norm, np.float32(1e-12))
    return descriptors

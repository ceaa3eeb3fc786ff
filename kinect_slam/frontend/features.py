"""Keypoints with descriptors and 3D points, and descriptor matching.

Detectors: ORB (binary, Hamming) and SIFT / SURF (float, L2). A frame's features keep only
keypoints with a valid, edge-free depth, so every feature carries its 3D point in the camera
(optical) frame.

Lens distortion: when the camera has distortion coefficients (TUM's fr1 and fr2), keypoints
are undistorted to the pinhole image K describes, and their depth is read there: a Kinect
registers its depth image to the colour camera's pinhole model, while the colour image keeps
the lens's distortion. Everything after the features (RANSAC, reprojection, PnP) is pinhole.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np

from kinect_slam.config import FeaturesConfig
from kinect_slam.frontend import match_native
from kinect_slam.frontend.surf import Surf, create_surf
from kinect_slam.geometry import backproject
from kinect_slam.stats import distinct
from kinect_slam.types import Intrinsics, RgbdFrame

log = logging.getLogger(__name__)


@dataclass
class Features:
    """Features of one frame.

    uv: Nx2 pixels; points_cam: Nx3 metres (optical frame); level_scale: N, the detection scale
    relative to the full image (1 at the finest pyramid level), so a keypoint's position noise is
    about level_scale pixels.
    """

    uv: np.ndarray
    descriptors: np.ndarray
    points_cam: np.ndarray
    binary: bool
    level_scale: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.uv)


def select_grid(keypoints, responses, image_shape: tuple[int, ...], max_features: int,
                cells: tuple[int, int] = (8, 6)) -> np.ndarray:
    """Indices of at most max_features keypoints spread evenly over the image (grid bucketing).

    keypoints: list of cv2.KeyPoint or (N, 2) array of (x, y) pixels. responses: (N,) scores,
    larger is better. image_shape: (height, width, ...). cells: (columns, rows) of the grid.
    Each cell keeps its strongest ceil(max_features / n_cells) keypoints; the places left by
    cells with fewer go to the strongest of the rest. Returned strongest first.
    """
    if len(keypoints) and isinstance(keypoints[0], cv2.KeyPoint):
        xy = np.array([kp.pt for kp in keypoints], dtype=np.float64)
    else:
        xy = np.asarray(keypoints, dtype=np.float64).reshape(-1, 2)
    responses = np.asarray(responses, dtype=np.float64).reshape(-1)
    if len(xy) != len(responses):
        raise ValueError(f'select_grid: {len(xy)} keypoints but {len(responses)} responses')
    if len(xy) <= max_features:
        return np.argsort(-responses, kind='stable')
    height, width = image_shape[:2]
    n_cols, n_rows = cells
    column = np.clip((xy[:, 0] * n_cols / width).astype(int), 0, n_cols - 1)
    row = np.clip((xy[:, 1] * n_rows / height).astype(int), 0, n_rows - 1)
    cell = row * n_cols + column
    order = np.lexsort((-responses, cell))           # by cell, strongest first inside a cell
    sorted_cell = cell[order]
    cell_start = np.searchsorted(sorted_cell, sorted_cell, side='left')
    rank = np.empty(len(xy), dtype=int)
    rank[order] = np.arange(len(xy)) - cell_start
    quota = -(-max_features // (n_cols * n_rows))
    chosen = rank < quota
    chosen_index = np.flatnonzero(chosen)
    chosen_index = chosen_index[np.argsort(-responses[chosen_index], kind='stable')]
    if len(chosen_index) >= max_features:
        return chosen_index[:max_features]
    rest = np.flatnonzero(~chosen)
    rest = rest[np.argsort(-responses[rest], kind='stable')][:max_features - len(chosen_index)]
    selected = np.concatenate([chosen_index, rest])
    return selected[np.argsort(-responses[selected], kind='stable')]


class FeatureExtractor:
    """Detects and describes keypoints and lifts them to 3D with the frame's depth."""

    def __init__(self, config: FeaturesConfig):
        self.config = config
        self.binary = config.type == 'orb'
        budget = config.max_features * (3 if config.grid else 1)
        # keypoint size at the finest level: ORB's patch (31 px); SIFT/SURF sizes grow from ~2-3 px
        self._base_size = {'orb': 31.0, 'sift': 2.5, 'surf': 20.0}[config.type]
        if config.type == 'orb':
            self._detector = cv2.ORB_create(
                nfeatures=budget, scaleFactor=config.orb_scale_factor,
                nlevels=config.orb_levels, fastThreshold=config.orb_fast_threshold)
        elif config.type == 'sift':
            self._detector = cv2.SIFT_create(nfeatures=budget)
        else:
            self._detector = create_surf(hessian_threshold=config.surf_hessian_threshold,
                                         max_features=budget, isotropic=config.surf_isotropic)

    def detect(self, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(uv Nx2 float64, descriptors, level scale N) of one grayscale image."""
        keypoints, descriptors = (self._detect_grid(gray) if self.config.grid
                                  else self._detect_all(gray))
        if descriptors is None or not len(keypoints):
            empty = np.zeros((0, 32), np.uint8) if self.binary else np.zeros((0, 64), np.float32)
            return np.zeros((0, 2)), empty, np.zeros(0)
        # OpenCV's conversion of the points (the same float32 values a list of kp.pt gives):
        # 0.26 -> 0.05 ms for 1000 keypoints of the thread's time holding the GIL
        uv = cv2.KeyPoint_convert(keypoints).astype(np.float64).reshape(-1, 2)
        level_scale = np.fromiter((kp.size for kp in keypoints), np.float64,
                                  len(keypoints)) / self._base_size
        return uv, descriptors, np.maximum(level_scale, 1.0)

    def _detect_all(self, gray):
        if hasattr(self._detector, 'detect_and_compute'):
            return self._detector.detect_and_compute(gray)
        return self._detector.detectAndCompute(gray, None)

    def _detect_grid(self, gray):
        """Detect a larger budget, keep an even spread, describe only the kept keypoints."""
        budget = self.config.max_features
        if isinstance(self._detector, Surf):
            candidates = self._detector.detect(gray)
            keep = select_grid(candidates.xy, candidates.response, gray.shape, budget)
            chosen, descriptors = self._detector.describe(gray, candidates.subset(keep))
            return chosen.to_cv(), descriptors
        detector = getattr(self._detector, 'detector', self._detector)  # OpenCV's SURF wrapped
        candidates = detector.detect(gray, None)
        if not candidates:
            return [], None
        keep = select_grid([kp.pt for kp in candidates], [kp.response for kp in candidates],
                           gray.shape, budget)
        return detector.compute(gray, [candidates[i] for i in keep])

    def undistort(self, uv: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
        """Nx2 keypoints of the colour image moved to the pinhole image of intrinsics.K (as
        they are when the camera has no distortion or `features.undistort` is off)."""
        if not (self.config.undistort and intrinsics.distorted and len(uv)):
            return uv
        K = intrinsics.K
        moved = cv2.undistortPoints(uv.reshape(-1, 1, 2), K, np.array(intrinsics.distortion),
                                    P=K)
        return moved.reshape(-1, 2).astype(np.float64)

    def extract(self, frame: RgbdFrame, detected: tuple | None = None) -> Features:
        """The frame's features with depth; detected: detect()'s result for its image, when
        it was found already."""
        uv, descriptors, level_scale = detected if detected is not None else self.detect(
            frame.gray)
        uv = self.undistort(uv, frame.intrinsics)
        depth = sample_depth(frame.depth_m, uv)
        valid = (depth >= self.config.min_depth_m) & (depth <= self.config.max_depth_m)
        uv, descriptors, depth = uv[valid], descriptors[valid], depth[valid]
        points = backproject(uv[:, 0], uv[:, 1], depth, frame.intrinsics.K)
        return Features(uv, descriptors, points, self.binary, level_scale[valid])


def sample_depth(depth_m: np.ndarray, uv: np.ndarray, max_step: float = 0.03) -> np.ndarray:
    """Depth at each sub-pixel keypoint (bilinear), 0 where missing or on a depth edge.

    Keypoints are sub-pixel; reading the nearest pixel would misplace the 3D point by up to half
    a pixel (6 mm at 3 m). A keypoint is on an edge when its 3x3 neighbourhood spans more than
    max_step metres per metre of depth (foreground/background mixing makes such depths unreliable).
    """
    height, width = depth_m.shape
    x = np.clip(uv[:, 0], 1, width - 2.001)
    y = np.clip(uv[:, 1], 1, height - 2.001)
    # one gather from the flat image per value (0.30 -> 0.17 ms for 1000 keypoints against
    # two broadcast index arrays, the same values): the tracking thread holds the GIL here
    flat = depth_m.reshape(-1)
    centre = np.rint(y).astype(np.intp) * width + np.rint(x).astype(np.intp)
    patch = flat[centre[:, None] + np.array([-width - 1, -width, -width + 1, -1, 0, 1,
                                             width - 1, width, width + 1])]
    low, high = patch.min(axis=1), patch.max(axis=1)
    ok = (low > 0) & (high - low <= max_step * patch[:, 4])
    u0, v0 = np.floor(x).astype(np.intp), np.floor(y).astype(np.intp)
    fu, fv = x - u0, y - v0
    corner = v0 * width + u0
    depth = ((1 - fu) * (1 - fv) * flat[corner] + fu * (1 - fv) * flat[corner + 1]
             + (1 - fu) * fv * flat[corner + width] + fu * fv * flat[corner + width + 1])
    return np.where(ok, depth, 0.0).astype(np.float64)


class Matcher:
    """k-NN descriptor matching with Lowe's ratio test and an optional mutual check.

    Binary descriptors are matched by the native helper (match_native) when it is built: the
    same matches as OpenCV's brute force below, several times faster. native=False, or no
    helper, gives OpenCV's."""

    def __init__(self, config: FeaturesConfig, binary: bool, native: bool = True):
        self.ratio = config.ratio
        self.mutual = config.mutual
        self.binary = binary
        self.native = native
        self._matcher = cv2.BFMatcher(cv2.NORM_HAMMING if binary else cv2.NORM_L2)

    def match(self, query: np.ndarray, train: np.ndarray, with_distance: bool = False):
        """Mx2 index pairs (query index, train index) in query order; with_distance: and
        their M descriptor distances."""
        if len(query) < 2 or len(train) < 2:
            empty = np.zeros((0, 2), dtype=int)
            return (empty, np.zeros(0)) if with_distance else empty
        native = match_native.helper_for(query) if self.native and self.binary else None
        if native is not None:
            matches, distance = native.match(query, train, self.ratio, self.mutual)
            return (matches, distance) if with_distance else matches
        knn = self._matcher.knnMatch(query, train, k=2)
        pairs = np.array([(m[0].queryIdx, m[0].trainIdx, m[0].distance, m[1].distance)
                          for m in knn if len(m) == 2], dtype=np.float64).reshape(-1, 4)
        pairs = pairs[pairs[:, 2] < self.ratio * pairs[:, 3]]
        matches = pairs[:, :2].astype(int)
        if self.mutual and len(matches):
            # the best query of each matched train descriptor (only those: the ratio test left
            # about half of them)
            matched = distinct(matches[:, 1])
            backward = self._matcher.match(train[matched], query)
            best_query_of_train = np.full(len(train), -1)
            for m in backward:
                best_query_of_train[matched[m.queryIdx]] = m.trainIdx
            mutual = best_query_of_train[matches[:, 1]] == matches[:, 0]
            matches, pairs = matches[mutual], pairs[mutual]
        return (matches, pairs[:, 2]) if with_distance else matches

"""The floor plane in keyframe depth, and the z-up map frame put on it.

The SLAM world is the first camera's optical frame (x right, y down, z forward); the map frame
is z-up with its origin on the floor below the first camera and x along that camera's viewing
direction (see MappingConfig).
"""
from __future__ import annotations

import cv2
import numpy as np

from kinect_slam.geometry import make_pose

# optical (x right, y down, z forward) -> body (x forward, y left, z up), REP 103
R_BODY_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def level_map_frame(camera_height_m: float) -> np.ndarray:
    """T_map_world for a level first camera camera_height_m above the floor."""
    return make_pose(R_BODY_OPTICAL, [0.0, 0.0, camera_height_m])


def estimate_floor(points: np.ndarray, up: np.ndarray, cameras: np.ndarray | None = None,
                   max_tilt_deg: float = 35.0, inlier_m: float = 0.03,
                   min_fraction: float = 0.05, hypotheses: int = 300, max_points: int = 10000,
                   seed: int = 0) -> tuple[np.ndarray, float, float] | None:
    """The floor among Nx3 points (world frame, metres): (unit normal n pointing up, offset d
    with n . p + d = 0 on the floor, inlier fraction), or None when there is none.

    Sequential RANSAC for planes whose normal is within max_tilt_deg of the `up` guess, largest
    first, each refined by least squares on its inliers. Each hypothesis takes a random point
    and two of its nearest neighbours, so a surface holding a tenth of the points is still
    sampled often. A plane is the floor when at least min_fraction of the points lie on it,
    hardly any below it (a table top has the floor under it), and every camera centre in
    `cameras` (Kx3) is at least 0.2 m above it.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    points = points[np.all(np.isfinite(points), axis=1)]
    rng = np.random.default_rng(seed)
    if len(points) > max_points:
        points = points[rng.choice(len(points), max_points, replace=False)]
    if len(points) < 100:
        return None
    up = np.asarray(up, dtype=np.float64) / np.linalg.norm(up)
    min_cos = np.cos(np.radians(max_tilt_deg))
    remaining = np.ones(len(points), bool)
    for _ in range(4):
        candidates = points[remaining]
        if len(candidates) < max(3, min_fraction * len(points)):
            return None
        neighbours = min(48, len(candidates))
        seeds = rng.integers(0, len(candidates), hypotheses)
        near = _nearest(candidates, candidates[seeds], neighbours)
        pick = np.argsort(rng.random((hypotheses, neighbours - 1)), axis=1)[:, :2] + 1
        rows = np.arange(hypotheses)[:, None]
        sample = candidates[np.concatenate([seeds[:, None], near[rows, pick]], axis=1)]
        normals = np.cross(sample[:, 1] - sample[:, 0], sample[:, 2] - sample[:, 0])
        length = np.linalg.norm(normals, axis=1)
        normals = normals / np.maximum(length, 1e-12)[:, None]
        normals *= np.sign(normals @ up)[:, None]       # pointing up
        keep = (length > 1e-6) & (normals @ up >= min_cos)
        if not keep.any():
            return None
        normals = normals[keep]
        offsets = -np.einsum('ij,ij->i', normals, sample[keep, 0])
        counts = _inliers_per_plane(candidates, normals, offsets, inlier_m)
        best = int(np.argmax(counts))
        normal, offset = normals[best], offsets[best]
        for _ in range(2):                              # least squares on the inliers
            on_plane = np.abs(candidates @ normal + offset) < inlier_m
            centre = candidates[on_plane].mean(axis=0)
            spread = candidates[on_plane] - centre
            normal = np.linalg.eigh(spread.T @ spread)[1][:, 0]  # least-variance direction
            normal *= np.sign(normal @ up)
            offset = -float(normal @ centre)
        distance = points @ normal + offset
        fraction = float(np.mean(np.abs(distance) < inlier_m))
        if fraction < min_fraction:
            return None
        above_cameras = cameras is None or bool(np.all(
            np.asarray(cameras, float).reshape(-1, 3) @ normal + offset > 0.2))
        if normal @ up >= min_cos and np.mean(distance < -3 * inlier_m) < 0.02 and above_cameras:
            return normal, offset, fraction
        remaining &= np.abs(distance) >= inlier_m       # not the floor: look further
    return None


def _inliers_per_plane(points: np.ndarray, normals: np.ndarray, offsets: np.ndarray,
                       inlier_m: float) -> np.ndarray:
    """For each plane n . p + d = 0 (normals Mx3, offsets M), how many of the Nx3 points lie
    within inlier_m of it: in float32 (millimetres at room scale) by einsum, which computes
    the products itself. A matrix product (numpy's @, cv2.gemm) starts the threads of an
    OpenBLAS (numpy's, OpenCV's own), which spin after the call on the core the tracking's
    other threads need: with numpy's products here and in _nearest, teddy odometry ran at
    86.0 fps against 91.4 with these, CPU 21.7 against 20.0 ms a frame (median of 5
    alternations, 2026-12-24; cv2.gemm here: 20.8 ms)."""
    distances = np.einsum('ij,kj->ik', points.astype(np.float32), normals.astype(np.float32))
    return (np.abs(distances + offsets.astype(np.float32)) < inlier_m).sum(axis=0)


def _nearest(points: np.ndarray, queries: np.ndarray, k: int, spare: int = 8) -> np.ndarray:
    """Indices of the k points nearest each query, nearest first (what a k-d tree's query
    returns, ties aside). Candidates: the k + spare nearest by OpenCV's brute force in float32,
    ordered by the exact distance (the floor search asks 300 queries among 10 000 points:
    13 ms, against 40-55 ms in numpy and 0.2 s to import scipy.spatial)."""
    k = min(k, len(points))
    _, near = cv2.batchDistance(np.ascontiguousarray(queries, dtype=np.float32),
                                np.ascontiguousarray(points, dtype=np.float32), cv2.CV_32F,
                                normType=cv2.NORM_L2SQR, K=min(k + spare, len(points)))
    exact = ((points[near] - queries[:, None, :]) ** 2).sum(-1)
    order = np.argsort(exact, axis=1, kind='stable')[:, :k]
    return np.take_along_axis(near, order, axis=1).astype(np.int64)


def floor_map_frame(normal: np.ndarray, offset: float) -> np.ndarray:
    """T_map_world of the z-up map frame on a floor plane n . p + d = 0 (world frame = the
    first camera's optical frame): origin on the floor below the first camera, x along that
    camera's viewing direction projected onto the floor, y to its left."""
    z = np.asarray(normal, dtype=np.float64) / np.linalg.norm(normal)
    forward = np.array([0.0, 0.0, 1.0]) - z[2] * z
    if np.linalg.norm(forward) < 1e-3:                   # looking straight down: x to the right
        forward = np.array([1.0, 0.0, 0.0]) - z[0] * z
    x = forward / np.linalg.norm(forward)
    R = np.stack([x, np.cross(z, x), z])                 # rows: map axes in world coordinates
    origin = -offset * z                                 # the first camera's foot on the floor
    return make_pose(R, -R @ origin)

"""The native GICP `_gicp_native.cpp`, through ctypes: open3d's Generalized-ICP with given
covariances and a Tukey kernel (see the C++ file for what it computes), without open3d, the
GICP cloud of a depth image (what registration.Gicp.make_cloud computes with numpy), the
registration's point-to-plane information (registration.information_sums), and the
rolling-shutter correction of a cloud or of feature points (geometry.deskew_points).

The information in numpy, a few dozen small array operations a registration holding the GIL,
cost the tracking thread 1.4 ms a teddy frame beside the reader and keypoint threads; in C++:
odometry 69 -> 80 fps, CPU 3.86 -> 3.35 s a run (teddy, medians of five alternations, the
same ATE to 1 um; 2026-12-25).

setup.py builds it as an optional extension next to this module (a C++ compiler at install
time). `helper()` loads it on first use and checks it on a cloud with a known motion; when it
is not built or fails the check it says why once and returns None, and registration.Gicp uses
open3d's GICP, which computes the same registration (odometry.deskew, numpy).
"""
from __future__ import annotations

import ctypes
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kinect_slam.geometry import deskew_points, row_times
from kinect_slam.native import HelperUnavailable, helper_path, load_helper, loaded_once

LIBRARY = '_gicp_native'
ABI = 4  # ks_gicp_abi() of a build whose interface matches this module
MAX_POINTS = 2 ** 31 // 9 - 1  # the helper indexes covariances with int32 arithmetic


class _Request(ctypes.Structure):
    _fields_ = [('source_points', ctypes.c_void_p), ('source_covariances', ctypes.c_void_p),
                ('source_count', ctypes.c_int64),
                ('target_points', ctypes.c_void_p), ('target_covariances', ctypes.c_void_p),
                ('target_count', ctypes.c_int64),
                ('max_distance', ctypes.c_double), ('tukey_k', ctypes.c_double),
                ('max_iterations', ctypes.c_int32), ('relative_fitness', ctypes.c_double),
                ('relative_rmse', ctypes.c_double), ('transform', ctypes.c_double * 16),
                ('correspondences', ctypes.c_void_p), ('correspondence_count', ctypes.c_int64),
                ('fitness', ctypes.c_double), ('inlier_rmse', ctypes.c_double),
                ('iterations', ctypes.c_int32)]


class _CloudRequest(ctypes.Structure):
    _fields_ = [('depth', ctypes.c_void_p), ('height', ctypes.c_int64), ('width', ctypes.c_int64),
                ('fx', ctypes.c_double), ('fy', ctypes.c_double), ('cx', ctypes.c_double),
                ('cy', ctypes.c_double), ('step', ctypes.c_int32), ('sample', ctypes.c_int32),
                ('window', ctypes.c_int32), ('min_depth', ctypes.c_double),
                ('max_depth', ctypes.c_double), ('tan_max', ctypes.c_double),
                ('cos_max', ctypes.c_double), ('lateral_sigma_px', ctypes.c_double),
                ('tangent_scale', ctypes.c_double), ('roughness_scale', ctypes.c_double),
                ('points', ctypes.c_void_p), ('normals', ctypes.c_void_p),
                ('covariances', ctypes.c_void_p), ('capacity', ctypes.c_int64),
                ('count', ctypes.c_int64)]


@dataclass
class NativeResult:
    """What open3d's RegistrationResult holds: the transform, fitness, inlier RMSE and the
    Kx2 (source, target) correspondences at it; and the Gauss-Newton steps taken."""

    transformation: np.ndarray
    fitness: float
    inlier_rmse: float
    correspondence_set: np.ndarray
    iterations: int


class NativeGicp:
    def __init__(self, library: ctypes.CDLL):
        self._gicp = library.ks_gicp
        self._gicp.restype = ctypes.c_int
        self._gicp.argtypes = [ctypes.POINTER(_Request)]
        self._cloud = library.ks_gicp_cloud
        self._cloud.restype = ctypes.c_int
        self._cloud.argtypes = [ctypes.POINTER(_CloudRequest)]
        self._deskew = library.ks_deskew
        self._deskew.restype = None
        self._deskew.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p,
                                 ctypes.c_int64, ctypes.c_void_p, ctypes.c_double,
                                 ctypes.c_double, ctypes.c_double, ctypes.c_double,
                                 ctypes.c_double * 3]
        self._information = library.ks_gicp_information
        self._information.restype = None
        self._information.argtypes = [ctypes.c_void_p] * 7 + [
            ctypes.c_int64, ctypes.c_double * 16, ctypes.c_double, ctypes.c_void_p,
            ctypes.c_void_p]

    def information(self, source_points, source_normals, source_covariances, target_points,
                    target_normals, target_covariances, correspondences: np.ndarray,
                    T: np.ndarray, tukey_k: float) -> tuple[np.ndarray, np.ndarray]:
        """(H 6x6, z2 K) of registration.Gicp.information's sums over the Kx2 correspondences
        (source, target index) at T: 0.06 ms for 1300 of them, the checks included, against
        numpy's 0.30 (alone; numpy's took 0.55 ms median within a teddy run)."""
        source = [np.ascontiguousarray(a, dtype=np.float64) for a in
                  (source_points, source_normals, source_covariances)]
        target = [np.ascontiguousarray(a, dtype=np.float64) for a in
                  (target_points, target_normals, target_covariances)]
        pairs = np.ascontiguousarray(correspondences, dtype=np.int64)
        count = len(pairs)
        if pairs.shape != (count, 2):
            raise ValueError('GICP information: correspondences must be Kx2')
        for points, normals, covariances in (source, target):
            size = len(points)
            if points.shape != (size, 3) or normals.shape != (size, 3) or \
                    covariances.shape != (size, 3, 3):
                raise ValueError('GICP information: points and normals Nx3, covariances Nx3x3')
        if count and (pairs.min() < 0 or pairs[:, 0].max() >= len(source[0])
                      or pairs[:, 1].max() >= len(target[0])):
            raise ValueError('GICP information: a correspondence outside its cloud')
        H, z2 = np.empty((6, 6)), np.empty(count)
        self._information(*(a.ctypes.data for a in source + target), pairs.ctypes.data, count,
                          (ctypes.c_double * 16)(*np.asarray(T, dtype=np.float64).ravel()),
                          float(tukey_k), z2.ctypes.data, H.ctypes.data)
        return H, z2

    def deskew(self, points: np.ndarray, rows: np.ndarray | None, fy: float, cy: float,
               height: int, readout_s: float, omega: np.ndarray,
               normals: np.ndarray | None = None, covariances: np.ndarray | None = None
               ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        """geometry.deskew_points of Nx3 points with their row times (geometry.row_times of
        `rows`, or of the points' projected rows fy y / z + cy when rows is None), and the
        normals (made unit again) and covariances turned with them: new arrays, the inputs
        left as they are (a 1200-point GICP cloud in 0.04 ms, copies included; numpy 0.23)."""
        moved = np.array(points, dtype=np.float64, order='C')
        turned = None if normals is None else np.array(normals, dtype=np.float64, order='C')
        covs = None if covariances is None else np.array(covariances, dtype=np.float64,
                                                            order='C')
        count = len(moved)
        if moved.shape != (count, 3) or (turned is not None and turned.shape != (count, 3)) \
                or (covs is not None and covs.shape != (count, 3, 3)):
            raise ValueError('deskew: points and normals must be Nx3, covariances Nx3x3')
        row_values = None if rows is None else np.ascontiguousarray(rows, dtype=np.float64)
        if row_values is not None and row_values.shape != (count,):
            raise ValueError('deskew: one row per point')
        self._deskew(moved.ctypes.data, None if turned is None else turned.ctypes.data,
                     None if covs is None else covs.ctypes.data, count,
                     None if row_values is None else row_values.ctypes.data, float(fy),
                     float(cy), float(height), float(readout_s),
                     (ctypes.c_double * 3)(*np.asarray(omega, dtype=np.float64).reshape(3)))
        return moved, turned, covs

    def cloud(self, depth_m: np.ndarray, K: np.ndarray, step: int, sample: int, window: int,
              min_depth: float, max_depth: float, tan_max: float, cos_max: float,
              lateral_sigma_px: float, tangent_scale: float, roughness_scale: float
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(points Nx3, normals Nx3, covariances Nx3x3) of registration.Gicp.make_cloud."""
        depth = np.ascontiguousarray(depth_m, dtype=np.float32)
        height, width = depth.shape
        half = window // 2
        grid_h, grid_w = len(range(step // 2, height, step)), len(range(step // 2, width, step))
        capacity = (len(range(half, grid_h - half, sample))
                    * len(range(half, grid_w - half, sample)))
        points, normals = np.empty((capacity, 3)), np.empty((capacity, 3))
        covariances = np.empty((capacity, 3, 3))
        request = _CloudRequest(
            depth=depth.ctypes.data, height=height, width=width, fx=float(K[0, 0]),
            fy=float(K[1, 1]), cx=float(K[0, 2]), cy=float(K[1, 2]), step=step, sample=sample,
            window=window, min_depth=min_depth, max_depth=max_depth, tan_max=tan_max,
            cos_max=cos_max, lateral_sigma_px=lateral_sigma_px, tangent_scale=tangent_scale,
            roughness_scale=roughness_scale, points=points.ctypes.data,
            normals=normals.ctypes.data, covariances=covariances.ctypes.data, capacity=capacity)
        if self._cloud(ctypes.byref(request)) != 0:
            raise RuntimeError('GICP cloud: more points than windows (a helper defect)')
        count = request.count
        return points[:count], normals[:count], covariances[:count]

    def register(self, source_points, source_covariances, target_points, target_covariances,
                 init_T_target_source: np.ndarray, max_distance: float, tukey_k: float,
                 max_iterations: int, relative_fitness: float = 1e-4,
                 relative_rmse: float = 1e-4) -> NativeResult:
        arrays = [np.ascontiguousarray(a, dtype=np.float64) for a in
                  (source_points, source_covariances, target_points, target_covariances)]
        ps, cs, pt, ct = arrays
        if ps.shape != (len(ps), 3) or cs.shape != (len(ps), 3, 3) or \
                pt.shape != (len(pt), 3) or ct.shape != (len(pt), 3, 3):
            raise ValueError('GICP: points must be Nx3 and covariances Nx3x3')
        if max(len(ps), len(pt)) > MAX_POINTS:
            raise ValueError(f'GICP: at most {MAX_POINTS} points a cloud')
        correspondences = np.empty((len(ps), 2), dtype=np.int64)
        request = _Request(
            source_points=ps.ctypes.data, source_covariances=cs.ctypes.data,
            source_count=len(ps), target_points=pt.ctypes.data,
            target_covariances=ct.ctypes.data, target_count=len(pt),
            max_distance=max_distance, tukey_k=tukey_k, max_iterations=max_iterations,
            relative_fitness=relative_fitness, relative_rmse=relative_rmse,
            transform=(ctypes.c_double * 16)(*np.asarray(init_T_target_source,
                                                         dtype=np.float64).ravel()),
            correspondences=correspondences.ctypes.data)
        if self._gicp(ctypes.byref(request)) != 0:
            raise MemoryError('GICP: out of memory')
        return NativeResult(np.array(request.transform, dtype=np.float64).reshape(4, 4),
                            float(request.fitness), float(request.inlier_rmse),
                            correspondences[:request.correspondence_count].copy(),
                            int(request.iterations))


def library_path() -> Path | None:
    """The built helper next to this module, or None."""
    return helper_path(Path(__file__).parent, LIBRARY)


def _load() -> NativeGicp:
    native = NativeGicp(load_helper(Path(__file__).parent, LIBRARY, 'ks_gicp_abi', ABI))
    _check(native)
    return native


helper = loaded_once(_load, "GICP: native helper unavailable (%s); using open3d's GICP "
                            "(and numpy's deskewing)")


def _check(native: NativeGicp) -> None:
    """A plane-rich cloud moved by a known small motion must be found again."""
    rng = np.random.default_rng(7)
    faces = []
    for axis in range(3):  # three orthogonal walls: every direction constrained
        p = rng.uniform(-1, 1, (300, 3))
        p[:, axis] = 0.0
        faces.append(p + [0.0, 0.0, 3.0])
    target = np.concatenate(faces)
    cov = np.tile(np.eye(3) * 1e-4, (len(target), 1, 1))
    angle = np.radians(1.0)
    T = np.eye(4)
    T[:3, :3] = [[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0],
                 [0, 0, 1]]
    T[:3, 3] = [0.01, -0.005, 0.008]
    source = (target - T[:3, 3]) @ T[:3, :3]  # T maps source to target
    result = native.register(source, cov, target, cov, np.eye(4), 0.1, 0.0, 30, 1e-9, 1e-9)
    if not np.allclose(result.transformation, T, atol=1e-6) or result.fitness < 0.99:
        raise HelperUnavailable('it did not find a known motion (check failed)')
    # the rolling-shutter correction against numpy's (geometry.deskew_points)
    omega, normals = np.array([0.9, -1.7, 0.6]), rng.normal(size=(len(target), 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    covariances = cov + rng.uniform(-2e-5, 2e-5, cov.shape)
    fy, cy, height, readout = 525.0, 239.5, 480, 0.03
    times = row_times(fy * target[:, 1] / target[:, 2] + cy, height, readout)
    want = deskew_points(target, times, omega, None, normals, covariances)
    want[1][:] /= np.linalg.norm(want[1], axis=1, keepdims=True)
    got = native.deskew(target, None, fy, cy, height, readout, omega, normals, covariances)
    if not all(np.allclose(g, w, rtol=1e-12, atol=1e-15) for g, w in zip(got, want)):
        raise HelperUnavailable('its rolling-shutter correction differs from numpy\'s '
                                '(check failed)')

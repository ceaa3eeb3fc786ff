"""The native map-cloud helper `_cloud_native.cpp`, through ctypes: dense.camera_cloud and
dense.voxel_down_sample computed to the bit in a fraction of numpy's time (a keyframe's cloud
on teddy: 25-50 -> 8-10 ms; see the C++ file for what it computes).

setup.py builds it as an optional extension next to this module (a C++ compiler at install
time). `helper()` loads it on first use and checks it on known clouds (test_dense holds it to
numpy on real and synthetic images); when it is not built or fails the check it says why once
and returns None, and dense computes with numpy.
"""
from __future__ import annotations

import ctypes
import functools
from pathlib import Path

import numpy as np

from kinect_slam.native import HelperUnavailable, helper_path, load_helper, loaded_once

LIBRARY = '_cloud_native'
ABI = 1  # ks_cloud_abi() of a build whose interface matches this module


class _CameraCloudRequest(ctypes.Structure):
    _fields_ = [('depth', ctypes.c_void_p), ('height', ctypes.c_int64),
                ('width', ctypes.c_int64), ('stride', ctypes.c_int64),
                ('fx', ctypes.c_double), ('fy', ctypes.c_double), ('cx', ctypes.c_double),
                ('cy', ctypes.c_double), ('max_depth', ctypes.c_double),
                ('rgb', ctypes.c_void_p), ('rgb_height', ctypes.c_int64),
                ('rgb_width', ctypes.c_int64), ('colour_index', ctypes.c_void_p),
                ('voxel', ctypes.c_double), ('points', ctypes.c_void_p),
                ('colours', ctypes.c_void_p), ('capacity', ctypes.c_int64),
                ('count', ctypes.c_int64)]


class NativeCloud:
    def __init__(self, library: ctypes.CDLL):
        self._camera_cloud = library.ks_camera_cloud
        self._camera_cloud.restype = ctypes.c_int
        self._camera_cloud.argtypes = [ctypes.POINTER(_CameraCloudRequest)]
        self._voxel_mean = library.ks_voxel_mean
        self._voxel_mean.restype = ctypes.c_int64
        self._voxel_mean.argtypes = [ctypes.c_void_p] * 2 + [ctypes.c_int64, ctypes.c_double,
                                                             ctypes.c_void_p, ctypes.c_void_p]

    def camera_cloud(self, rgb: np.ndarray, depth_m: np.ndarray, intrinsics, voxel: float,
                     max_depth: float, stride: int) -> tuple[np.ndarray, np.ndarray] | None:
        """dense.camera_cloud's (points, colours), float32; None where numpy must compute it
        (a key span beyond one int64 key)."""
        depth = np.ascontiguousarray(depth_m, dtype=np.float32)
        rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
        if depth.ndim != 2 or rgb.ndim != 3 or rgb.shape[2] != 3 or stride < 1:
            raise ValueError('camera cloud: an HxW depth and an HxWx3 colour image are needed')
        height, width = depth.shape
        capacity = -(-height // stride) * -(-width // stride)
        points = np.empty((capacity, 3), np.float32)
        colours = np.empty((capacity, 3), np.float32)
        index = (colour_index(intrinsics, depth.shape, rgb.shape[:2]) if intrinsics.distorted
                 else None)
        request = _CameraCloudRequest(
            depth.ctypes.data, height, width, int(stride), float(intrinsics.fx),
            float(intrinsics.fy), float(intrinsics.cx), float(intrinsics.cy), float(max_depth),
            rgb.ctypes.data, rgb.shape[0], rgb.shape[1],
            index.ctypes.data if index is not None else None, float(voxel),
            points.ctypes.data, colours.ctypes.data, capacity, 0)
        status = self._camera_cloud(ctypes.byref(request))
        if status == -1:
            raise MemoryError('camera cloud: out of memory')
        if status == -2:
            return None
        if status != 0:
            raise ValueError(f'camera cloud: the helper refused the request ({status})')
        return points[:request.count].copy(), colours[:request.count].copy()

    def voxel_mean(self, points: np.ndarray, colours: np.ndarray | None, voxel: float):
        """dense.voxel_down_sample's (points, colours or None), float64; None where numpy must
        compute it."""
        points = np.ascontiguousarray(points, dtype=np.float64)
        n = len(points)
        if colours is not None:
            colours = np.ascontiguousarray(colours, dtype=np.float64)
            if colours.shape != (n, 3):
                raise ValueError('voxel means: one colour per point is needed')
        if points.shape != (n, 3):
            raise ValueError('voxel means: Nx3 points are needed')
        out_points = np.empty((n, 3))
        out_colours = np.empty((n, 3)) if colours is not None else None
        count = self._voxel_mean(points.ctypes.data,
                                 colours.ctypes.data if colours is not None else None, n,
                                 float(voxel), out_points.ctypes.data,
                                 out_colours.ctypes.data if colours is not None else None)
        if count == -1:
            raise MemoryError('voxel means: out of memory')
        if count < 0:
            return None
        return out_points[:count].copy(), (out_colours[:count].copy()
                                            if colours is not None else None)


@functools.lru_cache(maxsize=4)
def colour_index(intrinsics, depth_shape: tuple[int, int], rgb_shape: tuple[int, int]
                 ) -> np.ndarray:
    """HxW int64: the colour-image pixel (row * width + column) of each depth pixel, for a
    colour image with lens distortion (what dense.camera_cloud looks up with raw_pixels)."""
    height, width = depth_shape
    v, u = np.mgrid[0:height, 0:width]
    raw = np.rint(intrinsics.raw_pixels(np.stack([u.ravel(), v.ravel()], axis=-1)))
    column = np.clip(raw[:, 0].astype(int), 0, rgb_shape[1] - 1)
    row = np.clip(raw[:, 1].astype(int), 0, rgb_shape[0] - 1)
    return np.ascontiguousarray((row * rgb_shape[1] + column).reshape(height, width),
                                dtype=np.int64)


def library_path() -> Path | None:
    """The built helper next to this module, or None."""
    return helper_path(Path(__file__).parent, LIBRARY)


def _load() -> NativeCloud:
    native = NativeCloud(load_helper(Path(__file__).parent, LIBRARY, 'ks_cloud_abi', ABI))
    _check(native)
    return native


helper = loaded_once(_load, 'map cloud: native helper unavailable (%s); using numpy')


def _check(native: NativeCloud) -> None:
    """Known answers: a 2x3 depth image (a hole, a far pixel, NaN) with every point kept and
    with two of them in one voxel; a cloud of three points in two voxels, with colours."""
    from kinect_slam.types import Intrinsics
    depth = np.array([[1.0, 0.0, 2.0], [np.nan, 1.0, 9.0]], np.float32)
    rgb = np.arange(18, dtype=np.uint8).reshape(2, 3, 3)
    intrinsics = Intrinsics(2.0, 4.0, 1.0, 0.5, 3, 2)
    found = native.camera_cloud(rgb, depth, intrinsics, 0.0, 3.0, 1)
    points = np.array([[-0.5, -0.125, 1.0], [1.0, -0.25, 2.0], [0.0, 0.125, 1.0]], np.float32)
    colours = np.array([[0, 1, 2], [6, 7, 8], [12, 13, 14]], np.float32) / np.float32(255)
    merged = native.camera_cloud(rgb, depth, intrinsics, 1.2, 3.0, 1)
    # voxel 1.2: origin (-1.1, -0.85, 0.4); keys (0, 0, 0) twice (pixels 0 and 4), (1, 0, 1)
    pair = np.array([[-0.25, 0.0, 1.0], [1.0, -0.25, 2.0]])
    pair_colours = np.array([[6, 7, 8], [6, 7, 8]]) / 255.0
    means = native.voxel_mean(np.array([[0.55, 0.0, 0.0], [0.01, 0.0, 0.0], [0.03, 0.0, 0.0]]),
                              np.array([[1.0, 0, 0], [0, 1, 0], [0, 0, 1]]), 0.1)
    if (found is None or merged is None or means is None
            or not np.allclose(found[0], points, rtol=1e-6)
            or not np.allclose(found[1], colours, rtol=1e-6)
            or not np.allclose(merged[0], pair.astype(np.float32), rtol=1e-6)
            or not np.allclose(merged[1], pair_colours.astype(np.float32), rtol=1e-6)
            or not np.allclose(means[0], [[0.02, 0, 0], [0.55, 0, 0]])
            or not np.allclose(means[1], [[0, 0.5, 0.5], [1, 0, 0]])):
        raise HelperUnavailable('it did not compute known clouds (check failed)')

"""The native reprojection refinement `_refine_native.cpp`, through ctypes: what
reprojection.refine_pose computes with numpy, in a fraction of its time (see the C++ file).

setup.py builds it as an optional extension next to this module (a C++ compiler at install
time). `helper()` loads it on first use and checks it on a synthetic problem with a known
motion (test_registration holds it to the numpy loop); when it is not built or fails the check
it says why once and returns None, and refine_pose computes with numpy.
"""
from __future__ import annotations

import ctypes
from pathlib import Path

import numpy as np

from kinect_slam.native import HelperUnavailable, helper_path, load_helper, loaded_once

LIBRARY = '_refine_native'
ABI = 2  # ks_refine_abi() of a build whose interface matches this module


class _Request(ctypes.Structure):
    _fields_ = [('points_source', ctypes.c_void_p), ('uv_source', ctypes.c_void_p),
                ('points_target', ctypes.c_void_p), ('uv_target', ctypes.c_void_p),
                ('scale_source', ctypes.c_void_p), ('scale_target', ctypes.c_void_p),
                ('view_target', ctypes.c_void_p), ('count', ctypes.c_int64),
                ('fx', ctypes.c_double), ('fy', ctypes.c_double), ('cx', ctypes.c_double),
                ('cy', ctypes.c_double), ('pixel_sigma', ctypes.c_double),
                ('huber_px', ctypes.c_double), ('converged_step', ctypes.c_double),
                ('iterations', ctypes.c_int32), ('symmetric', ctypes.c_int32),
                ('transform', ctypes.c_double * 16), ('information', ctypes.c_double * 81),
                ('sigma0_sq', ctypes.c_double), ('steps', ctypes.c_int32),
                ('times_source', ctypes.c_void_p), ('omega', ctypes.c_double * 3),
                ('omega_information', ctypes.c_double)]


class NativeRefinement:
    def __init__(self, library: ctypes.CDLL):
        self._refine = library.ks_refine_pose
        self._refine.restype = ctypes.c_int
        self._refine.argtypes = [ctypes.POINTER(_Request)]

    def refine(self, T_target_source, points_source, uv_source, points_target, uv_target, K,
               pixel_sigma, iterations, huber_px, symmetric, scale_source, scale_target,
               T_view_target, converged_step, times_source=None, omega=None,
               omega_information: float = 0.0):
        """(T, H in (rho, phi) order, variance of unit weight): see the C++ file. With
        times_source (a rolling shutter; symmetric only) the angular velocity is estimated too,
        from omega: (T, H 9x9 in (rho, phi, omega) order, variance, omega)."""
        n = len(uv_source)
        arrays = [np.ascontiguousarray(a, dtype=np.float64) for a in
                  (points_source, uv_source, points_target, uv_target, scale_source,
                   scale_target)]
        shapes = [(n, 3), (n, 2), (n, 3), (n, 2), (n,), (n,)]
        views = None
        if T_view_target is not None:
            views = np.ascontiguousarray(T_view_target, dtype=np.float64)
            arrays.append(views)
            shapes.append((n, 4, 4))
        times = None
        if times_source is not None:
            times = np.ascontiguousarray(times_source, dtype=np.float64)
            arrays.append(times)
            shapes.append((n,))
        if any(a.shape != shape for a, shape in zip(arrays, shapes)):
            raise ValueError('refinement: the matched arrays must have one row per match')
        request = _Request(
            *(a.ctypes.data for a in arrays[:6]),
            view_target=views.ctypes.data if views is not None else None, count=n,
            fx=float(K[0, 0]), fy=float(K[1, 1]), cx=float(K[0, 2]), cy=float(K[1, 2]),
            pixel_sigma=float(pixel_sigma), huber_px=float(huber_px),
            converged_step=float(converged_step), iterations=int(iterations),
            symmetric=int(bool(symmetric)),
            transform=(ctypes.c_double * 16)(*np.asarray(T_target_source,
                                                         dtype=np.float64).ravel()),
            times_source=times.ctypes.data if times is not None else None,
            omega=(ctypes.c_double * 3)(*(np.zeros(3) if omega is None else
                                          np.asarray(omega, dtype=np.float64))),
            omega_information=float(omega_information))
        status = self._refine(ctypes.byref(request))
        if status == 2:
            raise ValueError('refinement: a rolling shutter needs the symmetric residuals')
        if status != 0:
            raise MemoryError('refinement: out of memory')
        T = np.array(request.transform, dtype=np.float64).reshape(4, 4)
        if times is None:
            return (T, np.array(request.information[:36], dtype=np.float64).reshape(6, 6),
                    float(request.sigma0_sq))
        return (T, np.array(request.information, dtype=np.float64).reshape(9, 9),
                float(request.sigma0_sq), np.array(request.omega, dtype=np.float64))


def library_path() -> Path | None:
    """The built helper next to this module, or None."""
    return helper_path(Path(__file__).parent, LIBRARY)


def _load() -> NativeRefinement:
    native = NativeRefinement(load_helper(Path(__file__).parent, LIBRARY, 'ks_refine_abi', ABI))
    _check(native)
    return native


helper = loaded_once(_load, 'refinement: native helper unavailable (%s); using numpy')


def _check(native: NativeRefinement) -> None:
    """Matches of a known motion (half the target points seen from another view, varied
    pyramid scales), exact pixels but for five outliers: the refinement from a perturbed start
    must find the motion, with a positive definite information."""
    rng = np.random.default_rng(3)
    K = np.array([[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]])
    n = 120
    target = np.column_stack([rng.uniform(-1, 1, n), rng.uniform(-0.8, 0.8, n),
                              rng.uniform(1.0, 4.0, n)])
    T = np.eye(4)
    angle = np.radians(2.0)
    T[:3, :3] = [[np.cos(angle), 0, np.sin(angle)], [0, 1, 0],
                 [-np.sin(angle), 0, np.cos(angle)]]
    T[:3, 3] = [0.02, -0.01, 0.03]
    source = (target - T[:3, 3]) @ T[:3, :3]  # T maps source points onto target points

    def pixels(q):
        return np.column_stack([K[0, 0] * q[:, 0] / q[:, 2] + K[0, 2],
                                K[1, 1] * q[:, 1] / q[:, 2] + K[1, 2]])
    views = np.tile(np.eye(4), (n, 1, 1))
    views[n // 2:, :3, 3] = [0.05, 0.0, -0.02]
    uv_target = pixels(np.einsum('nij,nj->ni', views[:, :3, :3], target) + views[:, :3, 3])
    uv_source = pixels(source)
    uv_source[:5] += 25.0  # outliers: the Huber weights act
    scale = 1.2 ** rng.integers(0, 4, n)
    start = T.copy()
    start[:3, 3] += [0.01, 0.005, -0.01]
    found, H, _ = native.refine(start, source, uv_source, target, uv_target, K, 1.0, 20, 2.0,
                                True, scale, scale, views, 1e-12)
    if (not np.allclose(found, T, atol=1e-3) or not np.allclose(H, H.T, rtol=1e-9)
            or np.linalg.eigvalsh(H).min() <= 0):
        raise HelperUnavailable('it did not find a known motion (check failed)')

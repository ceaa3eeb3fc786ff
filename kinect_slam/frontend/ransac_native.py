"""The native RANSAC scoring `_ransac_native.cpp`, through ctypes: for a round of minimal
samples, the number of matches each sample's rigid fit brings within their thresholds (what
RigidRansac.estimate computes with numpy's batched SVD, in a fifth of its time or less; see the
C++ file).

setup.py builds it as an optional extension next to this module (a C++ compiler at install
time). `helper()` loads it on first use and checks it on a synthetic problem with a known
motion; when it is not built or fails the check it says why once and returns None, and
RigidRansac scores with numpy (ransac.hypothesis_inliers; test_ransac holds the two together on
real frames).
"""
from __future__ import annotations

import ctypes
from pathlib import Path

import numpy as np

from kinect_slam.native import HelperUnavailable, helper_path, load_helper, loaded_once

LIBRARY = '_ransac_native'
ABI = 1  # ks_ransac_abi() of a build whose interface matches this module


class NativeRansac:
    def __init__(self, library: ctypes.CDLL):
        self._counts = library.ks_ransac_counts
        self._counts.restype = ctypes.c_int
        self._counts.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p,
                                 ctypes.c_int64, ctypes.c_void_p, ctypes.c_int64,
                                 ctypes.c_void_p]

    def counts(self, source: np.ndarray, target: np.ndarray, threshold_sq: np.ndarray,
               samples: np.ndarray) -> np.ndarray:
        """For each row (three match indices) of samples: how many matches i the rigid fit of
        those three moves within threshold_sq[i] of their target, squared distance."""
        source = np.ascontiguousarray(source, dtype=np.float64)
        target = np.ascontiguousarray(target, dtype=np.float64)
        threshold_sq = np.ascontiguousarray(threshold_sq, dtype=np.float64)
        samples = np.ascontiguousarray(samples, dtype=np.int64)
        n = len(source)
        if (source.shape != (n, 3) or target.shape != (n, 3) or threshold_sq.shape != (n,)
                or samples.ndim != 2 or samples.shape[1] != 3):
            raise ValueError('RANSAC: n x 3 points, n thresholds and m x 3 samples are needed')
        counts = np.empty(len(samples), dtype=np.int64)
        status = self._counts(source.ctypes.data, target.ctypes.data, threshold_sq.ctypes.data,
                              n, samples.ctypes.data, len(samples), counts.ctypes.data)
        if status == 1:
            raise ValueError(f'RANSAC: a sample index outside the {n} matches')
        if status != 0:
            raise MemoryError('RANSAC: out of memory')
        return counts


def library_path() -> Path | None:
    """The built helper next to this module, or None."""
    return helper_path(Path(__file__).parent, LIBRARY)


def _load() -> NativeRansac:
    native = NativeRansac(load_helper(Path(__file__).parent, LIBRARY, 'ks_ransac_abi', ABI))
    _check(native)
    return native


helper = loaded_once(_load, 'RANSAC: native helper unavailable (%s); using numpy')


def _check(native: NativeRansac) -> None:
    """Matches of a known motion, a third of them outliers 0.3-0.6 m off: a sample of three
    inliers must count every inlier, one with an outlier far fewer."""
    rng = np.random.default_rng(11)
    n = 90
    source = rng.uniform([-1.0, -0.8, 1.0], [1.0, 0.8, 4.0], (n, 3))
    angle = np.radians(3.0)
    R = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0],
                  [-np.sin(angle), 0, np.cos(angle)]])
    target = source @ R.T + [0.03, -0.02, 0.05]
    target[::3] += rng.uniform(0.3, 0.6, (len(target[::3]), 3))  # outliers
    counts = native.counts(source, target, np.full(n, 0.01 ** 2),
                           np.array([[1, 2, 4], [5, 7, 8], [11, 19, 49], [0, 1, 2], [3, 4, 6]]))
    if list(counts[:3]) != [60] * 3 or counts[3:].max() >= 30:
        raise HelperUnavailable(f'it did not count a known motion\'s inliers (check failed: '
                                f'{list(counts)})')

"""The native Hamming matcher `_match_native.cpp`, through ctypes: what features.Matcher computes
for binary descriptors with OpenCV (nearest and second-nearest train row, ratio test, mutual
check), in one pass and without the Python loops over OpenCV's DMatch objects; for ORB's
32-byte rows on a CPU with AVX-512's vector popcount, eight train rows at a time (5x faster:
1000 x 3000 rows in 0.9 ms instead of 4.5, 2026-12-25).

setup.py builds it as an optional extension next to this module (a C++ compiler at install
time). `helper()` loads it on first use and checks it against distances computed with numpy;
when it is not built, the CPU lacks popcnt or the check fails it says why once and returns
None, and the Matcher uses OpenCV, which finds the same matches (test_registration holds the
two together on real frames).
"""
from __future__ import annotations

import ctypes
from pathlib import Path

import numpy as np

from kinect_slam.native import HelperUnavailable, helper_path, load_helper, loaded_once

LIBRARY = '_match_native'
ABI = 2  # ks_match_abi() of a build whose interface matches this module


class NativeMatcher:
    def __init__(self, library: ctypes.CDLL):
        self._match = library.ks_match_hamming
        self._match.restype = ctypes.c_int64
        self._match.argtypes = [ctypes.c_void_p, ctypes.c_int64, ctypes.c_void_p, ctypes.c_int64,
                                ctypes.c_int64, ctypes.c_double, ctypes.c_int32,
                                ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p]
        self._nearest = library.ks_match_nearest
        self._nearest.restype = ctypes.c_int
        self._nearest.argtypes = [ctypes.c_void_p, ctypes.c_int64, ctypes.c_void_p,
                                  ctypes.c_int64, ctypes.c_int64, ctypes.c_void_p]
        self._vector = library.ks_match_vector
        self._vector.restype = ctypes.c_int
        self._vector.argtypes = [ctypes.c_int]

    def vector(self, enable: bool) -> bool:
        """Scan eight 32-byte train rows at a time with AVX-512's vector popcount where the CPU
        has it (the same results, about 5x faster), or one at a time; True when the eight-row
        scan is in use. The helper's load turns it on; tests compare the two."""
        return bool(self._vector(int(bool(enable))))

    def nearest(self, query: np.ndarray, train: np.ndarray) -> np.ndarray:
        """Each query row's nearest train row (the first of equal distances, as OpenCV's
        brute-force match), for uint8 rows a multiple of 8 bytes long."""
        query, train = _rows(query, train)
        index = np.empty(len(query), dtype=np.int64)
        status = self._nearest(query.ctypes.data, len(query), train.ctypes.data, len(train),
                               query.shape[1], index.ctypes.data)
        if status == -1:
            raise MemoryError('matching: out of memory')
        if status != 0:
            raise ValueError(f'matching: no train rows, {query.shape[1]}-byte descriptors or '
                             f'more than 2^31 rows')
        return index.astype(int)

    def match(self, query: np.ndarray, train: np.ndarray, ratio: float, mutual: bool
              ) -> tuple[np.ndarray, np.ndarray]:
        """(Mx2 (query row, train row), M distances) of two uint8 descriptor arrays whose rows
        are a multiple of 8 bytes long."""
        query, train = _rows(query, train)
        n = len(query)
        rows = np.empty((2, n), dtype=np.int64)
        distance = np.empty(n, dtype=np.float64)
        count = self._match(query.ctypes.data, n, train.ctypes.data, len(train), query.shape[1],
                            float(ratio), int(bool(mutual)), rows[0].ctypes.data,
                            rows[1].ctypes.data, distance.ctypes.data)
        if count == -1:
            raise MemoryError('matching: out of memory')
        if count < 0:
            raise ValueError(f'matching: {query.shape[1]}-byte descriptors (a multiple of 8 '
                             f'is needed) or more than 2^31 rows')
        return rows[:, :count].T.astype(int), distance[:count]


def _rows(query: np.ndarray, train: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    query = np.ascontiguousarray(query, dtype=np.uint8)
    train = np.ascontiguousarray(train, dtype=np.uint8)
    if query.ndim != 2 or train.ndim != 2 or query.shape[1] != train.shape[1]:
        raise ValueError('matching: descriptor arrays of different row lengths')
    return query, train


def library_path() -> Path | None:
    """The built helper next to this module, or None."""
    return helper_path(Path(__file__).parent, LIBRARY)


def _load() -> NativeMatcher:
    native = NativeMatcher(load_helper(
        Path(__file__).parent, LIBRARY, 'ks_match_abi', ABI,
        supported=('ks_match_supported', 'this CPU has no popcnt instruction')))
    native.vector(True)
    _check(native)
    return native


helper = loaded_once(_load, 'matching: native helper unavailable (%s); using OpenCV')


def helper_for(descriptors: np.ndarray) -> NativeMatcher | None:
    """The helper, for descriptors it takes (uint8 rows a multiple of 8 bytes long: ORB's);
    None otherwise or when it is unavailable."""
    if descriptors.dtype != np.uint8 or descriptors.ndim != 2 or descriptors.shape[1] % 8:
        return None
    return helper()


def hamming_distances(query: np.ndarray, train: np.ndarray) -> np.ndarray:
    """The full query x train matrix of Hamming distances, with numpy (small inputs)."""
    return np.unpackbits(query[:, None, :] ^ train[None, :, :], axis=2).sum(axis=2,
                                                                           dtype=np.int64)


def reference_match(query: np.ndarray, train: np.ndarray, ratio: float, mutual: bool,
                    distance: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The same matches from numpy's full distance matrix (small inputs: the check and tests;
    distance: hamming_distances(query, train), when the caller has it)."""
    if distance is None:
        distance = hamming_distances(query, train)
    nearest = np.argmin(distance, axis=1)  # the first of equal distances, as OpenCV
    d1 = distance[np.arange(len(query)), nearest]
    d2 = np.partition(distance, 1, axis=1)[:, 1]
    keep = d1.astype(np.float64) < ratio * d2.astype(np.float64)
    if mutual:
        keep &= np.argmin(distance, axis=0)[nearest] == np.arange(len(query))
    rows = np.flatnonzero(keep)
    return np.column_stack([rows, nearest[rows]]).astype(int), d1[rows].astype(np.float64)


def _check(native: NativeMatcher) -> None:
    """Random 32-byte descriptors, a third of them near copies of train rows (true matches) and
    some exact duplicates (ties): the helper must find what numpy finds."""
    rng = np.random.default_rng(5)
    train = rng.integers(0, 256, (90, 32), dtype=np.uint8)
    train[10:14] = train[3]  # equal train rows: the first must win
    query = rng.integers(0, 256, (70, 32), dtype=np.uint8)
    flips = rng.integers(0, 256, (25, 32), dtype=np.uint8) & rng.integers(0, 256, (25, 32),
                                                                            dtype=np.uint8)
    query[:25] = train[rng.choice(90, 25, replace=False)] ^ (flips & (flips >> 1) & 0x11)
    query[30:33] = query[0]  # equal queries: the mutual check keeps the first
    distance = hamming_distances(query, train)  # once, not four times (1.5 ms each)
    for ratio, mutual in ((0.8, True), (0.8, False), (0.95, True)):
        found = native.match(query, train, ratio, mutual)
        expected = reference_match(query, train, ratio, mutual, distance)
        if (found[0].shape != expected[0].shape or not np.array_equal(found[0], expected[0])
                or not np.array_equal(found[1], expected[1]) or not len(expected[0])):
            raise HelperUnavailable('its matches differ from numpy\'s (check failed)')
    nearest = np.argmin(distance, axis=1)
    if not np.array_equal(native.nearest(query, train), nearest):
        raise HelperUnavailable('its nearest rows differ from numpy\'s (check failed)')

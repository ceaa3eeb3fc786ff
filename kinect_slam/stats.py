"""The median and a percentile of an array, as numpy computes them, and the distinct values of
non-negative integers, as np.unique gives them, without numpy's functions.

np.median, np.percentile and np.unique import numpy.ma on their first call
(`_median_nancheck`, `np.ma.isMaskedArray`, `np.ma.is_masked`): 30-60 ms, most of it the
import's docstrings built with `inspect`, holding the GIL. In a run that landed on the tracking
thread's first frame (GICP's noise level, the reprojection's) and again in the results'
statistics. These use np.partition and np.bincount and give numpy's numbers to the bit
(tested): the median of any real values (the middle pair's mean in their type), the linear
percentile of float64 values (others are taken as float64; numpy interpolates float32 in
float32), NaN when a value is NaN, np.unique's values of non-negative integers.
"""
from __future__ import annotations

import numpy as np


def median(values) -> float:
    """np.median of the values (all of them, flattened), as a float."""
    data = _data(values)
    if not data.size:
        return float('nan')  # np.median's value (which also warns: "Mean of empty slice")
    half = data.size // 2
    part = np.partition(data, (max(half - 1, 0), half, data.size - 1))
    if np.isnan(part[-1]):
        return float('nan')
    # the middle one or two by np.mean, as np.median takes them (its sum turns -0.0 into 0.0)
    return float(np.mean(part[half:half + 1] if data.size % 2 else part[half - 1:half + 1]))


def percentile(values, q: float) -> float:
    """np.percentile of the values as float64 with its default, linear interpolation, as a
    float."""
    if not 0 <= q <= 100:
        raise ValueError('Percentiles must be in the range [0, 100]')  # numpy's words
    data = np.asarray(values, dtype=np.float64).ravel()
    if not data.size:
        raise IndexError('percentile of an empty array')  # as np.percentile raises
    position = (data.size - 1) * np.true_divide(q, 100)
    below = int(np.floor(position))
    above = min(below + 1, data.size - 1)
    part = np.partition(data, (below, above, data.size - 1))
    if np.isnan(part[-1]):
        return float('nan')
    low, high = part[below], part[above]
    fraction = position - below
    step = high - low
    # numpy's _lerp: from the nearer end, so that the result stays within [low, high]
    return float(high - step * (1 - fraction) if fraction >= 0.5 else low + step * fraction)


def distinct(ids: np.ndarray) -> np.ndarray:
    """The distinct values of non-negative integers (ids, sizes), ascending: np.unique's."""
    return np.flatnonzero(np.bincount(ids)) if len(ids) else np.zeros(0, dtype=np.intp)


def _data(values) -> np.ndarray:
    data = np.asarray(values).ravel()
    return data if data.dtype.kind == 'f' else data.astype(np.float64)

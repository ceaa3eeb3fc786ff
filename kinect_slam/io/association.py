"""Timestamp association of two streams (colour and depth images, estimate and ground truth),
as the TUM RGB-D benchmark's associate.py does it."""
from __future__ import annotations

import numpy as np

from kinect_slam.errors import ConfigError


def associate(stamps_a: np.ndarray, stamps_b: np.ndarray, max_diff: float = 0.02,
              offset: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Greedy one-to-one stamp association (TUM associate.py).

    Candidates are all pairs with |a - (b + offset)| < max_diff. They are taken in increasing
    order of that difference (ties by a, then b) and a pair is kept when neither stamp is used
    yet. Returns index arrays (idx_a, idx_b) into the inputs, ordered by stamps_a.
    """
    if not (np.isfinite(max_diff) and max_diff > 0 and np.isfinite(offset)):
        raise ConfigError(f'association window must be a finite number of seconds > 0 (and the '
                          f'offset finite), got {max_diff} (offset {offset})')
    a = np.asarray(stamps_a, dtype=np.float64).reshape(-1)
    b_raw = np.asarray(stamps_b, dtype=np.float64).reshape(-1)
    b = b_raw + offset
    order_b = np.argsort(b, kind='stable')
    b_sorted = b[order_b]
    # A slightly wider window, then the strict test below, so that the candidates are exactly
    # those of TUM's float expression.
    window = max_diff + 1e-6
    lo = np.searchsorted(b_sorted, a - window, side='left')
    hi = np.searchsorted(b_sorted, a + window, side='right')
    counts = hi - lo
    cand_a = np.repeat(np.arange(len(a)), counts)
    run_start = np.cumsum(counts) - counts
    cand_b = order_b[np.arange(counts.sum()) - np.repeat(run_start - lo, counts)]
    diff = np.abs(a[cand_a] - b[cand_b])
    within = diff < max_diff
    cand_a, cand_b, diff = cand_a[within], cand_b[within], diff[within]
    order = np.lexsort((b_raw[cand_b], a[cand_a], diff))
    used_a, used_b, pairs = set(), set(), []
    for i, j in zip(cand_a[order].tolist(), cand_b[order].tolist()):
        if i not in used_a and j not in used_b:
            used_a.add(i)
            used_b.add(j)
            pairs.append((i, j))
    idx = np.array(pairs, dtype=np.int64).reshape(-1, 2)
    idx = idx[np.argsort(a[idx[:, 0]], kind='stable')]
    return idx[:, 0], idx[:, 1]

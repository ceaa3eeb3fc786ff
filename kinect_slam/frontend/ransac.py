"""3D-3D RANSAC with a closed-form rigid fit (Umeyama's SVD or Horn's quaternion method).

All fits are batched: a RANSAC round fits and scores many minimal samples at once, in the
native helper (ransac_native) where it is built, otherwise with numpy.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kinect_slam.config import RansacConfig
from kinect_slam.frontend import ransac_native
from kinect_slam.geometry import make_pose


def kinect_depth_sigma(z: np.ndarray) -> np.ndarray:
    """Axial depth noise of a Kinect-class sensor, metres (Nguyen et al. 2012)."""
    return 0.0012 + 0.0019 * (np.asarray(z) - 0.4) ** 2


def _centred(source: np.ndarray, target: np.ndarray, weights: np.ndarray | None):
    """Weighted centroids and the 3x3 cross-covariance sum w (t - mu_t)(s - mu_s)^T, batched."""
    if weights is None:
        weights = np.ones(source.shape[:-1])
    w = weights / weights.sum(axis=-1, keepdims=True)
    # matrix products, not einsum: a three-operand einsum took half of RANSAC's time
    mu_s = (w[..., None, :] @ source)[..., 0, :]
    mu_t = (w[..., None, :] @ target)[..., 0, :]
    H = (np.swapaxes((target - mu_t[..., None, :]) * w[..., None], -1, -2)
         @ (source - mu_s[..., None, :]))
    return mu_s, mu_t, H


def fit_umeyama(source: np.ndarray, target: np.ndarray, weights: np.ndarray | None = None):
    """(R, t) minimizing sum w ||R s + t - t'||^2 by SVD (Umeyama 1991). Batched over leading axes.

    source, target: (..., N, 3). Returns R (..., 3, 3), t (..., 3).
    """
    mu_s, mu_t, H = _centred(source, target, weights)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(U @ Vt))
    D = np.zeros(H.shape)
    D[..., 0, 0] = 1.0
    D[..., 1, 1] = 1.0
    D[..., 2, 2] = d
    R = U @ D @ Vt
    t = mu_t - (R @ mu_s[..., None])[..., 0]
    return R, t


def fit_horn(source: np.ndarray, target: np.ndarray, weights: np.ndarray | None = None):
    """(R, t) by Horn's closed-form quaternion method (Horn 1987). Batched over leading axes.

    The rotation is the unit quaternion maximizing q^T N q: the top eigenvector of the
    symmetric 4x4 matrix N built from the cross-covariance S = sum (s - mu_s)(t - mu_t)^T.
    """
    mu_s, mu_t, H = _centred(source, target, weights)
    S = np.swapaxes(H, -1, -2)  # S_ij = sum s_i t_j
    Sxx, Sxy, Sxz = S[..., 0, 0], S[..., 0, 1], S[..., 0, 2]
    Syx, Syy, Syz = S[..., 1, 0], S[..., 1, 1], S[..., 1, 2]
    Szx, Szy, Szz = S[..., 2, 0], S[..., 2, 1], S[..., 2, 2]
    N = np.stack([
        np.stack([Sxx + Syy + Szz, Syz - Szy, Szx - Sxz, Sxy - Syx], -1),
        np.stack([Syz - Szy, Sxx - Syy - Szz, Sxy + Syx, Szx + Sxz], -1),
        np.stack([Szx - Sxz, Sxy + Syx, -Sxx + Syy - Szz, Syz + Szy], -1),
        np.stack([Sxy - Syx, Szx + Sxz, Syz + Szy, -Sxx - Syy + Szz], -1),
    ], -2)
    _, vectors = np.linalg.eigh(N)
    w, x, y, z = np.moveaxis(vectors[..., :, -1], -1, 0)
    R = np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], -2)
    t = mu_t - (R @ mu_s[..., None])[..., 0]
    return R, t


FITS = {'umeyama': fit_umeyama, 'horn': fit_horn}


def hypothesis_inliers(source: np.ndarray, target: np.ndarray, threshold_sq: np.ndarray,
                       samples: np.ndarray, fit=fit_umeyama) -> np.ndarray:
    """m x n: which of the n matches the rigid fit of each of the m samples (rows of three
    match indices) moves within threshold_sq of its target (numpy; ransac_native counts
    them)."""
    R, t = fit(source[samples], target[samples])
    moved = source @ np.swapaxes(R, -1, -2) + t[:, None, :]  # every hypothesis
    return ((moved - target) ** 2).sum(-1) < threshold_sq


@dataclass
class RansacResult:
    """T_target_source maps source points onto target points; inliers is a boolean mask."""

    T_target_source: np.ndarray
    inliers: np.ndarray
    iterations: int

    @property
    def num_inliers(self) -> int:
        return int(self.inliers.sum())


class RigidRansac:
    """Robust rigid transform between matched 3D points."""

    batch = 64

    def __init__(self, config: RansacConfig):
        self.config = config
        self.fit = FITS[config.method]
        self.rng = np.random.default_rng(config.seed)
        self.native = ransac_native.helper()  # None: the rounds are scored with numpy

    def thresholds(self, source: np.ndarray, target: np.ndarray) -> np.ndarray:
        """Per-match inlier distance (m): the base threshold plus 3 sigma of depth noise."""
        z = np.maximum(source[:, 2], target[:, 2])
        return self.config.inlier_threshold_m + 3.0 * kinect_depth_sigma(z)

    def estimate(self, source: np.ndarray, target: np.ndarray) -> RansacResult | None:
        """Best T_target_source, refit on all inliers; None with fewer than 3 matches."""
        n = len(source)
        if n < 3:
            return None
        threshold_sq = self.thresholds(source, target) ** 2
        best_inliers = np.zeros(n, dtype=bool)
        best_count = 0
        needed = self.config.max_iterations
        done = 0
        while done < min(needed, self.config.max_iterations):
            samples = self._samples(n, self.batch)
            if self.native is not None:  # counts only; the best sample is fitted again below
                counts, inliers = self.native.counts(source, target, threshold_sq, samples), None
            else:
                inliers = hypothesis_inliers(source, target, threshold_sq, samples, self.fit)
                counts = inliers.sum(1)
            k = int(np.argmax(counts))
            if counts[k] > best_count:
                best = (inliers[k] if inliers is not None else  # else numpy's, of the one
                        hypothesis_inliers(source, target, threshold_sq, samples[k:k + 1],
                                           self.fit)[0])
                count = int(best.sum())
                if count > best_count:  # (numpy's count may be one lower: rounding)
                    best_count, best_inliers = count, best
                    needed = self._iterations_needed(best_count / n)
            done += self.batch
        if best_count < 3:
            return None
        # refit on all inliers, then re-score once more with the refined transform
        for _ in range(2):
            R, t = self.fit(source[best_inliers], target[best_inliers])
            residual_sq = ((source @ R.T + t - target) ** 2).sum(-1)
            refined = residual_sq < threshold_sq
            if refined.sum() < 3:
                break
            best_inliers = refined
        return RansacResult(make_pose(R, t), best_inliers, done)

    def _samples(self, n: int, count: int) -> np.ndarray:
        """count x 3 distinct random indices."""
        samples = np.empty((count, 3), dtype=int)
        samples[:, 0] = self.rng.integers(0, n, count)
        samples[:, 1] = (samples[:, 0] + self.rng.integers(1, n, count)) % n
        third = self.rng.integers(0, n - 2, count) if n > 3 else np.zeros(count, dtype=int)
        # map onto the n - 2 indices different from the first two
        low = np.minimum(samples[:, 0], samples[:, 1])
        high = np.maximum(samples[:, 0], samples[:, 1])
        third = third + (third >= low)
        third = third + (third >= high)
        samples[:, 2] = third if n > 3 else 3 - samples[:, 0] - samples[:, 1]
        return samples

    def _iterations_needed(self, inlier_ratio: float) -> int:
        """Iterations for `confidence` of drawing one all-inlier sample."""
        good = inlier_ratio ** 3
        if good >= 1.0:
            return self.batch
        if good <= 0.0:
            return self.config.max_iterations
        return int(np.ceil(np.log(1 - self.config.confidence) / np.log(1 - good)))

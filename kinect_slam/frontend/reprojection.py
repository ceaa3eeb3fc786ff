"""Motion-only refinement of a relative pose on symmetric reprojection error (for a rolling
shutter's source image with its angular velocity too: refine_pose_rolling).

Kinect depth is far noisier along the ray (1-3 cm at 2-4 m) than a keypoint is across it (about
a pixel), so after RANSAC the pose is refined on pixel residuals in both images instead of on
3D distances:
    r_target = pi(A T p_source) - uv_target,   r_source = pi(T^-1 p_target) - uv_source,
with Huber weights, by Gauss-Newton under the left perturbation T <- [exp(phi) | rho] T. A is
the identity when a target point is seen in the target camera; a local map's points are
expressed in its reference keyframe but observed in their own keyframes, A = T_view_target.

The Gauss-Newton loop is computed by the native helper (refine_native, _refine_native.cpp) when
it is built, else by numpy (_gauss_newton); the two agree to rounding (a test holds them
together).
"""
from __future__ import annotations

import numpy as np

from kinect_slam.frontend import refine_native
from kinect_slam.geometry import exp_so3, make_pose
from kinect_slam.stats import median

# Median of chi^2 with 2 degrees of freedom: a pixel residual's whitened squared norm.
CHI2_2_MEDIAN = 1.3863
# Gauss-Newton stops when its step (radians and metres) is below this: 10 um and 0.6 mdeg; on
# teddy and fr1/rpy the ATE moved by < 0.1 um against 1e-8, with about 4 instead of 7 iterations
CONVERGED_STEP = 1e-5
# (rho, phi) -> (phi, rho): the informations returned put the rotation first, as open3d's do
ROTATION_FIRST = [3, 4, 5, 0, 1, 2]


def _projection_jacobian(q: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Nx2x3 derivative of the pinhole projection at camera points q."""
    fx, fy = K[0, 0], K[1, 1]
    x, y, z = q[:, 0], q[:, 1], q[:, 2]
    J = np.zeros((len(q), 2, 3))
    J[:, 0, 0] = fx / z
    J[:, 0, 2] = -fx * x / z ** 2
    J[:, 1, 1] = fy / z
    J[:, 1, 2] = -fy * y / z ** 2
    return J


def _project(q: np.ndarray, K: np.ndarray) -> np.ndarray:
    return np.stack([K[0, 0] * q[:, 0] / q[:, 2] + K[0, 2],
                     K[1, 1] * q[:, 1] / q[:, 2] + K[1, 2]], 1)


def _skew_batch(v: np.ndarray) -> np.ndarray:
    S = np.zeros((len(v), 3, 3))
    S[:, 0, 1], S[:, 0, 2] = -v[:, 2], v[:, 1]
    S[:, 1, 0], S[:, 1, 2] = v[:, 2], -v[:, 0]
    S[:, 2, 0], S[:, 2, 1] = -v[:, 1], v[:, 0]
    return S


def refine_pose(T_target_source: np.ndarray, points_source: np.ndarray, uv_source: np.ndarray,
                points_target: np.ndarray, uv_target: np.ndarray, K: np.ndarray,
                pixel_sigma: float = 1.0, iterations: int = 10, huber_px: float = 2.0,
                symmetric: bool = True, scale_source: np.ndarray | None = None,
                scale_target: np.ndarray | None = None,
                T_view_target: np.ndarray | None = None,
                variance_factor: bool = False, min_variance_factor: float = 1.0,
                native: bool = True):
    """Refined T_target_source and its 6x6 information (rx, ry, rz, tx, ty, tz; left perturbation).

    points_*: Nx3 metres in each camera's optical frame; uv_*: Nx2 pixels of the same features.
    With symmetric=False only the target-image residuals are used (PnP on source points).
    scale_*: per-feature detection scale (pyramid level); a residual's sigma is
    pixel_sigma * scale, as keypoints found on coarse levels are placed less precisely.
    T_view_target: Nx4x4, where uv_target is seen from (default: the target camera).
    variance_factor: divide the information by the a-posteriori variance of unit weight (the
    median whitened residual against the model's; at least min_variance_factor), so that it
    follows the noise the images actually have (blur, rolling shutter) instead of the model's.
    native: the native helper computes it when it is built (False: numpy).
    """
    ones = np.ones(len(uv_source))
    scale_source = ones if scale_source is None else scale_source
    scale_target = ones if scale_target is None else scale_target
    helper = refine_native.helper() if native else None
    if helper is not None:
        T, H, sigma0_sq = helper.refine(T_target_source, points_source, uv_source, points_target,
                                        uv_target, K, pixel_sigma, iterations, huber_px,
                                        symmetric, scale_source, scale_target, T_view_target,
                                        CONVERGED_STEP)
    else:
        T, H, sigma0_sq, _ = _gauss_newton(T_target_source, points_source, uv_source,
                                           points_target, uv_target, K, pixel_sigma, iterations,
                                           huber_px, symmetric, scale_source, scale_target,
                                           T_view_target)
    if variance_factor:
        H = H / max(sigma0_sq, min_variance_factor)
    return T, H[np.ix_(ROTATION_FIRST, ROTATION_FIRST)]


def _gauss_newton(T_target_source, points_source, uv_source, points_target, uv_target, K,
                  pixel_sigma, iterations, huber_px, symmetric, scale_source, scale_target,
                  T_view_target, times_source=None, omega=None, omega_information=0.0):
    """refine_pose's loop in numpy: (T, H in (rho, phi) order, variance of unit weight, None).

    With times_source (refine_pose_rolling; symmetric) the source's angular velocity is a
    parameter too, from omega with that prior: (T, H 9x9 in (rho, phi, omega) order, variance,
    omega)."""
    if T_view_target is not None:
        R_view, t_view = T_view_target[:, :3, :3], T_view_target[:, :3, 3]
    rolling = times_source is not None
    P = 9 if rolling else 6
    if rolling:
        times = np.asarray(times_source, dtype=np.float64)
        prior = np.asarray(omega, dtype=np.float64)
        w = prior.copy()
    T = T_target_source.copy()
    weight_scale = 1.0 / pixel_sigma ** 2
    H = np.zeros((P, P))
    sigma0_sq = 1.0
    for _ in range(iterations):
        R, t = T[:3, :3], T[:3, 3]
        blocks_J, blocks_r, blocks_s = [], [], []
        source = points_source
        if rolling:  # the source points at the reference time: p_s + t (omega x p_s)
            source = points_source + times[:, None] * np.cross(w, points_source)
        p = source @ R.T + t  # source points in the target frame
        # d p / d (rho, phi) = [I, -[p]x]; d p / d omega = R (-t [p_s]x)
        columns = [np.broadcast_to(np.eye(3), (len(p), 3, 3)), -_skew_batch(p)]
        if rolling:
            columns.append(R @ (-times[:, None, None] * _skew_batch(points_source)))
        dp = np.concatenate(columns, 2)
        if T_view_target is None:
            q = p
        else:  # seen from its own view: q = R_view p + t_view, dq = R_view dp
            q = np.einsum('nij,nj->ni', R_view, p) + t_view
            dp = R_view @ dp
        ok = q[:, 2] > 0.05
        blocks_J.append(_projection_jacobian(q[ok], K) @ dp[ok])
        blocks_r.append(_project(q[ok], K) - uv_target[ok])
        blocks_s.append(scale_target[ok])
        if symmetric:
            q2 = (points_target - t) @ R  # R^T (p - t): target points seen from the source camera
            m = q2
            if rolling:  # seen at the row's time, turned back: m - t (omega x m)
                q2 = m - times[:, None] * np.cross(w, m)
            ok2 = q2[:, 2] > 0.05
            # d q2 / d (rho, phi) = [-R^T, R^T [p]x]; d q2 / d omega = t [m]x
            RT = R.T
            columns = [np.broadcast_to(-RT, (ok2.sum(), 3, 3)),
                       RT @ _skew_batch(points_target[ok2])]
            if rolling:
                columns.append(times[ok2, None, None] * _skew_batch(m[ok2]))
            dq2 = np.concatenate(columns, 2)
            blocks_J.append(_projection_jacobian(q2[ok2], K) @ dq2)
            blocks_r.append(_project(q2[ok2], K) - uv_source[ok2])
            blocks_s.append(scale_source[ok2])
        J = np.concatenate(blocks_J)  # N x 2 x P
        r = np.concatenate(blocks_r)  # N x 2
        if len(r) < P:
            break
        level = np.concatenate(blocks_s)
        norm = np.linalg.norm(r, axis=1) / level
        weights = weight_scale / level ** 2 * np.where(norm <= huber_px, 1.0,
                                                       huber_px / np.maximum(norm, 1e-12))
        J_rows = J.reshape(-1, P)  # two rows per residual, both with the residual's weight
        J_weighted = J_rows * np.repeat(weights, 2)[:, None]
        H = J_rows.T @ J_weighted
        g = J_weighted.T @ r.reshape(-1)
        sigma0_sq = median((norm / pixel_sigma) ** 2) / CHI2_2_MEDIAN
        if rolling:  # the prior on omega
            H[6:, 6:] += omega_information * np.eye(3)
            g[6:] += omega_information * (w - prior)
        try:
            delta = -np.linalg.solve(H, g)
        except np.linalg.LinAlgError:
            break
        T = make_pose(exp_so3(delta[3:6]), delta[:3]) @ T
        if rolling:
            w = w + delta[6:]
        if np.linalg.norm(delta[:6]) < CONVERGED_STEP:
            break
    return T, H, sigma0_sq, (w if rolling else None)


def refine_matches(T_target_source: np.ndarray, source, target, matches: np.ndarray,
                   K: np.ndarray, pixel_sigma: float = 1.0, iterations: int = 10, **options):
    """refine_pose on matched Features: matches is Mx2 (source index, target index), the
    RANSAC inliers; each residual is weighted by its keypoint's pyramid level. options: those
    of refine_pose (variance_factor, min_variance_factor)."""
    s, t = matches[:, 0], matches[:, 1]
    return refine_pose(T_target_source, source.points_cam[s], source.uv[s], target.points_cam[t],
                       target.uv[t], K, pixel_sigma, iterations,
                       scale_source=source.level_scale[s], scale_target=target.level_scale[t],
                       **options)


def refine_pose_rolling(T_target_source: np.ndarray, omega: np.ndarray, omega_information: float,
                        points_source: np.ndarray, uv_source: np.ndarray,
                        times_source: np.ndarray, points_target: np.ndarray,
                        uv_target: np.ndarray, K: np.ndarray, pixel_sigma: float = 1.0,
                        iterations: int = 10, huber_px: float = 2.0,
                        scale_source: np.ndarray | None = None,
                        scale_target: np.ndarray | None = None,
                        T_view_target: np.ndarray | None = None, native: bool = True):
    """refine_pose (symmetric) for a source image from a rolling shutter, with the source
    camera's angular velocity estimated too: (T, 6x6 pose information with the velocity
    marginalised, omega rad/s).

    The source's points and pixels are as measured, each row at its own time: times_source (N,
    s from the reference time, geometry.row_times). Its points are taken to the reference time
    with omega before they are moved into the target, and the target's points are seen from the
    source camera turned by omega for their row's time. The target's points and pixels are of a
    reference time already (a deskewed keyframe). omega starts from the given one, a prior with
    omega_information (per (rad/s)^2 on each axis, in the units of the pixel residuals' weights).
    The skew this models moves the edge rows by a pixel at 8 deg/s (30 ms readout, f 525): on
    synthetic frames 300 matches give omega within 1 deg/s (test_registration), where a
    frame's step from the last one is off by about 10.
    The native helper computes it when it is built (native=False: numpy), the same to rounding.
    Raises np.linalg.LinAlgError when no step could be taken (too few residuals).
    """
    ones = np.ones(len(uv_source))
    scale_source = ones if scale_source is None else scale_source
    scale_target = ones if scale_target is None else scale_target
    helper = refine_native.helper() if native else None
    if helper is not None:
        T, H, _, w = helper.refine(T_target_source, points_source, uv_source, points_target,
                                   uv_target, K, pixel_sigma, iterations, huber_px, True,
                                   scale_source, scale_target, T_view_target, CONVERGED_STEP,
                                   times_source, omega, omega_information)
    else:
        T, H, _, w = _gauss_newton(T_target_source, points_source, uv_source, points_target,
                                   uv_target, K, pixel_sigma, iterations, huber_px, True,
                                   scale_source, scale_target, T_view_target, times_source,
                                   omega, omega_information)
    # the pose's information with omega marginalised (Schur complement), rotation first
    pose = H[:6, :6] - H[:6, 6:] @ np.linalg.solve(H[6:, 6:], H[6:, :6])
    return T, pose[np.ix_(ROTATION_FIRST, ROTATION_FIRST)], w

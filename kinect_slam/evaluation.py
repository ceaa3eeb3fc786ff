"""Trajectory accuracy as the TUM RGB-D benchmark measures it.

Follows the benchmark's associate.py, evaluate_ate.py and evaluate_rpe.py (Sturm et al.,
"A Benchmark for the Evaluation of RGB-D SLAM Systems", IROS 2012). Ground truth poses are
T_gt_cam in the motion-capture world; estimates are T_est_cam in the SLAM map (identity at the
first frame). ATE aligns the two worlds first; RPE compares relative motions and needs no
alignment.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kinect_slam.errors import DataError
from kinect_slam.geometry import interpolate_pose, invert, make_pose, rotation_angle
from kinect_slam.io.association import associate
from kinect_slam.io.trajectory import read_tum_trajectory
from kinect_slam.native import display
from kinect_slam.stats import median
from kinect_slam.types import Trajectory

log = logging.getLogger(__name__)


@dataclass
class AteResult:
    """Absolute trajectory error; lengths in metres.

    T_gt_est: 4x4 rigid alignment from the estimate's world into the ground truth's, applied
    after scaling the estimate's positions by `scale` (1 unless aligned with scale).
    stamps: estimate stamps of the associated pairs; errors: position error of each pair.
    """

    rmse: float
    mean: float
    median: float
    std: float
    min: float
    max: float
    pairs: int
    T_gt_est: np.ndarray
    scale: float
    stamps: np.ndarray
    errors: np.ndarray


@dataclass
class RpeResult:
    """Relative pose error over `delta` (`delta_unit` 's' seconds or 'f' frames).

    Translation in metres per delta, rotation in degrees per delta. stamps_i, stamps_j:
    estimate stamps of each pair; trans_errors, rot_errors_deg: the error of each pair.
    """

    trans_rmse: float
    trans_mean: float
    trans_median: float
    trans_max: float
    rot_rmse_deg: float
    rot_mean_deg: float
    pairs: int
    delta: float
    delta_unit: str
    stamps_i: np.ndarray
    stamps_j: np.ndarray
    trans_errors: np.ndarray
    rot_errors_deg: np.ndarray


def align_umeyama(model_points: np.ndarray, data_points: np.ndarray,
                  with_scale: bool = False) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares (R, t, s) with data_i ~ s R model_i + t (Umeyama, PAMI 1991).

    With means mu_m, mu_d, variance sigma2 = mean |m_i - mu_m|^2 and covariance
    C = mean (d_i - mu_d)(m_i - mu_m)^T = U D V^T, S = diag(1, 1, sign(det U det V)):
    R = U S V^T, s = tr(D S) / sigma2 (1 without scale), t = mu_d - s R mu_m.
    For ATE the model is the estimate and the data the ground truth, so this is T_gt_est.
    model_points, data_points: Nx3 corresponding points.
    """
    model = np.asarray(model_points, dtype=np.float64).reshape(-1, 3)
    data = np.asarray(data_points, dtype=np.float64).reshape(-1, 3)
    if len(model) != len(data) or len(model) == 0:
        raise ValueError(f'align_umeyama: need equal non-zero point counts, got '
                         f'{len(model)} and {len(data)}')
    with np.errstate(over='ignore', invalid='ignore'):  # checked below instead
        mu_m, mu_d = model.mean(axis=0), data.mean(axis=0)
        model_c, data_c = model - mu_m, data - mu_d
        covariance = data_c.T @ model_c / len(model)
    if not np.all(np.isfinite(covariance)):  # LAPACK's SVD may never return on inf or NaN
        raise DataError('alignment: positions too large to align (their products overflow)')
    U, D, Vt = np.linalg.svd(covariance)
    S = np.diag([1.0, 1.0, -1.0 if np.linalg.det(U) * np.linalg.det(Vt) < 0 else 1.0])
    R = U @ S @ Vt
    scale = 1.0
    if with_scale:
        sigma2 = np.mean(np.sum(model_c ** 2, axis=1))
        if sigma2 <= 0:
            raise DataError('scale alignment: all estimate positions are identical')
        scale = float(np.trace(np.diag(D) @ S) / sigma2)
    return R, mu_d - scale * R @ mu_m, scale


def transform_trajectory(trajectory: Trajectory, T_b_a: np.ndarray,
                         scale: float = 1.0) -> Trajectory:
    """Poses T_a_cam re-expressed in frame b: R_b_cam = R R_a_cam, t_b_cam = s R t_a_cam + t."""
    poses = np.einsum('ij,njk->nik', T_b_a, trajectory.poses)
    poses[:, :3, 3] = scale * trajectory.positions @ T_b_a[:3, :3].T + T_b_a[:3, 3]
    return Trajectory(trajectory.stamps.copy(), poses)


def time_range(trajectory: Trajectory) -> str:
    """'[first, last] s (N poses)' for messages."""
    if len(trajectory) == 0:
        return 'no poses'
    return (f'[{trajectory.stamps.min():.3f}, {trajectory.stamps.max():.3f}] s '
            f'({len(trajectory)} poses)')


def associate_trajectories(groundtruth: Trajectory, estimate: Trajectory,
                           max_diff: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """associate() on the two trajectories' stamps; DataError when fewer than 2 pairs."""
    idx_gt, idx_est = associate(groundtruth.stamps, estimate.stamps, max_diff)
    if len(idx_gt) < 2:
        overlap = (len(groundtruth) and len(estimate)
                   and groundtruth.stamps.min() <= estimate.stamps.max() + max_diff
                   and estimate.stamps.min() <= groundtruth.stamps.max() + max_diff)
        reason = (f'only {len(idx_gt)} pose pairs within {max_diff} s' if overlap
                  else 'no time overlap')
        raise DataError(f'{reason} between ground truth {time_range(groundtruth)} and estimate '
                        f'{time_range(estimate)}; need at least 2 pairs')
    return idx_gt, idx_est


def _stats(errors: np.ndarray) -> dict:
    return dict(rmse=float(np.sqrt(np.mean(errors ** 2))), mean=float(np.mean(errors)),
                median=median(errors), std=float(np.std(errors)),
                min=float(np.min(errors)), max=float(np.max(errors)))


def ate(groundtruth: Trajectory, estimate: Trajectory, max_diff: float = 0.02,
        align: bool = True, with_scale: bool = False) -> AteResult:
    """Absolute trajectory error (TUM evaluate_ate.py): e_i = |p_gt,i - (s R p_est,i + t)|.

    Poses are paired by associate(); (R, t, s) = align_umeyama(p_est, p_gt, with_scale), or the
    identity with align=False. Only positions enter, as in the benchmark.
    """
    idx_gt, idx_est = associate_trajectories(groundtruth, estimate, max_diff)
    p_gt, p_est = groundtruth.positions[idx_gt], estimate.positions[idx_est]
    if align:
        R, t, scale = align_umeyama(p_est, p_gt, with_scale)
    else:
        R, t, scale = np.eye(3), np.zeros(3), 1.0
    errors = np.linalg.norm(p_gt - (scale * p_est @ R.T + t), axis=1)
    return AteResult(**_stats(errors), pairs=len(errors), T_gt_est=make_pose(R, t), scale=scale,
                     stamps=estimate.stamps[idx_est], errors=errors)


def aligned_estimate(groundtruth: Trajectory, estimate: Trajectory, max_diff: float = 0.02,
                     with_scale: bool = False) -> Trajectory:
    """The estimate in the ground truth's world: T_gt_est (and scale) of ate() applied."""
    result = ate(groundtruth, estimate, max_diff, align=True, with_scale=with_scale)
    return transform_trajectory(estimate, result.T_gt_est, result.scale)


def _nearest(sorted_values: np.ndarray, queries: np.ndarray) -> np.ndarray:
    """Index of the element of sorted_values (non-empty) nearest to each query, earlier on ties."""
    if len(sorted_values) == 1:
        return np.zeros(len(queries), dtype=np.int64)
    right = np.clip(np.searchsorted(sorted_values, queries), 1, len(sorted_values) - 1)
    left = right - 1
    take_right = np.abs(sorted_values[right] - queries) < np.abs(queries - sorted_values[left])
    return np.where(take_right, right, left)


def _relative(T_a: np.ndarray, T_b: np.ndarray) -> np.ndarray:
    """Batched T_a^-1 T_b for rigid Nx4x4 transforms."""
    Rt = np.transpose(T_a[:, :3, :3], (0, 2, 1))
    out = np.zeros_like(T_b)
    out[:, :3, :3] = Rt @ T_b[:, :3, :3]
    out[:, :3, 3] = np.einsum('nij,nj->ni', Rt, T_b[:, :3, 3] - T_a[:, :3, 3])
    out[:, 3, 3] = 1.0
    return out


def _rotation_angles(R: np.ndarray) -> np.ndarray:
    """Angles (radians) of Nx3x3 rotations, atan2(|vee(R - R^T)| / 2, (tr R - 1) / 2)."""
    axis = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], 1)
    return np.arctan2(np.linalg.norm(axis, axis=1) / 2, (np.trace(R, axis1=1, axis2=2) - 1) / 2)


def rpe(groundtruth: Trajectory, estimate: Trajectory, delta: float = 1.0,
        delta_unit: str = 's', max_diff: float = 0.02) -> RpeResult:
    """Relative pose error over a fixed delta (TUM evaluate_rpe.py --fixed_delta, all pairs).

    For every estimate pose i, j is the pose whose stamp ('s') or index ('f') is nearest to that
    of i plus delta; pairs whose target lies more than half a median step past the last pose are
    dropped. Q_i, Q_j are the ground truth poses nearest in time (within max_diff), P_i, P_j the
    estimates, and E = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j). Translational error |t(E)| (metres per
    delta), rotational error angle(R(E)) (degrees per delta).
    """
    if delta_unit not in ('s', 'f'):
        raise ValueError(f"rpe: delta_unit must be 's' or 'f', got {delta_unit!r}")
    gt_order, est_order = np.argsort(groundtruth.stamps), np.argsort(estimate.stamps)
    gt_stamps, gt_poses = groundtruth.stamps[gt_order], groundtruth.poses[gt_order]
    est_stamps, est_poses = estimate.stamps[est_order], estimate.poses[est_order]
    if len(gt_stamps) == 0 or len(est_stamps) < 2:
        raise DataError(f'RPE needs poses: ground truth {time_range(groundtruth)}, estimate '
                        f'{time_range(estimate)}')
    index = est_stamps if delta_unit == 's' else np.arange(len(est_stamps), dtype=np.float64)
    target = index + delta
    i = np.arange(len(index))
    j = _nearest(index, target)
    keep = (j > i) & (target <= index[-1] + 0.5 * median(np.diff(index)))
    gt_of = _nearest(gt_stamps, est_stamps)
    synced = np.abs(gt_stamps[gt_of] - est_stamps) < max_diff
    keep &= synced[i] & synced[j]
    i, j = i[keep], j[keep]
    if len(i) == 0:
        raise DataError(f'RPE: no pose pairs {delta} {delta_unit} apart with ground truth within '
                        f'{max_diff} s; ground truth {time_range(groundtruth)}, estimate '
                        f'{time_range(estimate)}')
    E = _relative(_relative(gt_poses[gt_of[i]], gt_poses[gt_of[j]]),
                  _relative(est_poses[i], est_poses[j]))
    trans = np.linalg.norm(E[:, :3, 3], axis=1)
    rot = np.degrees(_rotation_angles(E[:, :3, :3]))
    t_stats, r_stats = _stats(trans), _stats(rot)
    return RpeResult(trans_rmse=t_stats['rmse'], trans_mean=t_stats['mean'],
                     trans_median=t_stats['median'], trans_max=t_stats['max'],
                     rot_rmse_deg=r_stats['rmse'], rot_mean_deg=r_stats['mean'], pairs=len(i),
                     delta=float(delta), delta_unit=delta_unit, stamps_i=est_stamps[i],
                     stamps_j=est_stamps[j], trans_errors=trans, rot_errors_deg=rot)


def poses_at(trajectory: Trajectory, stamps: np.ndarray, max_gap: float = 0.05
             ) -> tuple[np.ndarray, np.ndarray]:
    """(Nx4x4 poses, N bool valid): `trajectory` interpolated at `stamps` (linear in position,
    geodesic in rotation) between its two poses around each stamp, when those are at most
    max_gap seconds apart (motion capture at 100 Hz: 0.01 s)."""
    order = np.argsort(trajectory.stamps)
    times, poses = trajectory.stamps[order], trajectory.poses[order]
    stamps = np.asarray(stamps, dtype=np.float64)
    after = np.searchsorted(times, stamps)
    valid = (after > 0) & (after < len(times))
    out = np.tile(np.eye(4), (len(stamps), 1, 1))
    for i in np.nonzero(valid)[0]:
        a, b = after[i] - 1, after[i]
        if times[b] - times[a] > max_gap:
            valid[i] = False
            continue
        fraction = (stamps[i] - times[a]) / (times[b] - times[a])
        out[i] = interpolate_pose(poses[a], poses[b], fraction)
    return out, valid


def step_errors(groundtruth: Trajectory, estimate: Trajectory, max_gap: float = 0.05,
                frames: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(translation m, rotation deg) error of each frame-to-frame motion of `estimate` against
    the ground truth interpolated at the same stamps; NaN where the ground truth has no pose.

    frames: indices into `estimate` (increasing); the motions are then those from each of
    them to the next (default: every frame).
    """
    truth, valid = poses_at(groundtruth, estimate.stamps, max_gap)
    frames = np.arange(len(estimate)) if frames is None else np.asarray(frames, dtype=int)
    trans = np.full(max(len(frames) - 1, 0), np.nan)
    rot = trans.copy()
    for k, (a, b) in enumerate(zip(frames[:-1], frames[1:])):
        if valid[a] and valid[b]:
            E = (invert(invert(truth[a]) @ truth[b])
                 @ invert(estimate.poses[a]) @ estimate.poses[b])
            trans[k] = np.linalg.norm(E[:3, 3])
            rot[k] = np.degrees(rotation_angle(E))
    return trans, rot


def gross_steps(groundtruth: Trajectory, estimate: Trajectory, max_m: float = 0.03,
                max_deg: float = 3.0, trusted: np.ndarray | None = None) -> int:
    """Frame-to-frame motions wrong by more than max_m or max_deg (step_errors).

    trusted: N bool, the frames tracking vouched for (tracked, first, recovered); then only the
    motions from one trusted frame to the next count: what tracking accepted wrongly, not the
    frames it flagged weak or lost, nor the step back from them.
    """
    frames = None if trusted is None else np.flatnonzero(trusted)
    trans, rot = step_errors(groundtruth, estimate, frames=frames)
    return int(np.count_nonzero((trans > max_m) | (rot > max_deg)))


def evaluate(groundtruth: Trajectory, estimate: Trajectory, max_diff: float = 0.02) -> dict:
    """JSON-able summary: ATE (SE(3)-aligned, m), RPE over 1 s (m/s, deg/s) and the count of
    gross steps (frame-to-frame motions wrong by more than 3 cm or 3 degrees).

    RPE values are None, with a warning, when the estimate is too short for a 1 s interval.
    Raises DataError when fewer than 2 poses associate.
    """
    absolute = ate(groundtruth, estimate, max_diff)
    try:
        relative = rpe(groundtruth, estimate, 1.0, 's', max_diff)
    except DataError as error:
        log.warning('RPE not computed: %s', error)
        relative = None
    return {
        'ate_rmse_m': absolute.rmse,
        'ate_mean_m': absolute.mean,
        'ate_median_m': absolute.median,
        'ate_max_m': absolute.max,
        'rpe_trans_rmse_m_per_s': relative.trans_rmse if relative else None,
        'rpe_rot_rmse_deg_per_s': relative.rot_rmse_deg if relative else None,
        'pairs': absolute.pairs,
        'rpe_pairs': relative.pairs if relative else 0,
        'gross_steps': gross_steps(groundtruth, estimate),
    }


def evaluate_files(groundtruth: str | Path, estimate: str | Path, max_diff: float = 0.02) -> dict:
    """evaluate() of two TUM trajectory files (DataError names a file that cannot be read or
    holds no pose)."""
    trajectories = []
    for path in (groundtruth, estimate):
        trajectory = read_tum_trajectory(path)
        if not len(trajectory):
            raise DataError(f'{display(path)}: no poses (TUM lines: stamp tx ty tz qx qy qz qw)')
        trajectories.append(trajectory)
    return evaluate(*trajectories, max_diff)

"""SE(3) helpers on 4x4 float64 homogeneous matrices, quaternions and back-projection.

Quaternions are in TUM order (qx, qy, qz, qw), unit norm, qw >= 0 on output.
Poses are named by frames: T_a_b maps points in frame b into frame a.
"""
from __future__ import annotations

import numpy as np


def make_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4x4 transform from a 3x3 rotation and a 3-vector translation."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t, dtype=float).reshape(3)
    return T


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform, T^-1 = [R^T, -R^T t]."""
    R, t = T[:3, :3], T[:3, 3]
    Ti = np.eye(4)
    Ti[:3, :3] = R.T
    Ti[:3, 3] = -R.T @ t
    return Ti


def relative(T_world_a: np.ndarray, T_world_b: np.ndarray) -> np.ndarray:
    """T_a_b = T_world_a^-1 @ T_world_b."""
    return invert(T_world_a) @ T_world_b


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply T to Nx3 points."""
    return points @ T[:3, :3].T + T[:3, 3]


def rotation_angle(R: np.ndarray) -> float:
    """Angle of a rotation matrix, radians in [0, pi]."""
    cos = (np.trace(R[:3, :3]) - 1.0) / 2.0
    return float(np.arccos(np.clip(cos, -1.0, 1.0)))


def translation_norm(T: np.ndarray) -> float:
    return float(np.linalg.norm(T[:3, 3]))


def within(T: np.ndarray, max_m: float, max_deg: float) -> bool:
    """A motion (or the difference of two poses) of at most max_m metres and max_deg degrees."""
    return translation_norm(T) <= max_m and np.degrees(rotation_angle(T)) <= max_deg


def orthonormalize(R: np.ndarray) -> np.ndarray:
    """Nearest rotation matrix (SVD), to stop round-off from accumulating in chained poses."""
    U, _, Vt = np.linalg.svd(R)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def quat_to_rotation(q: np.ndarray) -> np.ndarray:
    """Rotation matrix from (qx, qy, qz, qw), or (..., 3, 3) from (..., 4); each quaternion is
    normalized first (scaled by its largest component before: the norm of components near 1e300
    would overflow to infinity and the rotation come out as the identity)."""
    q = np.asarray(q, dtype=float)
    q = q / np.abs(q).max(axis=-1, keepdims=True)
    x, y, z, w = np.moveaxis(q / np.linalg.norm(q, axis=-1, keepdims=True), -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def rotation_to_quat(R: np.ndarray) -> np.ndarray:
    """(qx, qy, qz, qw) of a rotation matrix, qw >= 0 (Shepperd's method)."""
    m = R[:3, :3]
    trace = np.trace(m)
    if trace > 0:
        s = 2.0 * np.sqrt(trace + 1.0)
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


def pose_from_tum(values) -> np.ndarray:
    """4x4 pose from TUM's (tx, ty, tz, qx, qy, qz, qw)."""
    values = np.asarray(values, dtype=float)
    return make_pose(quat_to_rotation(values[3:7]), values[:3])


def pose_to_tum(T: np.ndarray) -> np.ndarray:
    """TUM's (tx, ty, tz, qx, qy, qz, qw) of a 4x4 pose."""
    return np.concatenate([T[:3, 3], rotation_to_quat(T[:3, :3])])


def skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def exp_so3(omega: np.ndarray) -> np.ndarray:
    """Rodrigues: rotation matrix of the rotation vector omega (radians)."""
    theta = np.linalg.norm(omega)
    if theta < 1e-12:
        return np.eye(3) + skew(omega)
    K = skew(omega / theta)
    return np.eye(3) + np.sin(theta) * K + (1 - np.cos(theta)) * K @ K


def log_so3(R: np.ndarray) -> np.ndarray:
    """Rotation vector (radians) of a rotation matrix."""
    theta = rotation_angle(R)
    if theta < 1e-9:
        return np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2.0
    if np.pi - theta < 1e-6:
        # Near pi the antisymmetric part vanishes; take the axis from R + I.
        M = (R + np.eye(3)) / 2.0
        axis = M[np.argmax(np.diag(M))]
        return theta * axis / np.linalg.norm(axis)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    return theta * w / (2.0 * np.sin(theta))


def interpolate_pose(T_a: np.ndarray, T_b: np.ndarray, alpha: float) -> np.ndarray:
    """Pose a fraction alpha of the way from T_a to T_b (linear in t, geodesic in R)."""
    delta_R = T_a[:3, :3].T @ T_b[:3, :3]
    R = T_a[:3, :3] @ exp_so3(alpha * log_so3(delta_R))
    t = (1 - alpha) * T_a[:3, 3] + alpha * T_b[:3, 3]
    return make_pose(R, t)


def backproject(u: np.ndarray, v: np.ndarray, depth_m: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Nx3 points in the optical frame from pixel coordinates and their depths (metres)."""
    z = np.asarray(depth_m, dtype=np.float64)
    x = (np.asarray(u, dtype=np.float64) - K[0, 2]) * z / K[0, 0]
    y = (np.asarray(v, dtype=np.float64) - K[1, 2]) * z / K[1, 1]
    return np.stack([x, y, z], axis=-1)


def depth_to_points(depth_m: np.ndarray, K: np.ndarray, stride: int = 1,
                    max_depth: float = np.inf) -> np.ndarray:
    """Nx3 points (optical frame) of every valid depth pixel, sampled every `stride` pixels."""
    d = depth_m[::stride, ::stride]
    v, u = np.nonzero((d > 0) & (d < max_depth))
    return backproject(u * stride, v * stride, d[v, u], K)


def row_times(rows: np.ndarray, height: int, readout_s: float) -> np.ndarray:
    """Seconds from the middle row's exposure to each (sub-pixel) row's in a rolling-shutter
    image read out top to bottom in readout_s (row 0 first)."""
    return (np.asarray(rows, dtype=np.float64) + 0.5 - height / 2.0) * (readout_s / height)


def deskew_points(points: np.ndarray, times_s: np.ndarray, omega: np.ndarray,
                  velocity: np.ndarray | None = None, directions: np.ndarray | None = None,
                  covariances: np.ndarray | None = None):
    """Nx3 optical-frame points each measured times_s (N) after the reference time by a camera
    moving with the body twist (omega rad/s, velocity m/s or None for none): the same points in
    the camera frame of the reference time, P + (omega x P + velocity) t. First order in the
    motion within a readout: at 150 deg/s, 15 ms from the middle row turn 2.3 degrees, and the
    second-order term is 0.08 % of a point's distance. directions (Nx3 normals) and
    covariances (Nx3x3) turn with the points, to first order too.

    Returns the points, or (points, directions, covariances) when either is given."""
    times = np.asarray(times_s, dtype=np.float64)[:, None]
    angles = times * np.asarray(omega, dtype=np.float64)[None, :]  # N rotation vectors
    moved = points + np.cross(angles, points)
    if velocity is not None:
        moved += times * np.asarray(velocity, dtype=np.float64)[None, :]
    if directions is None and covariances is None:
        return moved
    turned = None if directions is None else directions + np.cross(angles, directions)
    if covariances is not None:
        W = np.zeros((len(angles), 3, 3))  # skew(angle) per point: R = I + W to first order
        W[:, 0, 1], W[:, 0, 2], W[:, 1, 2] = -angles[:, 2], angles[:, 1], -angles[:, 0]
        W[:, 1, 0], W[:, 2, 0], W[:, 2, 1] = angles[:, 2], -angles[:, 1], angles[:, 0]
        WC = W @ covariances
        covariances = covariances + WC + WC.transpose(0, 2, 1)  # R C R^T, first order
    return moved, turned, covariances


def project(points: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Nx2 pixel coordinates of Nx3 optical-frame points (z > 0 assumed)."""
    z = points[:, 2]
    return np.stack([K[0, 0] * points[:, 0] / z + K[0, 2], K[1, 1] * points[:, 1] / z + K[1, 2]],
                    axis=-1)

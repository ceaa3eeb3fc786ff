"""Dense refinement: Generalized-ICP between depth clouds, weighted by the sensor model.

The feature estimate is GICP's initial guess, and GICP's answer is fused with it by information
weighting (odometry.fuse), so GICP's information must be an inverse covariance in the units of
the reprojection refinement's (rad, m; rotation first, left perturbation in the target frame).
Kinect depth at 2-4 m is noisy (1-3 cm along the ray); open3d's GICP on a voxel grid with its
default covariances and a unit-weight information matrix let far, noisy points pull a good
feature estimate away (ATE 0.11 m on TUM fr3/teddy against 0.024 m without GICP). So:

* Points come from a grid on the depth image (a fixed angle per cell, so the density does not
  depend on the resolution), not a voxel grid, which over-represents the noisy far range. A
  point is kept only when its k x k grid window is complete, free of depth discontinuities, and
  its local plane is not seen at a grazing angle: holes, depth edges, shadows and grazing
  surfaces are where Kinect depth is worst.
* Each point's covariance (m^2) is part of the cloud (GicpCloud), and GICP uses them as they
  are: the Kinect axial noise along the point's ray, sigma_z(z) = 0.0012 + 0.0019 (z-0.4)^2
  (ransac.kinect_depth_sigma), a pixel of lateral noise across it, the local plane fit's residual
  along the normal, and a sliding freedom of a few sample spacings within the plane (the nearest
  neighbour is another sample of the same surface, not the same point: with less freedom the
  sampling offsets bias the pose). Residuals are thus whitened by the noise expected at each
  range, so near, well-measured surfaces dominate; a Tukey kernel on the whitened residuals
  rejects the remaining mismatches.
* The information is the point-to-plane one at the solution, sum a a^T / var_n over the
  correspondences, a = (q x n, n), var_n each point's variance along its own normal: the in-plane
  freedom is a data-association device, not a measurement, and counting it would claim
  constraints along a wall the geometry does not give. The information is rank-deficient where
  the scene is degenerate, so the fusion then keeps the feature estimate in those directions.
* It is divided by the a-posteriori variance factor of the point-to-plane distances (median of
  d_n^2 / var_n, one degree of freedom each), so the noise model's absolute level is checked on
  every registration instead of assumed: consecutive Kinect frames agree better than the
  absolute noise model says (factor ~0.2 on teddy), their depth errors being largely shared.
* The answer is rejected when too few points correspond or when it corrects the feature estimate
  by more than a bounded amount: the two must describe the same motion.

The registration itself is open3d's Generalized-ICP (registration_generalized_icp with these
covariances and the Tukey kernel), computed by the native helper (gicp_native,
_gicp_native.cpp) when it is built, so that tracking does not import open3d, or by open3d
(gicp.backend open3d, or without the helper); test_registration compares the two.

Limitation: GICP trusts the depth geometry. An uncalibrated radial depth distortion (synthetic
0.5 % towards the corners) biases its rotation consistently, and the fusion then follows it in
the features' weak direction (lateral translation against yaw); calibrate the depth, or set
gicp.enabled false, for such sensors.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from kinect_slam.config import GicpConfig
from kinect_slam.frontend import gicp_native
from kinect_slam.frontend.ransac import kinect_depth_sigma
from kinect_slam.geometry import invert, rotation_angle
from kinect_slam.stats import median

log = logging.getLogger(__name__)

TOO_FEW_POINTS = 'too few points'  # RegistrationResult.reason when a cloud is nearly empty


@dataclass
class GicpCloud:
    """A depth cloud for GICP, optical frame: Nx3 points (m), Nx3 unit normals (towards the
    camera) and Nx3x3 covariances (m^2)."""

    points: np.ndarray
    normals: np.ndarray
    covariances: np.ndarray


@dataclass
class RegistrationResult:
    """T_target_source with its quality.

    fitness: share of source points with a correspondence within max_correspondence_m.
    inlier_rmse: metres over those correspondences.
    information: 6x6 inverse covariance of T_target_source (rad, m) for a perturbation applied
    on the left (in the target frame), ordered (rx, ry, rz, tx, ty, tz) as in open3d.
    """

    T_target_source: np.ndarray
    fitness: float
    inlier_rmse: float
    information: np.ndarray
    accepted: bool
    reason: str = ''
    variance_factor: float = 1.0  # a-posteriori variance of unit weight (1 = noise model exact)
    correction_m: float = 0.0  # how far GICP moved the initial estimate: translation, metres
    correction_deg: float = 0.0  # and rotation, degrees


def _smallest_eigen(A: np.ndarray):
    """Smallest eigenvalue and its unit eigenvector of a batch of symmetric 3x3 matrices."""
    a00, a11, a22 = A[:, 0, 0], A[:, 1, 1], A[:, 2, 2]
    a01, a02, a12 = A[:, 0, 1], A[:, 0, 2], A[:, 1, 2]
    qm = (a00 + a11 + a22) / 3
    p1 = a01 ** 2 + a02 ** 2 + a12 ** 2
    p2 = (a00 - qm) ** 2 + (a11 - qm) ** 2 + (a22 - qm) ** 2 + 2 * p1
    pm = np.sqrt(np.maximum(p2 / 6, 1e-30))
    b00, b11, b22 = (a00 - qm) / pm, (a11 - qm) / pm, (a22 - qm) / pm
    b01, b02, b12 = a01 / pm, a02 / pm, a12 / pm
    det = (b00 * (b11 * b22 - b12 ** 2) - b01 * (b01 * b22 - b12 * b02)
           + b02 * (b01 * b12 - b11 * b02))
    phi = np.arccos(np.clip(det / 2, -1, 1)) / 3
    lam = qm + 2 * pm * np.cos(phi + 2 * np.pi / 3)
    # eigenvector: the largest cross product of two rows of A - lam I
    r0 = np.stack([a00 - lam, a01, a02], -1)
    r1 = np.stack([a01, a11 - lam, a12], -1)
    r2 = np.stack([a02, a12, a22 - lam], -1)
    cands = np.stack([np.cross(r0, r1), np.cross(r0, r2), np.cross(r1, r2)], 1)
    norms = np.linalg.norm(cands, axis=2)
    best = np.argmax(norms, 1)
    idx = np.arange(len(A))
    vec = cands[idx, best] / np.maximum(norms[idx, best], 1e-30)[:, None]
    return np.maximum(lam, 0.0), vec


def with_lever(information: np.ndarray, T_target_source: np.ndarray, lever_m: float
               ) -> np.ndarray:
    """GICP's information (RegistrationResult.information: perturbation on the left, rotation
    first) with the translation's covariance grown by lever_m^2 (R - I)(R - I)^T, R the
    registration's rotation: the error of a depth geometry whose centre sits off the colour
    camera's by lever_m per axis, in a direction not known (gicp.lever). The same as inverting,
    adding and inverting back, without inverting a singular information."""
    if lever_m <= 0:
        return information
    B = np.zeros((6, 3))
    B[3:] = lever_m * (T_target_source[:3, :3] - np.eye(3))
    IB = information @ B
    # Woodbury: (C + B B^T)^-1 = C^-1 - C^-1 B (I + B^T C^-1 B)^-1 B^T C^-1, C^-1 = information
    grown = information - IB @ np.linalg.solve(np.eye(3) + B.T @ IB, IB.T)
    return 0.5 * (grown + grown.T)


class LeverEstimate:
    """The offset c (m, camera frame) of the depth geometry from the colour camera's centre,
    measured from the frames that both the features and GICP registered: GICP's translation
    differs from the features' by (R - I) c under the turn R (gicp.lever). Least squares over
    those frames, each weighted by the inverse of the two estimates' translation covariances,
    with a zero-mean prior of prior_m per axis, so that a few frames say little: the normal
    equations are all it keeps (JSON-able, for a saved map)."""

    def __init__(self, prior_m: float):
        self.normal = np.eye(3) / prior_m ** 2
        self.rhs = np.zeros(3)

    @property
    def offset_m(self) -> np.ndarray:
        return np.linalg.solve(self.normal, self.rhs)

    @property
    def lever_m(self) -> float:
        """The offset's size per axis, |c| / sqrt(3): with_lever's lever. Only the size is
        used: the uncertainty along c alone measured worse (fr1/rpy: a gross step in the first
        frames, while c still turns)."""
        return float(np.linalg.norm(self.offset_m)) / np.sqrt(3.0)

    def add(self, T_features: np.ndarray, information_features: np.ndarray,
            T_gicp: np.ndarray, information_gicp: np.ndarray) -> None:
        try:
            weight = np.linalg.inv(np.linalg.inv(information_features)[3:, 3:]
                                   + np.linalg.inv(information_gicp)[3:, 3:])
        except np.linalg.LinAlgError:  # an estimate with a direction it does not measure
            return
        A = T_features[:3, :3] - np.eye(3)
        self.normal += A.T @ weight @ A
        self.rhs += A.T @ weight @ (T_features[:3, 3] - T_gicp[:3, 3])

    def state(self) -> dict:
        return {'normal': self.normal.tolist(), 'rhs': self.rhs.tolist()}

    def restore(self, state: dict) -> None:
        self.normal = np.asarray(state['normal'], dtype=np.float64).reshape(3, 3)
        self.rhs = np.asarray(state['rhs'], dtype=np.float64).reshape(3)


class Gicp:
    """GICP on image-grid-sampled clouds whose covariances come from the Kinect noise model."""

    RELATIVE_FITNESS = RELATIVE_RMSE = 1e-4  # convergence: changes of one iteration

    def __init__(self, config: GicpConfig):
        self.config = config
        self._native = gicp_native.helper() if config.backend == 'native' else None
        self._open3d = None  # (estimation, criteria), when open3d computes the registration
        self._template = None  # open3d cloud whose slices take our arrays

    @property
    def backend(self) -> str:
        """'native' or 'open3d': what computes the registrations."""
        return 'native' if self._native is not None else 'open3d'

    # ------------------------------------------------------------------ clouds
    def make_cloud(self, depth_m: np.ndarray, K: np.ndarray, native: bool = True) -> GicpCloud:
        """Cloud (optical frame) with per-point covariances in m^2 (sensor noise + local plane);
        computed by the native helper when GICP uses it (native=False: numpy), the same to
        rounding."""
        cfg = self.config
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        s = max(1, int(round(np.tan(np.radians(cfg.grid_step_deg)) * fx)))  # grid step, pixels
        q, k = cfg.sample_every, cfg.normal_window
        tan_max = np.tan(np.radians(cfg.max_incidence_deg))
        cos_max = np.cos(np.radians(cfg.max_incidence_deg))
        if native and self._native is not None and depth_m.dtype == np.float32:
            return GicpCloud(*self._native.cloud(
                depth_m, K, s, q, k, cfg.min_depth_m, cfg.max_depth_m, tan_max, cos_max,
                cfg.lateral_sigma_px, cfg.tangent_scale, cfg.roughness_scale))
        d = depth_m[s // 2::s, s // 2::s]
        h, w = d.shape
        half = k // 2
        # window centres on every q-th grid point, away from the border
        rows, cols = np.meshgrid(np.arange(half, h - half, q), np.arange(half, w - half, q),
                                 indexing='ij')
        rows, cols = rows.ravel(), cols.ravel()
        centre = d[rows, cols]
        cand = (centre > cfg.min_depth_m) & (centre < cfg.max_depth_m)
        rows, cols, centre = rows[cand], cols[cand], centre[cand].astype(np.float64)
        off_r, off_c = np.meshgrid(np.arange(-half, half + 1), np.arange(-half, half + 1),
                                   indexing='ij')
        rr = rows[:, None] + off_r.ravel()
        cc = cols[:, None] + off_c.ravel()
        win = d[rr, cc].astype(np.float64)  # (N, k*k) depths of each window
        zmin, zmax = win.min(1), win.max(1)
        span_m = centre * (k - 1) * s / fx  # lateral extent of the window
        # depth edges (foreground/background mixing, shadows) and holes
        keep = (zmin > 0) & (zmax - zmin <= span_m * tan_max + 4 * kinect_depth_sigma(centre))
        win, rr, cc = win[keep], rr[keep], cc[keep]
        X = ((cc * s + s // 2) - cx) / fx * win
        Y = ((rr * s + s // 2) - cy) / fy * win
        P = np.stack([X, Y, win], 1)  # (N, 3, k*k)
        c = (k * k) // 2
        p = np.ascontiguousarray(P[:, :, c])
        D = P - P.mean(2, keepdims=True)
        cov = D @ D.transpose(0, 2, 1) / (k * k)
        lam, n = _smallest_eigen(cov)
        rng = np.linalg.norm(p, axis=1)
        ray = p / rng[:, None]
        cos_inc = np.einsum('ni,ni->n', n, ray)
        n *= -np.sign(cos_inc)[:, None]  # towards the camera
        ok = np.abs(cos_inc) > cos_max
        p, n, ray, rng, lam = p[ok], n[ok], ray[ok], rng[ok], lam[ok]
        zz = p[:, 2]
        # sensor noise: a depth error moves the point along its ray, a pixel error across it
        var_ray = (kinect_depth_sigma(zz) * rng / zz) ** 2
        var_lat = (cfg.lateral_sigma_px * zz / fx) ** 2
        # local plane: the nearest neighbour may lie anywhere on the surface within the sample
        # spacing; the plane fit's residual (roughness, curvature) adds along the normal
        var_tan = (zz * s * q / fx * cfg.tangent_scale) ** 2
        var_n = cfg.roughness_scale * lam
        rr3 = ray[:, :, None] * ray[:, None, :]
        nn = n[:, :, None] * n[:, None, :]
        C = (var_ray - var_lat)[:, None, None] * rr3 + (var_n - var_tan)[:, None, None] * nn
        C += (var_lat + var_tan)[:, None, None] * np.eye(3)
        return GicpCloud(p, n, C)

    def _open3d_cloud(self, cloud: GicpCloud):
        """open3d cloud of a GicpCloud; the arrays are copied into a slice of a preallocated
        template, which is much faster than open3d's element-wise Matrix3dVector conversion."""
        import open3d as o3d  # gicp.backend open3d, or no native helper
        points, normals, covariances = cloud.points, cloud.normals, cloud.covariances
        count = len(points)
        if self._template is None or len(self._template.points) < count:
            size = max(count, 4096 if self._template is None else 2 * len(self._template.points))
            zeros = np.zeros((size, 3))
            self._template = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(zeros))
            self._template.normals = o3d.utility.Vector3dVector(np.zeros((size, 3)))
            self._template.covariances = o3d.utility.Matrix3dVector(np.zeros((size, 3, 3)))
        cloud = self._template.select_by_index(np.arange(count))
        np.asarray(cloud.points)[:] = points
        np.asarray(cloud.normals)[:] = normals
        np.asarray(cloud.covariances)[:] = covariances
        return cloud

    # ------------------------------------------------------------ registration
    def register(self, source: GicpCloud, target: GicpCloud,
                 init_T_target_source: np.ndarray) -> RegistrationResult:
        cfg = self.config
        if len(source.points) < 50 or len(target.points) < 50:
            return RegistrationResult(init_T_target_source, 0.0, np.inf, np.zeros((6, 6)), False,
                                      TOO_FEW_POINTS)
        if self._native is not None:
            result = self._native.register(
                source.points, source.covariances, target.points, target.covariances,
                init_T_target_source, cfg.max_correspondence_m, cfg.robust_k,
                cfg.max_iterations, self.RELATIVE_FITNESS, self.RELATIVE_RMSE)
        else:
            result = self._register_open3d(source, target, init_T_target_source)
        T = np.asarray(result.transformation).copy()
        corr = np.asarray(result.correspondence_set)
        information, sigma0_sq = self.information(source, target, corr, T)
        if cfg.variance_factor:
            information = information / np.clip(sigma0_sq, cfg.min_variance_factor, 1e3)
        correction = invert(init_T_target_source) @ T
        correction_m = float(np.linalg.norm(correction[:3, 3]))
        correction_deg = float(np.degrees(rotation_angle(correction)))
        reason = ''
        if result.fitness < cfg.min_fitness:
            reason = f'fitness {result.fitness:.2f} < {cfg.min_fitness}'
        elif correction_m > cfg.max_correction_m:
            reason = f'correction {correction_m:.3f} m too large'
        elif correction_deg > cfg.max_correction_deg:
            reason = f'correction {correction_deg:.1f} deg too large'
        return RegistrationResult(T, float(result.fitness), float(result.inlier_rmse),
                                  information, not reason, reason, sigma0_sq, correction_m,
                                  correction_deg)

    def _register_open3d(self, source: GicpCloud, target: GicpCloud, init: np.ndarray):
        import open3d as o3d  # gicp.backend open3d, or no native helper
        cfg = self.config
        if self._open3d is None:
            registration = o3d.pipelines.registration
            kernel = registration.TukeyLoss(k=cfg.robust_k) if cfg.robust_k > 0 \
                else registration.L2Loss()
            self._open3d = (
                registration.TransformationEstimationForGeneralizedICP(kernel),
                registration.ICPConvergenceCriteria(relative_fitness=self.RELATIVE_FITNESS,
                                                    relative_rmse=self.RELATIVE_RMSE,
                                                    max_iteration=cfg.max_iterations))
        estimation, criteria = self._open3d
        return o3d.pipelines.registration.registration_generalized_icp(
            self._open3d_cloud(source), self._open3d_cloud(target), cfg.max_correspondence_m,
            init, estimation, criteria)

    def information(self, source, target, corr, T):
        """Information of T (rot first, left perturbation) and the a-posteriori variance factor.

        The GICP cost is plane-to-plane, but only the distance along the surface normal is a
        measurement: the in-plane covariance is sliding freedom for the data association, and
        counting it (the full sum J^T (C_t + R C_s R^T)^-1 J) would claim constraints along a
        wall or floor that the geometry does not give. So the information is the point-to-plane
        one, sum a a^T / var_n with a = (q x n, n) and var_n = n^T (C_t + R C_s R^T) n, which is
        rank-deficient exactly where the scene is (and the feature estimate then decides).
        """
        if len(corr) < 6:
            return np.zeros((6, 6)), np.inf
        if self._native is not None:  # the same sums in C++ (information_sums: the reference)
            H, z2 = self._native.information(
                source.points, source.normals, source.covariances, target.points,
                target.normals, target.covariances, corr, T, self.config.robust_k)
        else:
            H, z2 = information_sums(source, target, corr, T, self.config.robust_k)
        # variance of unit weight of the point-to-plane distances (median-based, so that
        # mismatches do not inflate it): the noise model's overall level on this pair
        return H, median(z2) / 0.4549


def information_sums(source: GicpCloud, target: GicpCloud, corr: np.ndarray, T: np.ndarray,
                     robust_k: float) -> tuple[np.ndarray, np.ndarray]:
    """Gicp.information's point-to-plane information H (6x6) over the Kx2 correspondences at T
    and each one's squared whitened distance z2 (numpy; gicp_native computes the same)."""
    R, t = T[:3, :3], T[:3, 3]
    ps = np.asarray(source.points)[corr[:, 0]]
    Cs = np.asarray(source.covariances)[corr[:, 0]]
    pt = np.asarray(target.points)[corr[:, 1]]
    Ct = np.asarray(target.covariances)[corr[:, 1]]
    n = np.asarray(target.normals)[corr[:, 1]]
    ns = np.asarray(source.normals)[corr[:, 0]]
    q = ps @ R.T + t
    d = np.einsum('ni,ni->n', q - pt, n)
    # each point's variance along its own normal: sensor noise and plane-fit residual only,
    # not the in-plane sliding freedom (which normal noise would otherwise leak in)
    var = np.einsum('ni,nij,nj->n', n, Ct, n) + np.einsum('ni,nij,nj->n', ns, Cs, ns)
    z2 = d * d / var
    k2 = robust_k ** 2
    w = np.where(z2 < k2, (1 - z2 / k2) ** 2, 0.0) if k2 > 0 else np.ones(len(d))
    a = np.concatenate([np.cross(q, n), n], 1)
    return (a * (w / var)[:, None]).T @ a, z2

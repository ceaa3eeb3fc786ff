"""Frame-to-keyframe RGB-D odometry: features -> matching -> RANSAC -> reprojection refinement
-> GICP, chained with 4x4 transforms and carried by a constant-velocity prior when lost."""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np
import open3d as o3d

from kinect_slam.config import Config
from kinect_slam.frontend.features import FeatureExtractor, Features, Matcher
from kinect_slam.frontend.ransac import RigidRansac
from kinect_slam.frontend.registration import Gicp
from kinect_slam.frontend.reprojection import refine_matches
from kinect_slam.geometry import (exp_so3, invert, log_so3, make_pose, orthonormalize,
                                  rotation_angle, translation_norm)
from kinect_slam.types import Intrinsics, RgbdFrame, TrackingStatus

log = logging.getLogger(__name__)

@dataclass
class Keyframe:
    """A frame that later frames are tracked against. T_world_cam is the optical frame's pose."""

    id: int
    frame_index: int
    stamp: float
    T_world_cam: np.ndarray
    features: Features
    cloud: object | None = None  # open3d PointCloud with covariances (optical frame)
    intrinsics: Intrinsics | None = None

    def to_dict(self) -> dict:
        """The keyframe's scalars and pose, JSON-able (its arrays: to_arrays())."""
        i = self.intrinsics
        return {'id': self.id, 'frame_index': self.frame_index, 'stamp': self.stamp,
                'T_world_cam': self.T_world_cam.tolist(),
                'intrinsics': [i.fx, i.fy, i.cx, i.cy, i.width, i.height]}

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Features (uv, descriptors, points, level_scale) and, when present, the GICP cloud
        (cloud, covariances, normals)."""
        f = self.features
        arrays = {'uv': f.uv, 'descriptors': f.descriptors, 'points': f.points_cam,
                  'level_scale': f.level_scale}
        if self.cloud is not None:
            arrays['cloud'] = np.asarray(self.cloud.points)
            if self.cloud.has_covariances():
                arrays['covariances'] = np.asarray(self.cloud.covariances)
            if self.cloud.has_normals():
                arrays['normals'] = np.asarray(self.cloud.normals)
        return arrays

    @classmethod
    def from_saved(cls, entry: dict, arrays: dict[str, np.ndarray], binary: bool,
                   with_cloud: bool = True) -> 'Keyframe':
        """The keyframe of to_dict() and to_arrays()."""
        features = Features(arrays['uv'], arrays['descriptors'], arrays['points'], binary,
                            arrays['level_scale'])
        cloud = None
        if with_cloud and 'cloud' in arrays:
            cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(arrays['cloud']))
            if 'covariances' in arrays:
                cloud.covariances = o3d.utility.Matrix3dVector(arrays['covariances'])
            if 'normals' in arrays:
                cloud.normals = o3d.utility.Vector3dVector(arrays['normals'])
        fx, fy, cx, cy, width, height = entry['intrinsics']
        return cls(entry['id'], entry['frame_index'], entry['stamp'],
                   np.asarray(entry['T_world_cam'], dtype=np.float64), features, cloud,
                   Intrinsics(fx, fy, cx, cy, int(width), int(height)))


@dataclass
class TrackingResult:
    """Outcome of one frame.

    T_keyframe_cam: pose relative to `keyframe_id`; information: 6x6 (rx, ry, rz, tx, ty, tz)
    for that relative pose; status: FIRST, TRACKED, LOST (pose from the motion prior) or
    RECOVERED (set by Slam after relocalization).
    """

    stamp: float
    T_world_cam: np.ndarray
    T_keyframe_cam: np.ndarray
    keyframe_id: int
    status: TrackingStatus
    is_keyframe: bool
    matches: int = 0
    inliers: int = 0
    gicp_accepted: bool = False
    gicp_fitness: float = 0.0
    gicp_rmse: float = 0.0
    gicp_correction_m: float = 0.0  # GICP's change of the feature estimate (also if rejected)
    gicp_correction_deg: float = 0.0
    information: np.ndarray = field(default_factory=lambda: np.eye(6))
    reason: str = ''  # why the frame is not tracked, or why GICP was not used
    stage_ms: dict[str, float] = field(default_factory=dict)

    def diagnostics(self) -> dict:
        """The per-frame record of frames.csv and the nodes' diagnostics (DIAGNOSTIC_COLUMNS,
        then one `<stage>_ms` column per timed stage)."""
        record = {'stamp': self.stamp, 'status': str(self.status), 'cause': self.reason,
                  'keyframe': self.is_keyframe, 'keyframe_id': self.keyframe_id,
                  'matches': self.matches, 'inliers': self.inliers,
                  'inlier_ratio': self.inliers / self.matches if self.matches else 0.0,
                  'gicp_accepted': self.gicp_accepted, 'gicp_fitness': self.gicp_fitness,
                  'gicp_rmse_m': self.gicp_rmse, 'gicp_correction_m': self.gicp_correction_m,
                  'gicp_correction_deg': self.gicp_correction_deg}
        record.update({f'{stage}_ms': ms for stage, ms in self.stage_ms.items()})
        return record


class _Timer:
    def __init__(self, stages: dict[str, float], name: str):
        self.stages, self.name = stages, name

    def __enter__(self):
        self.start = time.perf_counter()

    def __exit__(self, *exc):
        self.stages[self.name] = (time.perf_counter() - self.start) * 1e3


def fuse(T_a, info_a, T_b, info_b):
    """Information-weighted mean of two estimates of one pose.

    Poses are perturbed on the left, T = [exp(phi) | rho] T_a, with xi = (phi, rho) rotation
    first: the parametrization of reprojection.refine_matches' and registration.Gicp's
    informations, which must both be inverse covariances in (rad, m). One Gauss-Newton step
    from T_a, exact to first order in the (small) difference of the two estimates.
    """
    C = T_b @ invert(T_a)
    xi_b = np.concatenate([log_so3(C[:3, :3]), C[:3, 3]])
    total = info_a + info_b
    xi = np.linalg.solve(total, info_b @ xi_b)
    return make_pose(exp_so3(xi[:3]), xi[3:]) @ T_a, total


class Odometry:
    """Tracks each frame against the current keyframe; the world frame is the first camera."""

    def __init__(self, config: Config):
        self.config = config
        self.extractor = FeatureExtractor(config.features)
        self.matcher = Matcher(config.features, self.extractor.binary)
        self.ransac = RigidRansac(config.ransac)
        self.gicp = Gicp(config.gicp) if config.gicp.enabled else None
        self.keyframes: list[Keyframe] = []
        self.reference: Keyframe | None = None  # the keyframe frames are tracked against
        self.last_T_world_cam: np.ndarray | None = None
        self.last_T_reference_cam = np.eye(4)
        self.last_features: Features | None = None
        self.velocity = np.eye(4)  # T_prev_last: the last frame-to-frame motion
        self.last_stamp: float | None = None

    @property
    def keyframe(self) -> Keyframe | None:
        return self.reference

    def relocalize(self, keyframe: Keyframe, T_keyframe_cam: np.ndarray, stamp: float
                   ) -> np.ndarray:
        """Continue tracking against `keyframe` from a pose found by relocalization."""
        self.reference = keyframe
        self.last_T_reference_cam = T_keyframe_cam.copy()
        self.last_T_world_cam = keyframe.T_world_cam @ T_keyframe_cam
        self.velocity = np.eye(4)  # the motion before the loss says nothing about now
        self.last_stamp = stamp
        return self.last_T_world_cam

    def state(self) -> dict:
        """What tracking needs to continue (JSON-able; the keyframes are saved apart)."""
        return {
            'reference': self.reference.id if self.reference is not None else None,
            'last_T_reference_cam': self.last_T_reference_cam.tolist(),
            'last_T_world_cam': (self.last_T_world_cam.tolist()
                                 if self.last_T_world_cam is not None else None),
            'velocity': self.velocity.tolist(),
            'last_stamp': self.last_stamp,
            'ransac_rng': self.ransac.rng.bit_generator.state,
        }

    def restore(self, state: dict, keyframes: list[Keyframe]) -> None:
        """Continue from state() with the saved keyframes."""
        self.keyframes = keyframes
        if state['reference'] is not None:
            self.reference = keyframes[state['reference']]
        self.last_T_reference_cam = np.asarray(state['last_T_reference_cam'], dtype=np.float64)
        if state['last_T_world_cam'] is not None:
            self.last_T_world_cam = np.asarray(state['last_T_world_cam'], dtype=np.float64)
        self.velocity = np.asarray(state['velocity'], dtype=np.float64)
        self.last_stamp = state['last_stamp']
        self.ransac.rng.bit_generator.state = state['ransac_rng']

    def keyframes_moved(self) -> None:
        """Re-anchor the last pose after the back-end changed keyframe poses."""
        if self.reference is not None:
            self.last_T_world_cam = self.reference.T_world_cam @ self.last_T_reference_cam

    def track(self, frame: RgbdFrame) -> TrackingResult:
        stages: dict[str, float] = {}
        with _Timer(stages, 'features'):
            features = self.extractor.extract(frame)
        self.last_features = features
        cloud = None
        if self.gicp is not None:
            with _Timer(stages, 'cloud'):
                cloud = self.gicp.make_cloud(frame.depth_m, frame.intrinsics.K)
        if self.keyframe is None:
            return self._first(frame, features, cloud, stages)

        keyframe = self.keyframe
        initial_guess = self.last_T_world_cam @ (self.velocity
                                                 if self.config.odometry.constant_velocity
                                                 else np.eye(4))
        init_T_keyframe_cam = invert(keyframe.T_world_cam) @ initial_guess
        T_keyframe_cam, information, result = self._register(frame, features, cloud, keyframe,
                                                        init_T_keyframe_cam, stages)
        if result.status == TrackingStatus.LOST:
            T_keyframe_cam = init_T_keyframe_cam
            log.warning('frame %d (t=%.3f): tracking lost (%s), pose from the motion prior',
                        frame.index, frame.stamp, result.reason)
        T_world_cam = keyframe.T_world_cam @ T_keyframe_cam
        T_world_cam[:3, :3] = orthonormalize(T_world_cam[:3, :3])
        if result.status == TrackingStatus.TRACKED:
            self.velocity = invert(self.last_T_world_cam) @ T_world_cam
        # when lost, keep the velocity: the prior carries the pose until features match again
        result.T_world_cam, result.T_keyframe_cam = T_world_cam, T_keyframe_cam
        result.keyframe_id, result.information = keyframe.id, information
        result.is_keyframe = (result.status == TrackingStatus.TRACKED
                              and self._needs_keyframe(T_keyframe_cam, result, len(features)))
        if result.is_keyframe:
            self._add_keyframe(frame, features, cloud, T_world_cam)
        self.last_T_world_cam, self.last_stamp = T_world_cam, frame.stamp
        self.last_T_reference_cam = np.eye(4) if result.is_keyframe else T_keyframe_cam
        result.stage_ms = stages
        return result

    def _first(self, frame, features, cloud, stages) -> TrackingResult:
        T = np.eye(4)
        self._add_keyframe(frame, features, cloud, T)
        self.last_T_world_cam, self.last_stamp = T, frame.stamp
        return TrackingResult(frame.stamp, T, np.eye(4), 0, TrackingStatus.FIRST, True,
                              stage_ms=stages)

    def _register(self, frame, features, cloud, keyframe, init_T_keyframe_cam, stages):
        """T_keyframe_cam from features (+ GICP); result.status LOST when it cannot be trusted."""
        cfg = self.config
        result = TrackingResult(frame.stamp, np.eye(4), np.eye(4), keyframe.id,
                                TrackingStatus.TRACKED, False)
        information = np.eye(6)
        with _Timer(stages, 'matching'):
            matches = self.matcher.match(features.descriptors, keyframe.features.descriptors)
        result.matches = len(matches)
        if len(matches) < cfg.ransac.min_inliers:
            result.status, result.reason = TrackingStatus.LOST, f'{len(matches)} matches'
            return init_T_keyframe_cam, information, result
        source = features.points_cam[matches[:, 0]]
        target = keyframe.features.points_cam[matches[:, 1]]
        with _Timer(stages, 'ransac'):
            ransac = self.ransac.estimate(source, target)
        if ransac is None or ransac.num_inliers < cfg.ransac.min_inliers:
            result.status = TrackingStatus.LOST
            result.reason = f'{0 if ransac is None else ransac.num_inliers} RANSAC inliers'
            return init_T_keyframe_cam, information, result
        result.inliers = ransac.num_inliers
        T_keyframe_cam = ransac.T_target_source
        inl = matches[ransac.inliers]
        if cfg.refinement.enabled:
            with _Timer(stages, 'refine'):
                T_keyframe_cam, information = refine_matches(
                    T_keyframe_cam, features, keyframe.features, inl, frame.intrinsics.K,
                    cfg.refinement.pixel_sigma, cfg.refinement.iterations)
        # a feature estimate far from the motion prior is a failure, not a jump
        deviation = invert(init_T_keyframe_cam) @ T_keyframe_cam
        if (translation_norm(deviation) > cfg.odometry.max_translation_per_frame_m
                or (np.degrees(rotation_angle(deviation))
                    > cfg.odometry.max_rotation_per_frame_deg)):
            result.status = TrackingStatus.LOST
            result.reason = (f'estimate {translation_norm(deviation):.2f} m / '
                             f'{np.degrees(rotation_angle(deviation)):.1f} deg '
                             f'off the motion prior')
            return init_T_keyframe_cam, information, result
        if self.gicp is not None and keyframe.cloud is not None:
            with _Timer(stages, 'gicp'):
                gicp = self.gicp.register(cloud, keyframe.cloud, T_keyframe_cam)
            result.gicp_accepted, result.gicp_fitness = gicp.accepted, gicp.fitness
            result.gicp_rmse = gicp.inlier_rmse
            result.gicp_correction_m = gicp.correction_m
            result.gicp_correction_deg = gicp.correction_deg
            if gicp.accepted:
                # both informations are inverse covariances in (rad, m), same perturbation
                T_keyframe_cam, information = fuse(T_keyframe_cam, information,
                                                   gicp.T_target_source,
                                                   gicp.information * cfg.gicp.weight)
            else:
                result.reason = f'GICP rejected: {gicp.reason}'
                log.debug('frame %d: GICP rejected (%s)', frame.index, gicp.reason)
        return T_keyframe_cam, information, result

    def _needs_keyframe(self, T_keyframe_cam: np.ndarray, result: TrackingResult, n_features: int
                        ) -> bool:
        cfg = self.config.odometry
        if translation_norm(T_keyframe_cam) > cfg.keyframe_translation_m:
            return True
        if np.degrees(rotation_angle(T_keyframe_cam)) > cfg.keyframe_rotation_deg:
            return True
        reference = max(1, min(n_features, len(self.keyframe.features)))
        return result.inliers < cfg.keyframe_min_inlier_ratio * reference

    def _add_keyframe(self, frame, features, cloud, T_world_cam) -> None:
        self.reference = Keyframe(len(self.keyframes), frame.index, frame.stamp,
                                  T_world_cam.copy(), features, cloud, frame.intrinsics)
        self.keyframes.append(self.reference)

"""Frame-to-keyframe RGB-D odometry: features -> matching -> RANSAC -> reprojection refinement
-> GICP, chained with 4x4 transforms and carried by a constant-velocity prior when lost.

A rolling-shutter camera (Intrinsics.readout_s, or data.readout_s) exposes its rows one after
the other, so under fast rotation every row sees the scene from another pose: on fr1/rpy, at
up to 150 degrees a second, the last row is 4.5 degrees on from the first. The frame's angular
velocity is estimated with its pose: the reprojection refinement (refine_pose_rolling) models
each row's time, starting from the step before's velocity as a prior; the matching and RANSAC
use the features moved to the middle row's time with that prior, GICP and the keyframes the
features and cloud moved with the refined velocity (deskew). The step before's velocity alone
is 17 degrees a second off (median of the norm on fr1/rpy, 5-8 on each axis; 58 true):
deskewing with it, or with the frame's own step, measured worse than not deskewing
(docs/measurements.md). The first keyframe, seen before any motion, is deskewed once the
second frame is tracked.
Rotation only: a handheld camera's translation over a readout (a few millimetres) is below
what a frame's step measures (9 cm/s off), and estimating it too measured worse."""
from __future__ import annotations

import logging
import time
from collections import deque
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from kinect_slam.config import Config
from kinect_slam.frontend import gicp_native
from kinect_slam.frontend.features import FeatureExtractor, Features, Matcher
from kinect_slam.frontend.ransac import RigidRansac
from kinect_slam.frontend.registration import (TOO_FEW_POINTS, Gicp, GicpCloud, LeverEstimate,
                                               with_lever)
from kinect_slam.frontend.reprojection import refine_pose, refine_pose_rolling
from kinect_slam.geometry import (deskew_points, exp_so3, invert, log_so3, make_pose,
                                  orthonormalize, project, rotation_angle, row_times,
                                  transform_points, translation_norm, within)
from kinect_slam.types import Intrinsics, RgbdFrame, TrackingStatus

log = logging.getLogger(__name__)

# Why a frame is lost or weak (TrackingResult.cause; metrics count frames by cause).
FEW_MATCHES = 'few matches'
FEW_RANSAC_INLIERS = 'few RANSAC inliers'
OFF_THE_PRIOR = 'far from the motion prior'
FEW_INLIERS = 'few feature inliers, no usable geometry'
ESTIMATES_DISAGREE = 'features and GICP disagree'

# The prior on a frame's angular velocity in the joint refinement: the step before's, with its
# error on each axis as its sigma (rad/s). Against the motion capture that error is 5-8 deg/s
# median on each axis on fr1/rpy and on teddy alike (a Gaussian's median |e| is 0.67 sigma:
# sigma 10); 17 deg/s, the median of the error's norm, made the prior too weak. The features'
# skew alone measures the velocity worse than the prior on every axis but the pan (per axis on
# fr1/rpy 12-22 deg/s off with sigma 17, 11-14 with 10), so a tighter prior tracks better on
# every sequence: 2026-12-25, seeds 0-3, fr1/rpy odometry 2.05 -> 1.93 cm, full SLAM 1.50 ->
# 1.45, teddy 0.41 -> 0.41 / 0.42 -> 0.42, synthetic:shake's RPE 0.31 -> 0.23 deg/s. Tighter
# still (5-7 deg/s) helped full SLAM more (1.31) but put one fr1/rpy odometry seed at 2.4 cm:
# where the velocity changes within a step, the prior is off by much more than its median.
OMEGA_PRIOR_SIGMA = np.radians(10.0)
MAX_OMEGA = 2 * np.pi  # rad/s: a faster estimate is a failure of the refinement, not a motion
# an angular velocity is taken over at most this long (longer: the frames between were weak or
# lost, and their motion is not known well enough to deskew with)
MAX_VELOCITY_SPAN_S = 0.2


@dataclass
class _Candidate:
    """The last frame, tracked and no keyframe: what makes it the keyframe in the place of the
    next frame (odometry.keyframe_from_previous)."""

    frame_index: int
    stamp: float
    T_keyframe_cam: np.ndarray
    keyframe_id: int
    inliers: int
    features: Features
    cloud: GicpCloud | None
    intrinsics: Intrinsics


@dataclass
class Keyframe:
    """A frame that later frames are tracked against. T_world_cam is the optical frame's pose."""

    id: int
    frame_index: int
    stamp: float
    T_world_cam: np.ndarray
    features: Features
    cloud: GicpCloud | None = None  # the GICP cloud (optical frame)
    intrinsics: Intrinsics | None = None

    def to_dict(self) -> dict:
        """The keyframe's scalars and pose, JSON-able (its arrays: to_arrays())."""
        i = self.intrinsics
        entry = {'id': self.id, 'frame_index': self.frame_index, 'stamp': self.stamp,
                 'T_world_cam': self.T_world_cam.tolist(),
                 'intrinsics': [i.fx, i.fy, i.cx, i.cy, i.width, i.height]}
        if i.distorted:
            entry['distortion'] = list(i.distortion)
        return entry

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Features (uv, descriptors, points, level_scale) and, when present, the GICP cloud
        (cloud, covariances, normals)."""
        f = self.features
        arrays = {'uv': f.uv, 'descriptors': f.descriptors, 'points': f.points_cam,
                  'level_scale': f.level_scale}
        if self.cloud is not None:
            arrays.update(cloud=self.cloud.points, covariances=self.cloud.covariances,
                          normals=self.cloud.normals)
        return arrays

    @classmethod
    def from_saved(cls, entry: dict, arrays: dict[str, np.ndarray], binary: bool,
                   with_cloud: bool = True) -> 'Keyframe':
        """The keyframe of to_dict() and to_arrays()."""
        features = Features(arrays['uv'], arrays['descriptors'], arrays['points'], binary,
                            arrays['level_scale'])
        cloud = None
        if with_cloud and all(name in arrays for name in ('cloud', 'covariances', 'normals')):
            cloud = GicpCloud(arrays['cloud'], arrays['normals'], arrays['covariances'])
        fx, fy, cx, cy, width, height = entry['intrinsics']
        return cls(entry['id'], entry['frame_index'], entry['stamp'],
                   np.asarray(entry['T_world_cam'], dtype=np.float64), features, cloud,
                   Intrinsics(fx, fy, cx, cy, int(width), int(height),
                              tuple(entry.get('distortion', ()))))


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
    cause: str = ''  # why the frame is lost or weak: one of the constants above
    reason: str = ''  # the details: why, or how a disagreement was resolved
    # which estimate the pose is: 'features', 'gicp', 'fused' (both), 'features+arbiter'
    hypothesis: str = ''
    local_keyframes: int = 0  # keyframes in the local map the features were matched against
    # rolling shutter: the angular speed the rows were moved to the middle row's time with
    # (deg/s, as the features' refinement measured it; 0: not deskewed)
    deskew_deg_per_s: float = 0.0
    # the frame before this one became keyframe `keyframe_id` in its place, and this one was
    # tracked against it (odometry.keyframe_from_previous; Slam gives that frame to the back-end)
    keyframe_from_previous: bool = False
    stage_ms: dict[str, float] = field(default_factory=dict)

    def diagnostics(self) -> dict:
        """The per-frame record of frames.csv and the nodes' diagnostics (these fields, then
        one `<stage>_ms` column per timed stage)."""
        record = {'stamp': self.stamp, 'status': str(self.status), 'cause': self.cause,
                  'reason': self.reason,
                  'keyframe': self.is_keyframe, 'keyframe_id': self.keyframe_id,
                  'matches': self.matches, 'inliers': self.inliers,
                  'inlier_ratio': self.inliers / self.matches if self.matches else 0.0,
                  'gicp_accepted': self.gicp_accepted, 'gicp_fitness': self.gicp_fitness,
                  'gicp_rmse_m': self.gicp_rmse, 'gicp_correction_m': self.gicp_correction_m,
                  'gicp_correction_deg': self.gicp_correction_deg,
                  'hypothesis': self.hypothesis, 'local_keyframes': self.local_keyframes,
                  'deskew_deg_per_s': self.deskew_deg_per_s,
                  'keyframe_from_previous': self.keyframe_from_previous}
        record.update({f'{stage}_ms': ms for stage, ms in self.stage_ms.items()})
        return record


@dataclass
class LocalMap:
    """The feature points a frame is tracked against: the reference keyframe's and those of
    nearby keyframes, all in the reference keyframe's optical frame.

    points: Nx3 metres; uv: Nx2 pixels in the image of the keyframe that saw them; level_scale: N;
    descriptors: N rows; T_view_reference: Nx4x4, the pose of the reference in that keyframe
    (identity for the reference's own points), or None when they are all the reference's.
    keyframes: the keyframes, reference first.
    """

    keyframes: list
    points: np.ndarray
    uv: np.ndarray
    level_scale: np.ndarray
    descriptors: np.ndarray
    offsets: np.ndarray  # start of each keyframe's points
    T_view_reference: np.ndarray | None


@dataclass
class _Estimate:
    """A candidate T_keyframe_cam with its 6x6 information (rotation first, left perturbation)."""

    T: np.ndarray
    information: np.ndarray


@dataclass
class _Rolling:
    """A rolling-shutter frame's registration: its features and cloud as measured (each row at
    its own time), and its angular velocity (rad/s, body frame): the prior, then what the
    features' joint refinement measured."""

    readout_s: float
    omega: np.ndarray
    features: Features
    cloud: GicpCloud | None
    _deskewed: tuple | None = None  # (omega, the cloud deskewed with it)

    def deskewed_cloud(self, intrinsics: Intrinsics) -> GicpCloud | None:
        """The cloud moved to the middle row's time with omega as it is now (once per omega)."""
        if self._deskewed is None or not np.array_equal(self._deskewed[0], self.omega):
            self._deskewed = (self.omega.copy(), deskew(None, self.cloud, intrinsics,
                                                        self.readout_s, self.omega)[1])
        return self._deskewed[1]


@dataclass
class PreparedFrame:
    """The part of a frame's tracking that needs nothing but its image, computed ahead on
    another thread (Odometry.preparer): the detector's keypoints and descriptors
    (FeatureExtractor.detect) and its ms (counted in the stage 'features'). validated: the
    frame, when the preparer checked it (RgbdFrame.validate; Slam.preparer's do), so that
    Slam.process need not check it again."""

    detected: tuple[np.ndarray, np.ndarray, np.ndarray]
    detect_ms: float
    validated: RgbdFrame | None = None


class _Timer:
    def __init__(self, stages: dict[str, float], name: str):
        self.stages, self.name = stages, name

    def __enter__(self):
        self.start = time.perf_counter()

    def __exit__(self, *exc):
        # adds up: a stage timed more than once in a frame (deskew) counts every time
        self.stages[self.name] = (self.stages.get(self.name, 0.0)
                                  + (time.perf_counter() - self.start) * 1e3)


def angular_velocity(T_world_a: np.ndarray, T_world_b: np.ndarray, seconds: float
                     ) -> np.ndarray:
    """The constant body-frame angular velocity (rad/s) that turns a camera from pose a to
    pose b in `seconds`."""
    return log_so3(T_world_a[:3, :3].T @ T_world_b[:3, :3]) / seconds


def _span(start: float, end: float) -> float | None:
    """end - start (s) when an angular velocity may be taken over it (MAX_VELOCITY_SPAN_S)."""
    span = end - start
    return span if 0 < span <= MAX_VELOCITY_SPAN_S else None


def deskew(features: Features | None, cloud: GicpCloud | None, intrinsics: Intrinsics,
           readout_s: float, omega: np.ndarray) -> tuple[Features | None, GicpCloud | None]:
    """The frame's features and GICP cloud moved to the middle row's time (geometry.
    deskew_points) for a camera turning at omega (rad/s, body frame), each row by its offset in
    the readout; the features' pixels with them (the pinhole image at that time). The inputs
    are left as they are."""
    K, height = intrinsics.K, intrinsics.height
    native = gicp_native.helper()  # the same in C++: a cloud in 0.04 ms instead of 0.23
    if features is not None and len(features):
        if native is not None:
            points = native.deskew(features.points_cam, features.uv[:, 1], K[1, 1], K[1, 2],
                                   height, readout_s, omega)[0]
        else:
            points = deskew_points(features.points_cam,
                                   row_times(features.uv[:, 1], height, readout_s), omega)
        features = replace(features, points_cam=points, uv=project(points, K))
    if cloud is not None and len(cloud.points):
        # normals and covariances turn with the points (leaving them as they were measured
        # worse on fr1/rpy: 2.05 -> 2.29 cm full SLAM, 3.23 -> 3.70 cm odometry, seeds 0-3)
        if native is not None:
            points, normals, covariances = native.deskew(
                cloud.points, None, K[1, 1], K[1, 2], height, readout_s, omega,
                cloud.normals, cloud.covariances)
        else:
            rows = K[1, 1] * cloud.points[:, 1] / cloud.points[:, 2] + K[1, 2]
            points, normals, covariances = deskew_points(
                cloud.points, row_times(rows, height, readout_s), omega, None,
                cloud.normals, cloud.covariances)
            normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        cloud = GicpCloud(points, normals, covariances)
    return features, cloud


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
        # the depth geometry's offset from the colour camera (gicp.lever)
        self.lever = LeverEstimate(config.gicp.lever_prior_m)
        self.gicp = Gicp(config.gicp) if config.gicp.enabled else None
        self.keyframes: list[Keyframe] = []
        self.reference: Keyframe | None = None  # the keyframe frames are tracked against
        self.last_T_world_cam: np.ndarray | None = None
        self.last_T_reference_cam = np.eye(4)
        self.last_features: Features | None = None
        self.last_cloud = None  # the last frame's GICP cloud (for relocalization)
        self.velocity = np.eye(4)  # T_prev_last: the last frame-to-frame motion
        # (stamp, T_world_cam) of the last two tracked frames: the angular velocity to deskew
        # a rolling shutter's rows with
        self.recent: deque = deque(maxlen=2)
        self._first_skewed = True  # the first keyframe is as measured until the second frame
        self.last_stamp: float | None = None
        self._candidate: _Candidate | None = None  # the last frame, if tracked and no keyframe

    @property
    def keyframe(self) -> Keyframe | None:
        return self.reference

    def _odometry_alone(self, setting: bool | None) -> bool:
        """A switch as it applies: its None is true for odometry alone (loop closure off)."""
        return not self.config.loop_closure.enabled if setting is None else setting

    @property
    def keyframe_from_previous(self) -> bool:
        """odometry.keyframe_from_previous as it applies."""
        return self._odometry_alone(self.config.odometry.keyframe_from_previous)

    @property
    def gicp_lever(self) -> bool:
        """gicp.lever as it applies."""
        return self._odometry_alone(self.config.gicp.lever)

    def _gicp_estimate(self, registration) -> _Estimate:
        """A GICP registration as an estimate to fuse: its information weighted
        (gicp.weight) and, with gicp.lever, its translation's uncertainty grown along the depth
        geometry's offset measured so far."""
        information = registration.information * self.config.gicp.weight
        if self.gicp_lever:
            information = with_lever(information, registration.T_target_source,
                                     self.lever.lever_m)
        return _Estimate(registration.T_target_source, information)

    def relocalize(self, keyframe: Keyframe, T_keyframe_cam: np.ndarray, stamp: float
                   ) -> np.ndarray:
        """Continue tracking against `keyframe` from a pose found by relocalization."""
        self.reference = keyframe
        self.last_T_reference_cam = T_keyframe_cam.copy()
        self.last_T_world_cam = keyframe.T_world_cam @ T_keyframe_cam
        self.velocity = np.eye(4)  # the motion before the loss says nothing about now
        self.recent.clear()
        self._candidate = None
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
            'recent': [[stamp, T.tolist()] for stamp, T in self.recent],
            'last_stamp': self.last_stamp,
            'ransac_rng': self.ransac.rng.bit_generator.state,
            'lever': self.lever.state(),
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
        self._first_skewed = False  # the saved keyframes are as they were tracked against
        self.recent.clear()  # a state saved before it has none: no angular velocity yet
        self.recent.extend((float(stamp), np.asarray(T, dtype=np.float64))
                           for stamp, T in state.get('recent', []))
        self.last_stamp = state['last_stamp']
        self._candidate = None  # (its images are not saved: the back-end could not take it)
        self.ransac.rng.bit_generator.state = state['ransac_rng']
        self.lever = LeverEstimate(self.config.gicp.lever_prior_m)
        if 'lever' in state:  # (maps saved before it have none)
            self.lever.restore(state['lever'])

    def keyframes_moved(self) -> None:
        """Re-anchor the last pose after the back-end changed keyframe poses."""
        if self.reference is not None:
            before = self.last_T_world_cam
            self.last_T_world_cam = self.reference.T_world_cam @ self.last_T_reference_cam
            if before is not None:  # the recent frames move with the last one
                moved = self.last_T_world_cam @ invert(before)
                self.recent = deque(((stamp, moved @ T) for stamp, T in self.recent),
                                    maxlen=self.recent.maxlen)

    def preparer(self) -> Callable[[RgbdFrame], PreparedFrame]:
        """A function computing the PreparedFrame of a frame, for another thread to call ahead
        of track() (pipeline.prefetch's second reader: the detector releases the GIL, so on two
        cores the next frame's keypoints are found while this one is tracked). It has its own
        detector (an OpenCV detector is not shared between threads), whose results are those
        track() finds itself. Only the detection: with the depth sampling and the GICP cloud
        too (numpy, holding the GIL) teddy's odometry ran at 53.5 fps against 60.7 (inline
        45.8; A/B x4, 2026-12-24)."""
        extractor = FeatureExtractor(self.config.features)

        def prepare(frame: RgbdFrame) -> PreparedFrame:
            start = time.perf_counter()
            detected = extractor.detect(frame.gray)
            return PreparedFrame(detected, (time.perf_counter() - start) * 1e3)
        return prepare

    def track(self, frame: RgbdFrame, prepared: PreparedFrame | None = None) -> TrackingResult:
        """Track one frame (its keypoints from `prepared`, the preparer()'s for this frame,
        when given)."""
        stages: dict[str, float] = {}
        with _Timer(stages, 'features'):
            features = self.extractor.extract(frame, prepared.detected if prepared else None)
        if prepared is not None:
            stages['features'] += prepared.detect_ms
        self.last_features = features
        cloud = None
        if self.gicp is not None:
            with _Timer(stages, 'cloud'):
                cloud = self.gicp.make_cloud(frame.depth_m, frame.intrinsics.K)
        self.last_cloud = cloud
        if self.keyframe is None:
            return self._first(frame, features, cloud, stages)

        keyframe = self.keyframe
        initial_guess = self.last_T_world_cam @ (self.velocity
                                                 if self.config.odometry.constant_velocity
                                                 else np.eye(4))
        init_T_keyframe_cam = invert(keyframe.T_world_cam) @ initial_guess
        readout = self.readout_s(frame)
        rolling = None
        if readout > 0:
            omega = np.zeros(3)  # rad/s, body frame: the step before's, or none known
            if len(self.recent) == 2 and _span(self.recent[0][0], self.recent[1][0]):
                (start, T_start), (end, T_end) = self.recent
                omega = angular_velocity(T_start, T_end, end - start)
            rolling = _Rolling(readout, omega, features, cloud)
            with _Timer(stages, 'deskew'):  # for the matching and RANSAC
                features, _ = deskew(features, None, frame.intrinsics, readout, omega)
        T_keyframe_cam, information, result = self._register(frame, features, cloud, keyframe,
                                                             init_T_keyframe_cam, stages, rolling)
        if (rolling is not None and self._first_skewed and keyframe.id == 0
                and result.status == TrackingStatus.TRACKED):
            # the first keyframe was kept as measured (no motion known then): deskew it with
            # the first tracked step's angular velocity, when that step is short enough
            self._first_skewed = False
            span = _span(keyframe.stamp, frame.stamp)
            if span:
                first = angular_velocity(keyframe.T_world_cam,
                                         keyframe.T_world_cam @ T_keyframe_cam, span)
                keyframe.features, keyframe.cloud = deskew(keyframe.features, keyframe.cloud,
                                                           keyframe.intrinsics, readout, first)
        if rolling is not None:  # with the angular velocity the features measured
            with _Timer(stages, 'deskew'):
                features, _ = deskew(rolling.features, None, frame.intrinsics, readout,
                                     rolling.omega)
                cloud = rolling.deskewed_cloud(frame.intrinsics)
            result.deskew_deg_per_s = float(np.degrees(np.linalg.norm(rolling.omega)))
        self.last_features, self.last_cloud = features, cloud
        candidate, self._candidate = self._candidate, None
        if (candidate is not None and self.keyframe_from_previous
                and result.status == TrackingStatus.TRACKED
                and candidate.keyframe_id == keyframe.id and candidate.inliers > result.inliers
                and self._few_inliers(result, len(features))):
            promoted = self._from_candidate(frame, features, cloud, keyframe, candidate,
                                            T_keyframe_cam, result, stages)
            if promoted is not None:
                keyframe, T_keyframe_cam, information = promoted
        if result.status == TrackingStatus.LOST:
            T_keyframe_cam = init_T_keyframe_cam
            log.warning('frame %d (t=%.3f): tracking lost (%s), pose from the motion prior',
                        frame.index, frame.stamp, result.reason)
        elif result.status == TrackingStatus.WEAK:
            log.info('frame %d (t=%.3f): weak, not a keyframe (%s)', frame.index, frame.stamp,
                     result.reason)
        T_world_cam = keyframe.T_world_cam @ T_keyframe_cam
        T_world_cam[:3, :3] = orthonormalize(T_world_cam[:3, :3])
        if result.status == TrackingStatus.TRACKED:
            self.velocity = invert(self.last_T_world_cam) @ T_world_cam
            self.recent.append((frame.stamp, T_world_cam.copy()))
        # when weak or lost, keep the velocity: an unverified pose must not steer the prior
        result.T_world_cam, result.T_keyframe_cam = T_world_cam, T_keyframe_cam
        result.keyframe_id, result.information = keyframe.id, information
        result.is_keyframe = (result.status == TrackingStatus.TRACKED
                              and not result.keyframe_from_previous
                              and self._needs_keyframe(T_keyframe_cam, result, len(features)))
        if result.is_keyframe:
            self._add_keyframe(frame, features, cloud, T_world_cam)
        elif result.status == TrackingStatus.TRACKED:
            self._candidate = _Candidate(frame.index, frame.stamp, T_keyframe_cam, keyframe.id,
                                         result.inliers, features, cloud, frame.intrinsics)
        self.last_T_world_cam, self.last_stamp = T_world_cam, frame.stamp
        self.last_T_reference_cam = np.eye(4) if result.is_keyframe else T_keyframe_cam
        result.stage_ms = stages
        return result

    def readout_s(self, frame: RgbdFrame) -> float:
        """The rolling-shutter readout of the frame's camera (data.readout_s overrides it)."""
        configured = self.config.data.readout_s
        return frame.intrinsics.readout_s if configured is None else configured

    def _first(self, frame, features, cloud, stages) -> TrackingResult:
        T = np.eye(4)
        self._add_keyframe(frame, features, cloud, T)
        self.last_T_world_cam, self.last_stamp = T, frame.stamp
        self.recent.append((frame.stamp, T.copy()))
        return TrackingResult(frame.stamp, T, np.eye(4), 0, TrackingStatus.FIRST, True,
                              stage_ms=stages)

    def _register(self, frame, features, cloud, keyframe, init_T_keyframe_cam, stages,
                  rolling: '_Rolling | None' = None):
        """T_keyframe_cam and its information from features and GICP, and the result: TRACKED
        when the evidence verifies it, WEAK when it does not, LOST when there is no estimate.

        GICP refines the feature estimate; when the two disagree (GICP rejects it), or agree
        but leave the constant-velocity prior far behind (GICP started from a wrong feature
        estimate may settle right beside it), GICP started from the prior arbitrates: two GICP
        runs from independent starts that meet verify the geometry's answer, and the frame is
        TRACKED with it (it may become a keyframe: keeping such frames out raised fr1/rpy's
        odometry ATE from 3.68 to 4.77 cm, as the next frames then track against an older
        keyframe). Estimates that nothing settles leave the frame WEAK, never a keyframe.
        """
        cfg = self.config
        result = TrackingResult(frame.stamp, np.eye(4), np.eye(4), keyframe.id,
                                TrackingStatus.TRACKED, False)
        feature = self._feature_estimate(frame, features, keyframe, init_T_keyframe_cam, stages,
                                         result, rolling)
        if rolling is not None:
            with _Timer(stages, 'deskew'):  # with the angular velocity the features measured
                cloud = rolling.deskewed_cloud(frame.intrinsics)
        if feature is None:
            result.status = TrackingStatus.LOST
            return init_T_keyframe_cam, np.eye(6), result
        if self.gicp is None or keyframe.cloud is None:
            return self._judge(feature, result, 'features', geometry=False)
        with _Timer(stages, 'gicp'):
            gicp = self.gicp.register(cloud, keyframe.cloud, feature.T)
        result.gicp_accepted, result.gicp_fitness = gicp.accepted, gicp.fitness
        result.gicp_rmse = gicp.inlier_rmse
        result.gicp_correction_m = gicp.correction_m
        result.gicp_correction_deg = gicp.correction_deg
        gicp_estimate = self._gicp_estimate(gicp)
        if not cfg.odometry.verify:  # the old behaviour: features whenever GICP disagrees
            if not gicp.accepted:
                result.reason = f'GICP rejected: {gicp.reason}'
                return feature.T, feature.information, result
            return (*fuse(feature.T, feature.information, gicp_estimate.T,
                          gicp_estimate.information), result)
        if gicp.reason == TOO_FEW_POINTS:  # no geometry to check the features with
            result.reason = f'GICP unusable: {gicp.reason}'
            return self._judge(feature, result, 'features', geometry=False)
        if gicp.accepted:
            if result.inliers < cfg.odometry.min_verified_inliers:
                # too few features to weigh against the geometry: GICP on its own
                chosen, hypothesis = gicp_estimate, 'gicp'
            else:
                chosen, hypothesis = _Estimate(*fuse(feature.T, feature.information,
                                                     gicp_estimate.T,
                                                     gicp_estimate.information)), 'fused'
            if self._agree(chosen.T, init_T_keyframe_cam, limits='prior'):
                if hypothesis == 'fused' and self.gicp_lever:  # two estimates that agree
                    self.lever.add(feature.T, feature.information, gicp.T_target_source,
                                   gicp.information * cfg.gicp.weight)
                return self._judge(chosen, result, hypothesis)
        with _Timer(stages, 'arbiter'):
            arbiter = self.gicp.register(cloud, keyframe.cloud, init_T_keyframe_cam)
        arbiter_estimate = self._gicp_estimate(arbiter)
        arbiter_fits = arbiter.fitness >= cfg.gicp.min_fitness
        # the geometry overrules the features only where it clearly fits better from the
        # independent start (on far, noisy depth two GICP runs may settle apart, neither wrong)
        arbiter_better = (arbiter_fits and arbiter.fitness
                          >= gicp.fitness + cfg.odometry.arbiter_fitness_margin)
        if gicp.accepted and (not arbiter_better or self._agree(arbiter.T_target_source,
                                                                 chosen.T, limits='gicp')):
            result.reason = (f'far from the motion prior; GICP from the prior '
                             f'{"agrees" if arbiter_better else "fits no better"}')
            return self._judge(chosen, result, hypothesis)
        if not gicp.accepted and gicp.fitness >= cfg.gicp.min_fitness and self._agree(
                arbiter.T_target_source, gicp.T_target_source, limits='gicp'):
            result.reason = 'features disagreed with GICP; GICP from the motion prior agrees'
            return self._judge(gicp_estimate, result, 'gicp')
        if not gicp.accepted and arbiter_fits and self._agree(arbiter.T_target_source,
                                                              feature.T):
            result.reason = 'GICP from the features diverged; GICP from the motion prior agrees'
            fused = _Estimate(*fuse(feature.T, feature.information, arbiter_estimate.T,
                                    arbiter_estimate.information))
            return self._judge(fused, result, 'features+arbiter')
        if not gicp.accepted and not arbiter_fits and gicp.fitness < cfg.gicp.min_fitness:
            # neither start finds the depth overlapping: too little common geometry to check
            # the features with (the camera moved on), not a contradiction
            result.reason = f'GICP unusable: {gicp.reason}'
            return self._judge(feature, result, 'features', geometry=False)
        # the estimates disagree and nothing settles it: the frame keeps the geometry's answer
        # from the independent start if it has one, but is not verified
        result.status, result.cause = TrackingStatus.WEAK, ESTIMATES_DISAGREE
        if arbiter_better:
            result.hypothesis = 'arbiter'
            result.reason = (f'features ({"with" if gicp.accepted else "against"} GICP, '
                             f'fitness {gicp.fitness:.2f}) and GICP from the motion prior '
                             f'(fitness {arbiter.fitness:.2f}) settle apart')
            return arbiter_estimate.T, arbiter_estimate.information, result
        usable = gicp.accepted or gicp.fitness >= cfg.gicp.min_fitness
        result.hypothesis = 'gicp' if usable else 'features'
        result.reason = (f'features and GICP (fitness {gicp.fitness:.2f}) disagree, and GICP from '
                         f'the motion prior (fitness {arbiter.fitness:.2f}) settles with neither')
        estimate = gicp_estimate if usable else feature
        return estimate.T, estimate.information, result

    def nearby_keyframes(self, T_world_cam: np.ndarray, exclude: tuple, count: int
                         ) -> list[Keyframe]:
        """Up to `count` of the recent keyframes (the last window.size, still holding their
        features, none whose id is in `exclude`) within window.max_distance_m and
        window.max_angle_deg of T_world_cam, nearest first (distance, plus the angle scaled by
        max_distance_m / max_angle_deg)."""
        cfg = self.config.window
        others = [other for other in (self.keyframes[-cfg.size - 1:] if count > 0 else ())
                  if other.id not in exclude and other.features is not None]
        if not others:
            return []
        # all at once (every frame asks): T_other^-1 T_world_cam has the rotation R_o^T R, of
        # trace sum(R_o * R), and the translation R_o^T (t - t_o), of norm |t - t_o|
        poses = np.array([other.T_world_cam for other in others])
        distance = np.linalg.norm(T_world_cam[:3, 3] - poses[:, :3, 3], axis=1)
        cos = (np.einsum('nij,ij->n', poses[:, :3, :3], T_world_cam[:3, :3]) - 1.0) / 2.0
        angle = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
        score = distance + cfg.max_distance_m * angle / cfg.max_angle_deg
        near = np.flatnonzero((distance <= cfg.max_distance_m) & (angle <= cfg.max_angle_deg))
        return [others[i] for _, _, i in sorted((score[i], others[i].id, i)
                                                 for i in near)[:count]]

    def local_map(self, reference: Keyframe, T_world_guess: np.ndarray) -> LocalMap:
        """The reference keyframe and up to odometry.local_keyframes - 1 others near the
        predicted pose (nearby_keyframes), all in the reference's optical frame."""
        return self._local_map(self._local_keyframes(reference, T_world_guess))

    def _local_keyframes(self, reference: Keyframe, T_world_guess: np.ndarray) -> list[Keyframe]:
        """The local map's keyframes, reference first."""
        return [reference] + self.nearby_keyframes(T_world_guess, (reference.id,),
                                                   self.config.odometry.local_keyframes - 1)

    @staticmethod
    def _local_map(keyframes: list[Keyframe]) -> LocalMap:
        """The points of `keyframes` (reference first) in the reference's optical frame."""
        reference = keyframes[0]
        parts = {'points': [], 'uv': [], 'level_scale': [], 'descriptors': [], 'views': []}
        T_reference_world = invert(reference.T_world_cam)
        for keyframe in keyframes:
            f = keyframe.features
            T_reference_keyframe = T_reference_world @ keyframe.T_world_cam
            parts['points'].append(transform_points(T_reference_keyframe, f.points_cam))
            parts['uv'].append(f.uv)
            parts['level_scale'].append(f.level_scale)
            parts['descriptors'].append(f.descriptors)
            parts['views'].append(np.broadcast_to(invert(T_reference_keyframe), (len(f), 4, 4)))
        counts = [len(k.features) for k in keyframes]
        return LocalMap(keyframes, *(np.concatenate(parts[name]) for name in
                                     ('points', 'uv', 'level_scale', 'descriptors')),
                        np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(int),
                        np.concatenate(parts['views']) if len(keyframes) > 1 else None)

    def _match_keyframes(self, features: Features, keyframes: list[Keyframe]
                         ) -> tuple[np.ndarray, int]:
        """(Mx2 (frame feature, point of the local map of the matched keyframes), how many of
        `keyframes` were matched): each frame feature's best match over the keyframes (each
        matched on its own: a point seen by two keyframes would defeat the ratio test on their
        union). The others are matched only when the reference gives fewer than
        odometry.local_map_below_matches: their cost (matching, and refinement on more points)
        buys nothing where the reference is rich."""
        below = self.config.odometry.local_map_below_matches
        found, distances, offset = [], [], 0
        for keyframe in keyframes:
            if found and below and len(found[0]) >= below:
                break
            matches, distance = self.matcher.match(features.descriptors,
                                                   keyframe.features.descriptors,
                                                   with_distance=True)
            found.append(matches + [0, offset])
            distances.append(distance)
            offset += len(keyframe.features)
        if len(found) == 1:
            return found[0], 1
        matches, distances = np.concatenate(found), np.concatenate(distances)
        order = np.lexsort((distances, matches[:, 0]))  # per frame feature, the nearest first
        matches = matches[order]
        first = np.ones(len(matches), bool)
        first[1:] = matches[1:, 0] != matches[:-1, 0]
        return matches[first], len(found)

    def _feature_estimate(self, frame, features, keyframe, init_T_keyframe_cam, stages,
                          result, rolling: '_Rolling | None' = None) -> '_Estimate | None':
        """Matching against the local map, RANSAC and the reprojection refinement; None
        (result.reason says why) when they give no estimate or one far from the motion prior."""
        cfg = self.config
        with _Timer(stages, 'matching'):
            keyframes = self._local_keyframes(keyframe,
                                              keyframe.T_world_cam @ init_T_keyframe_cam)
            matches, result.local_keyframes = self._match_keyframes(features, keyframes)
            local = self._local_map(keyframes[:result.local_keyframes])
        result.matches = len(matches)
        if len(matches) < cfg.ransac.min_inliers:
            result.cause, result.reason = FEW_MATCHES, f'{len(matches)} matches'
            return None
        source = features.points_cam[matches[:, 0]]
        target = local.points[matches[:, 1]]
        with _Timer(stages, 'ransac'):
            ransac = self.ransac.estimate(source, target)
        if ransac is None or ransac.num_inliers < cfg.ransac.min_inliers:
            result.cause = FEW_RANSAC_INLIERS
            result.reason = f'{0 if ransac is None else ransac.num_inliers} RANSAC inliers'
            return None
        result.inliers = ransac.num_inliers
        estimate = _Estimate(ransac.T_target_source, np.eye(6))
        if cfg.refinement.enabled:
            inliers = matches[ransac.inliers]
            s, t = inliers[:, 0], inliers[:, 1]
            with _Timer(stages, 'refine'):
                refined = (self._refine_rolling(estimate, frame, rolling, s, local, t)
                           if rolling is not None else None)
                if refined is not None:
                    estimate = refined
                else:
                    estimate = _Estimate(*refine_pose(
                        estimate.T, features.points_cam[s], features.uv[s], local.points[t],
                        local.uv[t], frame.intrinsics.K, cfg.refinement.pixel_sigma,
                        cfg.refinement.iterations, scale_source=features.level_scale[s],
                        scale_target=local.level_scale[t],
                        T_view_target=(None if local.T_view_reference is None
                                       else local.T_view_reference[t])))
        # a feature estimate far from the motion prior is a failure, not a jump
        deviation = invert(init_T_keyframe_cam) @ estimate.T
        if (translation_norm(deviation) > cfg.odometry.max_translation_per_frame_m
                or (np.degrees(rotation_angle(deviation))
                    > cfg.odometry.max_rotation_per_frame_deg)):
            result.cause = OFF_THE_PRIOR
            result.reason = (f'estimate {translation_norm(deviation):.2f} m / '
                             f'{np.degrees(rotation_angle(deviation)):.1f} deg '
                             f'off the motion prior')
            return None
        return estimate

    def _refine_rolling(self, estimate: '_Estimate', frame: RgbdFrame, rolling: '_Rolling',
                        s: np.ndarray, local: LocalMap, t: np.ndarray) -> '_Estimate | None':
        """The reprojection refinement with the frame's angular velocity estimated too
        (refine_pose_rolling, on the features as measured); rolling.omega becomes what it
        measured. None when it could not step or found no motion (the caller then refines
        without it, and the rows are deskewed with the prior)."""
        cfg, raw = self.config.refinement, rolling.features
        try:
            T, information, omega = refine_pose_rolling(
                estimate.T, rolling.omega, OMEGA_PRIOR_SIGMA ** -2, raw.points_cam[s],
                raw.uv[s], row_times(raw.uv[s, 1], frame.intrinsics.height, rolling.readout_s),
                local.points[t], local.uv[t], frame.intrinsics.K, cfg.pixel_sigma,
                cfg.iterations, scale_source=raw.level_scale[s],
                scale_target=local.level_scale[t],
                T_view_target=(None if local.T_view_reference is None
                               else local.T_view_reference[t]))
        except np.linalg.LinAlgError:  # too few residuals to take a step
            return None
        if np.all(np.isfinite(T)) and np.linalg.norm(omega) < MAX_OMEGA:
            rolling.omega = omega
            return _Estimate(T, information)
        return None

    def _agree(self, T_a: np.ndarray, T_b: np.ndarray, limits: str = 'correction') -> bool:
        """Two estimates of one pose agree within the limits of: 'gicp' (two GICP runs from
        different starts, odometry.agreement_*), 'prior' (an estimate and the constant-velocity
        prior, odometry.prior_agreement_*) or 'correction' (a GICP run and the features, the
        GICP correction gates)."""
        cfg = self.config
        limit_m, limit_deg = {
            'gicp': (cfg.odometry.agreement_m, cfg.odometry.agreement_deg),
            'prior': (cfg.odometry.prior_agreement_m, cfg.odometry.prior_agreement_deg),
            'correction': (cfg.gicp.max_correction_m, cfg.gicp.max_correction_deg)}[limits]
        return within(invert(T_a) @ T_b, limit_m, limit_deg)

    def _judge(self, estimate: '_Estimate', result: TrackingResult, hypothesis: str,
               geometry: bool = True) -> tuple[np.ndarray, np.ndarray, TrackingResult]:
        """The chosen estimate, TRACKED if verified, else WEAK with the cause: features without
        usable geometry need odometry.min_verified_inliers."""
        cfg = self.config.odometry
        result.hypothesis = hypothesis
        if not geometry and result.inliers < cfg.min_verified_inliers:
            result.status, result.cause = TrackingStatus.WEAK, FEW_INLIERS
            result.reason = (f'{result.inliers} feature inliers and no usable geometry'
                             + (f' ({result.reason})' if result.reason else ''))
        return estimate.T, estimate.information, result

    def _needs_keyframe(self, T_keyframe_cam: np.ndarray, result: TrackingResult, n_features: int
                        ) -> bool:
        cfg = self.config.odometry
        if translation_norm(T_keyframe_cam) > cfg.keyframe_translation_m:
            return True
        if np.degrees(rotation_angle(T_keyframe_cam)) > cfg.keyframe_rotation_deg:
            return True
        return self._few_inliers(result, n_features)

    def _few_inliers(self, result: TrackingResult, n_features: int) -> bool:
        """The keyframe rule on the inliers: fewer than keyframe_min_inlier_ratio of the
        features (the frame's or the keyframe's, the fewer)."""
        reference = max(1, min(n_features, len(self.keyframe.features)))
        return result.inliers < self.config.odometry.keyframe_min_inlier_ratio * reference

    def _from_candidate(self, frame, features, cloud, keyframe: Keyframe, candidate: _Candidate,
                        T_keyframe_cam, result: TrackingResult, stages):
        """The frame before (candidate) made the keyframe in this frame's place, and this frame
        tracked against it: (the new keyframe, T_keyframe_cam, information), with result's
        diagnostics those of that tracking; None (nothing changed) when it is not TRACKED."""
        new = Keyframe(len(self.keyframes), candidate.frame_index, candidate.stamp,
                       keyframe.T_world_cam @ candidate.T_keyframe_cam, candidate.features,
                       candidate.cloud, candidate.intrinsics)
        T_new_cam, information, step = self._register(
            frame, features, cloud, new, invert(candidate.T_keyframe_cam) @ T_keyframe_cam, stages)
        if step.status != TrackingStatus.TRACKED:
            return None
        log.info('frame %d (t=%.3f): %d inliers against keyframe %d, the frame before (%d, '
                 'with %d) became keyframe %d', frame.index, frame.stamp, result.inliers,
                 keyframe.id, candidate.frame_index, candidate.inliers, new.id)
        for name in ('matches', 'inliers', 'gicp_accepted', 'gicp_fitness', 'gicp_rmse',
                     'gicp_correction_m', 'gicp_correction_deg', 'local_keyframes', 'reason',
                     'hypothesis'):
            setattr(result, name, getattr(step, name))
        result.keyframe_from_previous = True
        self.keyframes.append(new)
        self.reference = new
        return new, T_new_cam, information

    def _add_keyframe(self, frame, features, cloud, T_world_cam) -> None:
        self.reference = Keyframe(len(self.keyframes), frame.index, frame.stamp,
                                  T_world_cam.copy(), features, cloud, frame.intrinsics)
        self.keyframes.append(self.reference)

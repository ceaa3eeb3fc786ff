"""Loop closure: candidate retrieval, geometric verification and a consistency check.

Candidates come from two places: a bag-of-words index over keyframe descriptors (appearance)
and keyframes near the current pose estimate (geometry); the keyframes just before the query are
excluded, they are its odometry neighbours anyway. A candidate becomes a loop edge only when
feature RANSAC finds enough inliers, the reprojection refinement and GICP agree with strict
fitness, the correction it implies is within the drift odometry could have accumulated, and a
second, independent loop hypothesis agrees with it through odometry. A wrong loop closure bends
the whole map, a missed one costs only drift, so every gate leans towards rejecting.
"""
from __future__ import annotations

import logging
from concurrent.futures import Future
from dataclasses import dataclass

import numpy as np

from kinect_slam.backend.place_recognition import PlaceIndex, Vocabulary
from kinect_slam.config import Config
from kinect_slam.frontend.features import Features
from kinect_slam.frontend.odometry import Keyframe, Odometry, fuse
from kinect_slam.frontend.reprojection import refine_matches
from kinect_slam.geometry import invert, rotation_angle, translation_norm, within
from kinect_slam.threads import on_thread

log = logging.getLogger(__name__)

# keyframes after the start of a vocabulary's training at which it replaces the one before
# (LoopCloser.add_keyframe): a teddy keyframe comes every 0.1 s, a training of 10-20 keyframes'
# descriptors takes 0.1-0.3 s on the core the tracking leaves
TRAINING_LAG = 3


@dataclass
class Match:
    """A verified relative pose: T_match_query maps the query camera into the match keyframe.

    information: 6x6, rotation first, left perturbation in the match keyframe's frame.
    """

    query: int
    match: int
    T_match_query: np.ndarray
    information: np.ndarray
    inliers: int
    matches: int
    score: float = 0.0
    gicp_rmse: float = 0.0

    def to_dict(self) -> dict:
        return {'query': self.query, 'match': self.match,
                'T_match_query': self.T_match_query.tolist(),
                'information': self.information.tolist(), 'inliers': self.inliers,
                'matches': self.matches}

    @classmethod
    def from_dict(cls, values: dict) -> 'Match':
        return cls(values['query'], values['match'],
                   np.asarray(values['T_match_query'], dtype=np.float64),
                   np.asarray(values['information'], dtype=np.float64), values['inliers'],
                   values['matches'])


class KeyframeVerifier:
    """Relative pose of a frame's features against a keyframe, with strict gates."""

    def __init__(self, odometry: Odometry, min_inliers: int, min_inlier_ratio: float,
                 use_gicp: bool = True, min_gicp_fitness: float = 0.5,
                 max_gicp_rmse_m: float = 0.03, fuse_gicp: bool = False,
                 max_gicp_correction: tuple[float, float] | None = None):
        """use_gicp: GICP must confirm the feature estimate (when both have clouds), moving it
        by at most max_gicp_correction (m, deg) when given (else gicp.max_correction_*);
        fuse_gicp: the result is then the information-weighted fusion of both estimates."""
        self.odometry = odometry
        self.min_inliers, self.min_inlier_ratio = min_inliers, min_inlier_ratio
        self.use_gicp = use_gicp and odometry.gicp is not None
        self.fuse_gicp = fuse_gicp
        self.max_gicp_correction = max_gicp_correction
        self.min_gicp_fitness, self.max_gicp_rmse_m = min_gicp_fitness, max_gicp_rmse_m
        self.rejections: dict[str, int] = {}

    def _reject(self, why: str) -> None:
        self.rejections[why] = self.rejections.get(why, 0) + 1

    def verify(self, features: Features, cloud, K: np.ndarray, keyframe: Keyframe,
               query_key: int = -1) -> Match | None:
        if not len(keyframe.features.descriptors):  # a keyframe with no features matches none
            self._reject('too few matches')
            return None
        matches = self.odometry.matcher.match(features.descriptors, keyframe.features.descriptors)
        if len(matches) < self.min_inliers:
            self._reject('too few matches')
            return None
        ransac = self.odometry.ransac.estimate(features.points_cam[matches[:, 0]],
                                               keyframe.features.points_cam[matches[:, 1]])
        if (ransac is None or ransac.num_inliers < self.min_inliers
                or ransac.num_inliers < self.min_inlier_ratio * len(matches)):
            self._reject('too few RANSAC inliers')
            return None
        T, information = refine_matches(ransac.T_target_source, features, keyframe.features,
                                        matches[ransac.inliers], K)
        gicp_rmse = 0.0
        if self.use_gicp and cloud is not None and keyframe.cloud is not None:
            gicp = self.odometry.gicp.register(cloud, keyframe.cloud, T)
            if (not gicp.accepted or gicp.fitness < self.min_gicp_fitness
                    or gicp.inlier_rmse > self.max_gicp_rmse_m):
                self._reject('GICP disagrees')
                return None
            if self.max_gicp_correction is not None and (
                    gicp.correction_m > self.max_gicp_correction[0]
                    or gicp.correction_deg > self.max_gicp_correction[1]):
                self._reject('GICP corrects the features too much')
                return None
            gicp_rmse = gicp.inlier_rmse
            if self.fuse_gicp:
                T, information = fuse(T, information, gicp.T_target_source,
                                      gicp.information * self.odometry.config.gicp.weight)
        return Match(query_key, keyframe.id, T, information, ransac.num_inliers, len(matches),
                     gicp_rmse=gicp_rmse)

    def best(self, features: Features, cloud, K: np.ndarray,
             keyframes: list[Keyframe]) -> Match | None:
        """The verified match with the most inliers among keyframes, or None."""
        best = None
        for keyframe in keyframes:
            match = self.verify(features, cloud, K, keyframe)
            if match is not None and (best is None or match.inliers > best.inliers):
                best = match
        return best


class LoopCloser:
    """Finds verified, consistent loop edges for each new keyframe."""

    def __init__(self, config: Config, odometry: Odometry):
        self.config = config.loop_closure
        self.odometry = odometry
        cfg = self.config
        self.verifier = KeyframeVerifier(odometry, cfg.min_inliers, cfg.min_inlier_ratio, True,
                                         cfg.min_gicp_fitness, cfg.max_gicp_rmse_m,
                                         fuse_gicp=cfg.fuse_gicp,
                                         max_gicp_correction=(cfg.max_gicp_correction_m,
                                                              cfg.max_gicp_correction_deg))
        self.index: PlaceIndex | None = None
        self._trained_on = 0  # keyframes the index's vocabulary was trained on
        self._training: tuple[int, Future] | None = None  # (keyframes, the training under way)
        self._pending: list[Match] = []  # verified hypotheses waiting for a consistent second
        self.accepted: list[Match] = []
        self.rejected_inconsistent = 0
        self.rejected_drift = 0

    # --- state -------------------------------------------------------------------------
    def state(self) -> dict:
        """Accepted and pending loops and the place vocabulary in use: JSON-able but for the
        vocabulary's `words` array ('vocabulary' is None before one is trained), and the
        keyframes a training under way began with (a restored map trains it again and uses
        it from the same keyframe on)."""
        vocabulary = None
        if self.index is not None:
            vocabulary = {'words': self.index.vocabulary.words,
                          'binary': self.index.vocabulary.binary}
        return {'loops': [m.to_dict() for m in self.accepted],
                'pending_loops': [m.to_dict() for m in self._pending],
                'vocabulary_trained_on': self._trained_on, 'vocabulary': vocabulary,
                'vocabulary_training_on': None if self._training is None else self._training[0]}

    def restore(self, state: dict) -> None:
        """Continue from state(); the keyframes are the odometry's (restored first)."""
        self.accepted = [Match.from_dict(d) for d in state['loops']]
        self._pending = [Match.from_dict(d) for d in state['pending_loops']]
        self._trained_on = state['vocabulary_trained_on']
        vocabulary = state['vocabulary']
        if vocabulary is not None:
            self.index = PlaceIndex(Vocabulary(vocabulary['words'], bool(vocabulary['binary'])))
            for keyframe in self.odometry.keyframes:
                self.index.add(keyframe.id, keyframe.features.descriptors)
        training_on = state.get('vocabulary_training_on')  # maps saved before 2026-12-25: none
        if training_on is not None:
            self._train(self.odometry.keyframes[:training_on])

    # --- place recognition -------------------------------------------------------------
    def add_keyframe(self, keyframe: Keyframe) -> None:
        """Index the new keyframe. The vocabulary is (re)trained while the map is small and
        doubling, on a thread: the keyframes in between are indexed and queried with the
        vocabulary before it (none before the first), and the new one takes over exactly
        TRAINING_LAG keyframes after its training began, waiting for it if it is not done. So
        the tracking does not stall for the training (0.1-0.3 s) and a run's loops do not
        depend on how fast the machine trained."""
        keyframes = self.odometry.keyframes
        cfg = self.config
        indexed = False
        if self._training is not None and len(keyframes) >= self._training[0] + TRAINING_LAG:
            trained_on, training = self._training
            self._training = None
            try:
                vocabulary = training.result()
            except Exception as failure:  # a library below; the vocabulary before is kept
                log.warning('place vocabulary not trained (%s): the one before is kept',
                            failure)
            else:
                self.index = PlaceIndex(vocabulary)
                for k in keyframes:
                    self.index.add(k.id, k.features.descriptors)
                self._trained_on, indexed = trained_on, True
        if self.index is not None and not indexed:
            self.index.add(keyframe.id, keyframe.features.descriptors)
        if self._training is None and len(keyframes) >= cfg.vocabulary_min_keyframes and (
                self.index is None or (len(keyframes) >= 2 * self._trained_on
                                       and self._trained_on < 64)):
            self._train(keyframes)

    def _train(self, keyframes: list[Keyframe]) -> None:
        """A vocabulary of these keyframes' descriptors, trained on a thread (add_keyframe)."""
        descriptors = np.concatenate([k.features.descriptors for k in keyframes])
        size, binary = self.config.vocabulary_size, self.odometry.extractor.binary
        # (the native matcher and numpy release the GIL)
        self._training = (len(keyframes), on_thread(
            lambda: Vocabulary.train(descriptors, size, binary), 'kinect_slam-vocabulary'))

    def candidates(self, keyframe: Keyframe, T_world_query: np.ndarray,
                   poses: dict[int, np.ndarray], exclude_recent: int | None = None) -> list[int]:
        """Keyframe ids to verify: BoW matches plus keyframes near T_world_query."""
        cfg = self.config
        recent = cfg.exclude_recent if exclude_recent is None else exclude_recent
        excluded = {k for k in poses if k > keyframe.id - recent - 1} | {keyframe.id}
        chosen: list[int] = []
        if self.index is not None:
            for key, score in self.index.query(keyframe.features.descriptors, cfg.top_k,
                                               excluded):
                if score >= cfg.min_score:
                    chosen.append(key)
        nearby = []
        for key, T in poses.items():
            if key in excluded or key in chosen:
                continue
            delta = invert(T) @ T_world_query
            if (translation_norm(delta) < cfg.spatial_radius_m
                    and np.degrees(rotation_angle(delta)) < cfg.spatial_angle_deg):
                nearby.append((translation_norm(delta), key))
        return chosen + [key for _, key in sorted(nearby)[:cfg.top_k]]

    # --- detection ---------------------------------------------------------------------
    def detect(self, keyframe: Keyframe, poses: dict[int, np.ndarray],
               path_length: dict[int, float]) -> list[Match]:
        """Loop edges to add for `keyframe` (already in `poses`, the current graph estimate).

        path_length: distance travelled up to each keyframe (m), to bound plausible drift.
        """
        T_world_query = poses[keyframe.id]
        K = keyframe.intrinsics.K
        found = []
        for key in self.candidates(keyframe, T_world_query, poses):
            match = self.verifier.verify(keyframe.features, keyframe.cloud, K,
                                         self.odometry.keyframes[key], keyframe.id)
            if match is None:
                continue
            if not self._within_drift(match, poses, path_length):
                self.rejected_drift += 1
                continue
            found.append(match)
        accepted = []
        for match in found:
            partner = self._consistent_partner(match, poses, found)
            if partner is not None:
                for m in (partner, match):
                    if all(m is not a for a in self.accepted):
                        self.accepted.append(m)
                        accepted.append(m)
            else:
                self._pending.append(match)
        # hypotheses that found no partner within a few keyframes are dropped
        self._pending = [m for m in self._pending if keyframe.id - m.query <= 3
                         and all(m is not a for a in self.accepted)]
        return accepted

    def _within_drift(self, match: Match, poses, path_length) -> bool:
        """The loop's correction must be explainable by odometry drift since the match."""
        cfg = self.config
        T_world_query_loop = poses[match.match] @ match.T_match_query
        correction = invert(poses[match.query]) @ T_world_query_loop
        travelled = abs(path_length[match.query] - path_length[match.match])
        ok = within(correction, cfg.drift_base_m + cfg.drift_per_metre * travelled,
                    cfg.drift_base_deg + cfg.drift_deg_per_metre * travelled)
        if not ok:
            log.info('loop %d->%d rejected: correction %.2f m / %.1f deg after %.1f m travelled',
                     match.query, match.match, translation_norm(correction),
                     np.degrees(rotation_angle(correction)), travelled)
        return ok

    def _consistent_partner(self, match: Match, poses, found: list[Match]) -> Match | None:
        """Another hypothesis (pending, accepted or from this query) that agrees through odometry.

        For loops q1->m1 and q2->m2: T_m1_q1 should equal T_m1_m2 T_m2_q2 T_q2_q1, where the
        m1->m2 and q2->q1 legs come from the graph (short, locally accurate chains).
        """
        cfg = self.config
        for other in self._pending + self.accepted[-10:] + found:
            if other is match or (other.query == match.query and other.match == match.match):
                continue
            predicted = (invert(poses[match.match]) @ poses[other.match] @ other.T_match_query
                         @ invert(poses[other.query]) @ poses[match.query])
            error = invert(match.T_match_query) @ predicted
            if within(error, cfg.consistency_m, cfg.consistency_deg):
                return other
        self.rejected_inconsistent += 1
        return None


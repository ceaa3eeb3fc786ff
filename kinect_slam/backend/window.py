"""The keyframe window: each new keyframe is also registered against recent keyframes that see
the same part of the scene, so its pose rests on several measurements instead of the one
tracking edge to its reference keyframe.

Candidates are the last `window.size` keyframes near the new keyframe's pose (its reference
excluded: the tracking edge joins them already), nearest first. Each registration is verified
like a loop closure (feature RANSAC, refinement, GICP that must agree, both fused) and must
agree with the tracked poses within `window.max_disagreement_*`: the window corrects small
drift, a larger difference is a wrong registration, not drift. The verified edges go into the
pose graph with loop closure on, else into pose_graph.LocalWindow.
"""
from __future__ import annotations

import logging

import numpy as np

from kinect_slam.backend.loop_closure import KeyframeVerifier, Match
from kinect_slam.config import Config
from kinect_slam.frontend.odometry import Keyframe, Odometry
from kinect_slam.geometry import invert, rotation_angle, translation_norm, within

log = logging.getLogger(__name__)


class KeyframeWindow:
    """Finds the verified edges that join a new keyframe to the keyframes of its window."""

    def __init__(self, config: Config, odometry: Odometry):
        self.config = config.window
        self.odometry = odometry
        cfg = config.loop_closure
        self.verifier = KeyframeVerifier(odometry, self.config.min_inliers,
                                         self.config.min_inlier_ratio, True,
                                         cfg.min_gicp_fitness, cfg.max_gicp_rmse_m,
                                         fuse_gicp=True)
        self.rejected_disagreement = 0

    def links(self, keyframe: Keyframe, reference_id: int | None) -> list[Match]:
        """Verified relative poses T_other_keyframe of `keyframe` to its window keyframes."""
        cfg = self.config
        found = []
        for other in self.odometry.nearby_keyframes(keyframe.T_world_cam,
                                                    (keyframe.id, reference_id), cfg.links):
            match = self.verifier.verify(keyframe.features, keyframe.cloud,
                                         keyframe.intrinsics.K, other, keyframe.id)
            if match is None:
                continue
            tracked = invert(other.T_world_cam) @ keyframe.T_world_cam
            difference = invert(tracked) @ match.T_match_query
            if not within(difference, cfg.max_disagreement_m, cfg.max_disagreement_deg):
                self.rejected_disagreement += 1
                log.debug('window edge %d-%d rejected: %.3f m / %.2f deg from the tracked poses',
                          other.id, keyframe.id, translation_norm(difference),
                          np.degrees(rotation_angle(difference)))
                continue
            found.append(match)
        return found

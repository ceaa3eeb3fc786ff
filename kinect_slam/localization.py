"""Localization of a single colour image (optionally with depth) in a saved map.

Colour only: features matched against the keyframes the place index ranks best give 2D-3D
correspondences with the keyframes' 3D points in the world; EPnP inside RANSAC, then iterative
(Levenberg-Marquardt) refinement on the inliers. With depth: 3D-3D RANSAC and the reprojection
refinement against the best keyframe. An image is reported as localized only when the inliers
are many, a large share, and agree with one place; otherwise the answer is "not localized".
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from kinect_slam.backend.loop_closure import KeyframeVerifier
from kinect_slam.backend.place_recognition import PlaceIndex, Vocabulary
from kinect_slam.config import Config, LocalizationConfig
from kinect_slam.errors import DataError, FrameError
from kinect_slam.geometry import invert, make_pose, transform_points
from kinect_slam.io.images import image_size, read_color, read_depth
from kinect_slam.slam import Slam
from kinect_slam.types import Intrinsics, RgbdFrame

log = logging.getLogger(__name__)

TUM_DEPTH_SCALE = 5000.0  # depth image units per metre of the TUM benchmark


@dataclass
class Localization:
    """Result: T_world_cam when localized; confidence in [0, 1]; reason when not."""

    localized: bool
    T_world_cam: np.ndarray | None = None
    inliers: int = 0
    correspondences: int = 0
    confidence: float = 0.0
    keyframes: list[int] = field(default_factory=list)
    reason: str = ''


class Localizer:
    """Localizes images in the keyframe database of a Slam (loaded with Slam.load)."""

    def __init__(self, slam: Slam, config: LocalizationConfig | None = None):
        """config: default the map's (slam.config.localization)."""
        if not slam.keyframes:
            raise DataError('the map has no keyframes to localize in')
        self.slam = slam
        self.config = config or slam.config.localization
        if slam.loop_closer is not None and slam.loop_closer.index is not None:
            self._index = slam.loop_closer.index
        else:  # a map saved without loop closure has no place index yet: train one now
            descriptors = np.concatenate([k.features.descriptors for k in slam.keyframes])
            self._index = PlaceIndex(Vocabulary.train(
                descriptors, slam.config.loop_closure.vocabulary_size,
                slam.odometry.extractor.binary))
            for keyframe in slam.keyframes:
                self._index.add(keyframe.id, keyframe.features.descriptors)

    def map_camera(self, width: int, height: int, source: str, hint: str) -> Intrinsics:
        """The map camera's intrinsics for an image of width x height; DataError naming
        `source` (with `hint`: how to give intrinsics) when the sizes differ."""
        camera = self.slam.keyframes[0].intrinsics
        if (camera.width, camera.height) != (width, height):
            raise DataError(f'{source}: {width}x{height} differs from the map camera\'s '
                            f'{camera.width}x{camera.height}; {hint}')
        return camera

    def _candidates(self, descriptors: np.ndarray) -> list[int]:
        return [k for k, _ in self._index.query(descriptors, self.config.top_k)]

    def localize(self, rgb: np.ndarray, intrinsics: Intrinsics,
                 depth_m: np.ndarray | None = None) -> Localization:
        """rgb: HxWx3 uint8 RGB; depth_m: optional HxW float32 metres registered to it.
        FrameError when they are not."""
        check_image(rgb, depth_m)
        try:
            intrinsics.check_size(rgb.shape[1], rgb.shape[0])
        except DataError as error:
            raise FrameError(str(error)) from None
        odometry = self.slam.odometry
        frame = RgbdFrame(0.0, rgb, depth_m if depth_m is not None else
                          np.zeros(rgb.shape[:2], np.float32), intrinsics)
        uv, descriptors, level_scale = odometry.extractor.detect(frame.gray)
        uv = odometry.extractor.undistort(uv, intrinsics)
        if len(uv) < self.config.min_inliers:
            return Localization(False, reason=f'only {len(uv)} features in the image')
        candidates = self._candidates(descriptors)
        if depth_m is not None:
            return self._localize_depth(frame, candidates)
        return self._localize_pnp(uv, descriptors, level_scale, intrinsics, candidates)

    def _localize_pnp(self, uv, descriptors, level_scale, intrinsics, candidates):
        cfg = self.config
        keyframes = self.slam.keyframes
        matcher = self.slam.odometry.matcher
        # pool matches; each image keypoint keeps the first (best-ranked keyframe) match
        taken = np.zeros(len(uv), dtype=bool)
        query, world, owner = [np.zeros(0, int)], [np.zeros((0, 3))], [np.zeros(0, int)]
        for key in candidates:
            keyframe = keyframes[key]
            matches = matcher.match(descriptors, keyframe.features.descriptors)
            matches = matches[~taken[matches[:, 0]]]
            taken[matches[:, 0]] = True
            query.append(matches[:, 0])
            world.append(transform_points(keyframe.T_world_cam,
                                          keyframe.features.points_cam[matches[:, 1]]))
            owner.append(np.full(len(matches), key))
        query, owner = np.concatenate(query), np.concatenate(owner)
        n = len(query)
        if n < cfg.min_inliers:
            return Localization(False, correspondences=n, keyframes=candidates,
                                reason=f'{n} correspondences with the map')
        image_points, world_points = uv[query], np.concatenate(world)
        scales = level_scale[query]
        K = intrinsics.K
        ok, rvec, tvec, inliers = cv2.solvePnPRansac(
            world_points, image_points, K, None, iterationsCount=1000,
            reprojectionError=cfg.reprojection_px, confidence=0.999, flags=cv2.SOLVEPNP_EPNP)
        if not ok or inliers is None or len(inliers) < cfg.min_inliers:
            count = 0 if inliers is None else len(inliers)
            return Localization(False, inliers=count, correspondences=n, keyframes=candidates,
                                reason=f'PnP found {count} inliers')
        inliers = inliers.ravel()
        rvec, tvec = cv2.solvePnPRefineLM(world_points[inliers], image_points[inliers], K, None,
                                          rvec, tvec)
        T_cam_world = make_pose(cv2.Rodrigues(rvec)[0], tvec.ravel())
        # re-score on the refined pose (scale-aware threshold)
        projected, _ = cv2.projectPoints(world_points, rvec, tvec, K, None)
        error = np.linalg.norm(projected.reshape(-1, 2) - image_points, axis=1)
        in_front = transform_points(T_cam_world, world_points)[:, 2] > 0
        inlier_mask = (error < cfg.reprojection_px * scales) & in_front
        count, ratio = int(inlier_mask.sum()), float(inlier_mask.mean())
        T_world_cam = invert(T_cam_world)
        return self._judge(T_world_cam, count, n, ratio, owner[inlier_mask], candidates)

    def _localize_depth(self, frame: RgbdFrame, candidates):
        odometry = self.slam.odometry
        features = odometry.extractor.extract(frame)
        verifier = KeyframeVerifier(odometry, self.config.min_inliers,
                                    self.config.min_inlier_ratio, use_gicp=False)
        best = verifier.best(features, None, frame.intrinsics.K,
                             [self.slam.keyframes[key] for key in candidates])
        if best is None:
            return Localization(False, keyframes=candidates, reason='no keyframe verified')
        T_world_cam = self.slam.keyframes[best.match].T_world_cam @ best.T_match_query
        return self._judge(T_world_cam, best.inliers, best.matches, best.inliers / best.matches,
                           np.full(best.inliers, best.match), candidates)

    def _judge(self, T_world_cam, inliers, correspondences, ratio, owners, candidates):
        cfg = self.config
        result = Localization(False, T_world_cam, inliers, correspondences, keyframes=candidates)
        # confidence grows with the inlier count and share, saturating
        result.confidence = float(min(1.0, inliers / (4.0 * cfg.min_inliers))
                                  * min(1.0, ratio / 0.6))
        if inliers < cfg.min_inliers or ratio < cfg.min_inlier_ratio:
            result.reason = f'{inliers} inliers of {correspondences} ({ratio:.0%})'
            return result
        # the camera must be near the keyframes that supplied most inliers
        main_keyframe = self.slam.keyframes[int(np.bincount(owners).argmax())]
        distance = float(np.linalg.norm(main_keyframe.T_world_cam[:3, 3] - T_world_cam[:3, 3]))
        if distance > cfg.max_distance_from_keyframe_m:
            result.reason = f'pose {distance:.2f} m from the keyframe it matched'
            return result
        result.localized = True
        return result


    def localize_file(self, image_path: str | Path, depth_path: str | Path | None = None,
                      depth_scale: float = TUM_DEPTH_SCALE,
                      intrinsics: Intrinsics | None = None) -> Localization:
        """Localize a colour image file (with its registered depth image, if given: 16-bit
        with depth_scale units per metre, or 32-bit float metres). intrinsics default to the map
        camera's, which needs the image to have its size; DataError names the file at fault."""
        given = intrinsics is not None
        if not given:  # an image of another size is refused before it is decoded
            intrinsics = self.map_camera(*image_size(image_path), str(image_path),
                                         'give --intrinsics fx,fy,cx,cy[,k1,k2,p1,p2[,k3]]')
        rgb = read_color(image_path)
        height, width = rgb.shape[:2]
        if given:
            intrinsics = intrinsics.with_size(width, height).validate('--intrinsics')
            if self.slam.keyframes[0].intrinsics.distorted and not intrinsics.distorted:
                log.info('%s: --intrinsics give no lens distortion (the map camera has one): '
                         'the image is taken as undistorted', image_path)
        depth = None
        if depth_path is not None:
            depth = read_depth(depth_path, depth_scale, size=(width, height))
        return self.localize(rgb, intrinsics, depth)


def check_image(rgb, depth_m=None) -> None:
    """FrameError unless rgb is HxWx3 uint8 and depth_m None or HxW float32 of its size."""
    if not (isinstance(rgb, np.ndarray) and rgb.ndim == 3 and rgb.shape[2] == 3
            and rgb.dtype == np.uint8 and rgb.size):
        raise FrameError(f'image: rgb must be an HxWx3 uint8 array, got '
                         f'{getattr(rgb, "shape", type(rgb).__name__)}')
    if depth_m is not None and not (isinstance(depth_m, np.ndarray)
                                    and depth_m.shape == rgb.shape[:2]
                                    and depth_m.dtype == np.float32):
        raise FrameError(f'image: depth_m must be an HxW float32 array of the image\'s size, '
                         f'got {getattr(depth_m, "shape", type(depth_m).__name__)}')


def localize_image(map_path, rgb: np.ndarray, intrinsics: Intrinsics | None = None,
                   depth_m: np.ndarray | None = None, config: Config | None = None
                   ) -> Localization:
    """Load the map at map_path and localize one image.

    `intrinsics` default to the map camera's, which needs the image to have its size.
    """
    check_image(rgb, depth_m)
    localizer = Localizer(Slam.load(map_path, config))
    height, width = rgb.shape[:2]
    if intrinsics is None:
        intrinsics = localizer.map_camera(width, height, 'image', 'pass its intrinsics')
    return localizer.localize(rgb, intrinsics.with_size(width, height).validate(), depth_m)

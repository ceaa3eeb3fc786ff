"""Typed configuration: one section per stage, loaded from YAML, unknown keys rejected.

The same dotted names (`section.key`) serve the YAML file, the CLI and ROS parameters. Each key
declares its allowed values beside its default (`setting(default, rule)`); numbers must be
finite. `Config.set` checks a key's type and rule, `Config.validate` every key and the rules
that tie keys together, so a YAML file, `--set`, a CLI flag and a ROS parameter all get the
same one-line ConfigError naming the key, the value and what is allowed.
"""
from __future__ import annotations

import dataclasses
import functools
import math
import re
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np
import yaml

from kinect_slam.errors import ConfigError, KinectSlamError, first_line
from kinect_slam.files import require_regular_file, write_text_atomic


class _Loader(yaml.SafeLoader):
    """PyYAML's safe loader with YAML 1.2's floats: `1e-3` and `1E6` are numbers, as users
    write them (YAML 1.1 wants a dot, `1.0e-3`, and reads the others as text: 'must be a
    number, got '1e-3''), and a key twice in one mapping refused (PyYAML keeps the last one:
    a batch SPEC's second configuration of one name replaced the first without a word);
    everything else as safe_load reads it."""

    def construct_mapping(self, node, deep=False):
        seen = set()
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=deep)
            if not isinstance(key, (str, int, float, bool)):
                continue  # unhashable keys are safe_load's to refuse
            if key in seen:
                raise yaml.constructor.ConstructorError(
                    None, None, f'the key {key!r} twice in one mapping', key_node.start_mark)
            seen.add(key)
        return super().construct_mapping(node, deep)


_Loader.add_implicit_resolver(
    'tag:yaml.org,2002:float',
    re.compile(r'^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$'), list('-+0123456789'))


def _load_yaml(text: str):
    return yaml.load(text, Loader=_Loader)  # noqa: S506 - _Loader is a SafeLoader


@dataclass(frozen=True)
class Rule:
    """The values a config key allows: numbers from low to high (either end open or absent),
    or one of `choices`."""

    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False
    choices: tuple[str, ...] = ()

    def allows(self, value: Any) -> bool:
        if self.choices:
            return value in self.choices
        if self.low is not None and (value <= self.low if self.low_open else value < self.low):
            return False
        return self.high is None or (value < self.high if self.high_open else value <= self.high)

    def describe(self) -> str:
        """'> 0', '>= 1', 'in (0, 1)', 'one of orb, sift, surf'."""
        if self.choices:
            return 'one of ' + ', '.join(self.choices)
        if self.high is None:
            return f'{">" if self.low_open else ">="} {self.low:g}'
        return (f'in {"(" if self.low_open else "["}{self.low:g}, {self.high:g}'
                f'{")" if self.high_open else "]"}')


def above(low: float) -> Rule:
    return Rule(low, low_open=True)


def at_least(low: float) -> Rule:
    return Rule(low)


def one_of(*choices: str) -> Rule:
    return Rule(choices=choices)


PROBABILITY = Rule(0, 1, low_open=True, high_open=True)
FRACTION = Rule(0, 1)


def setting(default: Any, rule: Rule) -> Any:
    """A config field with its default and its rule (read back by Config.set)."""
    return field(default=default, metadata={'rule': rule})


@dataclass
class DataConfig:
    """How sources are read."""

    # s, colour/depth association window (TUM's default)
    association_max_diff: float = setting(0.02, above(0))
    # depth units per metre; None = source default
    depth_scale: float | None = setting(None, above(0))
    max_frames: int | None = setting(None, at_least(1))  # read only the source's first N frames
    # apply a bag's or camera topic's CameraInfo distortion (plumb_bob d) to the keypoints: for
    # raw colour images with depth registered to K's pinhole image (Kinect v1). Off by default:
    # a ROS camera_info describes the raw image also when the rectified one is subscribed to
    camera_info_distortion: bool = False
    # s, a rolling-shutter colour camera's readout (first row to last; 0: global shutter); None
    # = the source's: a Kinect's 0.0305 for TUM's freiburg folders (types.KINECT_READOUT_S), a
    # synthetic sequence's own, 0 for other folders, bags and ROS topics (whose camera it is not
    # known to be: a Kinect, or TUM's bags, want 0.0305)
    readout_s: float | None = setting(None, Rule(0, 1))
    # MiB of decompressed ROS 1 bag chunks the opening pass keeps for playback (bz2 paid once
    # for them instead of twice); 256: about 120 VGA frames
    bag_cache_mb: float = setting(256.0, at_least(0))


@dataclass
class FeaturesConfig:
    """Keypoints and descriptors, and how they are matched."""

    type: str = setting('orb', one_of('orb', 'sift', 'surf'))
    max_features: int = setting(1000, Rule(1, 100_000))  # more: OpenCV's bad_alloc
    grid: bool = False  # spatially even detection (grid bucketing)
    orb_scale_factor: float = setting(1.2, above(1))
    orb_levels: int = setting(8, Rule(1, 32))  # 1.2**31: a 640x480 image is 2x2 pixels
    orb_fast_threshold: int = setting(20, at_least(0))
    surf_hessian_threshold: float = setting(100.0, at_least(0))
    surf_isotropic: bool = True  # own SURF: Hessian also from the image turned 45 degrees
    ratio: float = setting(0.8, Rule(0, 1, low_open=True))  # Lowe's ratio test
    mutual: bool = True  # keep only mutual nearest neighbours
    min_depth_m: float = setting(0.3, at_least(0))
    max_depth_m: float = setting(5.0, above(0))
    # undistort keypoints with the camera's distortion coefficients (TUM fr1/fr2, --intrinsics
    # with k1,k2,p1,p2[,k3]); fr1/rpy odometry 4.0 -> 3.0 cm ATE (mean of 4 RANSAC seeds)
    undistort: bool = True


@dataclass
class RansacConfig:
    """3D-3D RANSAC with a closed-form rigid fit."""

    method: str = setting('umeyama', one_of('umeyama', 'horn'))
    # at 1 m; grows with depth squared like Kinect noise
    inlier_threshold_m: float = setting(0.03, above(0))
    max_iterations: int = setting(500, at_least(1))
    confidence: float = setting(0.999, PROBABILITY)
    min_inliers: int = setting(15, at_least(3))
    seed: int = setting(0, at_least(0))


@dataclass
class RefinementConfig:
    """Motion-only refinement on reprojection error of the RANSAC inliers."""

    enabled: bool = True
    pixel_sigma: float = setting(1.0, above(0))  # px, keypoint position noise
    iterations: int = setting(10, at_least(1))


@dataclass
class GicpConfig:
    """Generalized-ICP refinement on depth clouds, weighted by the Kinect noise model.

    Points are taken on a grid of the depth image, one per sample_every x sample_every cells of
    grid_step_deg (an angle, so the density does not depend on the image resolution); see
    kinect_slam/frontend/registration.py for the noise model and how the result is fused.
    """

    enabled: bool = True
    # what computes the registration: the native helper (open3d's GICP, without open3d; open3d
    # is used when the helper is not built) or open3d itself
    backend: str = setting('native', one_of('native', 'open3d'))
    # depth grid the local planes are fitted on (4 px at fx 535)
    grid_step_deg: float = setting(0.43, above(0))
    # one point per sample_every grid cells (both axes): 12 px at fx 535
    sample_every: int = setting(3, at_least(1))
    # grid cells per side of the local-plane window (covers a sample cell)
    normal_window: int = setting(5, at_least(3))
    min_depth_m: float = setting(0.3, at_least(0))
    max_depth_m: float = setting(4.0, above(0))
    # drop surfaces seen more obliquely, and depth edges
    max_incidence_deg: float = setting(75.0, Rule(0, 90, True, True))
    lateral_sigma_px: float = setting(1.0, above(0))  # depth-pixel position noise across the ray
    # sliding freedom within the local plane, in sample spacings
    tangent_scale: float = setting(3.0, above(0))
    # weight of the plane fit's residual along the normal
    roughness_scale: float = setting(1.0, at_least(0))
    # Tukey kernel on whitened residuals (sigmas); 0 = least squares
    robust_k: float = setting(3.0, at_least(0))
    max_correspondence_m: float = setting(0.04, above(0))
    max_iterations: int = setting(5, at_least(1))  # the feature estimate is a close initial guess
    min_fitness: float = setting(0.3, FRACTION)  # fraction of source points with a correspondence
    # larger GICP corrections of the feature estimate are rejected
    max_correction_m: float = setting(0.05, above(0))
    max_correction_deg: float = setting(3.0, above(0))
    variance_factor: bool = True  # rescale the information by the a-posteriori noise level
    # so the information grows at most 20x over the model's
    min_variance_factor: float = setting(0.05, above(0))
    weight: float = setting(1.0, at_least(0))  # extra factor on the GICP information when fusing
    # GICP aligns the depth alone, and a Kinect's depth geometry may not be the colour
    # camera's: under a turn R its translation is then off as if the depth camera sat at c
    # from the colour camera's centre, by (R - I) c (fr1/rpy, GICP converged from the motion
    # capture's pose over 5-frame steps: 2.1 cm RMS off, c of 5.5 cm; teddy: 0.44 cm, c of
    # 0.4 cm). With lever on, tracking estimates c from the frames that both the features and
    # GICP registered (t_features - t_gicp = (R - I) c, least squares with a zero-mean prior
    # of lever_prior_m per axis) and adds (|c|^2 / 3) (R - I)(R - I)^T to GICP's translation
    # covariance before fusing the two. None: on for odometry alone (loop_closure off, as in
    # rgbd_odometry), off with loop closure, where it measured worse (docs/measurements.md:
    # Tracking on hard data)
    lever: bool | None = None
    lever_prior_m: float = setting(0.01, above(0))


@dataclass
class OdometryConfig:
    """Frame-to-keyframe tracking and keyframe selection."""

    keyframe_translation_m: float = setting(0.10, above(0))
    keyframe_rotation_deg: float = setting(10.0, above(0))
    # new keyframe when inliers fall below this share
    keyframe_min_inlier_ratio: float = setting(0.2, FRACTION)
    # Where that rule fires, the frame tracks poorly against its keyframe (on fr1/rpy such
    # frames were 1.57 cm off, median, against 0.42 cm for the frames that became no keyframe):
    # the frame before, when it tracked better against the same keyframe, becomes the keyframe
    # instead and the frame is tracked again against it. false: the frame itself. None: true
    # for odometry alone (loop_closure off), false with loop closure. On with loop closure
    # too since the bundle adjustment: fr1/rpy full SLAM no gross step in any seed (0.75 a
    # seed without), 1.58 -> 1.60 cm, the synthetic loop 0.62 -> 0.52 cm
    # (docs/measurements.md: Tracking on hard data)
    keyframe_from_previous: bool | None = True
    constant_velocity: bool = True
    # larger jumps are treated as tracking failures
    max_translation_per_frame_m: float = setting(0.3, above(0))
    max_rotation_per_frame_deg: float = setting(30.0, above(0))
    # The gross-error guard: a frame is tracked (and may become a keyframe) only when the
    # evidence agrees; else it is weak (or lost), counted by cause. false: the old behaviour
    # (features kept whenever GICP disagrees with them), for comparison.
    verify: bool = True
    # keyframes the features are matched against (1: the reference)
    local_keyframes: int = setting(2, at_least(1))
    # the others are matched too only when the reference gives fewer matches (0: always)
    local_map_below_matches: int = setting(200, at_least(0))
    # fewer feature inliers cannot verify a pose on their own
    min_verified_inliers: int = setting(40, at_least(3))
    agreement_m: float = setting(0.01, above(0))  # two GICP runs from different starts agree
    agreement_deg: float = setting(0.5, above(0))
    # an estimate further than this from the constant-velocity prediction is checked by GICP
    # from the prediction (handheld on fr1/rpy, 58 deg/s median: at most 5.8 cm and 4 degrees)
    prior_agreement_m: float = setting(0.05, above(0))
    prior_agreement_deg: float = setting(5.0, above(0))
    # GICP from the prior overrules features GICP confirmed only with this much more fitness
    arbiter_fitness_margin: float = setting(0.1, at_least(0))
    # 0: every keyframe keeps its features and cloud. N > 0: only the last N do, older ones keep
    # their pose (bounded memory for odometry running for hours, as in the rgbd_odometry node);
    # needs loop_closure and mapping off; such a Slam cannot be saved, and its trajectory holds
    # the latest 10 000 frames.
    keep_keyframes: int = setting(0, at_least(0))


@dataclass
class LoopClosureConfig:
    """Place recognition, geometric verification and the pose graph."""

    enabled: bool = True
    # visual words, trained on the fly from the map's descriptors
    vocabulary_size: int = setting(500, at_least(2))
    vocabulary_min_keyframes: int = setting(5, at_least(1))
    top_k: int = setting(5, at_least(1))  # BoW candidates per query
    min_score: float = setting(0.05, FRACTION)  # cosine similarity of tf-idf histograms
    # keyframes just before the query are neighbours anyway
    exclude_recent: int = setting(8, at_least(0))
    # candidates near the current pose estimate too
    spatial_radius_m: float = setting(0.6, at_least(0))
    spatial_angle_deg: float = setting(35.0, at_least(0))
    min_inliers: int = setting(40, at_least(3))  # feature RANSAC inliers to accept a loop
    min_inlier_ratio: float = setting(0.3, FRACTION)  # inliers per match
    # of correspondences within gicp.max_correspondence_m
    max_gicp_rmse_m: float = setting(0.04, above(0))
    min_gicp_fitness: float = setting(0.3, FRACTION)
    fuse_gicp: bool = False  # the loop edge fuses GICP's estimate (else features only)
    # A loop edge is the features' estimate; GICP from it must land this close (stricter than
    # gicp.max_correction_*: a loop is optional, an imprecise one bends the whole graph)
    max_gicp_correction_m: float = setting(0.03, above(0))
    max_gicp_correction_deg: float = setting(2.0, above(0))
    # the loop may correct at most this much drift per metre
    drift_per_metre: float = setting(0.1, at_least(0))
    drift_base_m: float = setting(0.05, at_least(0))
    drift_base_deg: float = setting(3.0, at_least(0))
    drift_deg_per_metre: float = setting(5.0, at_least(0))
    # two loop hypotheses must agree this well through odometry
    consistency_m: float = setting(0.05, at_least(0))
    consistency_deg: float = setting(2.0, at_least(0))
    # Cauchy kernel width of loop edges, in whitened residuals: wider than the typical one, or a
    # true loop is treated as an outlier (measured on fr1/rpy: scaled NEES of accepted loops
    # about 16, a whitened residual of about 4)
    cauchy_scale: float = setting(3.0, above(0))
    # registration information assumes independent residuals
    information_scale: float = setting(0.01, above(0))
    # loop edges worse than this after optimization are removed
    max_loop_residual_m: float = setting(0.1, above(0))
    max_loop_residual_deg: float = setting(5.0, above(0))


@dataclass
class WindowConfig:
    """The keyframe window (kinect_slam/backend/window.py): each new keyframe is also
    registered against nearby recent keyframes and the window is optimized (in the pose graph,
    or, with loop closure off, in a sliding window of its own)."""

    enabled: bool = True
    # recent keyframes a new keyframe may be linked to (and the sliding window)
    size: int = setting(10, at_least(2))
    links: int = setting(3, at_least(1))  # registrations per new keyframe, nearest first
    # candidates within this of the new keyframe's pose
    max_distance_m: float = setting(1.0, above(0))
    max_angle_deg: float = setting(45.0, above(0))
    min_inliers: int = setting(30, at_least(3))  # feature RANSAC inliers of a window edge
    min_inlier_ratio: float = setting(0.3, FRACTION)
    # an edge this far from the tracked poses is wrong
    max_disagreement_m: float = setting(0.05, above(0))
    max_disagreement_deg: float = setting(3.0, above(0))
    # With loop closure on, the window refines each new keyframe's tracking edge, and only
    # that edge enters the pose graph; true: the window edges enter it too. Window edges share
    # the sensor's biases with the tracking edges (depth distortion), so counting them as
    # independent stiffens the graph against the loops that correct that drift.
    in_pose_graph: bool = False


@dataclass
class BundleConfig:
    """The bundle adjustment at the end of a run whose pose graph has loops
    (kinect_slam/backend/bundle.py): the keyframe poses and the points their features share,
    solved with the pose graph's edges, each kind of measurement (and each keyframe's bearings)
    weighted by the noise it shows (variance components). On fr1/rpy full SLAM 2.05 -> 1.50 cm
    (seeds 0-3)."""

    enabled: bool = True
    # a feature match between two keyframes an edge joins makes them share a point where the
    # optimized poses agree with it this well
    max_distance_m: float = setting(0.04, above(0))
    max_reprojection_px: float = setting(8.0, above(0))
    huber: float = setting(1.345, above(0))  # kernel width, in whitened residuals
    # solutions at most: the weights are measured again after each (on fr1/rpy the keyframes'
    # settle in 9-12, the kinds' in 3-4)
    rounds: int = setting(12, at_least(1))
    # a larger problem keeps the points seen most often, up to this many observations (0: no
    # limit; metrics.json's bundle_adjustment has observations_found). The cost is about linear
    # in the observations, with the rounds (on synthetic rings 0.85 s for 8600, 20 s for
    # 211000): this bounds the solve at the end of a long run (and of rgbd_slam's
    # save_on_shutdown) to about 50 s on the CI machine type; the matching that finds the
    # observations comes before it
    max_observations: int = setting(500_000, at_least(0))


@dataclass
class RelocalizationConfig:
    """Recovery after tracking is lost: the frame is verified against the keyframe database."""

    enabled: bool = True
    after_lost_frames: int = setting(1, at_least(1))
    min_inliers: int = setting(30, at_least(3))
    min_inlier_ratio: float = setting(0.3, FRACTION)  # RANSAC inliers per feature match


@dataclass
class LocalizationConfig:
    """Localization of single images in a saved map (kinect_slam.localization)."""

    top_k: int = setting(3, at_least(1))  # keyframes whose points are pooled
    min_inliers: int = setting(30, at_least(4))  # PnP needs 4 points
    min_inlier_ratio: float = setting(0.3, FRACTION)
    # PnP RANSAC threshold at the finest pyramid level
    reprojection_px: float = setting(3.0, above(0))
    # the image must be taken near what it matched
    max_distance_from_keyframe_m: float = setting(1.5, above(0))


@dataclass
class OctreeConfig:
    """OctoMap parameters (defaults: octomap_server's)."""

    # m, edge of the finest voxel. Finer is not a finer map of Kinect depth (its noise is
    # about 1 cm at 1 m): 3 synthetic frames took 1.3 GB at 1 cm, 3.9 GB at 5 mm, 17 GB at
    # 2 mm, and 0.1 mm ended the process in OctoMap's std::bad_alloc
    resolution: float = setting(0.05, at_least(0.01))
    max_range: float = 4.0  # m; longer rays are cut here and only mark free space; <= 0: unlimited
    # probability an endpoint's voxel is occupied, per measurement
    prob_hit: float = setting(0.7, Rule(0.5, 1, True, True))
    # probability a crossed voxel is occupied, per measurement
    prob_miss: float = setting(0.4, Rule(0, 0.5, True, True))
    # probabilities are clamped to [clamp_min, clamp_max]
    clamp_min: float = setting(0.12, PROBABILITY)
    clamp_max: float = setting(0.97, PROBABILITY)
    # One endpoint per voxel before ray casting (what OctoMap's `discretize` option does, done in
    # numpy): the same occupied voxels, and 3-10x fewer rays for a dense depth image.
    prefilter: bool = True
    # Apply each cloud's voxel updates in the tree's order with OctoMap's own functions (the
    # native helper, kinect_slam/octree_native.py): the same tree as OctoMap's insertPointCloud,
    # about 4x faster. Falls back to insertPointCloud when the helper is not built.
    sorted_insert: bool = True


@dataclass
class GridConfig:
    """How the octree becomes a 2D grid for a ground robot (world z, metres)."""

    floor_clearance: float = 0.05  # bottom of the height band: voxels below (floor) are ignored
    robot_height: float = setting(1.0, above(0))  # top of the height band
    robot_radius: float = setting(0.2, at_least(0))  # obstacles are inflated by this for planning


@dataclass
class MappingConfig:
    """The occupancy octree, 2D grid and dense outputs built from keyframes.

    The map frame is z-up: its origin is on the floor below the first camera, x along that
    camera's viewing direction, y to its left. While mapping, the first camera is taken as level
    and camera_height_m above the floor; offline runs then level the frame on the floor seen in
    the keyframes (level_floor) and rebuild the map in it. A robot passes its camera mounting
    instead (the ROS node), and that frame is kept.
    """

    enabled: bool = True
    depth_stride: int = setting(4, at_least(1))  # depth pixels sampled per keyframe for the octree
    # first camera above the floor, until the floor is found
    camera_height_m: float = setting(1.0, at_least(0))
    level_floor: bool = True  # at the end of a run, put the map frame on the floor plane
    # floor normals sought within this of the first camera's up
    floor_max_tilt_deg: float = setting(35.0, Rule(0, 90, True, True))
    rebuild_on_loop: bool = True  # re-insert keyframes at their optimized poses after a loop
    # ... unless no keyframe's points moved more than this many voxels (octree.resolution)
    # since they were inserted (also at the end of a run); 0: whenever a pose changed at all
    rebuild_tolerance: float = setting(0.25, at_least(0))
    keep_images: bool = True  # keyframe images for cloud.ply / mesh.ply
    cloud_voxel_m: float = setting(0.01, above(0))
    # Kinect depth noise grows with z^2: the cloud uses near depth
    cloud_max_depth_m: float = setting(3.0, above(0))
    # mesh.ply (Poisson) too: optional, it costs seconds at the end of a run (teddy 0-149: 3-7 s,
    # more than writing every other result)
    mesh: bool = False
    # Poisson runs on this coarser cloud (time grows with points)
    mesh_voxel_m: float = setting(0.02, above(0))
    poisson_depth: int = setting(8, Rule(1, 16))
    # share of lowest-density mesh vertices trimmed
    density_quantile: float = setting(0.05, Rule(0, 1, high_open=True))


@dataclass
class Config:
    """The whole configuration tree."""

    data: DataConfig = field(default_factory=DataConfig)
    features: FeaturesConfig = field(default_factory=FeaturesConfig)
    ransac: RansacConfig = field(default_factory=RansacConfig)
    refinement: RefinementConfig = field(default_factory=RefinementConfig)
    gicp: GicpConfig = field(default_factory=GicpConfig)
    odometry: OdometryConfig = field(default_factory=OdometryConfig)
    loop_closure: LoopClosureConfig = field(default_factory=LoopClosureConfig)
    window: WindowConfig = field(default_factory=WindowConfig)
    bundle: BundleConfig = field(default_factory=BundleConfig)
    relocalization: RelocalizationConfig = field(default_factory=RelocalizationConfig)
    localization: LocalizationConfig = field(default_factory=LocalizationConfig)
    mapping: MappingConfig = field(default_factory=MappingConfig)
    octree: OctreeConfig = field(default_factory=OctreeConfig)
    grid: GridConfig = field(default_factory=GridConfig)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def flat(self) -> dict[str, Any]:
        """{'section.key': value} for every key (the ROS parameter names)."""
        return {f'{section}.{key}': value
                for section, values in self.to_dict().items() for key, value in values.items()}

    def set(self, dotted: str, value: Any) -> None:
        """Set one key by its dotted name, checking its type and rule. Rules that tie keys
        together are checked by validate(), once a batch of keys is set."""
        section_name, _, key = dotted.partition('.') if isinstance(dotted, str) else ('', '', '')
        if section_name not in SECTIONS or not key:
            raise ConfigError(_unknown_key(str(dotted)))
        section = getattr(self, section_name)
        fields = {f.name: f for f in dataclasses.fields(section)}
        if key not in fields:
            raise ConfigError(_unknown_key(dotted))
        setattr(section, key, checked_value(dotted, value, fields[key], type(section)))

    def validate(self) -> 'Config':
        """Check every key (also those assigned as attributes, which are then of their key's
        type: a numpy number becomes a Python one) and the rules between keys; returns self.
        ConfigError names the key, its value and what is allowed, or an attribute assigned
        that is no key (a misspelt one would otherwise be ignored)."""
        for name in vars(self):
            if name not in SECTIONS:
                raise ConfigError(f'unknown config section {name!r} (assigned as an attribute)')
        for section_field in dataclasses.fields(self):
            section = getattr(self, section_field.name)
            keys = {f.name for f in dataclasses.fields(section)}
            for name in vars(section):
                if name not in keys:
                    raise ConfigError(f'{_unknown_key(f"{section_field.name}.{name}")} '
                                      f'(assigned as an attribute)')
            for key_field in dataclasses.fields(section):
                dotted = f'{section_field.name}.{key_field.name}'
                setattr(section, key_field.name, checked_value(
                    dotted, getattr(section, key_field.name), key_field, type(section)))
        flat = self.flat()
        for low, high in ORDERED_KEYS:
            if not flat[low] < flat[high]:
                raise ConfigError(f'{low} ({shown(flat[low])}) must be below {high} '
                                  f'({shown(flat[high])})')
        return self

    def apply_overrides(self, overrides: Iterable[str]) -> 'Config':
        """Apply 'section.key=value' overrides (the value in YAML syntax: 0.5, true, orb, null)
        in order, then validate(); returns self. ConfigError names the override at fault."""
        for item in overrides:
            key, sep, value = item.partition('=')
            if not sep or not key.strip():
                raise ConfigError(f'--set {item!r}: expected SECTION.KEY=VALUE')
            try:
                parsed = _load_yaml(value)
            except yaml.YAMLError:
                raise ConfigError(f'--set {item!r}: the value is not valid YAML') from None
            self.set(key.strip(), parsed)
        return self.validate()

    @classmethod
    def from_dict(cls, values: dict[str, Any] | None, source: str = 'config',
                  lines: dict[str, int] | None = None) -> 'Config':
        """The defaults updated by {section: {key: value}}, validated. ConfigError names
        `source` (with the line of the key, from `lines`: {'section.key': line})."""
        lines = lines or {}
        config = cls()
        if not isinstance(values, (dict, type(None))):
            raise ConfigError(f'{source}: expected a mapping of sections, got '
                              f'{type(values).__name__}')
        for section_name, section_values in (values or {}).items():
            where = _where(source, lines, str(section_name))
            if section_name not in SECTIONS and not (isinstance(section_values, dict)
                                                     and section_values):  # `bogus: {}`
                raise ConfigError(f'{where}: {_unknown_key(str(section_name))} (a section; '
                                  f'sections: {", ".join(sorted(SECTIONS))})')  # (a key of
                # one is named by set() below, as unknown keys of known sections are)
            if section_values is None:  # `features:` with every key commented out
                continue
            if not isinstance(section_values, dict):
                raise ConfigError(f'{where}: section {section_name!r} must be a mapping')
            for key, value in section_values.items():
                dotted = f'{section_name}.{key}'
                try:
                    config.set(dotted, value)
                except ConfigError as error:
                    raise ConfigError(f'{_where(source, lines, dotted)}: {error}') from None
        try:
            return config.validate()
        except ConfigError as error:
            raise ConfigError(f'{source}: {error}') from None


SECTIONS = frozenset(f.name for f in dataclasses.fields(Config))
# Sections renamed when the vocabulary was made one (-ize, as ROS writes it): old configs and
# saved maps are refused with the new name.
RENAMED_SECTIONS = {'relocalisation': 'relocalization', 'localisation': 'localization'}


def _unknown_key(dotted: str) -> str:
    section, _, key = dotted.partition('.')
    if section in RENAMED_SECTIONS:
        return (f'unknown config key {dotted!r}: section {section!r} is now '
                f'{RENAMED_SECTIONS[section]!r}')
    return f'unknown config key {dotted!r}'


def coerce_value(name: str, value: Any, hint: Any) -> Any:
    """value checked against the type hint (bool, int, float, str or Optional of one); ints are
    accepted for floats. ConfigError names `name`."""
    args = typing.get_args(hint)
    optional = type(None) in args
    if optional:
        if value is None:
            return None
        hint = next(a for a in args if a is not type(None))
    if hint is bool:
        if isinstance(value, (bool, np.bool_)):
            return bool(value)
        raise ConfigError(f'{name} must be true or false, got {shown(value)}')
    if isinstance(value, np.integer):  # numpy numbers (a sweep's np.arange) as Python's
        value = int(value)
    elif isinstance(value, np.floating):  # float32's 0.05 as 0.05, not 0.0500000007...
        value = float(str(value)) if value.dtype.itemsize < 8 else float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f'{name} must be an integer, got {shown(value)}')
        if not -2 ** 31 <= value < 2 ** 31:  # what the C libraries below take
            raise ConfigError(f'{name} must be a 32-bit integer, got {shown(value)}')
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f'{name} must be a number, got {shown(value)}')
        try:
            return float(value)
        except OverflowError:  # an integer beyond any float
            raise ConfigError(f'{name} must be a finite number, got {shown(value)}') from None
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f'{name} must be a string, got {shown(value)}')
        return value
    raise ConfigError(f'{name}: unsupported type {hint}')


@functools.lru_cache(maxsize=None)
def _type_hints(section: type) -> dict[str, Any]:
    """The section's resolved field types (typing.get_type_hints evaluates every annotation
    each call: a validation of all keys took 50 ms that way)."""
    return typing.get_type_hints(section)


def checked_value(name: str, value: Any, key_field: dataclasses.Field, section: type) -> Any:
    """value coerced to the key's type (coerce_value), finite if a number, within the key's
    rule. ConfigError names `name`, the value and what is allowed."""
    value = coerce_value(name, value, _type_hints(section)[key_field.name])
    rule = key_field.metadata.get('rule')
    if isinstance(value, float) and not math.isfinite(value):
        wanted = 'a finite number' + (f' {rule.describe()}' if rule is not None else '')
        raise ConfigError(f'{name} must be {wanted}, got {shown(value)}')
    if value is not None and rule is not None and not rule.allows(value):
        raise ConfigError(f'{name} must be {rule.describe()}, got {shown(value)}')
    return value


# (low, high): the first key must stay below the second (checked by Config.validate)
ORDERED_KEYS = (('features.min_depth_m', 'features.max_depth_m'),
                ('gicp.min_depth_m', 'gicp.max_depth_m'),
                ('octree.clamp_min', 'octree.clamp_max'),
                ('grid.floor_clearance', 'grid.robot_height'))


def shown(value: Any, limit: int = 40) -> str:
    """repr of a value for a one-line message, shortened."""
    text = repr(value)
    return text if len(text) <= limit else text[:limit - 3] + '...'


def _where(source: str, lines: dict[str, int], dotted: str) -> str:
    """`source:line` of a key when its line is known, else `source`."""
    return f'{source}:{lines[dotted]}' if dotted in lines else source


def load_config(path: str | Path | None = None) -> Config:
    """Config from a YAML file (None: defaults), validated. ConfigError names the file and the
    line of the key at fault (unknown keys, wrong types, values outside their rule)."""
    if path is None:
        return Config()
    path = Path(path)
    values, lines = read_yaml(path, ConfigError, 'config', with_lines=True)
    if values is not None and not isinstance(values, dict):
        raise ConfigError(f'{path}: top level must be a mapping of sections')
    return Config.from_dict(values, source=str(path), lines=lines)


def read_yaml(path: Path, error: type[KinectSlamError], what: str, with_lines: bool = False
              ) -> Any:
    """The parsed YAML file; `error` naming the file (and `what` it should hold) in one line,
    with the line and column of a syntax error, when it cannot be read or parsed.

    with_lines: return (parsed, {'key.subkey': line}) with the 1-based line of every mapping key
    (nested keys dotted), for messages about a key's value.
    """
    require_regular_file(path, error)
    try:
        text = Path(path).read_bytes().decode('utf-8')
        parsed = _load_yaml(text)
        lines = _key_lines(yaml.compose(text, Loader=_Loader)) if with_lines else {}
    except OSError as failure:
        raise error(f'{path}: cannot read {what} ({failure.strerror or failure})') from None
    except UnicodeDecodeError:
        raise error(f'{path}: not a UTF-8 text file') from None
    except yaml.MarkedYAMLError as failure:
        mark = failure.problem_mark or failure.context_mark
        where = f'{path}:{mark.line + 1}:{mark.column + 1}' if mark is not None else str(path)
        problem = ': '.join(part for part in (failure.context, failure.problem) if part)
        raise error(f'{where}: not valid YAML ({problem or "syntax error"})') from None
    except yaml.YAMLError as failure:
        raise error(f'{path}: not valid YAML ({first_line(failure)})') from None
    except RecursionError:  # a pathologically nested document
        raise error(f'{path}: not valid YAML (nested too deeply)') from None
    return (parsed, lines) if with_lines else parsed


def _key_lines(node: Any, prefix: str = '', seen: set[int] | None = None) -> dict[str, int]:
    """{'key.subkey': 1-based line} of the mapping keys in a composed YAML node. A node
    that aliases one already walked is not walked again: through nested aliases an 800-byte
    file ('billion laughs') would otherwise name hundreds of millions of keys."""
    seen = set() if seen is None else seen
    lines: dict[str, int] = {}
    if isinstance(node, yaml.MappingNode) and id(node) not in seen:
        seen.add(id(node))
        for key, value in node.value:
            if isinstance(key, yaml.ScalarNode):
                name = prefix + str(key.value)
                lines[name] = key.start_mark.line + 1
                lines.update(_key_lines(value, name + '.', seen))
    return lines


def save_config(config: Config, path: str | Path) -> None:
    """Write the configuration as YAML (atomically: the file is whole or the previous one)."""
    write_text_atomic(path, yaml.safe_dump(config.to_dict(), sort_keys=False))

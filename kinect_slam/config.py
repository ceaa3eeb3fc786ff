"""Typed configuration: one section per stage, loaded from YAML, unknown keys rejected.

The same dotted names (`section.key`) serve the YAML file, the CLI and ROS parameters.
"""
from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import yaml

from kinect_slam.errors import ConfigError, KinectSlamError


@dataclass
class DataConfig:
    """How sources are read."""

    association_max_diff: float = 0.02  # s, colour/depth association window (TUM's default)
    depth_scale: float | None = None  # depth units per metre; None = source default
    max_frames: int | None = None  # stop after this many frames


@dataclass
class FeaturesConfig:
    """Keypoints and descriptors, and how they are matched."""

    type: str = 'orb'  # orb | sift | surf
    max_features: int = 1000
    grid: bool = False  # spatially even detection (grid bucketing)
    orb_scale_factor: float = 1.2
    orb_levels: int = 8
    orb_fast_threshold: int = 20
    surf_hessian_threshold: float = 100.0
    surf_isotropic: bool = True  # own SURF: Hessian also from the image turned 45 degrees
    ratio: float = 0.8  # Lowe's ratio test
    mutual: bool = True  # keep only mutual nearest neighbours
    min_depth_m: float = 0.3
    max_depth_m: float = 5.0


@dataclass
class RansacConfig:
    """3D-3D RANSAC with a closed-form rigid fit."""

    method: str = 'umeyama'  # umeyama | horn
    inlier_threshold_m: float = 0.03  # at 1 m; grows with depth squared like Kinect noise
    max_iterations: int = 500
    confidence: float = 0.999
    min_inliers: int = 15
    seed: int = 0


@dataclass
class RefinementConfig:
    """Motion-only refinement on reprojection error of the RANSAC inliers."""

    enabled: bool = True
    pixel_sigma: float = 1.0  # px, keypoint position noise
    iterations: int = 10


@dataclass
class GicpConfig:
    """Generalized-ICP refinement on depth clouds (open3d), weighted by the Kinect noise model.

    Points are taken on a grid of the depth image, one per sample_every x sample_every cells of
    grid_step_deg (an angle, so the density does not depend on the image resolution); see
    kinect_slam/registration.py for the noise model and how the result is fused.
    """

    enabled: bool = True
    grid_step_deg: float = 0.43  # depth grid the local planes are fitted on (4 px at fx 535)
    sample_every: int = 3  # one point per sample_every grid cells (both axes): 12 px at fx 535
    normal_window: int = 5  # grid cells per side of the local-plane window (covers a sample cell)
    min_depth_m: float = 0.3
    max_depth_m: float = 4.0
    max_incidence_deg: float = 75.0  # drop surfaces seen more obliquely, and depth edges
    lateral_sigma_px: float = 1.0  # depth-pixel position noise across the ray
    tangent_scale: float = 3.0  # sliding freedom within the local plane, in sample spacings
    roughness_scale: float = 1.0  # weight of the plane fit's residual along the normal
    robust_k: float = 3.0  # Tukey kernel on whitened residuals (sigmas); 0 = least squares
    max_correspondence_m: float = 0.04
    max_iterations: int = 5  # the feature estimate is a close initial guess
    min_fitness: float = 0.3  # fraction of source points with a correspondence
    max_correction_m: float = 0.05  # larger GICP corrections of the feature estimate are rejected
    max_correction_deg: float = 3.0
    variance_factor: bool = True  # rescale the information by the a-posteriori noise level
    min_variance_factor: float = 0.05  # so the information grows at most 20x over the model's
    weight: float = 1.0  # extra factor on the GICP information when fusing


@dataclass
class OdometryConfig:
    """Frame-to-keyframe tracking and keyframe selection."""

    keyframe_translation_m: float = 0.10
    keyframe_rotation_deg: float = 10.0
    keyframe_min_inlier_ratio: float = 0.2  # new keyframe when inliers fall below this share
    constant_velocity: bool = True
    max_translation_per_frame_m: float = 0.3  # larger jumps are treated as tracking failures
    max_rotation_per_frame_deg: float = 30.0
    # The gross-error guard: a frame is tracked (and may become a keyframe) only when the
    # evidence agrees; else it is weak (or lost), counted by cause. false: the old behaviour
    # (features kept whenever GICP disagrees with them), for comparison.
    verify: bool = True
    local_keyframes: int = 2  # keyframes the features are matched against (1: the reference)
    min_verified_inliers: int = 40  # fewer feature inliers cannot verify a pose on their own
    agreement_m: float = 0.01  # two GICP runs from different starts agree this well
    agreement_deg: float = 0.5
    # an estimate further than this from the constant-velocity prediction is checked by GICP
    # from the prediction (handheld on fr1/rpy, 58 deg/s median: at most 5.8 cm and 4 degrees)
    prior_agreement_m: float = 0.05
    prior_agreement_deg: float = 5.0
    # GICP from the prior overrules features GICP confirmed only with this much more fitness
    arbiter_fitness_margin: float = 0.1
    # 0: every keyframe keeps its features and cloud. N > 0: only the last N do, older ones keep
    # their pose (bounded memory for odometry running for hours, as in the rgbd_odometry node);
    # needs loop_closure and mapping off; such a Slam cannot be saved, and its trajectory holds
    # the latest 10 000 frames.
    keep_keyframes: int = 0


@dataclass
class LoopClosureConfig:
    """Place recognition, geometric verification and the pose graph."""

    enabled: bool = True
    vocabulary_size: int = 500  # visual words, trained on the fly from the map's descriptors
    vocabulary_min_keyframes: int = 5
    top_k: int = 5  # BoW candidates per query
    min_score: float = 0.05  # cosine similarity of tf-idf histograms
    exclude_recent: int = 8  # keyframes just before the query are neighbours anyway
    spatial_radius_m: float = 0.6  # candidates near the current pose estimate too
    spatial_angle_deg: float = 35.0
    min_inliers: int = 40  # feature RANSAC inliers to accept a loop
    min_inlier_ratio: float = 0.3  # inliers per match
    max_gicp_rmse_m: float = 0.04  # of correspondences within gicp.max_correspondence_m
    min_gicp_fitness: float = 0.3
    fuse_gicp: bool = False  # the loop edge fuses GICP's estimate (else features only)
    # A loop edge is the features' estimate; GICP from it must land this close (stricter than
    # gicp.max_correction_*: a loop is optional, an imprecise one bends the whole graph)
    max_gicp_correction_m: float = 0.03
    max_gicp_correction_deg: float = 2.0
    drift_per_metre: float = 0.1  # the loop may correct at most this much drift per metre
    drift_base_m: float = 0.05
    drift_base_deg: float = 3.0
    drift_deg_per_metre: float = 5.0
    consistency_m: float = 0.05  # two loop hypotheses must agree this well through odometry
    consistency_deg: float = 2.0
    # Cauchy kernel width of loop edges, in whitened residuals: wider than the typical one, or a
    # true loop is treated as an outlier (measured on fr1/rpy: scaled NEES of accepted loops
    # about 16, a whitened residual of about 4)
    cauchy_scale: float = 3.0
    information_scale: float = 0.01  # registration information assumes independent residuals
    max_loop_residual_m: float = 0.1  # loop edges worse than this after optimization are removed
    max_loop_residual_deg: float = 5.0


@dataclass
class WindowConfig:
    """The keyframe window (kinect_slam/backend/window.py): each new keyframe is also
    registered against nearby recent keyframes and the window is optimized (in the pose graph,
    or, with loop closure off, in a sliding window of its own)."""

    enabled: bool = True
    size: int = 10  # recent keyframes a new keyframe may be linked to (and the sliding window)
    links: int = 3  # registrations per new keyframe, nearest first
    max_distance_m: float = 1.0  # candidates within this of the new keyframe's pose
    max_angle_deg: float = 45.0
    min_inliers: int = 30  # feature RANSAC inliers of a window edge
    min_inlier_ratio: float = 0.3
    max_disagreement_m: float = 0.05  # an edge this far from the tracked poses is wrong
    max_disagreement_deg: float = 3.0
    # With loop closure on, the window refines each new keyframe's tracking edge, and only
    # that edge enters the pose graph; true: the window edges enter it too. Window edges share
    # the sensor's biases with the tracking edges (depth distortion), so counting them as
    # independent stiffens the graph against the loops that correct that drift.
    in_pose_graph: bool = False


@dataclass
class RelocalizationConfig:
    """Recovery after tracking is lost: the frame is verified against the keyframe database."""

    enabled: bool = True
    after_lost_frames: int = 1
    min_inliers: int = 30
    min_inlier_ratio: float = 0.3  # RANSAC inliers per feature match


@dataclass
class LocalizationConfig:
    """Localization of single images in a saved map (kinect_slam.localization)."""

    top_k: int = 3  # keyframes whose points are pooled
    min_inliers: int = 30
    min_inlier_ratio: float = 0.3
    reprojection_px: float = 3.0  # PnP RANSAC threshold at the finest pyramid level
    max_distance_from_keyframe_m: float = 1.5  # the image must be taken near what it matched


@dataclass
class OctreeConfig:
    """OctoMap parameters (defaults: octomap_server's)."""

    resolution: float = 0.05  # m, edge of the finest voxel
    max_range: float = 4.0  # m; longer rays are cut here and only mark free space; <= 0: unlimited
    prob_hit: float = 0.7  # probability an endpoint's voxel is occupied, per measurement
    prob_miss: float = 0.4  # probability a crossed voxel is occupied, per measurement
    clamp_min: float = 0.12  # probabilities are clamped to [clamp_min, clamp_max]
    clamp_max: float = 0.97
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
    robot_height: float = 1.0  # top of the height band
    robot_radius: float = 0.2  # obstacles are inflated by this for planning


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
    depth_stride: int = 4  # depth pixels sampled per keyframe for the octree
    camera_height_m: float = 1.0  # first camera above the floor, until the floor is found
    level_floor: bool = True  # at the end of a run, put the map frame on the floor plane
    floor_max_tilt_deg: float = 35.0  # floor normals sought within this of the first camera's up
    rebuild_on_loop: bool = True  # re-insert keyframes at their optimized poses after a loop
    keep_images: bool = True  # keyframe images for cloud.ply / mesh.ply
    cloud_voxel_m: float = 0.01
    cloud_max_depth_m: float = 3.0  # Kinect depth noise grows with z^2: the cloud uses near depth
    mesh: bool = True
    mesh_voxel_m: float = 0.02  # Poisson runs on this coarser cloud (time grows with points)
    poisson_depth: int = 8
    density_quantile: float = 0.05  # share of lowest-density mesh vertices trimmed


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
        """Set one key by its dotted name, checking the type."""
        section_name, _, key = dotted.partition('.')
        section = getattr(self, section_name, None)
        if section is None or not dataclasses.is_dataclass(section) or not key:
            raise ConfigError(_unknown_key(dotted))
        fields = {f.name: f for f in dataclasses.fields(section)}
        if key not in fields:
            raise ConfigError(_unknown_key(dotted))
        hint = typing.get_type_hints(type(section))[key]
        setattr(section, key, coerce_value(dotted, value, hint))
        _validate_choice(self)

    def apply_overrides(self, overrides: Iterable[str]) -> 'Config':
        """Apply 'section.key=value' overrides (the value in YAML syntax: 0.5, true, orb, null)
        in order; returns self. ConfigError names the override at fault."""
        for item in overrides:
            key, sep, value = item.partition('=')
            if not sep or not key.strip():
                raise ConfigError(f'--set {item!r}: expected SECTION.KEY=VALUE')
            try:
                parsed = yaml.safe_load(value)
            except yaml.YAMLError:
                raise ConfigError(f'--set {item!r}: the value is not valid YAML') from None
            self.set(key.strip(), parsed)
        return self

    @classmethod
    def from_dict(cls, values: dict[str, Any] | None, source: str = 'config') -> 'Config':
        config = cls()
        for section_name, section_values in (values or {}).items():
            if not isinstance(section_values, dict):
                raise ConfigError(f'{source}: section {section_name!r} must be a mapping')
            for key, value in section_values.items():
                try:
                    config.set(f'{section_name}.{key}', value)
                except ConfigError as error:
                    raise ConfigError(f'{source}: {error}') from None
        return config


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
        if isinstance(value, bool):
            return value
        raise ConfigError(f'{name} must be true or false, got {value!r}')
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f'{name} must be an integer, got {value!r}')
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f'{name} must be a number, got {value!r}')
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f'{name} must be a string, got {value!r}')
        return value
    raise ConfigError(f'{name}: unsupported type {hint}')


_CHOICES = {('features', 'type'): ('orb', 'sift', 'surf'),
            ('ransac', 'method'): ('umeyama', 'horn')}


def _validate_choice(config: Config) -> None:
    for (section, key), choices in _CHOICES.items():
        value = getattr(getattr(config, section), key)
        if value not in choices:
            raise ConfigError(f'{section}.{key} must be one of {", ".join(choices)}, '
                              f'got {value!r}')


def load_config(path: str | Path | None = None) -> Config:
    """Config from a YAML file (None: defaults). Unknown keys raise ConfigError naming them."""
    if path is None:
        return Config()
    path = Path(path)
    values = read_yaml(path, ConfigError, 'config')
    if values is not None and not isinstance(values, dict):
        raise ConfigError(f'{path}: top level must be a mapping of sections')
    return Config.from_dict(values, source=str(path))


def read_yaml(path: Path, error: type[KinectSlamError], what: str) -> Any:
    """The parsed YAML file; `error` naming the file (and `what` it should hold) when it cannot
    be read or parsed."""
    try:
        return yaml.safe_load(path.read_text(encoding='utf-8'))
    except OSError as failure:
        raise error(f'{path}: cannot read {what} ({failure.strerror})') from None
    except UnicodeDecodeError:
        raise error(f'{path}: not a UTF-8 text file') from None
    except yaml.YAMLError as failure:
        raise error(f'{path}: not valid YAML ({failure})') from None


def save_config(config: Config, path: str | Path) -> None:
    Path(path).write_text(yaml.safe_dump(config.to_dict(), sort_keys=False))

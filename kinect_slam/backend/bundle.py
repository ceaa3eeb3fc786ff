"""Bundle adjustment of the keyframes at the end of a run whose pose graph has loops: the
keyframe poses and the 3D points their features share, solved together with the pose graph's
edges in GTSAM, each of the three kinds of measurement weighted by the noise it shows.

Why: the pose graph's edges are registrations, each summarised by one relative pose and an
information that treats its residuals as independent. On fast, blurred motion they are off by
1.5 cm (odometry edges) and 1.7 cm (loops) RMS against the motion capture, and loop closures
can only trade one edge's error against another's. The keypoints the registrations were made
of carry more: a point seen from several keyframes ties all of them at once.

The problem, for keyframes k and points l:
- every observation of l in k gives a bearing (its pinhole pixel, noise `level_scale` pixels:
  GenericProjectionFactorCal3_S2) and a range (the distance its depth gives, noise the Kinect's
  axial sigma, `frontend.ransac.kinect_depth_sigma`, along the ray: RangeFactor3D), both under
  a Huber kernel;
- the pose graph's active edges as they are (Gaussian, their information);
- the first keyframe held where it is.

Points are the features matched between the keyframes an edge joins (the tracking edges,
window edges and loops), kept where the optimized poses agree with the match (3D distance and
reprojection), chained into tracks (union-find); a track that holds two features of one
keyframe is dropped.

How much each kind is worth is not known beforehand: the Kinect's depth is worse than its
noise model where the depth and colour cameras are not registered exactly, and the edges'
informations are overconfident by a factor that depends on the data. Variance component
estimation (Foerstner 1979) measures it: after each solution, each kind's weight is divided by
its mean squared whitened residual per degree of freedom (bearings 2 per observation less 2 per
point, ranges 1 less 1, edges 6 each), and the problem is solved again until the weights
settle. On fr1/rpy (seeds 0-3) they settled at ranges 1/22 and edges 1/86 of the bearings'
(relative to their models); on the synthetic loop at 1/8 and 1/57.

The bearings are also weighed keyframe by keyframe: a keyframe taken in motion blur or through
a fast rolling shutter has keypoints worse than their pyramid level says, and weighing them as
the sharp ones pulls every keyframe they share points with. Each keyframe's bearings get the
same treatment within their kind (its share of the degrees of freedom in proportion to its
observations), their weight kept within KEYFRAME_WEIGHTS of the kind's: never above the noise
model (a keyframe whose points few others see looks better than it is), never so low that it
leaves the problem. The rounds go on until these settle too, 9-12 on fr1/rpy (weights 0.05-1,
median 0.6; ATE 1.60 -> 1.50 cm over seeds 0-3, the adjustment 1.3 -> 2.1-3.0 s) and 3 on the
synthetic loop, whose keyframes are all alike (0.73-1, the same ATE). The shares are a shortcut:
each bearing's own redundancy (two less its leverage on its point) gets to about the same
weights and ATE, but in 27 rounds (fr1/rpy seeds 0-1, 1.50 and 1.53 cm; after 5 rounds, where
its changes fall below SETTLED, 1.54-1.57).

Only with loops: on a chain of keyframes the edges' GICP-fused estimates are better than what
the sparse features alone say, and there is nothing to redistribute (teddy 0-149: 0.44 ->
0.50 cm).
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import gtsam
import numpy as np

from kinect_slam.backend.pose_graph import Edge, anchor, between_factor
from kinect_slam.frontend.features import Matcher
from kinect_slam.frontend.odometry import Keyframe
from kinect_slam.frontend.ransac import kinect_depth_sigma
from kinect_slam.geometry import invert, project
from kinect_slam.stats import distinct

log = logging.getLogger(__name__)

BEARING, RANGE, EDGE = 'bearing', 'range', 'edge'
SETTLED = 0.1  # the weights have settled when the kinds' variance factors agree this well and
# no keyframe's weight moved by more
SIGMA_STEP = 1.02  # range sigmas are rounded to powers of this (1 % at most)
# a keyframe's bearings count with a weight in this range relative to their kind's: none is
# better than its keypoints' pyramid level says, a blurred one keeps a little say
KEYFRAME_WEIGHTS = (0.05, 1.0)


@dataclass
class Observations:
    """Each observation: its keyframe, point index, pinhole pixel, range (m), the sigmas of
    both (pixels, metres; the range's on a grid of SIGMA_STEP, so that observations share
    noise models) and its camera (fx, fy, cx, cy); `points` the tracks' first world
    positions."""

    keyframe: np.ndarray
    point: np.ndarray
    uv: np.ndarray
    range_m: np.ndarray
    sigma_px: np.ndarray
    sigma_m: np.ndarray
    K: np.ndarray
    points: np.ndarray

    def __len__(self) -> int:
        return len(self.keyframe)


@dataclass
class BundleResult:
    """The adjusted keyframe poses (T_world_keyframe) and what the adjustment did: the weights
    each kind settled at (relative to its noise model; bearings 1), each keyframe's bearings'
    within their kind's (by keyframe id, of those with observations), rounds solved, ms."""

    poses: dict[int, np.ndarray]
    points: int
    observations: int
    weights: dict[str, float] = field(default_factory=dict)
    keyframe_weights: dict[int, float] = field(default_factory=dict)
    rounds: int = 0
    ms: float = 0.0
    found: int = 0  # observations associate() found: more than `observations` when thinned


def associate(keyframes: dict[int, Keyframe], edges: list[Edge], matcher: Matcher,
              max_distance_m: float, max_reprojection_px: float) -> Observations:
    """The points the keyframes joined by `edges` share (module docstring)."""
    pairs = sorted({(min(e.i, e.j), max(e.i, e.j)) for e in edges if e.active
                    and _usable(keyframes.get(e.i)) and _usable(keyframes.get(e.j))})
    parent: dict[tuple[int, int], tuple[int, int]] = {}

    def root(node):
        while parent.setdefault(node, node) != node:
            parent[node] = parent[parent[node]]
            node = parent[node]
        return node

    for i, j in pairs:
        first, second = keyframes[i], keyframes[j]
        matches = matcher.match(second.features.descriptors, first.features.descriptors)
        if not len(matches):
            continue
        T_i_j = invert(first.T_world_cam) @ second.T_world_cam
        in_i = second.features.points_cam[matches[:, 0]] @ T_i_j[:3, :3].T + T_i_j[:3, 3]
        measured = first.features.points_cam[matches[:, 1]]
        K = first.intrinsics.K
        reprojection = np.linalg.norm(project(in_i, K) - project(measured, K), axis=1)
        agree = ((np.linalg.norm(in_i - measured, axis=1) < max_distance_m)
                 & (reprojection < max_reprojection_px) & (in_i[:, 2] > 0))
        for q, t in matches[agree]:
            a, b = root((j, int(q))), root((i, int(t)))
            if a != b:
                parent[a] = b
    tracks: dict[tuple[int, int], list[tuple[int, int]]] = {}
    for node in list(parent):
        tracks.setdefault(root(node), []).append(node)
    rows, points = [], []  # rows: (keyframe, point, feature index)
    for members in tracks.values():
        seen = [key for key, _ in members]
        if len(set(seen)) != len(seen):  # two features of one keyframe: a wrong match in it
            continue
        world = [keyframes[key].T_world_cam[:3, :3] @ keyframes[key].features.points_cam[n]
                 + keyframes[key].T_world_cam[:3, 3] for key, n in members]
        points.append(np.mean(world, axis=0))
        rows += [(key, len(points) - 1, n) for key, n in members]
    keyframe, point, index = (np.array(column, dtype=int).reshape(-1) for column in
                              (zip(*rows) if rows else ((), (), ())))
    p_cam, uv, scale = np.ones((len(rows), 3)), np.zeros((len(rows), 2)), np.ones(len(rows))
    camera = np.ones((len(rows), 4))
    for key in distinct(keyframe):
        where = keyframe == key
        features, i = keyframes[key].features, keyframes[key].intrinsics
        p_cam[where] = features.points_cam[index[where]]
        uv[where] = project(p_cam[where], i.K)
        camera[where] = (i.fx, i.fy, i.cx, i.cy)
        if features.level_scale is not None:
            scale[where] = features.level_scale[index[where]]
    range_m = np.linalg.norm(p_cam, axis=1)
    sigma_m = kinect_depth_sigma(p_cam[:, 2]) * range_m / p_cam[:, 2]
    sigma_m = SIGMA_STEP ** np.round(np.log(sigma_m) / np.log(SIGMA_STEP))
    return Observations(keyframe, point, uv, range_m, scale, sigma_m, camera,
                        np.array(points).reshape(-1, 3))


def thin(observations: Observations, limit: int) -> Observations:
    """The observations of the points seen most often, as many as fit in `limit` (all when they
    do): a point seen by many keyframes ties them all at once, one seen twice ties a pair the
    pose graph's edge already ties. Among points seen equally often the first found stay."""
    if len(observations) <= limit:
        return observations
    seen = np.bincount(observations.point, minlength=len(observations.points))
    order = np.argsort(-seen, kind='stable')
    kept = order[np.cumsum(seen[order]) <= limit]
    keep = np.zeros(len(seen), bool)
    keep[kept] = True
    renumbered = np.cumsum(keep) - 1
    rows = keep[observations.point]
    return Observations(observations.keyframe[rows], renumbered[observations.point[rows]],
                        observations.uv[rows], observations.range_m[rows],
                        observations.sigma_px[rows], observations.sigma_m[rows],
                        observations.K[rows], observations.points[keep])


def bundle_adjust(keyframes: dict[int, Keyframe], edges: list[Edge], matcher: Matcher,
                  max_distance_m: float = 0.04, max_reprojection_px: float = 8.0,
                  huber: float = 1.345, rounds: int = 6, information_scale: float = 1.0,
                  max_observations: int = 0) -> BundleResult | None:
    """The keyframes' poses adjusted with the points they share and the pose graph's `edges`
    (module docstring); None when no point is seen twice. `keyframes` without features (released
    by odometry.keep_keyframes) are held by their edges alone. rounds: solutions at most
    (variance components re-estimated after each); information_scale: the edges' first
    weight; max_observations: when there are more, the points seen most often are kept, up to
    that many observations (thin; 0: no limit): the solve's cost is about linear in them."""
    start = time.perf_counter()
    edges = [edge for edge in edges if edge.active and edge.i in keyframes and edge.j in keyframes]
    observations = associate(keyframes, edges, matcher, max_distance_m, max_reprojection_px)
    found = len(observations)
    if max_observations:
        observations = thin(observations, max_observations)
        if found and not len(observations):
            log.warning('bundle adjustment skipped: no point\'s observations fit in '
                        'bundle.max_observations (%d; %d found)', max_observations, found)
    if not len(observations):
        return None
    calibrations = {key: gtsam.Cal3_S2(*_pinhole(keyframe)) for key, keyframe in keyframes.items()
                    if _usable(keyframe)}
    values = gtsam.Values()
    for key, keyframe in keyframes.items():
        values.insert(key, gtsam.Pose3(keyframe.T_world_cam))
    for n, point in enumerate(observations.points):
        values.insert(gtsam.symbol('l', n), gtsam.Point3(*point))
    weights = {BEARING: 1.0, RANGE: 1.0, EDGE: information_scale}
    free = {BEARING: 2 * (len(observations) - len(observations.points)),
            RANGE: len(observations) - len(observations.points), EDGE: 6 * len(edges)}
    # each keyframe's bearings: its weight within the kind's, and its share of their freedom
    keyed = distinct(observations.keyframe)
    keyframe_weight = np.ones(keyed[-1] + 1)
    share = np.bincount(observations.keyframe, minlength=len(keyframe_weight)) / len(observations)
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(30)
    params.setRelativeErrorTol(1e-3)  # the weights move more than the last 0.1 % would
    first = min(keyframes)
    solved = 0
    for solved in range(1, rounds + 1):
        graph, edge_factors = _problem(edges, observations, calibrations, huber, weights,
                                       keyframe_weight)
        graph.add(anchor(first, keyframes[first].T_world_cam))
        values = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
        squares, bearings = _squares(values, observations, huber, weights, keyframe_weight)
        squares[EDGE] = sum(2.0 * graph.at(n).error(values) for n in edge_factors)
        variance = {kind: squares[kind] / free[kind] for kind in squares
                    if free[kind] > 0 and squares[kind] > 0}
        if BEARING not in variance:  # every point fits its bearings exactly: nothing to weigh
            break
        # only the ratios matter: the weights settle when the kinds' factors agree
        change = max(abs(v / variance[BEARING] - 1.0) for v in variance.values())
        # each keyframe's bearings against their kind's (keyframes without any keep theirs)
        by_keyframe = np.bincount(observations.keyframe, bearings, len(keyframe_weight))
        ratio = np.divide(by_keyframe / squares[BEARING], share, out=np.ones_like(share),
                          where=share > 0)
        updated = np.clip(keyframe_weight / np.maximum(ratio, 1e-12), *KEYFRAME_WEIGHTS)
        change = max(change, float(np.max(np.abs(updated[keyed] / keyframe_weight[keyed] - 1))))
        keyframe_weight = updated
        log.debug('bundle adjustment, round %d: variance factors %s; keyframe weights %.2g-%.2g',
                  solved, ', '.join(f'{kind} {v:.3g}' for kind, v in variance.items()),
                  keyframe_weight[keyed].min(), keyframe_weight[keyed].max())
        for kind, v in variance.items():
            weights[kind] /= v
        weights = {kind: w / weights[BEARING] for kind, w in weights.items()}
        if change < SETTLED:
            break
    poses = {key: values.atPose3(key).matrix() for key in keyframes}
    result = BundleResult(poses, len(observations.points), len(observations), weights,
                          {int(key): float(keyframe_weight[key]) for key in keyed}, solved,
                          (time.perf_counter() - start) * 1e3, found)
    log.info('bundle adjustment: %d keyframes, %d points, %d observations%s, %d rounds, '
             'weights ranges %.3g edges %.3g, keyframes\' bearings %.2g-%.2g, %.0f ms',
             len(keyframes), result.points, result.observations,
             f' (of {found}: bundle.max_observations)' if found > result.observations else '',
             solved, weights[RANGE], weights[EDGE], keyframe_weight[keyed].min(),
             keyframe_weight[keyed].max(), result.ms)
    return result


def _problem(edges: list[Edge], observations: Observations, calibrations: dict, huber: float,
             weights: dict[str, float], keyframe_weight: np.ndarray
             ) -> tuple[gtsam.NonlinearFactorGraph, list[int]]:
    """The factor graph of one round, and the indices of the edges' factors. Observations of
    one sigma share a noise model (range sigmas are on a grid: associate; bearing sigmas are
    the keypoints' level scales, a few, over their keyframe's weight)."""
    graph = gtsam.NonlinearFactorGraph()
    kernel = gtsam.noiseModel.mEstimator.Huber.Create(huber)
    models: dict[tuple[int, float], gtsam.noiseModel.Base] = {}

    def model(dimension: int, sigma: float):
        if (dimension, sigma) not in models:
            models[dimension, sigma] = gtsam.noiseModel.Robust.Create(
                kernel, gtsam.noiseModel.Isotropic.Sigma(dimension, sigma))
        return models[dimension, sigma]

    bearing_sigma = (observations.sigma_px / np.sqrt(
        weights[BEARING] * keyframe_weight[observations.keyframe])).tolist()
    range_sigma = (observations.sigma_m * (1.0 / np.sqrt(weights[RANGE]))).tolist()
    # the noise models, symbols and factor types looked up once, the pixels passed as rows:
    # a round's 24 000 factors of fr1/rpy 75 -> 54 ms (12 rounds), the same graph
    bearing_models = {sigma: model(2, sigma) for sigma in set(bearing_sigma)}
    range_models = {sigma: model(1, sigma) for sigma in set(range_sigma)}
    points = [gtsam.symbol('l', n) for n in range(len(observations.points))]
    uv = np.asarray(observations.uv, dtype=np.float64)
    projection, range_factor, add = (gtsam.GenericProjectionFactorCal3_S2,
                                     gtsam.RangeFactor3D, graph.add)
    for key, n, pixel, range_m, sigma_px, sigma_m in zip(
            observations.keyframe.tolist(), observations.point.tolist(), uv,
            observations.range_m.tolist(), bearing_sigma, range_sigma):
        point = points[n]
        add(projection(pixel, bearing_models[sigma_px], key, point, calibrations[key]))
        add(range_factor(key, point, range_m, range_models[sigma_m]))
    edge_factors = []
    for edge in edges:
        edge_factors.append(graph.size())
        graph.add(between_factor(edge, 1.0, weights[EDGE], robust=False))
    return graph, edge_factors


def _squares(values: gtsam.Values, observations: Observations, huber: float,
             weights: dict[str, float], keyframe_weight: np.ndarray
             ) -> tuple[dict[str, float], np.ndarray]:
    """Each observation kind's sum of squared whitened residuals at `values`, under the Huber
    kernel as GTSAM counts it (twice its error), with the weights of the round; and each
    bearing's (0 for a point behind its camera: GTSAM counts it as a constant)."""
    points = np.array([values.atPoint3(gtsam.symbol('l', n))
                       for n in range(len(observations.points))]).reshape(-1, 3)
    p_cam = np.empty((len(observations), 3))
    for key in distinct(observations.keyframe):
        where = observations.keyframe == key
        pose = values.atPose3(int(key))
        R, t = pose.rotation().matrix(), pose.translation()
        p_cam[where] = (points[observations.point[where]] - t) @ R
    in_front = p_cam[:, 2] > 1e-6
    K = observations.K
    uv = np.column_stack((K[:, 0] * p_cam[:, 0] / np.where(in_front, p_cam[:, 2], 1) + K[:, 2],
                          K[:, 1] * p_cam[:, 1] / np.where(in_front, p_cam[:, 2], 1) + K[:, 3]))
    bearing = (np.linalg.norm(uv - observations.uv, axis=1) / observations.sigma_px
               * np.sqrt(weights[BEARING] * keyframe_weight[observations.keyframe]))
    range_ = (np.abs(np.linalg.norm(p_cam, axis=1) - observations.range_m)
              * np.sqrt(weights[RANGE]) / observations.sigma_m)

    def huber_squares(whitened: np.ndarray) -> np.ndarray:
        return np.where(whitened <= huber, whitened ** 2, 2.0 * huber * whitened - huber ** 2)

    bearings = np.where(in_front, huber_squares(bearing), 0.0)
    return {BEARING: float(np.sum(bearings)),
            RANGE: float(np.sum(huber_squares(range_)))}, bearings


def _usable(keyframe: Keyframe | None) -> bool:
    return (keyframe is not None and keyframe.features is not None
            and keyframe.intrinsics is not None and len(keyframe.features) > 0)


def _pinhole(keyframe: Keyframe) -> tuple[float, float, float, float, float]:
    i = keyframe.intrinsics
    return i.fx, i.fy, 0.0, i.cx, i.cy

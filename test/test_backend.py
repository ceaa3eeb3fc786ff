"""Back-end: pose graph, place recognition, loop closure, relocalization, map save/load."""
import dataclasses
import threading
import time

import numpy as np
import pytest

from kinect_slam.backend.bundle import bundle_adjust
from kinect_slam.backend.place_recognition import PlaceIndex, Vocabulary, word_sums
from kinect_slam.backend.pose_graph import (LOOP, ODOMETRY, WINDOW, Edge, LocalWindow, PoseGraph,
                                            left_to_right_information, sound)
from kinect_slam.config import Config
from kinect_slam.datasets.synthetic import SyntheticSequence
from kinect_slam.frontend.features import Features, Matcher
from kinect_slam.frontend.odometry import Keyframe
from kinect_slam.frontend.ransac import kinect_depth_sigma
from kinect_slam.geometry import exp_so3, invert, make_pose, rotation_angle
from kinect_slam.pipeline import run
from kinect_slam.slam import Slam
from kinect_slam.types import Intrinsics


def test_left_to_right_information_matches_numerical_jacobian():
    rng = np.random.default_rng(0)
    T = make_pose(exp_so3(rng.normal(size=3)), rng.normal(size=3))
    information_left = np.diag([4.0, 5.0, 6.0, 100.0, 200.0, 300.0])
    # xi_left = J xi_right with exp(xi_left) T = T exp(xi_right); find J column by column
    J = np.zeros((6, 6))
    eps = 1e-6
    for k in range(6):
        xi = np.zeros(6)
        xi[k] = eps
        right = T @ make_pose(exp_so3(xi[:3]), xi[3:])
        left = right @ invert(T)  # = exp(xi_left)
        J[:3, k] = np.array([left[2, 1] - left[1, 2], left[0, 2] - left[2, 0],
                             left[1, 0] - left[0, 1]]) / 2 / eps
        J[3:, k] = left[:3, 3] / eps
    np.testing.assert_allclose(left_to_right_information(T, information_left),
                               J.T @ information_left @ J, rtol=1e-4, atol=1e-3)


def square_loop_graph(bad_loop: bool):
    """Keyframes on a 4 m square with biased odometry and one loop edge back to the start."""
    truth = [make_pose(exp_so3([0, 0, np.pi / 2 * (i // 10)]), [0, 0, 0]) for i in range(40)]
    position = np.zeros(3)
    for i in range(40):
        truth[i][:3, 3] = position
        position = position + truth[i][:3, :3] @ np.array([0.4, 0, 0])
    graph = PoseGraph()
    # odometry: 1 mm / 0.06 deg noise per edge, biased by half of that (drift)
    bias = make_pose(exp_so3([0, 0, 0.0005]), [0.0005, 0, 0])
    information = np.diag([1e6] * 3 + [1e6] * 3)
    estimate = truth[0].copy()
    graph.add_keyframe(0, estimate)
    for i in range(1, 40):
        T_prev_i = (invert(truth[i - 1]) @ truth[i]) @ bias
        estimate = estimate @ T_prev_i
        graph.add_keyframe(i, estimate)
        graph.add_edge(i - 1, i, T_prev_i, information)
    T_loop = invert(truth[0]) @ truth[39]
    if bad_loop:
        T_loop = make_pose(exp_so3([0, 0, 0.5]), [1.0, 0.5, 0]) @ T_loop
    graph.add_edge(0, 39, T_loop, information, LOOP)
    return graph, truth


def position_rmse(graph, truth):
    return np.sqrt(np.mean([np.sum((graph.poses[i][:3, 3] - truth[i][:3, 3]) ** 2)
                            for i in range(len(truth))]))


def test_pose_graph_loop_removes_drift():
    graph, truth = square_loop_graph(bad_loop=False)
    graph.update()
    drifted = position_rmse(graph, truth)
    removed = graph.optimize_batch()
    assert not removed
    assert drifted > 0.01
    assert position_rmse(graph, truth) < 0.25 * drifted


def test_pose_graph_removes_a_wrong_loop_edge():
    graph, truth = square_loop_graph(bad_loop=True)
    removed = graph.optimize_batch()
    assert len(removed) == 1 and removed[0].kind == LOOP and not removed[0].active
    # without the wrong edge the graph is pure odometry again: first pose held by the prior
    np.testing.assert_allclose(graph.poses[0], truth[0], atol=1e-6)


def test_a_failed_graph_update_is_not_offered_again():
    """A factor GTSAM refuses (a non-finite transform: indeterminate system) is not sent again
    with later updates; after a rebuild from the edges the graph optimizes again. add_edge
    itself refuses non-finite edges."""
    import gtsam
    graph, truth = square_loop_graph(bad_loop=False)
    graph.update()
    T_bad = np.eye(4)
    T_bad[0, 3] = np.nan
    with pytest.raises(ValueError, match='edge 0-39: non-finite'):
        graph.add_edge(0, 39, T_bad, np.diag([1e6] * 6), LOOP)
    graph._pending_graph.add(gtsam.BetweenFactorPose3(
        0, 39, gtsam.Pose3(T_bad), gtsam.noiseModel.Isotropic.Sigma(6, 1e-3)))
    with pytest.raises(RuntimeError, match='Indeterminate'):
        graph.update()
    assert graph._pending_graph.size() == 0 and graph._pending_values.size() == 0
    graph.rebuild()
    graph.add_edge(0, 39, invert(truth[0]) @ truth[39], np.diag([1e6] * 6), LOOP)
    graph.update()
    assert all(np.all(np.isfinite(pose)) for pose in graph.poses.values())
    graph.optimize_batch()
    assert position_rmse(graph, truth) < 0.05


def test_slam_drops_a_loop_the_graph_refuses_and_goes_on():
    """A loop hypothesis GTSAM cannot use (non-finite) is dropped with a warning; tracking and
    the graph go on, and the trajectory stays as good as without it."""
    from kinect_slam.backend.loop_closure import Match
    sequence = SyntheticSequence(num_frames=40, width=320, height=240)
    config = Config()
    config.mapping.enabled = False
    slam = Slam(config)
    detect = slam.loop_closer.detect
    T_bad = np.eye(4)
    T_bad[0, 3] = np.nan

    def detect_with_one_bad_loop(keyframe, poses, path_length):
        found = detect(keyframe, poses, path_length)
        if keyframe.id == 2:
            bad = Match(2, 0, T_bad, np.diag([1e4] * 6), 100, 120)
            slam.loop_closer.accepted.append(bad)
            found = found + [bad]
        return found

    slam.loop_closer.detect = detect_with_one_bad_loop
    for index in range(len(sequence)):
        slam.process(sequence.render(index))
    slam.finish()
    assert len(slam.keyframes) >= 4 and slam.counters.loop_closures == 0
    assert not slam.loop_closer.accepted
    assert not any(e.active and e.kind == LOOP for e in slam.graph.edges)
    trajectory = slam.trajectory()
    assert np.all(np.isfinite(trajectory.poses))
    from kinect_slam.evaluation import evaluate
    assert evaluate(sequence.groundtruth, trajectory)['ate_rmse_m'] < 0.02


def test_slam_survives_a_failed_graph_update_with_a_loop():
    """GTSAM raising in the update that holds a new loop edge (injected once): that loop is
    dropped, the graph rebuilt from the other edges, and tracking goes on as before."""
    from kinect_slam.evaluation import evaluate
    from kinect_slam.backend.loop_closure import Match
    sequence = SyntheticSequence(num_frames=40, width=320, height=240)
    config = Config()
    config.mapping.enabled = False
    slam = Slam(config)
    detect, update = slam.loop_closer.detect, slam.graph.update
    injected = []

    def detect_with_one_loop(keyframe, poses, path_length):
        found = detect(keyframe, poses, path_length)
        if keyframe.id == 2:  # a plausible loop to keyframe 0, at the current estimate
            T_0_2 = np.linalg.inv(poses[0]) @ poses[2]
            loop = Match(2, 0, T_0_2, np.diag([1e4] * 6), 100, 120)
            slam.loop_closer.accepted.append(loop)
            injected.append(loop)
            found = found + [loop]
        return found

    def update_failing_once(extra_iterations=0):
        if injected and not getattr(update_failing_once, 'failed', False):
            update_failing_once.failed = True
            raise RuntimeError('Indeterminate linear system detected while working near '
                               'variable 2\nmore text')
        return update(extra_iterations)

    slam.loop_closer.detect = detect_with_one_loop
    slam.graph.update = update_failing_once
    for index in range(len(sequence)):
        slam.process(sequence.render(index))
    slam.finish()
    assert update_failing_once.failed and slam.counters.loop_closures == 0
    assert all(loop is not injected[0] for loop in slam.loop_closer.accepted)
    loop_edges = [e for e in slam.graph.edges if e.kind == LOOP]
    assert len(loop_edges) == 1 and not loop_edges[0].active
    assert len(slam.keyframes) >= 4
    assert evaluate(sequence.groundtruth, slam.trajectory())['ate_rmse_m'] < 0.02


def test_keep_keyframes_bounds_memory_and_tracks_the_same():
    """odometry.keep_keyframes = 2: older keyframes drop their features and cloud, tracking
    gives the same trajectory as keeping them all, and such a Slam refuses to be saved."""
    from kinect_slam.errors import ConfigError
    sequence = SyntheticSequence(num_frames=40, width=320, height=240)
    frames = [sequence.render(i) for i in range(len(sequence))]
    trajectories = []
    for keep in (0, 2):
        config = Config()
        config.loop_closure.enabled = config.mapping.enabled = False
        config.odometry.keep_keyframes = keep
        slam = Slam(config)
        for frame in frames:
            slam.process(frame)
        trajectories.append(slam.trajectory())
    assert len(slam.keyframes) >= 4
    assert all(k.features is None and k.cloud is None for k in slam.keyframes[:-2])
    assert all(k.features is not None for k in slam.keyframes[-2:])
    np.testing.assert_allclose(trajectories[1].poses, trajectories[0].poses, atol=1e-9)
    with pytest.raises(ConfigError, match='keep_keyframes'):
        slam.save('/nonexistent/never-written')
    config = Config()
    config.odometry.keep_keyframes = 3  # loop closure and mapping need every keyframe
    with pytest.raises(ConfigError, match='keep_keyframes needs'):
        Slam(config)


def test_slightly_indefinite_information_is_made_solvable():
    """Rounding can leave an information matrix with a tiny negative eigenvalue; the factor
    uses its positive semi-definite part."""
    graph, truth = square_loop_graph(bad_loop=False)
    information = np.diag([1e6] * 5 + [-1e-3])
    graph.add_edge(0, 39, invert(truth[0]) @ truth[39], information, LOOP)
    graph.update()
    assert all(np.all(np.isfinite(pose)) for pose in graph.poses.values())


def arc_of_keyframes(depth_noise: float, edge_noise: float, seed: int = 0,
                     blurred: dict[int, float] | None = None, track: int | None = None):
    """Ten keyframes on a quarter circle of 2 m radius around 500 points in a 1.2 m cube,
    each looking at its centre: their features measured in K's pinhole image (1 px of noise,
    as the model says at level_scale 1; `blurred`: keyframe -> pixels instead) and depth
    (depth_noise times the Kinect model's sigma); every point has one descriptor of its own
    and, with `track`, is seen by that many consecutive keyframes only. Edges: consecutive
    keyframes, and a loop from the last to the first, each relative pose off by edge_noise
    (metres and radians, per axis) where its information claims a tenth of that. Returns
    (truth, keyframes placed by the pose graph, its edges)."""
    rng = np.random.default_rng(seed)
    intrinsics = Intrinsics(525.0, 525.0, 319.5, 239.5, 640, 480)
    points = rng.uniform(-0.6, 0.6, size=(500, 3))
    descriptors = rng.integers(0, 256, size=(500, 32), dtype=np.uint8)
    truth = []
    for angle in np.radians(np.linspace(0, 90, 10)):
        centre = np.array([np.sin(angle), 0.0, -np.cos(angle)]) * 2.0
        z = -centre / np.linalg.norm(centre)
        x = np.cross([0.0, 1.0, 0.0], z)
        truth.append(make_pose(np.column_stack((x, np.cross(z, x), z)), centre))
    keyframes = []
    for key, T in enumerate(truth):
        p_cam = (points - T[:3, 3]) @ T[:3, :3]
        uv = (p_cam[:, :2] / p_cam[:, 2:] * 525.0 + [319.5, 239.5]
              + rng.normal(0, (blurred or {}).get(key, 1.0), (500, 2)))
        seen = np.all((uv > 0) & (uv < [640, 480]), axis=1)
        if track is not None:  # point i is first seen by keyframe i % (10 - track + 1)
            first = np.arange(500) % (10 - track + 1)
            seen &= (first <= key) & (key < first + track)
        depth = p_cam[:, 2] + rng.normal(size=500) * depth_noise * kinect_depth_sigma(p_cam[:, 2])
        measured = np.column_stack(((uv - [319.5, 239.5]) / 525.0 * depth[:, None], depth))
        features = Features(uv[seen], descriptors[seen], measured[seen], True, np.ones(seen.sum()))
        keyframes.append(Keyframe(key, key, float(key), T.copy(), features, None, intrinsics))
    graph = PoseGraph()
    graph.add_keyframe(0, truth[0])
    information = np.diag([1.0 / (0.1 * edge_noise) ** 2] * 6)
    estimate = truth[0]
    for i, j in [(k, k + 1) for k in range(9)] + [(0, 9)]:
        noise = make_pose(exp_so3(rng.normal(0, edge_noise, 3)), rng.normal(0, edge_noise, 3))
        T_i_j = invert(truth[i]) @ truth[j] @ noise
        if j == i + 1:
            estimate = estimate @ T_i_j
            graph.add_keyframe(j, estimate)
        graph.add_edge(i, j, T_i_j, information, LOOP if j != i + 1 else ODOMETRY)
    graph.optimize_batch(max_chi2=np.inf)  # the loop is as true as the rest
    for keyframe in keyframes:
        keyframe.T_world_cam = graph.poses[keyframe.id]
    return truth, {keyframe.id: keyframe for keyframe in keyframes}, graph.edges


def test_bundle_adjustment_recovers_what_the_edges_got_wrong_and_weighs_the_depth():
    """Against the exact poses: the keyframes of a pose graph whose edges are off by 5 mm /
    0.3 degrees per axis (up to 2.7 cm after its solution) move to within 4 mm; the depth,
    3x noisier than the Kinect model says, gets about a ninth of its weight, and edges ten
    times worse than their information claims about a hundredth."""
    truth, keyframes, edges = arc_of_keyframes(depth_noise=3.0, edge_noise=0.005)
    before = [np.linalg.norm(keyframes[k].T_world_cam[:3, 3] - truth[k][:3, 3]) for k in keyframes]
    result = bundle_adjust(keyframes, edges, Matcher(Config().features, True))
    after = [np.linalg.norm(result.poses[k][:3, 3] - truth[k][:3, 3]) for k in keyframes]
    angles = [np.degrees(rotation_angle(invert(truth[k]) @ result.poses[k])) for k in keyframes]
    assert max(before) > 0.02
    assert max(after) < 0.004 and max(angles) < 0.1
    assert result.points > 500 and result.observations > 4000
    assert 1 / 9 / 1.5 < result.weights['range'] < 1 / 9 * 1.5
    assert 1 / 100 / 3 < result.weights['edge'] < 1 / 100 * 3


def test_bundle_adjustment_trusts_blurred_keyframes_less(monkeypatch):
    """Keyframes 3 and 6 have keypoints 4 px off where the model says 1 (motion blur), and
    every point is seen by three keyframes in a row, so each blurred one spoils the points its
    neighbours rely on. Their bearings end with about 1/16 of the others' weight, and over six
    scenes the keyframes come out closer to the truth than when every keyframe's bearings
    count as their model says."""
    from kinect_slam.backend import bundle
    blurred = {3: 4.0, 6: 4.0}
    scenes = [arc_of_keyframes(1.0, 0.005, seed, blurred, track=3) for seed in range(6)]

    def errors(weights: tuple[float, float]) -> tuple[float, float]:
        """Mean over the scenes of the keyframes' RMS position (m) and rotation (degrees)
        errors, the keyframes' bearings weighed within `weights`."""
        monkeypatch.setattr(bundle, 'KEYFRAME_WEIGHTS', weights)
        positions, rotations = [], []
        for truth, keyframes, edges in scenes:
            result = bundle_adjust(keyframes, edges, Matcher(Config().features, True))
            if weights == (1.0, 1.0):
                assert set(result.keyframe_weights.values()) == {1.0}
            else:
                for key, weight in result.keyframe_weights.items():
                    assert (1 / 16 / 2 < weight < 1 / 16 * 2) if key in blurred else weight > 0.4
            positions.append(np.sqrt(np.mean([np.sum((result.poses[k][:3, 3] - truth[k][:3, 3])
                                                     ** 2) for k in keyframes])))
            rotations.append(np.sqrt(np.mean([np.degrees(rotation_angle(
                invert(truth[k]) @ result.poses[k])) ** 2 for k in keyframes])))
        return float(np.mean(positions)), float(np.mean(rotations))
    weighed, alike = errors(bundle.KEYFRAME_WEIGHTS), errors((1.0, 1.0))
    assert weighed[0] < 0.92 * alike[0] and weighed[1] < 0.85 * alike[1]


def test_bundle_adjustment_larger_than_allowed_keeps_the_points_seen_most_often(caplog):
    """bundle.max_observations: the observations of the points that most keyframes see, as
    many as fit, solved; against the exact poses still most of the full adjustment's gain.
    A cap below any point's observations leaves nothing to adjust, and says so."""
    from kinect_slam.backend.bundle import associate, thin
    truth, keyframes, edges = arc_of_keyframes(depth_noise=1.0, edge_noise=0.005)
    before = {key: keyframe.T_world_cam.copy() for key, keyframe in keyframes.items()}
    matcher = Matcher(Config().features, True)

    def worst(result) -> float:  # the largest keyframe position error, m
        return max(np.linalg.norm(result.poses[k][:3, 3] - truth[k][:3, 3]) for k in keyframes)
    full = bundle_adjust(keyframes, edges, matcher)
    found = full.observations
    assert full.found == found
    assert bundle_adjust(keyframes, edges, matcher, rounds=1,
                         max_observations=found).observations == found
    capped = bundle_adjust(keyframes, edges, matcher, max_observations=found // 3)
    assert found // 4 < capped.observations <= found // 3 and capped.found == found
    assert capped.points < full.points
    error_before = max(np.linalg.norm(before[k][:3, 3] - truth[k][:3, 3]) for k in keyframes)
    assert error_before > 0.02 and worst(full) < 0.004 and worst(capped) < 0.006
    for key, keyframe in keyframes.items():  # bundle_adjust never moves them itself
        np.testing.assert_array_equal(keyframe.T_world_cam, before[key])
    # thin() keeps whole points, each seen at least as often as any point it drops
    observations = associate(keyframes, [e for e in edges if e.active], matcher, 0.04, 8.0)
    kept = thin(observations, found // 3)
    seen = np.bincount(observations.point)
    rows = {(k, tuple(uv)) for k, uv in zip(kept.keyframe.tolist(), kept.uv.tolist())}
    in_kept = np.array([(k, tuple(uv)) in rows for k, uv in zip(observations.keyframe.tolist(),
                                                                observations.uv.tolist())])
    ids = np.unique(observations.point[in_kept])  # the points kept, as associate() numbered
    dropped = np.setdiff1d(np.arange(len(seen)), ids)
    assert len(kept.points) == len(ids) == len(np.unique(kept.point))
    assert len(kept) == seen[ids].sum()  # whole points
    np.testing.assert_array_equal(kept.points, observations.points[ids])
    assert seen[ids].min() >= seen[dropped].max()
    assert thin(observations, found) is observations
    assert bundle_adjust(keyframes, edges, matcher, max_observations=1) is None
    assert f'no point\'s observations fit in bundle.max_observations (1; {found} found)' \
        in caplog.text


def test_bundle_adjustment_needs_a_point_seen_twice():
    _, keyframes, edges = arc_of_keyframes(depth_noise=1.0, edge_noise=0.001)
    for key, keyframe in keyframes.items():  # no descriptor is shared any more
        keyframe.features = dataclasses.replace(keyframe.features, descriptors=np.full_like(
            keyframe.features.descriptors, key))
    assert bundle_adjust(keyframes, edges, Matcher(Config().features, True)) is None


def test_a_grossly_indefinite_information_is_held_as_a_weak_edge(caplog):
    """An information far from positive semi-definite (no rounding does that: a covariance
    inverted where it was near singular) is no measurement: the window holds its edge weak
    instead of following its positive part. Keyframes 0-3 along x, 10 cm apart; the tracking
    edge 2-3 says 20 cm too far with such an information, the window edge 1-3 the truth."""
    truth = [make_pose(np.eye(3), [0.1 * k, 0.0, 0.0]) for k in range(4)]
    strong = np.eye(6) * 1e6
    broken = np.diag([1e6, 1e6, 1e6, 1e9, -1e11, 1e9])
    wrong = make_pose(np.eye(3), [0.3, 0.0, 0.0])  # 2 -> 3, 20 cm too far
    window = LocalWindow(size=4)
    for k in range(3):
        edges = [] if k == 0 else [Edge(k - 1, k, invert(truth[k - 1]) @ truth[k], strong,
                                        ODOMETRY)]
        window.add(k, truth[k], edges)
    with caplog.at_level('WARNING', logger='kinect_slam.backend.pose_graph'):
        poses = window.add(3, truth[3], [Edge(2, 3, wrong, broken, ODOMETRY),
                                         Edge(1, 3, invert(truth[1]) @ truth[3], strong,
                                              WINDOW)])
    assert np.linalg.norm(poses[3][:3, 3] - truth[3][:3, 3]) < 0.005
    assert any('not positive semi-definite' in r.getMessage() for r in caplog.records)
    # rounding's few negative parts are the edge's own; a sound edge is the same object
    edge = Edge(0, 1, truth[1], np.diag([1e6] * 5 + [-1e-3]), ODOMETRY)
    assert sound(edge) is edge
    np.testing.assert_array_equal(sound(Edge(0, 1, truth[1], broken, LOOP)).information,
                                  np.eye(6))


def test_word_sums_add_each_word_s_members():
    """Against adding row by row: float rows (summed in float64), an unused word, and the bit
    counts of binary descriptors as training packs them, four 16-bit counters to a uint64, up
    to the largest count a counter holds (65535: none carries into the next)."""
    rng = np.random.default_rng(4)
    labels = rng.integers(0, 6, 500)
    labels[labels == 2] = 3  # word 2 has no member
    counts = np.bincount(labels, minlength=6)
    data = rng.normal(size=(500, 5)).astype(np.float32)
    expected = np.zeros((6, 5))
    for label, row in zip(labels, data):
        expected[label] += row
    np.testing.assert_allclose(word_sums(data, labels, counts), expected, rtol=1e-12)
    assert not word_sums(data, labels, counts)[2].any()

    bits = np.zeros((65535 + 3, 32), np.uint16)
    bits[:65535] = 1  # word 0: 65535 members with every bit set
    bits[65535:, 5] = 1  # word 1: three members with bit 5 set
    labels = np.r_[np.zeros(65535, int), np.ones(3, int)]
    sums = word_sums(bits.view(np.uint64), labels, np.bincount(labels), np.uint64).view(np.uint16)
    np.testing.assert_array_equal(sums[0], 65535)
    np.testing.assert_array_equal(sums[1], np.eye(32, dtype=np.uint16)[5] * 3)


def test_a_vocabulary_word_is_the_majority_of_its_members():
    """After training, every word whose members it kept is the bitwise majority of the
    descriptors nearest to it, or their mean for float descriptors (a k-means fixed point:
    training converged on these well separated clusters)."""
    rng = np.random.default_rng(5)
    centres = rng.integers(0, 256, (8, 32), dtype=np.uint8)
    flips = np.packbits(rng.random((800, 256)) < 0.1, axis=1)  # 10 % of the bits
    descriptors = centres[np.arange(800) % 8] ^ flips
    vocabulary = Vocabulary.train(descriptors, 8, binary=True, iterations=20)
    labels = vocabulary.assign(descriptors)
    for word in range(8):
        members = np.unpackbits(descriptors[labels == word], axis=1)
        majority = np.packbits(members.mean(axis=0) > 0.5)
        np.testing.assert_array_equal(vocabulary.words[word], majority)
    # the same words from a Fortran-ordered copy (unpacked bits keep its order)
    again = Vocabulary.train(np.asfortranarray(descriptors), 8, binary=True, iterations=20)
    np.testing.assert_array_equal(again.words, vocabulary.words)
    # 65 536 descriptors: the bit counts need 32-bit counters (16-bit ones would wrap to 0)
    ones = np.full((2 ** 16, 32), 255, np.uint8)
    np.testing.assert_array_equal(Vocabulary.train(ones, 2, binary=True, iterations=1,
                                                   max_samples=2 ** 16).words, 255)
    # integer descriptors taken as numbers (binary=False) are averaged, not summed in uint8
    small = np.full((300, 4), 200, np.uint8)
    np.testing.assert_array_equal(Vocabulary.train(small, 1, binary=False, iterations=1).words,
                                  200)
    floats = rng.normal(size=(8, 16)).astype(np.float32) * 10
    samples = floats[np.arange(800) % 8] + rng.normal(size=(800, 16)).astype(np.float32)
    vocabulary = Vocabulary.train(samples, 8, binary=False, iterations=20)
    labels = vocabulary.assign(samples)
    for word in range(8):
        np.testing.assert_allclose(vocabulary.words[word], samples[labels == word].mean(axis=0),
                                   rtol=1e-5, atol=1e-5)


def test_place_index_ranks_the_same_place_first():
    rng = np.random.default_rng(1)
    places = [rng.integers(0, 256, (400, 32), dtype=np.uint8) for _ in range(10)]
    vocabulary = Vocabulary.train(np.concatenate(places), 200, binary=True)
    index = PlaceIndex(vocabulary)
    for key, descriptors in enumerate(places):
        index.add(key, descriptors)
    # a revisit: 60 % of the same descriptors with a few flipped bits, the rest new
    query = places[7][:240].copy()
    query[:, 0] ^= 1
    query = np.concatenate([query, rng.integers(0, 256, (160, 32), dtype=np.uint8)])
    ranked = index.query(query, top_k=3)
    # uniform random bits: worst case
    assert ranked[0][0] == 7 and ranked[0][1] > ranked[1][1] + 0.1
    assert all(key != 7 for key, _ in index.query(query, top_k=3, exclude={7}))


def test_place_index_scores_are_tf_idf_cosines():
    """Scores equal the textbook tf-idf cosine, recomputed densely, also after further adds
    change the idf of the keyframes already in the index."""
    rng = np.random.default_rng(2)
    descriptors = rng.integers(0, 256, (3000, 32), dtype=np.uint8)
    vocabulary = Vocabulary.train(descriptors, 100, binary=True)
    index = PlaceIndex(vocabulary)
    counts = []
    for key in range(12):
        sample = descriptors[rng.integers(0, len(descriptors), int(rng.integers(50, 300)))]
        index.add(key, sample)
        counts.append(np.bincount(vocabulary.assign(sample), minlength=len(vocabulary)))
        if key in (3, 11):
            query = descriptors[rng.integers(0, len(descriptors), 200)]
            q = np.bincount(vocabulary.assign(query), minlength=len(vocabulary))
            C = np.array(counts, float)
            idf = np.log((len(C) + 1) / ((C > 0).sum(axis=0) + 1))
            rows = C * idf / np.linalg.norm(C * idf, axis=1, keepdims=True)
            expected = rows @ (q * idf) / np.linalg.norm(q * idf)
            ranked = index.query(query, top_k=len(C))
            np.testing.assert_allclose([score for _, score in ranked],
                                       expected[[k for k, _ in ranked]], atol=1e-12)
            np.testing.assert_allclose([score for _, score in ranked],
                                       np.sort(expected)[::-1], atol=1e-12)


def loop_errors(slam, groundtruth):
    """(translation m, rotation deg) of every accepted loop edge against ground truth."""
    frame_of = {k.id: k.frame_index for k in slam.keyframes}
    errors = []
    for loop in slam.loop_closer.accepted:
        T_true = (invert(groundtruth.poses[frame_of[loop.match]])
                  @ groundtruth.poses[frame_of[loop.query]])
        error = invert(T_true) @ loop.T_match_query
        errors.append((np.linalg.norm(error[:3, 3]), np.degrees(rotation_angle(error))))
    return np.array(errors).reshape(-1, 2)


@pytest.fixture(scope='module')
def loop_sequence():
    # 0.5 % radial depth distortion, as an uncalibrated Kinect: odometry drifts visibly
    return SyntheticSequence(num_frames=300, trajectory='loop', width=320, height=240,
                             depth_distortion=0.005)


@pytest.mark.slow
def test_loop_closure_halves_the_error_on_a_loop(loop_sequence):
    odometry_only = Config()
    odometry_only.set('loop_closure.enabled', False)
    without = run(loop_sequence, odometry_only)
    with_loops = run(loop_sequence, Config())
    assert without.metrics['ate_rmse_m'] > 0.02  # drift is visible
    assert with_loops.metrics['loop_closures_accepted'] >= 1
    assert with_loops.metrics['ate_rmse_m'] <= 0.5 * without.metrics['ate_rmse_m']
    # the loop found is the closing one: late keyframes matched to the first ones
    assert any(m.match <= 3 and m.query >= len(with_loops.slam.keyframes) - 5
               for m in with_loops.slam.loop_closer.accepted)
    errors = loop_errors(with_loops.slam, loop_sequence.groundtruth)
    assert errors[:, 0].max() < 0.05 and errors[:, 1].max() < 2.0
    # the final bundle adjustment ran, and made the trajectory better, not worse
    adjusted = with_loops.metrics['bundle_adjustment']
    assert adjusted['points'] > 1000 and adjusted['rounds'] >= 2
    pose_graph_only = run(loop_sequence, Config().apply_overrides(['bundle.enabled=false']))
    assert 'bundle_adjustment' not in pose_graph_only.metrics
    assert with_loops.metrics['ate_rmse_m'] < 0.9 * pose_graph_only.metrics['ate_rmse_m']
    # a problem larger than allowed keeps the points seen most often: still better than the
    # pose graph alone, and metrics.json says how many it found
    cap = adjusted['observations'] // 2
    capped = run(loop_sequence, Config().apply_overrides([f'bundle.max_observations={cap}']))
    thinned = capped.metrics['bundle_adjustment']
    assert thinned['observations_found'] == adjusted['observations'] == \
        adjusted['observations_found']
    assert cap / 2 < thinned['observations'] <= cap
    assert capped.metrics['ate_rmse_m'] < 0.95 * pose_graph_only.metrics['ate_rmse_m']


@pytest.mark.slow
def test_a_stopped_run_is_not_kept_waiting_for_the_bundle_adjustment(loop_sequence):
    """Ctrl-C on the last frame, after the loops: the pose graph's final solution is written,
    without the seconds of the bundle adjustment."""
    class StopAtTheEnd:
        def on_frame(self, frame, result, slam):
            if frame.index == len(loop_sequence) - 1:
                raise KeyboardInterrupt

        def on_finish(self, result):
            pass
    stopped = run(loop_sequence, Config().apply_overrides(['mapping.enabled=false']),
                  observers=[StopAtTheEnd()])
    assert stopped.interrupted and stopped.metrics['loop_closures_accepted'] >= 1
    assert 'bundle_adjustment' not in stopped.metrics


@pytest.mark.slow
def test_no_false_loop_on_repeated_textures():
    """The same texture patch on all four walls, seen on a loop around the room: every accepted
    loop edge agrees with ground truth (the repeated patches must not close loops)."""
    sequence = SyntheticSequence(num_frames=300, trajectory='loop', scene='repeated', width=320,
                                 height=240, seed=3)
    config = Config()
    config.set('mapping.enabled', False)  # also: loops close and finish() runs without a map
    result = run(sequence, config)
    errors = loop_errors(result.slam, sequence.groundtruth)
    assert len(errors) >= 1  # the true closing loop is still found
    assert errors[:, 0].max() < 0.05 and errors[:, 1].max() < 2.0


def test_relocalization_after_covered_camera_and_a_jump():
    """Covered camera (black frames), uncovered at a place seen long before: recover, not drift."""
    sequence = SyntheticSequence(num_frames=120, width=320, height=240, seed=2)
    frames = [sequence.render(i) for i in range(120)]
    truth = sequence.groundtruth.poses
    slam = Slam(Config())
    statuses = [slam.process(f).status for f in frames[:90]]
    stamp = frames[89].stamp
    for k in range(5):
        stamp += 1 / 30
        statuses.append(slam.process(dataclasses.replace(
            frames[89], stamp=stamp, rgb=np.zeros_like(frames[89].rgb), _gray=None)).status)
    errors = []
    for i in range(5, 15):  # the camera is back where it was at frame 5, about 1 m and 68 deg away
        stamp += 1 / 30
        result = slam.process(dataclasses.replace(frames[i], stamp=stamp, _gray=None))
        statuses.append(result.status)
        error = invert(invert(truth[0]) @ truth[i]) @ result.T_world_cam
        errors.append((np.linalg.norm(error[:3, 3]), np.degrees(rotation_angle(error))))
    assert statuses[90:95] == ['lost'] * 5
    assert 'recovered' in statuses[95:97] and slam.counters.recovered >= 1
    errors = np.array(errors)
    assert errors[:, 0].max() < 0.05 and errors[:, 1].max() < 2.0


def vocabulary_swaps(slam: Slam, frames) -> list[int]:
    """Process `frames`; the keyframe counts at which the place vocabulary in use changed."""
    index = slam.loop_closer.index
    swaps, vocabulary = [], None if index is None else index.vocabulary
    for frame in frames:
        slam.process(frame)
        index = slam.loop_closer.index
        if index is not None and index.vocabulary is not vocabulary:
            vocabulary = index.vocabulary
            swaps.append(len(slam.keyframes))
    return swaps


@pytest.mark.slow
def test_the_vocabulary_trains_beside_the_tracking_and_takes_over_on_time(
        tmp_path, loop_sequence, monkeypatch):
    """The place vocabulary is trained on a thread and takes over TRAINING_LAG keyframes after
    its training began, however long the training took: a slow machine finds the same loops.
    A map saved while a training is under way trains it again when loaded, for the same
    keyframe."""
    from kinect_slam.backend.loop_closure import TRAINING_LAG
    frames = [loop_sequence.render(i) for i in range(0, 300, 3)]
    fast = Slam(Config())
    fast_swaps = vocabulary_swaps(fast, frames)
    trained_on = Config().loop_closure.vocabulary_min_keyframes
    assert fast_swaps[:3] == [n + TRAINING_LAG for n in (trained_on, 2 * trained_on,
                                                          4 * trained_on)]
    train, threads = Vocabulary.train, []

    def slow_train(*args, **kwargs):
        threads.append(threading.current_thread().name)
        time.sleep(0.5)  # several frames' tracking
        return train(*args, **kwargs)
    monkeypatch.setattr(Vocabulary, 'train', slow_train)
    slow = Slam(Config())
    assert vocabulary_swaps(slow, frames) == fast_swaps
    assert threads and all(name == 'kinect_slam-vocabulary' for name in threads)
    np.testing.assert_array_equal(slow.trajectory().poses, fast.trajectory().poses)
    assert slow.counters.loop_closures == fast.counters.loop_closures > 0

    first = Slam(Config())
    count = 0
    while first.state().document['loop_closure']['vocabulary_training_on'] is None:
        first.process(frames[count])
        count += 1
    first.save(tmp_path / 'map')
    resumed = Slam.load(tmp_path / 'map')
    swaps = vocabulary_swaps(resumed, frames[count:])
    assert swaps == [n for n in fast_swaps if n > len(first.keyframes)]
    for T_a, T_b in zip(fast.trajectory().poses, resumed.trajectory().poses):
        error = invert(T_a) @ T_b  # solved afresh: test_save_load_continue_equals_uninterrupted
        assert np.linalg.norm(error[:3, 3]) < 0.002


def test_a_saved_map_keeps_the_depth_geometry_s_offset(tmp_path, loop_sequence):
    """Odometry alone measures the offset of the depth geometry on the way (gicp.lever); a
    map saved and loaded goes on from what was measured, not from the prior again."""
    config = Config().apply_overrides(['loop_closure.enabled=false'])
    first = Slam(config)
    for i in range(0, 60, 3):
        first.process(loop_sequence.render(i))
    measured = first.odometry.lever
    assert first.odometry.gicp_lever and measured.normal[0, 0] > 1.5 / 0.01 ** 2
    first.save(tmp_path / 'map')
    resumed = Slam.load(tmp_path / 'map').odometry.lever
    np.testing.assert_array_equal(resumed.normal, measured.normal)
    np.testing.assert_array_equal(resumed.rhs, measured.rhs)


@pytest.mark.slow
def test_save_load_continue_equals_uninterrupted(tmp_path, loop_sequence):
    frames = [loop_sequence.render(i) for i in range(0, 300, 3)]  # faster motion, fewer frames
    whole = Slam(Config())
    for frame in frames:
        whole.process(frame)
    whole.finish()
    first = Slam(Config())
    for frame in frames[:50]:
        first.process(frame)
    first.save(tmp_path / 'map')
    resumed = Slam.load(tmp_path / 'map')
    assert len(resumed.keyframes) == len(first.keyframes)
    for frame in frames[50:]:
        resumed.process(frame)
    resumed.finish()
    a, b = whole.trajectory(), resumed.trajectory()
    assert len(a) == len(b) == len(frames)
    # The tracking state and the graph are restored exactly; the reloaded graph is then solved
    # afresh where the uninterrupted run's iSAM2 relinearizes only past
    # relinearize_threshold (0.01): the keyframe after the resume differs by 1.5 mm, and the
    # trajectory by up to 1.07 mm (2026-12-17)
    for T_a, T_b in zip(a.poses, b.poses):
        error = invert(T_a) @ T_b
        assert np.linalg.norm(error[:3, 3]) < 0.002
        assert np.degrees(rotation_angle(error)) < 0.05

"""Closed-form rigid fits and RANSAC recover known transforms."""
import numpy as np
import pytest

from kinect_slam.config import RansacConfig
from kinect_slam.frontend.ransac import RigidRansac, fit_horn, fit_umeyama, hypothesis_inliers
from kinect_slam.geometry import exp_so3, invert, make_pose, rotation_angle


def scene(rng, n=300):
    T = make_pose(exp_so3([0.05, -0.12, 0.08]), [0.20, -0.05, 0.10])
    source = rng.uniform([-2, -1.5, 1], [2, 1.5, 4], (n, 3))
    target = source @ T[:3, :3].T + T[:3, 3]
    return T, source, target


@pytest.mark.parametrize('fit', [fit_umeyama, fit_horn])
def test_closed_form_fit_exact(fit):
    T, source, target = scene(np.random.default_rng(0))
    R, t = fit(source, target)
    np.testing.assert_allclose(R, T[:3, :3], atol=1e-10)
    np.testing.assert_allclose(t, T[:3, 3], atol=1e-10)


def test_fits_batched_and_agree_under_noise():
    rng = np.random.default_rng(1)
    T, source, target = scene(rng)
    target = target + rng.normal(0, 0.01, target.shape)
    R1, t1 = fit_umeyama(source, target)
    R2, t2 = fit_horn(source, target)
    np.testing.assert_allclose(R1, R2, atol=1e-9)
    np.testing.assert_allclose(t1, t2, atol=1e-9)
    batch_R, batch_t = fit_umeyama(np.stack([source, source]), np.stack([target, target]))
    np.testing.assert_allclose(batch_R[1], R1, atol=1e-12)


def ransac(config: RansacConfig, scoring: str) -> RigidRansac:
    """A RigidRansac whose rounds are scored by the native helper or by numpy."""
    made = RigidRansac(config)
    if scoring == 'numpy':
        made.native = None
    else:
        assert made.native is not None, 'the RANSAC helper is not built'
    return made


SCORING = pytest.mark.parametrize('scoring', ['native', 'numpy'])


def assert_counts_agree(counts: np.ndarray, reference: np.ndarray) -> None:
    """The helper's counts are numpy's but where rounding moves a match across its threshold:
    for a few samples in a thousand, by a match or two."""
    assert np.mean(counts != reference) < 0.002 and np.abs(counts - reference).max() <= 2


def assert_same_estimate(a, b) -> None:
    np.testing.assert_array_equal(a.T_target_source, b.T_target_source)
    np.testing.assert_array_equal(a.inliers, b.inliers)
    assert a.iterations == b.iterations


@SCORING
@pytest.mark.parametrize('method', ['umeyama', 'horn'])
def test_ransac_with_half_outliers(method, scoring):
    rng = np.random.default_rng(2)
    T, source, target = scene(rng, 400)
    target = target + rng.normal(0, 0.003, target.shape)
    outliers = rng.permutation(400)[:200]
    target[outliers] = rng.uniform([-2, -1.5, 1], [2, 1.5, 4], (200, 3))
    result = ransac(RansacConfig(method=method, seed=5), scoring).estimate(source, target)
    error = invert(T) @ result.T_target_source
    assert np.linalg.norm(error[:3, 3]) < 0.005  # metres
    assert np.degrees(rotation_angle(error)) < 0.2
    found = np.flatnonzero(~result.inliers)
    assert len(np.intersect1d(found, outliers)) >= 195  # nearly every outlier rejected
    assert result.inliers.sum() >= 195


@SCORING
def test_ransac_is_seedable(scoring):
    rng = np.random.default_rng(3)
    _, source, target = scene(rng, 100)
    target[:60] = rng.uniform(-2, 2, (60, 3))
    a = ransac(RansacConfig(seed=7), scoring).estimate(source, target)
    b = ransac(RansacConfig(seed=7), scoring).estimate(source, target)
    np.testing.assert_array_equal(a.T_target_source, b.T_target_source)
    assert a.iterations == b.iterations


@SCORING
def test_ransac_adapts_iterations(scoring):
    rng = np.random.default_rng(4)
    _, source, target = scene(rng, 200)
    clean = ransac(RansacConfig(), scoring).estimate(source, target)
    target[:140] = rng.uniform(-2, 2, (140, 3))
    noisy = ransac(RansacConfig(max_iterations=2000), scoring).estimate(source, target)
    assert clean.iterations < noisy.iterations


def test_the_native_counts_are_numpy_s_on_a_synthetic_scene():
    """Without real data too: each sample's count is numpy's on noisy matches with 60 %
    outliers, for Umeyama's and Horn's fits alike, and the estimates agree to the bit."""
    rng = np.random.default_rng(8)
    _, source, target = scene(rng, 300)
    target = target + rng.normal(0, 0.004, target.shape)
    target[:180] = rng.uniform([-2, -1.5, 1], [2, 1.5, 4], (180, 3))
    with_native, with_numpy = ransac(RansacConfig(seed=2), 'native'), ransac(
        RansacConfig(seed=2), 'numpy')
    threshold_sq = with_native.thresholds(source, target) ** 2
    samples = with_native._samples(len(source), 2000)
    counts = with_native.native.counts(source, target, threshold_sq, samples)
    for fit in (fit_umeyama, fit_horn):
        assert_counts_agree(counts, hypothesis_inliers(source, target, threshold_sq, samples,
                                                       fit).sum(1))
    assert counts.max() > 100
    assert_same_estimate(with_native.estimate(source, target),
                         with_numpy.estimate(source, target))


def test_ransac_too_few_points():
    assert RigidRansac(RansacConfig()).estimate(np.zeros((2, 3)), np.zeros((2, 3))) is None


@pytest.fixture(scope='module')
def rpy_matches(rpy_folder):
    """ORB matches (source points, target points) of fr1/rpy frames 6 apart (every sixth of
    the first 120): fast rotation and blur, so many outliers and matches near their
    thresholds."""
    from itertools import islice

    from kinect_slam.config import FeaturesConfig
    from kinect_slam.datasets import open_sequence
    from kinect_slam.frontend.features import FeatureExtractor, Matcher
    config = FeaturesConfig()
    extractor, matcher = FeatureExtractor(config), Matcher(config, True)
    features = [extractor.extract(frame)
                for frame in islice(open_sequence(rpy_folder), 0, 120, 6)]
    pairs = []
    for a, b in zip(features, features[1:]):
        matches = matcher.match(b.descriptors, a.descriptors)
        pairs.append((b.points_cam[matches[:, 0]], a.points_cam[matches[:, 1]]))
    return pairs


def test_the_native_counts_are_numpy_s_on_real_frames(rpy_matches):
    """The helper's count of each RANSAC sample is numpy's (hypothesis_inliers) on real matches
    but where rounding moves a match across its threshold: that happens for thin triangles,
    whose fit rounding errors grow (on these pairs one sample in 4000, its count 6 against 7);
    and the estimate with the helper is the one numpy's scoring gives."""
    from kinect_slam.frontend import ransac_native
    native = ransac_native.helper()
    assert native is not None, 'the RANSAC helper is not built'
    sampler, counts, reference = RigidRansac(RansacConfig()), [], []
    for source, target in rpy_matches:
        threshold_sq = sampler.thresholds(source, target) ** 2
        for _ in range(4):
            samples = sampler._samples(len(source), 64)
            counts.append(native.counts(source, target, threshold_sq, samples))
            reference.append(hypothesis_inliers(source, target, threshold_sq, samples,
                                                fit_umeyama).sum(1))
    counts, reference = np.concatenate(counts), np.concatenate(reference)
    assert len(counts) >= 64 * 4 * 15 and reference.max() > 100
    assert_counts_agree(counts, reference)
    with_native, with_numpy = (ransac(RansacConfig(seed=3), scoring)
                               for scoring in ('native', 'numpy'))
    for source, target in rpy_matches:
        assert_same_estimate(with_native.estimate(source, target),
                             with_numpy.estimate(source, target))


def test_the_native_counts_of_degenerate_samples_and_bad_indices():
    """A sample of repeated or collinear points has no unique fit: its count is some count of
    the matches, not a failure (a smoke test of that), beside an exact sample that counts every
    match; an index outside the matches is refused."""
    from kinect_slam.frontend import ransac_native
    native = ransac_native.helper()
    rng = np.random.default_rng(6)
    T, source, target = scene(rng, 50)
    source[:3] = [[0, 0, 1], [0, 0, 2], [0, 0, 3]]  # on a line
    target[:3] = source[:3] @ T[:3, :3].T + T[:3, 3]
    threshold_sq = np.full(50, 1e-4)
    counts = native.counts(source, target, threshold_sq, np.array([[0, 1, 2], [4, 4, 4],
                                                                   [5, 5, 6], [7, 8, 9]]))
    assert np.all((counts >= 0) & (counts <= 50)) and counts[3] == 50
    with pytest.raises(ValueError, match='outside the 50 matches'):
        native.counts(source, target, threshold_sq, np.array([[0, 1, 50]]))

"""Closed-form rigid fits and RANSAC recover known transforms."""
import numpy as np
import pytest

from kinect_slam.config import RansacConfig
from kinect_slam.frontend.ransac import RigidRansac, fit_horn, fit_umeyama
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


@pytest.mark.parametrize('method', ['umeyama', 'horn'])
def test_ransac_with_half_outliers(method):
    rng = np.random.default_rng(2)
    T, source, target = scene(rng, 400)
    target = target + rng.normal(0, 0.003, target.shape)
    outliers = rng.permutation(400)[:200]
    target[outliers] = rng.uniform([-2, -1.5, 1], [2, 1.5, 4], (200, 3))
    result = RigidRansac(RansacConfig(method=method, seed=5)).estimate(source, target)
    error = invert(T) @ result.T_target_source
    assert np.linalg.norm(error[:3, 3]) < 0.005  # metres
    assert np.degrees(rotation_angle(error)) < 0.2
    found = np.flatnonzero(~result.inliers)
    assert len(np.intersect1d(found, outliers)) >= 195  # nearly every outlier rejected
    assert result.inliers.sum() >= 195


def test_ransac_is_seedable():
    rng = np.random.default_rng(3)
    _, source, target = scene(rng, 100)
    target[:60] = rng.uniform(-2, 2, (60, 3))
    a = RigidRansac(RansacConfig(seed=7)).estimate(source, target)
    b = RigidRansac(RansacConfig(seed=7)).estimate(source, target)
    np.testing.assert_array_equal(a.T_target_source, b.T_target_source)
    assert a.iterations == b.iterations


def test_ransac_adapts_iterations():
    rng = np.random.default_rng(4)
    _, source, target = scene(rng, 200)
    clean = RigidRansac(RansacConfig()).estimate(source, target)
    target[:140] = rng.uniform(-2, 2, (140, 3))
    noisy = RigidRansac(RansacConfig(max_iterations=2000)).estimate(source, target)
    assert clean.iterations < noisy.iterations


def test_ransac_too_few_points():
    assert RigidRansac(RansacConfig()).estimate(np.zeros((2, 3)), np.zeros((2, 3))) is None

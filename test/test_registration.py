"""GICP and the reprojection refinement recover known relative poses on synthetic views."""
import numpy as np
import pytest

from kinect_slam.config import GicpConfig
from kinect_slam.config import FeaturesConfig, RansacConfig
from kinect_slam.datasets.synthetic import SyntheticSequence
from kinect_slam.frontend.features import FeatureExtractor, Matcher
from kinect_slam.frontend.ransac import RigidRansac
from kinect_slam.frontend.odometry import fuse
from kinect_slam.frontend.registration import Gicp, GicpCloud, LeverEstimate, with_lever
from kinect_slam.frontend.reprojection import refine_matches, refine_pose
from kinect_slam.geometry import (deskew_points, exp_so3, invert, make_pose, rotation_angle,
                                row_times)


@pytest.fixture(scope='module')
def views():
    sequence = SyntheticSequence(num_frames=30, width=320, height=240, noise=False, seed=1)
    a, b = sequence.render(10), sequence.render(14)
    T_a_b = invert(sequence.groundtruth.poses[10]) @ sequence.groundtruth.poses[14]
    return a, b, T_a_b


def pose_error(T_estimate, T_true):
    error = invert(T_true) @ T_estimate
    return np.linalg.norm(error[:3, 3]), np.degrees(rotation_angle(error))


def test_gicp_recovers_known_transform(views):
    a, b, T_a_b = views
    gicp = Gicp(GicpConfig())
    target, source = (gicp.make_cloud(a.depth_m, a.intrinsics.K),
                      gicp.make_cloud(b.depth_m, b.intrinsics.K))
    init = make_pose(exp_so3([0.01, -0.01, 0.005]), [0.02, -0.01, 0.015]) @ T_a_b
    before = pose_error(init, T_a_b)
    result = gicp.register(source, target, init)
    trans, rot = pose_error(result.T_target_source, T_a_b)
    assert result.accepted, result.reason
    assert trans < 0.005 and trans < before[0] / 4  # metres
    assert rot < 0.2 and rot < before[1] / 4  # degrees
    assert result.fitness > 0.5  # the views overlap partly
    assert result.information.shape == (6, 6)
    assert np.all(np.linalg.eigvalsh(result.information) > 0)


def test_the_gicp_helper_is_built_and_passes_its_check():
    from kinect_slam.frontend import gicp_native
    assert gicp_native.library_path() is not None, 'run ./run.sh setup (needs g++)'
    assert gicp_native.helper() is not None
    assert Gicp(GicpConfig()).backend == 'native'


def test_without_the_helper_gicp_is_open3d_s(monkeypatch, caplog, views):
    """A helper built from another interface version is refused with one warning, and GICP
    registers with open3d, to the same result."""
    import logging

    from kinect_slam.frontend import gicp_native
    from kinect_slam.native import loaded_once
    a, b, T_a_b = views
    native = Gicp(GicpConfig())
    target, source = (native.make_cloud(a.depth_m, a.intrinsics.K),
                      native.make_cloud(b.depth_m, b.intrinsics.K))
    expected = native.register(source, target, T_a_b)
    monkeypatch.setattr(gicp_native, 'helper', loaded_once(
        gicp_native._load, 'GICP: native helper unavailable (%s)'))
    monkeypatch.setattr(gicp_native, 'ABI', gicp_native.ABI + 1)
    with caplog.at_level(logging.WARNING, logger='kinect_slam.frontend.gicp_native'):
        fallback, again = Gicp(GicpConfig()), Gicp(GicpConfig())
    warnings = [r.getMessage() for r in caplog.records if 'native helper' in r.getMessage()]
    assert len(warnings) == 1 and 'another version of its source' in warnings[0]
    assert fallback.backend == again.backend == 'open3d'
    result = fallback.register(source, target, T_a_b)
    assert np.abs(result.T_target_source - expected.T_target_source).max() < 1e-9


@pytest.mark.parametrize('robust_k', [3.0, 0.0], ids=['tukey', 'least-squares'])
def test_the_native_information_is_numpy_s(views, robust_k):
    """The registration's information and whitened distances from the helper equal numpy's
    (information_sums, the reference) to rounding, at a converged and a perturbed pose."""
    from kinect_slam.frontend import gicp_native
    from kinect_slam.frontend.registration import information_sums
    a, b, T_a_b = views
    gicp = Gicp(GicpConfig(robust_k=robust_k))
    target, source = (gicp.make_cloud(a.depth_m, a.intrinsics.K),
                      gicp.make_cloud(b.depth_m, b.intrinsics.K))
    result = gicp.register(source, target, T_a_b)
    corr = gicp_native.helper().register(
        source.points, source.covariances, target.points, target.covariances, T_a_b,
        GicpConfig().max_correspondence_m, robust_k, 30).correspondence_set
    assert len(corr) > 500
    for T in (result.T_target_source, make_pose(exp_so3([0.01, 0.0, -0.01]), [0.02, 0, 0])
              @ result.T_target_source):
        H, z2 = gicp_native.helper().information(
            source.points, source.normals, source.covariances, target.points, target.normals,
            target.covariances, corr, T, robust_k)
        H_numpy, z2_numpy = information_sums(source, target, corr, T, robust_k)
        # d is a difference of nearby coordinates: its rounding differs in the last bits
        np.testing.assert_allclose(z2, z2_numpy, rtol=1e-6, atol=1e-12)
        np.testing.assert_allclose(H, H_numpy, rtol=1e-9, atol=1e-12 * np.abs(H_numpy).max())
        assert np.array_equal(H, H.T)
    with pytest.raises(ValueError, match='outside its cloud'):
        gicp_native.helper().information(
            source.points, source.normals, source.covariances, target.points, target.normals,
            target.covariances, corr + [0, len(target.points)], T_a_b, robust_k)


@pytest.mark.parametrize('robust_k', [3.0, 0.0], ids=['tukey', 'least-squares'])
def test_the_native_gicp_computes_open3d_s_registration(robust_k):
    """Same transform, fitness, RMSE, correspondences and information as open3d's GICP on
    noisy Kinect-model views, from good and poor initial guesses."""
    sequence = SyntheticSequence(num_frames=40, width=320, height=240, noise=True, seed=2)
    native = Gicp(GicpConfig(robust_k=robust_k))
    reference = Gicp(GicpConfig(robust_k=robust_k, backend='open3d'))
    assert (native.backend, reference.backend) == ('native', 'open3d')
    frames = [sequence.render(i) for i in (0, 3, 8, 20)]
    clouds = [native.make_cloud(f.depth_m, f.intrinsics.K) for f in frames]
    poses = sequence.groundtruth.poses[[0, 3, 8, 20]]
    compared = 0
    for i, j in ((0, 1), (1, 2), (0, 2), (2, 3)):
        T_true = invert(poses[i]) @ poses[j]
        off = make_pose(exp_so3([0.02, -0.01, 0.01]), [0.03, 0.0, -0.02])
        for init in (T_true, off @ T_true):
            a = native.register(clouds[j], clouds[i], init)
            b = reference.register(clouds[j], clouds[i], init)
            assert np.abs(a.T_target_source - b.T_target_source).max() < 1e-9
            assert a.fitness == pytest.approx(b.fitness, abs=1e-12)
            assert a.inlier_rmse == pytest.approx(b.inlier_rmse, rel=1e-9)
            assert np.allclose(a.information, b.information, rtol=1e-6, atol=1e-6 * np.abs(
                b.information).max())
            assert (a.accepted, a.reason) == (b.accepted, b.reason)
            compared += a.fitness > 0.3
    assert compared >= 4  # enough of the pairs overlap to say something


def test_gicp_rejects_a_far_initial_guess(views):
    a, b, T_a_b = views
    gicp = Gicp(GicpConfig())
    target, source = (gicp.make_cloud(a.depth_m, a.intrinsics.K),
                      gicp.make_cloud(b.depth_m, b.intrinsics.K))
    far = make_pose(exp_so3([0.0, 0.3, 0.0]), [0.5, 0.0, 0.0]) @ T_a_b
    assert not gicp.register(source, target, far).accepted


def test_the_lever_grows_the_translation_s_covariance_by_its_turn():
    """with_lever adds lever^2 (R - I)(R - I)^T to the translation block of the covariance
    (information perturbed on the left, rotation first), nothing for no turn or no lever, and
    keeps a singular information (a plane: no translation along it) finite."""
    rng = np.random.default_rng(3)
    A = rng.normal(size=(6, 6))
    information = A @ A.T + 6 * np.eye(6)
    T = make_pose(exp_so3([0.05, -0.12, 0.08]), [0.01, 0.02, -0.01])
    R_minus_I = T[:3, :3] - np.eye(3)
    grown = np.linalg.inv(information)
    grown[3:, 3:] += 0.03 ** 2 * R_minus_I @ R_minus_I.T
    np.testing.assert_allclose(np.linalg.inv(with_lever(information, T, 0.03)), grown,
                               rtol=1e-9, atol=1e-14)
    np.testing.assert_array_equal(with_lever(information, T, 0.0), information)
    np.testing.assert_allclose(with_lever(information, make_pose(np.eye(3), [0.1, 0, 0]), 0.03),
                               information)
    plane = information.copy()
    plane[5, :] = plane[:, 5] = 0.0
    levered = with_lever(plane, T, 0.03)
    assert np.all(np.isfinite(levered)) and np.linalg.eigvalsh(levered).min() > -1e-9


def test_the_lever_estimate_finds_the_depth_geometry_s_offset():
    """LeverEstimate on turns whose GICP translation is off by (R - I) c (c = 2, 0, -5 cm) and
    whose two estimates carry their own noise (features 3 mm, GICP 1 mm): c within 5 mm after
    300 frames; from a few frames the prior keeps it small; with no offset it stays small."""
    rng = np.random.default_rng(7)

    def measured(offset, frames):
        lever = LeverEstimate(0.01)
        information = np.diag([1e5, 1e5, 1e5, 1 / 0.003 ** 2, 1 / 0.003 ** 2, 1 / 0.003 ** 2])
        gicp_information = np.diag([1e6, 1e6, 1e6, 1e6, 1e6, 1e6])
        for _ in range(frames):
            T = make_pose(exp_so3(rng.normal(scale=0.08, size=3)), rng.normal(scale=0.01, size=3))
            T_features, T_gicp = T.copy(), T.copy()
            T_features[:3, 3] += rng.normal(scale=0.003, size=3)
            T_gicp[:3, 3] += -(T[:3, :3] - np.eye(3)) @ offset + rng.normal(scale=0.001, size=3)
            lever.add(T_features, information, T_gicp, gicp_information)
        return lever

    c = np.array([0.02, 0.0, -0.05])
    found = measured(c, 300)
    assert np.abs(found.offset_m - c).max() < 0.005
    assert abs(found.lever_m - np.linalg.norm(c) / np.sqrt(3)) < 0.003
    assert np.linalg.norm(measured(c, 2).offset_m) < np.linalg.norm(c) / 2
    assert np.linalg.norm(measured(np.zeros(3), 300).offset_m) < 0.005
    restored = LeverEstimate(0.01)
    restored.restore(found.state())
    np.testing.assert_array_equal(restored.offset_m, found.offset_m)


def test_the_lever_keeps_an_offset_depth_geometry_from_pulling_the_fused_pose():
    """A turn on the spot (8 degrees, exact views) whose depth geometry sits 5 cm from the
    colour camera's centre (both clouds moved by c): GICP is off by exactly (R - I) c, 6.7 mm,
    and fused as it claims to be sure it pulls the features' estimate (3.5 mm off) further off
    (7.9 mm). With the lever's uncertainty (|c| / sqrt(3) per axis, as gicp.lever takes it)
    GICP keeps the rotation and the features the translation: 0.9 mm. Depth that is the
    colour camera's loses little."""
    sequence = SyntheticSequence(num_frames=30, width=320, height=240, noise=False, seed=1,
                                 trajectory='shake')
    a, b = sequence.render(10), sequence.render(15)
    T_a_b = invert(sequence.groundtruth.poses[10]) @ sequence.groundtruth.poses[15]
    assert 6 < np.degrees(rotation_angle(T_a_b)) < 10 and np.linalg.norm(T_a_b[:3, 3]) < 0.003
    fa, fb, matches, ransac = _orb_ransac(a, b)
    T_features, information = refine_matches(ransac.T_target_source, fb, fa,
                                             matches[ransac.inliers], a.intrinsics.K)
    gicp = Gicp(GicpConfig(max_iterations=30))
    c = np.array([0.03, 0.0, 0.04])

    def cloud(view, offset):
        made = gicp.make_cloud(view.depth_m, view.intrinsics.K)
        return GicpCloud(made.points + offset, made.normals, made.covariances)

    def error_m(T):
        return np.linalg.norm((invert(T_a_b) @ T)[:3, 3])

    def fused(registration, lever_m):
        T = registration.T_target_source
        return fuse(T_features, information, T,
                    with_lever(registration.information, T, lever_m))[0]

    offset = gicp.register(cloud(b, c), cloud(a, c), T_a_b)
    biased = T_a_b[:3, 3] - (T_a_b[:3, :3] - np.eye(3)) @ c
    assert np.linalg.norm(offset.T_target_source[:3, 3] - biased) < 0.001
    assert error_m(offset.T_target_source) > 0.005
    lever_m = np.linalg.norm(c) / np.sqrt(3)
    plain, levered = error_m(fused(offset, 0.0)), error_m(fused(offset, lever_m))
    assert plain > error_m(T_features) and levered < error_m(T_features) / 2
    assert levered < 0.002 and plain > 3 * levered
    aligned = gicp.register(cloud(b, 0.0), cloud(a, 0.0), T_a_b)
    assert error_m(fused(aligned, lever_m)) < 0.0015


def test_refinement_beats_3d_ransac_on_kinect_noise():
    """With depth noise growing with z^2, pixel residuals pin the pose better than 3D distances."""
    sequence = SyntheticSequence(num_frames=30, width=640, height=480, noise=True, seed=0)
    config = FeaturesConfig()
    extractor, matcher = FeatureExtractor(config), Matcher(config, True)
    ransac_errors, refined_errors = [], []
    for i in range(0, 24, 4):
        a, b = sequence.render(i), sequence.render(i + 4)
        T_a_b = invert(sequence.groundtruth.poses[i]) @ sequence.groundtruth.poses[i + 4]
        fa, fb = extractor.extract(a), extractor.extract(b)
        matches = matcher.match(fb.descriptors, fa.descriptors)
        assert len(matches) > 100
        ransac = RigidRansac(RansacConfig()).estimate(fb.points_cam[matches[:, 0]],
                                                      fa.points_cam[matches[:, 1]])
        s, t = matches[ransac.inliers, 0], matches[ransac.inliers, 1]
        T, information = refine_pose(ransac.T_target_source, fb.points_cam[s], fb.uv[s],
                                     fa.points_cam[t], fa.uv[t], a.intrinsics.K,
                                     scale_source=fb.level_scale[s],
                                     scale_target=fa.level_scale[t])
        assert np.all(np.linalg.eigvalsh(information) > 0)
        ransac_errors.append(pose_error(ransac.T_target_source, T_a_b))
        refined_errors.append(pose_error(T, T_a_b))
    ransac_errors, refined_errors = np.array(ransac_errors), np.array(refined_errors)
    assert ransac_errors[:, 0].max() < 0.015 and ransac_errors[:, 1].max() < 0.5
    assert refined_errors[:, 0].max() < 0.005 and refined_errors[:, 1].max() < 0.2
    assert refined_errors[:, 0].mean() < 0.6 * ransac_errors[:, 0].mean()


def _orb_ransac(a, b):
    """ORB features of views a and b, b's matches into a and the 3D-3D RANSAC on them."""
    config = FeaturesConfig()
    extractor = FeatureExtractor(config)
    fa, fb = extractor.extract(a), extractor.extract(b)
    matches = Matcher(config, True).match(fb.descriptors, fa.descriptors)
    ransac = RigidRansac(RansacConfig()).estimate(fb.points_cam[matches[:, 0]],
                                                  fa.points_cam[matches[:, 1]])
    return fa, fb, matches, ransac


@pytest.fixture(scope='module')
def matched(views):
    """Real ORB matches of two synthetic views: (T_a_b from RANSAC, the refinement's inputs)."""
    a, b, _ = views
    fa, fb, matches, ransac = _orb_ransac(a, b)
    s, t = matches[ransac.inliers, 0], matches[ransac.inliers, 1]
    return ransac.T_target_source, (fb.points_cam[s], fb.uv[s], fa.points_cam[t], fa.uv[t],
                                    a.intrinsics.K), fb.level_scale[s], fa.level_scale[t]


def _local_map_views(points_target, K):
    """A local map's views of target points (every other one seen from another keyframe) and
    their pixels there, 10 of them wrong by 20 px."""
    views = np.tile(np.eye(4), (len(points_target), 1, 1))
    views[::2] = make_pose(exp_so3([0.0, 0.02, 0.01]), [0.03, -0.01, 0.02])
    seen = np.einsum('nij,nj->ni', views[:, :3, :3], points_target) + views[:, :3, 3]
    uv_view = np.column_stack([K[0, 0] * seen[:, 0] / seen[:, 2] + K[0, 2],
                               K[1, 1] * seen[:, 1] / seen[:, 2] + K[1, 2]])
    uv_view[:10] += 20.0
    return views, uv_view


def test_the_refinement_helper_is_built_and_equals_numpy(matched):
    """The native Gauss-Newton computes numpy's: one-sided and symmetric, with views (a local
    map's points), pyramid scales, outliers under the Huber weights, the variance factor, and
    the points behind a camera left out."""
    from kinect_slam.frontend import refine_native
    assert refine_native.library_path() is not None, 'run ./run.sh setup (needs g++)'
    assert refine_native.helper() is not None
    T0, arrays, scale_source, scale_target = matched
    points_source, uv_source, points_target, uv_target, K = arrays
    views, uv_view = _local_map_views(points_target, K)
    behind = points_source.copy()
    behind[:5, 2] = -1.0  # five source points behind the camera
    start = make_pose(exp_so3([0.01, -0.01, 0.0]), [0.01, 0.0, -0.01]) @ T0
    cases = [dict(), dict(symmetric=False), dict(variance_factor=True),
             dict(T_view_target=views, uv_target=uv_view),
             dict(points_source=behind, iterations=3)]
    for case in cases:
        case = dict(case)
        inputs = dict(points_source=case.pop('points_source', points_source),
                      uv_source=uv_source, points_target=points_target,
                      uv_target=case.pop('uv_target', uv_target), K=K,
                      scale_source=scale_source, scale_target=scale_target, **case)
        T_native, H_native = refine_pose(start, **inputs)
        T_numpy, H_numpy = refine_pose(start, **inputs, native=False)
        assert np.abs(T_native - T_numpy).max() < 1e-9, case.keys()
        assert np.abs(H_native - H_numpy).max() < 1e-7 * np.abs(H_numpy).max(), case.keys()
        assert np.all(np.linalg.eigvalsh(H_native) > 0)
    # fewer than 6 residuals: no step, no information
    T, H = refine_pose(start, points_source[:2], uv_source[:2], points_target[:2],
                       uv_target[:2], K)
    assert np.array_equal(T, start) and not H.any()


def test_without_the_refinement_helper_numpy_refines(monkeypatch, caplog, matched):
    """A helper built from another interface version is refused with one warning; numpy
    refines, to the same result."""
    import logging

    from kinect_slam.frontend import refine_native
    from kinect_slam.native import loaded_once
    T0, arrays, scale_source, scale_target = matched
    expected = refine_pose(T0, *arrays, scale_source=scale_source, scale_target=scale_target)
    monkeypatch.setattr(refine_native, 'helper', loaded_once(
        refine_native._load, 'refinement: native helper unavailable (%s)'))
    monkeypatch.setattr(refine_native, 'ABI', refine_native.ABI + 1)
    with caplog.at_level(logging.WARNING, logger='kinect_slam.frontend.refine_native'):
        results = [refine_pose(T0, *arrays, scale_source=scale_source,
                               scale_target=scale_target) for _ in range(2)]
    warnings = [r.getMessage() for r in caplog.records if 'native helper' in r.getMessage()]
    assert len(warnings) == 1 and 'another version of its source' in warnings[0]
    for T, H in results:
        assert np.abs(T - expected[0]).max() < 1e-9
        assert np.abs(H - expected[1]).max() < 1e-7 * np.abs(expected[1]).max()


def test_the_native_gicp_cloud_equals_numpy_s():
    """The helper's cloud is make_cloud's numpy one: the same points kept (depth range, holes,
    depth edges, oblique surfaces), normals and covariances to rounding."""
    sequence = SyntheticSequence(num_frames=10, width=640, height=480, noise=True, seed=2)
    gicp = Gicp(GicpConfig())
    assert gicp.backend == 'native'
    frame = sequence.render(3)
    depth = frame.depth_m.copy()
    depth[100:140, 200:260] = 0.0  # a hole
    depth[300:, :80] = 6.0  # beyond max_depth_m
    depth[200:260, 400:] += 0.5  # a step: depth edges around it
    K = frame.intrinsics.K
    native, numpy = gicp.make_cloud(depth, K), gicp.make_cloud(depth, K, native=False)
    assert 200 < len(native.points) == len(numpy.points)
    np.testing.assert_array_equal(native.points, numpy.points)
    np.testing.assert_allclose(native.normals, numpy.normals, atol=1e-9)
    np.testing.assert_allclose(native.covariances, numpy.covariances,
                               atol=1e-9 * np.abs(numpy.covariances).max())
    # a float64 image is numpy's (the helper reads float32, as frames hold depth)
    wide = gicp.make_cloud(depth.astype(np.float64), K)
    assert len(wide.points) == len(numpy.points)


def test_the_native_deskew_equals_numpy_s(monkeypatch):
    """The helper's rolling-shutter correction is geometry.deskew_points: a GICP cloud (rows
    from the points' projections, normals made unit again, covariances turned) and feature
    points (rows given), on a camera turning fast; the inputs are left as they were."""
    from kinect_slam.frontend import gicp_native
    native = gicp_native.helper()
    assert native is not None, 'run ./run.sh setup (needs g++)'
    rng = np.random.default_rng(4)
    points = rng.uniform([-1.5, -1.2, 0.6], [1.5, 1.2, 4.0], (500, 3))
    normals = rng.normal(size=(500, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    A = rng.normal(size=(500, 3, 3)) * 0.01
    covariances = A @ A.transpose(0, 2, 1)
    omega, fy, cy, height, readout = np.radians([40.0, -150.0, 60.0]), 517.3, 255.3, 480, 0.033
    before = [a.copy() for a in (points, normals, covariances)]
    times = row_times(fy * points[:, 1] / points[:, 2] + cy, height, readout)
    want = list(deskew_points(points, times, omega, None, normals, covariances))
    want[1] = want[1] / np.linalg.norm(want[1], axis=1, keepdims=True)
    got = native.deskew(points, None, fy, cy, height, readout, omega, normals, covariances)
    # the same to the bit where the compiler fuses no multiply-adds (x86-64's baseline)
    np.testing.assert_allclose(got[0], want[0], rtol=0, atol=1e-15)
    np.testing.assert_allclose(got[1], want[1], rtol=0, atol=1e-15)
    np.testing.assert_allclose(got[2], want[2], rtol=0, atol=1e-12 * np.abs(want[2]).max())
    assert np.abs(got[0] - points).max() > 0.01  # it moved them
    for array, copy in zip((points, normals, covariances), before):
        np.testing.assert_array_equal(array, copy)
    rows = rng.uniform(0, height, 500)  # feature points: their keypoints' rows
    moved, none, nothing = native.deskew(points, rows, fy, cy, height, readout, omega)
    assert none is None and nothing is None
    np.testing.assert_allclose(
        moved, deskew_points(points, row_times(rows, height, readout), omega), rtol=0,
        atol=1e-15)
    with pytest.raises(ValueError):
        native.deskew(points, None, fy, cy, height, readout, omega[:2])
    # the tracking's deskew, features and cloud: the helper's where it is built, numpy's
    # without it, the same
    from kinect_slam.frontend import odometry
    frame = SyntheticSequence(num_frames=2, width=640, height=480, seed=3).render(1)
    features = FeatureExtractor(FeaturesConfig()).extract(frame)
    assert len(features) > 100
    intrinsics = frame.intrinsics
    cloud = GicpCloud(points, normals, covariances)
    quick, fast = odometry.deskew(features, cloud, intrinsics, readout, omega)
    monkeypatch.setattr(gicp_native, 'helper', lambda: None)
    plain, slow = odometry.deskew(features, cloud, intrinsics, readout, omega)
    np.testing.assert_allclose(quick.points_cam, plain.points_cam, rtol=0, atol=1e-15)
    np.testing.assert_allclose(quick.uv, plain.uv, rtol=0, atol=1e-9)
    assert np.abs(quick.uv - features.uv).max() > 1.0  # it moved the keypoints
    np.testing.assert_allclose(fast.points, slow.points, rtol=0, atol=1e-15)
    np.testing.assert_allclose(fast.normals, slow.normals, rtol=0, atol=1e-15)
    np.testing.assert_allclose(fast.covariances, slow.covariances, rtol=0,
                               atol=1e-12 * np.abs(slow.covariances).max())


def test_the_native_matcher_finds_opencv_s_matches():
    """On real frames (synthetic ones without ../shared/data; consecutive and five apart,
    ratio and mutual tests on and off) the helper's matches and distances are OpenCV's brute
    force ones, to the index; and numpy's full distance matrix agrees with both. Its nearest
    rows are OpenCV's brute-force match."""
    from conftest import TEDDY
    from kinect_slam.datasets import open_sequence
    from kinect_slam.frontend import match_native
    assert match_native.library_path() is not None, 'run ./run.sh setup (needs g++)'
    assert match_native.helper() is not None
    config = FeaturesConfig()
    extractor = FeatureExtractor(config)
    source = (open_sequence(TEDDY) if (TEDDY / 'rgb.txt').is_file() else
              SyntheticSequence(num_frames=12, noise=True, seed=4))
    features = [extractor.extract(frame) for _, frame in zip(range(12), source)]
    compared = 0
    for ratio, mutual in ((0.8, True), (0.8, False), (0.95, True)):
        config.ratio, config.mutual = ratio, mutual
        native, opencv = Matcher(config, True), Matcher(config, True, native=False)
        for i in range(0, 11, 2):
            for j in (i + 1, min(i + 5, 11)):
                query, train = features[j].descriptors, features[i].descriptors
                found = native.match(query, train, with_distance=True)
                expected = opencv.match(query, train, with_distance=True)
                assert len(expected[0]) > 50
                np.testing.assert_array_equal(found[0], expected[0])
                np.testing.assert_array_equal(found[1], expected[1])
                compared += 1
        reference = match_native.reference_match(query[:200], train[:300], ratio, mutual)
        found = native.match(query[:200], train[:300], with_distance=True)
        np.testing.assert_array_equal(found[0], reference[0])
        np.testing.assert_array_equal(found[1], reference[1])
    assert compared == 36
    # nearest rows (the place vocabulary's words): OpenCV's brute-force match, ties included
    import cv2
    helper = match_native.helper()
    everything = np.concatenate([f.descriptors for f in features])
    words = np.concatenate([everything[::37], everything[:20]])  # 20 words twice: ties
    expected = [m.trainIdx for m in cv2.BFMatcher(cv2.NORM_HAMMING).match(everything, words)]
    np.testing.assert_array_equal(helper.nearest(everything, words), expected)


def test_the_eight_row_scan_finds_what_the_scalar_scan_finds():
    """AVX-512's eight-train-rows-at-a-time scan against the row-at-a-time one: the same
    matches, distances and nearest rows, to the index among equal distances, for train sets
    of every size around whole blocks of eight, few distinct descriptors (ties everywhere) and
    many, and the ratio and mutual tests on and off. Skips where the CPU has no vector
    popcount (the helper then scans a row at a time)."""
    from kinect_slam.frontend import match_native
    helper = match_native.helper()
    assert helper is not None
    if not helper.vector(True):
        pytest.skip('this CPU has no AVX-512 vector popcount: the scalar scan is the only one')
    rng = np.random.default_rng(11)
    try:
        for m in (1, 2, 7, 8, 9, 15, 16, 17, 63, 300):
            for distinct in (3, 1000):  # 3: rows of a few patterns only, equal distances
                patterns = rng.integers(0, 256, (distinct, 32), dtype=np.uint8)
                train = patterns[rng.integers(0, distinct, m)]
                query = patterns[rng.integers(0, distinct, 40)] ^ (
                    rng.integers(0, 256, (40, 32), dtype=np.uint8)
                    & rng.integers(0, 256, (40, 32), dtype=np.uint8) & 0x21)
                found = []
                for vector in (True, False):
                    assert helper.vector(vector) == vector
                    found.append([helper.nearest(query, train)] + [
                        part for ratio, mutual in ((0.8, True), (0.95, False), (1.0, True))
                        for part in helper.match(query, train, ratio, mutual)])
                for eight, one in zip(*found):
                    np.testing.assert_array_equal(eight, one)
                np.testing.assert_array_equal(
                    found[0][0], np.argmin(match_native.hamming_distances(query, train), axis=1))
    finally:
        helper.vector(True)


def test_without_the_matching_helper_opencv_matches(monkeypatch, caplog, views):
    """A helper built from another interface version is refused with one warning; OpenCV
    matches, to the same result. Float descriptors (SIFT, SURF) never reach the helper."""
    import logging

    from kinect_slam.frontend import match_native
    from kinect_slam.native import loaded_once
    a, b, _ = views
    config = FeaturesConfig()
    extractor = FeatureExtractor(config)
    fa, fb = extractor.extract(a), extractor.extract(b)
    expected = Matcher(config, True).match(fb.descriptors, fa.descriptors)
    assert len(expected) > 50
    monkeypatch.setattr(match_native, 'helper', loaded_once(
        match_native._load, 'matching: native helper unavailable (%s)'))
    monkeypatch.setattr(match_native, 'ABI', match_native.ABI + 1)
    with caplog.at_level(logging.WARNING, logger='kinect_slam.frontend.match_native'):
        results = [Matcher(config, True).match(fb.descriptors, fa.descriptors)
                   for _ in range(2)]
    warnings = [r.getMessage() for r in caplog.records if 'native helper' in r.getMessage()]
    assert len(warnings) == 1 and 'another version of its source' in warnings[0]
    for found in results:
        np.testing.assert_array_equal(found, expected)
    floats = np.random.default_rng(0).normal(size=(40, 64)).astype(np.float32)
    monkeypatch.setattr(match_native, 'helper', lambda: pytest.fail('float descriptors'))
    assert len(Matcher(config, False).match(floats, floats)) == 40


def _rolling_problem(omega_deg, n=300, seed=0, noise_px=0.5):
    """Matches of a known motion whose source image comes from a rolling shutter (30 ms, top
    row first) turning at omega: the source's points and pixels each at its row's time, found
    by iterating the row a point falls on; the target's a global shutter's."""
    from kinect_slam.geometry import row_times
    rng = np.random.default_rng(seed)
    K = np.array([[520.0, 0, 320], [0, 520, 240], [0, 0, 1]])
    uv_target = np.column_stack([rng.uniform(0, 640, n), rng.uniform(0, 480, n)])
    z = rng.uniform(1, 3, n)
    target = np.column_stack([(uv_target[:, 0] - 320) * z / 520,
                              (uv_target[:, 1] - 240) * z / 520, z])
    T = make_pose(exp_so3(np.radians([1.0, 2.0, -1.0])), [0.02, -0.01, 0.01])
    omega = np.radians(omega_deg)
    mid = (target - T[:3, 3]) @ T[:3, :3]  # the source camera's, at the middle row's time
    times = np.zeros(n)
    for _ in range(6):
        seen = mid - times[:, None] * np.cross(omega, mid)
        uv_source = np.column_stack([520 * seen[:, 0] / seen[:, 2] + 320,
                                     520 * seen[:, 1] / seen[:, 2] + 240])
        times = row_times(uv_source[:, 1], 480, 0.03)
    uv_source = uv_source + rng.normal(0, noise_px, uv_source.shape)
    uv_target = uv_target + rng.normal(0, noise_px, uv_target.shape)
    return T, omega, mid, (seen, uv_source, times, target, uv_target, K)


@pytest.mark.parametrize('omega_deg', [(20, -70, 15), (5, -60, 40), (0, 0, 0)])
def test_the_rolling_refinement_measures_the_angular_velocity_from_the_skew(omega_deg):
    """From the motion and a prior of 0 (17 deg/s), one frame's 300 matches give its angular
    velocity within 1 deg/s and the motion within 0.5 mm / 0.02 degree; the plain
    refinement, which takes the rows for one time, is centimetres and degrees off."""
    from kinect_slam.frontend.reprojection import refine_pose_rolling
    T, omega, _, (points, uv, times, target, uv_target, K) = _rolling_problem(omega_deg)
    found, information, measured = refine_pose_rolling(
        T, np.zeros(3), np.radians(17.0) ** -2, points, uv, times, target, uv_target, K,
        iterations=20)
    assert np.degrees(np.linalg.norm(measured - omega)) < 1.0
    assert translation_error(found, T) < 5e-4 and rotation_error_deg(found, T) < 0.02
    assert np.all(np.linalg.eigvalsh(information) > 0)
    plain, _ = refine_pose(T, points, uv, target, uv_target, K, iterations=20)
    if any(omega_deg):
        assert rotation_error_deg(plain, T) > 0.1


def test_the_rolling_refinement_helper_equals_numpy():
    """The native helper's 9-parameter Gauss-Newton computes numpy's: with views (a local
    map's points), pyramid scales and outliers; too few residuals raise LinAlgError."""
    from kinect_slam.frontend.reprojection import refine_pose_rolling
    T, omega, _, (points, uv, times, target, uv_target, K) = _rolling_problem((10, -50, 20))
    views, uv_view = _local_map_views(target, K)
    scale = 1.2 ** np.random.default_rng(1).integers(0, 4, len(uv))
    start = make_pose(exp_so3([0.01, -0.01, 0.0]), [0.01, 0.0, -0.01]) @ T
    for case in (dict(), dict(T_view_target=views, uv_target=uv_view)):
        inputs = dict(uv_target=case.pop('uv_target', uv_target), K=K, scale_source=scale,
                      scale_target=scale, **case)
        native = refine_pose_rolling(start, np.radians([5.0, -30, 0]), 10.0, points, uv, times,
                                     target, **inputs)
        numpy = refine_pose_rolling(start, np.radians([5.0, -30, 0]), 10.0, points, uv, times,
                                    target, **inputs, native=False)
        for a, b in zip(native, numpy):
            assert np.abs(a - b).max() < 1e-7 * max(1.0, np.abs(b).max())
    with pytest.raises(np.linalg.LinAlgError):
        refine_pose_rolling(start, np.zeros(3), 10.0, points[:3], uv[:3], times[:3],
                            target[:3], uv_target[:3], K)


def translation_error(A, B):
    return float(np.linalg.norm(A[:3, 3] - B[:3, 3]))


def rotation_error_deg(A, B):
    return float(np.degrees(rotation_angle(A[:3, :3].T @ B[:3, :3])))

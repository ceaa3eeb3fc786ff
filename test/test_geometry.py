"""SE(3) and quaternion helper invariants."""
import numpy as np
import pytest

from kinect_slam import geometry as g


def random_pose(rng):
    return g.make_pose(g.exp_so3(rng.normal(size=3)), rng.normal(size=3))


def test_inverse_and_composition():
    rng = np.random.default_rng(0)
    for _ in range(20):
        T_a_b, T_b_c = random_pose(rng), random_pose(rng)
        np.testing.assert_allclose(g.invert(T_a_b) @ T_a_b, np.eye(4), atol=1e-12)
        np.testing.assert_allclose(g.invert(T_a_b @ T_b_c), g.invert(T_b_c) @ g.invert(T_a_b),
                                   atol=1e-12)
        np.testing.assert_allclose(g.relative(T_a_b, T_a_b @ T_b_c), T_b_c, atol=1e-12)


def test_quaternion_round_trip_and_convention():
    rng = np.random.default_rng(1)
    for _ in range(50):
        R = g.exp_so3(rng.normal(size=3) * 2)
        q = g.rotation_to_quat(R)
        assert q[3] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-12
        np.testing.assert_allclose(g.quat_to_rotation(q), R, atol=1e-12)
    # TUM order (qx, qy, qz, qw): 90 degrees about z
    q = np.array([0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)])
    np.testing.assert_allclose(g.quat_to_rotation(q) @ [1, 0, 0], [0, 1, 0], atol=1e-12)


@pytest.mark.parametrize('scale', [1e-150, 1e300])
def test_quaternions_of_any_finite_scale_are_normalized(scale):
    """Components near 1e300 overflowed the norm to infinity: the rotation came out as the
    identity, silently (a TUM row or a ROS message with such a quaternion)."""
    q = np.array([0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)])
    np.testing.assert_allclose(g.quat_to_rotation(q * scale), g.quat_to_rotation(q),
                               atol=1e-12)
    T = g.pose_from_tum([1.0, 2.0, 3.0, *(q * scale)])
    np.testing.assert_allclose(T[:3, :3] @ [1, 0, 0], [0, 1, 0], atol=1e-12)


def test_tum_row_round_trip():
    rng = np.random.default_rng(2)
    T = random_pose(rng)
    np.testing.assert_allclose(g.pose_from_tum(g.pose_to_tum(T)), T, atol=1e-12)


@pytest.mark.parametrize('angle', [1e-10, 0.3, 2.0, np.pi - 1e-7])
def test_log_exp_so3(angle):
    axis = np.array([1.0, -2.0, 0.5]) / np.linalg.norm([1.0, -2.0, 0.5])
    R = g.exp_so3(axis * angle)
    assert g.rotation_angle(R) == pytest.approx(angle, abs=1e-6)
    np.testing.assert_allclose(g.exp_so3(g.log_so3(R)), R, atol=1e-6)


def test_interpolation_endpoints_and_midpoint():
    T_a = np.eye(4)
    T_b = g.make_pose(g.exp_so3([0, 0, 1.0]), [2, 0, 0])
    np.testing.assert_allclose(g.interpolate_pose(T_a, T_b, 0), T_a, atol=1e-12)
    np.testing.assert_allclose(g.interpolate_pose(T_a, T_b, 1), T_b, atol=1e-12)
    mid = g.interpolate_pose(T_a, T_b, 0.5)
    assert g.rotation_angle(mid) == pytest.approx(0.5)
    np.testing.assert_allclose(mid[:3, 3], [1, 0, 0])


def test_backproject_project_round_trip():
    K = np.array([[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]])
    rng = np.random.default_rng(3)
    uv = rng.uniform([0, 0], [640, 480], (100, 2))
    z = rng.uniform(0.5, 4, 100)
    points = g.backproject(uv[:, 0], uv[:, 1], z, K)
    np.testing.assert_allclose(points[:, 2], z)
    np.testing.assert_allclose(g.project(points, K), uv, atol=1e-9)


def test_depth_to_points_skips_invalid():
    K = np.array([[100.0, 0, 2], [0, 100.0, 2], [0, 0, 1]])
    depth = np.zeros((4, 4), np.float32)
    depth[1, 2] = 2.0
    depth[3, 0] = 9.0
    points = g.depth_to_points(depth, K, max_depth=5.0)
    np.testing.assert_allclose(points, [[0.0, -0.02, 2.0]], atol=1e-7)


def test_deskewing_undoes_a_rolling_shutter_s_motion():
    """Points each seen at its row's time by a camera turning (and moving) at a known twist
    come back to the middle row's camera frame, to first order in the motion within the
    readout; normals turn with them and covariances are rotated, R C R^T."""
    rng = np.random.default_rng(0)
    mid = np.column_stack([rng.uniform(-1, 1, 200), rng.uniform(-1, 1, 200),
                           rng.uniform(1, 4, 200)])
    omega, velocity = np.radians([30.0, -80.0, 20.0]), np.array([0.2, 0.0, -0.1])
    times = g.row_times(rng.uniform(0, 480, 200), 480, 0.03)
    assert g.row_times(np.array([239.5]), 480, 0.03)[0] == pytest.approx(0.0)
    assert g.row_times(np.array([-0.5, 479.5]), 480, 0.03) == pytest.approx([-0.015, 0.015])
    # the camera at time t: T(t) = T_mid [exp(omega t) | velocity t]; a point seen then
    seen = np.array([g.transform_points(g.invert(g.make_pose(g.exp_so3(omega * t),
                                                             velocity * t)), p[None])[0]
                     for p, t in zip(mid, times)])
    normals = np.tile([0.0, 0.0, -1.0], (200, 1))
    covariances = np.tile(np.diag([1e-4, 4e-4, 9e-4]), (200, 1, 1))
    back, turned, rotated = g.deskew_points(seen, times, omega, velocity, normals, covariances)
    assert np.array_equal(g.deskew_points(seen, times, omega, velocity), back)
    R = g.exp_so3(omega * times[0])  # the normals and covariances turn with the points
    assert turned[0] == pytest.approx(R @ normals[0], abs=5e-4)
    assert rotated[0] == pytest.approx(R @ covariances[0] @ R.T, abs=1e-6)
    # 1.3 degrees at most in half a readout: the first-order error is theta^2 / 2, 2.6e-4 of a
    # point's range
    assert (np.linalg.norm(back - mid, axis=1) / np.linalg.norm(mid, axis=1)).max() < 3e-4
    assert np.abs(seen - mid).max() > 0.02  # what it undid
    # without the velocity only the turn is undone
    assert np.abs(g.deskew_points(seen, times, omega) - back).max() > 1e-3

"""The nodes' pure-Python parts, without DDS: frames and covariances, sync, queue, parameters."""
import threading
import time

import numpy as np
import pytest

from kinect_slam.errors import ConfigError
from kinect_slam.geometry import exp_so3, invert, log_so3, make_pose
from kinect_slam_ros.frames import (OPTICAL_MOUNT, UNKNOWN_VARIANCE, FrameTree, OdometryChain,
                                    pose_from_xyz_quat, registration_covariance)
from kinect_slam_ros.sync import ApproximateSync, FrameQueue, SkipLog


def random_pose(rng, scale=1.0):
    return make_pose(exp_so3(rng.normal(size=3) * 0.5), rng.normal(size=3) * scale)


def test_optical_mount_is_rep103():
    """Optical z (forward) is base x, optical x (right) is base -y, optical y (down) base -z."""
    R = pose_from_xyz_quat(OPTICAL_MOUNT)[:3, :3]
    np.testing.assert_allclose(R @ [0, 0, 1], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(R @ [1, 0, 0], [0, -1, 0], atol=1e-12)
    np.testing.assert_allclose(R @ [0, 1, 0], [0, 0, -1], atol=1e-12)


def test_mount_parameter_is_checked():
    with pytest.raises(ConfigError, match='base_to_camera'):
        pose_from_xyz_quat([0, 0, 0, 1])
    with pytest.raises(ConfigError, match='unit length'):
        pose_from_xyz_quat([0, 0, 0, 0, 0, 0, 0])


def test_covariance_identity_frames_is_inverse_reordered():
    """With parent = keyframe = child, the ROS covariance is inv(information), trans first."""
    rng = np.random.default_rng(1)
    M = rng.normal(size=(6, 6))
    information = M @ M.T + 6 * np.eye(6)  # rotation first
    covariance_rot_first = np.linalg.inv(information)
    ros = registration_covariance(information, np.eye(4), np.eye(4))
    np.testing.assert_allclose(ros[:3, :3], covariance_rot_first[3:, 3:], rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(ros[3:, 3:], covariance_rot_first[:3, :3], rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(ros[:3, 3:], covariance_rot_first[3:, :3], rtol=1e-9, atol=1e-15)


def test_covariance_jacobian_matches_finite_differences():
    """J of the docstring: perturb T_keyframe_cam on the left, read (dp, dtheta) in the parent."""
    rng = np.random.default_rng(2)
    A, B = random_pose(rng), random_pose(rng)
    T = A @ B
    epsilon = 1e-6
    J = np.zeros((6, 6))
    for k in range(6):
        xi = np.zeros(6)
        xi[k] = epsilon
        T_perturbed = A @ make_pose(exp_so3(xi[:3]), xi[3:]) @ B
        J[:3, k] = (T_perturbed[:3, 3] - T[:3, 3]) / epsilon
        J[3:, k] = log_so3(T_perturbed[:3, :3] @ T[:3, :3].T) / epsilon
    information = np.diag([4e4, 5e4, 6e4, 1e5, 2e5, 3e5])
    expected = J @ np.linalg.inv(information) @ J.T
    np.testing.assert_allclose(registration_covariance(information, A, B), expected,
                               rtol=1e-4, atol=1e-12)


def test_covariance_by_status():
    tree = FrameTree(pose_from_xyz_quat(OPTICAL_MOUNT), child_is_base=True)
    assert not tree.covariance('first', np.eye(6), np.eye(4), np.eye(4)).any()
    lost = tree.covariance('lost', np.eye(6), np.eye(4), np.eye(4))
    np.testing.assert_array_equal(np.diag(lost), [UNKNOWN_VARIANCE] * 6)
    singular = tree.covariance('tracked', np.zeros((6, 6)), np.eye(4), np.eye(4))
    np.testing.assert_array_equal(np.diag(singular), [UNKNOWN_VARIANCE] * 6)
    # a translation-only uncertainty along the optical z axis is along base x in odom
    information = np.diag([1e12, 1e12, 1e12, 1e12, 1e12, 1e4])
    covariance = tree.covariance('tracked', information, np.eye(4), np.eye(4))
    assert covariance[0, 0] == pytest.approx(1e-4, rel=1e-6)
    assert covariance[1, 1] < 1e-10 and covariance[2, 2] < 1e-10


def test_frame_tree_round_trip_and_base_child():
    rng = np.random.default_rng(3)
    mount = pose_from_xyz_quat([0.1, 0.0, 0.3, -0.5, 0.5, -0.5, 0.5])
    for child_is_base in (False, True):
        tree = FrameTree(mount, child_is_base)
        T_world_cam = random_pose(rng)
        np.testing.assert_allclose(tree.camera_pose(tree.child_pose(T_world_cam)), T_world_cam,
                                   atol=1e-12)
    # the first camera pose is the identity: the base sits at the odom origin
    np.testing.assert_allclose(FrameTree(mount, True).child_pose(np.eye(4)), np.eye(4),
                               atol=1e-12)


def test_odometry_chain_is_continuous_across_corrections():
    """The chain follows relative motions; a back-end correction moves map -> odom only."""
    rng = np.random.default_rng(4)
    step = make_pose(exp_so3([0.0, 0.02, 0.0]), [0.05, 0.0, 0.01])
    chain = OdometryChain()
    chain.update(0, np.eye(4), np.eye(4), True, 0)  # first frame: keyframe 0
    keyframe_pose = {0: np.eye(4)}
    T_keyframe_cam = np.eye(4)
    truth = np.eye(4)
    for _ in range(3):  # frames tracked against keyframe 0
        T_keyframe_cam = T_keyframe_cam @ step
        truth = truth @ step
        T_odom_cam = chain.update(0, T_keyframe_cam, keyframe_pose[0] @ T_keyframe_cam, False)
    np.testing.assert_allclose(T_odom_cam, truth, atol=1e-12)
    # frame 4 becomes keyframe 1, then the back-end moves every keyframe
    T_keyframe_cam = T_keyframe_cam @ step
    truth = truth @ step
    correction = random_pose(rng, 0.1)
    keyframe_pose = {0: correction, 1: correction @ truth}
    chain.update(0, T_keyframe_cam, keyframe_pose[1], True, 1)
    T_keyframe_cam = step  # the next frame, against keyframe 1
    truth = truth @ step
    T_odom_cam = chain.update(1, T_keyframe_cam, keyframe_pose[1] @ T_keyframe_cam, False)
    np.testing.assert_allclose(T_odom_cam, truth, atol=1e-12)
    np.testing.assert_allclose(chain.T_world_odom(), correction, atol=1e-12)
    # relocalized against keyframe 0: the corrected poses bridge the gap
    T_relocalized = invert(keyframe_pose[0]) @ keyframe_pose[1] @ step @ step
    truth = truth @ step
    T_odom_cam = chain.update(0, T_relocalized, keyframe_pose[0] @ T_relocalized, False)
    np.testing.assert_allclose(T_odom_cam, truth, atol=1e-12)


def test_odometry_chain_follows_a_keyframe_made_one_frame_late():
    """odometry.keyframe_from_previous: a frame becomes keyframe 1 after its update, and the
    next frame comes tracked against it; rebase() keeps the chain on the relative motions
    while the back-end moves the keyframes (without it the corrected poses would bridge, and
    the correction would enter odom)."""
    rng = np.random.default_rng(5)
    step = make_pose(exp_so3([0.0, 0.02, 0.01]), [0.04, 0.0, 0.01])
    chain = OdometryChain()
    chain.update(0, np.eye(4), np.eye(4), True, 0)
    chain.update(0, step, step, False)  # frame 1 against keyframe 0: it becomes keyframe 1
    correction = random_pose(rng, 0.1)  # the back-end, adding keyframe 1, moves the map
    chain.rebase(1)
    T_odom_cam = chain.update(1, step, correction @ step @ step, False)
    np.testing.assert_allclose(T_odom_cam, step @ step, atol=1e-12)
    np.testing.assert_allclose(chain.T_world_odom(), correction, atol=1e-12)


def test_sync_pairs_nearest_within_slop():
    sync = ApproximateSync(slop=0.02)
    assert sync.add('colour', 1.000, 'c1') is None
    assert sync.add('depth', 1.030, 'd-far') is None  # 30 ms: too far from c1
    assert sync.add('colour', 1.033, 'c2') == ('c2', 'd-far')  # c1 is older: dropped
    assert sync.unmatched == 1
    assert sync.add('depth', 1.050, 'd3') is None
    assert sync.add('depth', 1.062, 'd3b') is None
    assert sync.add('colour', 1.066, 'c3') == ('c3', 'd3b')  # nearest, d3 (older) dropped
    assert sync.unmatched == 2


def test_sync_buffer_is_bounded():
    sync = ApproximateSync(slop=0.001, buffer=4)
    for k in range(100):
        sync.add('colour', float(k), k)
    assert sync.unmatched == 96


def test_queue_drops_oldest_and_never_blocks():
    release = threading.Event()
    handled = []

    def handler(item):
        release.wait(5)
        handled.append(item)

    queue = FrameQueue(handler, maxsize=2, on_error=lambda item, error: None)
    try:
        queue.put(0)
        time.sleep(0.1)  # the worker takes item 0 and blocks in the handler
        start = time.perf_counter()
        kept = [queue.put(k) for k in range(1, 11)]
        assert time.perf_counter() - start < 0.1
        assert kept.count(False) == 8 and queue.stats.dropped == 8
        assert queue.stats.high_water == 2
        release.set()
        deadline = time.monotonic() + 5
        while not queue.idle() and time.monotonic() < deadline:
            time.sleep(0.01)
        assert handled == [0, 9, 10]  # the newest survive
    finally:
        release.set()
        assert queue.stop()


def test_queue_survives_handler_errors():
    errors = []

    def handler(item):
        if item == 'bad':
            raise RuntimeError('boom')

    queue = FrameQueue(handler, maxsize=4, on_error=lambda item, error: errors.append(item))
    for item in ('bad', 'good', 'bad'):
        queue.put(item)
    deadline = time.monotonic() + 5
    while queue.stats.processed < 3 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert errors == ['bad', 'bad'] and queue.stats.processed == 3
    assert queue.stop()


def test_skip_log_first_per_cause():
    log = SkipLog()
    assert log.record('a') and not log.record('a') and log.record('b')
    assert log.counts == {'a': 2, 'b': 1} and log.total == 3

"""Acceptance on the real TUM fr3/teddy data in ../shared/data (skipped when it is absent)."""
import json

import numpy as np
import pytest

from kinect_slam.cli import main
from kinect_slam.config import Config
from kinect_slam.datasets import open_sequence
from kinect_slam.evaluation import poses_at
from kinect_slam.geometry import invert, make_pose, rotation_angle
from kinect_slam.localization import Localizer
from kinect_slam.pipeline import run
from kinect_slam.slam import Slam
from kinect_slam.types import KINECT_READOUT_S


def config(**values):
    result = Config()
    for key, value in values.items():
        result.set(key.replace('__', '.'), value)
    return result


@pytest.fixture(scope='module')
def teddy_odometry(teddy_folder):
    return run(open_sequence(teddy_folder), config(loop_closure__enabled=False))


@pytest.fixture(scope='module')
def teddy_slam(teddy_folder):
    return run(open_sequence(teddy_folder), Config())


def test_teddy_odometry_accuracy(teddy_odometry):
    metrics = teddy_odometry.metrics
    assert metrics['frames'] == 147
    assert metrics['lost_frames'] == 0 and metrics['skipped_frames'] == 0
    assert metrics['weak_frames'] == 0 and metrics['gross_steps'] == 0
    assert metrics['ate_rmse_m'] <= 0.005


def test_teddy_loop_closure_no_worse_and_no_false_loops(teddy_slam, teddy_odometry, teddy_folder):
    assert teddy_slam.metrics['ate_rmse_m'] <= 0.005 and teddy_slam.metrics['gross_steps'] == 0
    # Odometry alone re-optimizes the keyframe window, with loop closure the window refines
    # each tracking edge once before the pose graph takes it: without loops (none on teddy) the
    # two differ by a fraction of a millimetre (0.44 against 0.41 cm, 2026-12-17), on the same
    # tracking. Odometry alone also fuses GICP with its lever, which loop closure does not
    # (0.41 cm with it, 2026-12-24): on this slow sequence within half a millimetre too.
    same_tracking = run(open_sequence(teddy_folder), config(
        loop_closure__enabled=False, gicp__lever=False))
    assert teddy_slam.metrics['ate_rmse_m'] <= same_tracking.metrics['ate_rmse_m'] + 5e-4
    assert teddy_odometry.metrics['ate_rmse_m'] <= same_tracking.metrics['ate_rmse_m'] + 5e-4
    groundtruth = open_sequence(teddy_folder).groundtruth
    slam = teddy_slam.slam
    frame_stamp = {k.id: k.stamp for k in slam.keyframes}
    for loop in slam.loop_closer.accepted:  # every accepted loop agrees with the motion capture
        i = np.argmin(abs(groundtruth.stamps - frame_stamp[loop.match]))
        j = np.argmin(abs(groundtruth.stamps - frame_stamp[loop.query]))
        error = invert(invert(groundtruth.poses[i]) @ groundtruth.poses[j]) @ loop.T_match_query
        assert np.linalg.norm(error[:3, 3]) < 0.05 and np.degrees(rotation_angle(error)) < 3


def test_fr1_rpy_odometry_accepts_no_gross_step(rpy_folder):
    """The hard sequence (fast rotation, blur, a rolling shutter), odometry alone as
    rgbd_odometry publishes it: no step wrong by more than 3 cm or 3 degrees accepted as
    tracked, and the ATE within the issue's 2.5 cm (1.99 on 2026-12-25, RANSAC seeds 0-3
    1.88-1.99, with the angular velocity's prior at 10 deg/s; at 17 deg/s 2.09, 1.96-2.10).
    Each of the odometry's switches for this data is worth millimetres: without GICP's lever
    (the uncertainty of its translation under a turn, from the depth geometry's offset measured
    on the way) 2.84 cm, without keyframes from the frame before as well 3.14 cm."""
    metrics = run(open_sequence(rpy_folder), config(loop_closure__enabled=False)).metrics
    assert metrics['frames'] == 200 and metrics['lost_frames'] == 0
    assert metrics['gross_steps_tracked'] == 0 and metrics['weak_frames'] <= 2
    assert metrics['ate_rmse_m'] <= 0.025
    # the depth geometry's offset it measured (-2.5, 0.2, -5.5 cm; GICP converged from the
    # motion capture's poses behaves as if it were -1.3, -0.1, -5.3 cm)
    assert 0.04 < np.linalg.norm(metrics['depth_offset_m']) < 0.08
    no_lever = run(open_sequence(rpy_folder), config(
        loop_closure__enabled=False, gicp__lever=False)).metrics
    assert no_lever['ate_rmse_m'] > metrics['ate_rmse_m'] + 0.003
    neither = run(open_sequence(rpy_folder), config(
        loop_closure__enabled=False, gicp__lever=False,
        odometry__keyframe_from_previous=False)).metrics
    assert neither['ate_rmse_m'] > no_lever['ate_rmse_m'] + 0.003


@pytest.mark.slow
def test_fr1_rpy_full_slam_accepts_no_gross_step(rpy_folder):
    """Full SLAM on the hard sequence: no frame-to-frame step wrong by more than 3 cm or 3
    degrees against the motion capture, and the ATE within the tracking issue's 1.5 cm (1.46,
    RANSAC seeds 0-3 1.45-1.46, 2026-12-25, with the angular velocity's prior at 10 deg/s; at 17
    1.49-1.52; without weighing each keyframe's bearings 1.60; the pose graph alone 2.05, and
    its step into frame 53 3.0-3.5 cm in half the seeds). It takes the bundle adjustment and
    keyframes from the frame before."""
    metrics = run(open_sequence(rpy_folder), config()).metrics
    assert metrics['frames'] == 200 and metrics['lost_frames'] == 0
    assert metrics['loop_closures_accepted'] >= 20
    assert metrics['bundle_adjustment']['points'] > 1000
    assert metrics['gross_steps'] == 0
    assert metrics['ate_rmse_m'] <= 0.015


def test_bag_and_folder_give_the_same_trajectory(teddy_bag, teddy_folder):
    # the same camera: a freiburg folder's Kinect readout, which a bag does not name
    first_40 = config(data__max_frames=40, data__readout_s=KINECT_READOUT_S)
    from_bag = run(open_sequence(teddy_bag), first_40, evaluate=False).slam.trajectory()
    from_folder = run(open_sequence(teddy_folder), first_40, evaluate=False).slam.trajectory()
    assert len(from_bag) == len(from_folder) == 40
    np.testing.assert_allclose(from_bag.stamps, from_folder.stamps, atol=1e-6)
    for T_bag, T_folder in zip(from_bag.poses, from_folder.poses):
        error = invert(T_folder) @ T_bag
        assert np.linalg.norm(error[:3, 3]) < 0.001
        assert np.degrees(rotation_angle(error)) < 0.05


def _pose_alignment(groundtruth, keyframes):
    """The rigid T_gt_map that best maps the keyframes' poses, rotations included, onto the
    motion capture's: the chordal mean of the rotations, then the mean offset. (ATE's
    alignment fits positions alone; over 12 keyframes a metre apart its rotation was 1-3
    degrees off, which every localized image then carried.)"""
    truth, valid = poses_at(groundtruth, keyframes.stamps)
    truth, poses = truth[valid], keyframes.poses[valid]
    U, _, Vt = np.linalg.svd(np.einsum('nij,nkj->ik', truth[:, :3, :3], poses[:, :3, :3]))
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    return make_pose(R, np.mean(truth[:, :3, 3] - poses[:, :3, 3] @ R.T, axis=0))


@pytest.mark.slow
def test_localize_images_in_a_saved_map(tmp_path, teddy_folder):
    """Map from frames 0-99, colour images of frames 100-146 localized with PnP alone."""
    sequence = open_sequence(teddy_folder)
    run(sequence, config(data__max_frames=100), tmp_path)
    slam = Slam.load(tmp_path / 'map')
    groundtruth = sequence.groundtruth
    T_gt_map = _pose_alignment(groundtruth, slam.keyframe_trajectory())
    localizer = Localizer(slam)
    errors, not_localized = [], 0
    for frame in list(open_sequence(teddy_folder))[100:]:
        i = np.argmin(abs(groundtruth.stamps - frame.stamp))
        assert abs(groundtruth.stamps[i] - frame.stamp) < 0.02
        result = localizer.localize(frame.rgb, frame.intrinsics)
        if not result.localized:
            not_localized += 1
            continue
        error = invert(groundtruth.poses[i]) @ T_gt_map @ result.T_world_cam
        errors.append((np.linalg.norm(error[:3, 3]), np.degrees(rotation_angle(error))))
    errors = np.array(errors)
    # Images taken beyond the map's last keyframe localize while they overlap it: 12 of 47 with
    # the local-map tracking (12 keyframes over frames 0-99), 19 before
    # it (13 keyframes); counting the reference's inliers alone for the keyframe rule gave 18 of
    # 47 but 4.6 cm instead of 3.7 cm ATE on fr1/rpy (2026-12-17)
    # (median 1.8 cm and 1.5 degrees, 2026-12-24). With keyframes from the frame before (on
    # with loop closure since the bundle adjustment) every keyframe falls a frame earlier, the
    # last on frame 88 for 89: 11 of 47, 2.7 cm and 2.3 degrees; against the nearest keyframe
    # 2.4 cm / 1.9 degrees for 1.7 / 1.5. The map's own images (every other one that is no
    # keyframe) localize as well as before against their keyframe, 0.7 cm and 0.7 degrees
    # (2026-12-24 23:59)
    assert len(errors) >= (len(errors) + not_localized) / 5
    assert np.median(errors[:, 0]) <= 0.03 and np.median(errors[:, 1]) <= 2.5
    assert errors[:, 0].max() <= 0.15  # every image is localized within 15 cm or refused


def test_localize_command(tmp_path, teddy_folder, capsys):
    run(open_sequence(teddy_folder), config(data__max_frames=60), tmp_path)
    image = sorted((teddy_folder / 'rgb').iterdir())[62]
    assert main(['localize', str(tmp_path), str(image), '--json']) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary['localized'] and len(summary['pose_tum']) == 7 and summary['inliers'] >= 30

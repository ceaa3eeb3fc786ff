"""Tracking that holds: the gross-error guard, the keyframe window and the local map on scenes
with exact poses, and the per-frame diagnostics.

The guard's cases are constructed so that the truth is known: a frame whose colour image is
another view's (its depth the frame's own) gives feature matches that are wrong but agree with
each other, so RANSAC finds a confident wrong pose; only the geometry and the motion prior can
tell.
"""
import csv
import dataclasses

import cv2
import numpy as np
import pytest

from kinect_slam.config import Config
from kinect_slam.datasets.base import Sequence
from kinect_slam.datasets.synthetic import SyntheticSequence
from kinect_slam.errors import FrameError
from kinect_slam.evaluation import ate, gross_steps, poses_at, step_errors
from kinect_slam.frontend.features import FeatureExtractor
from kinect_slam.geometry import exp_so3, invert, make_pose, rotation_angle, translation_norm
from kinect_slam.pipeline import run
from kinect_slam.slam import Slam
from kinect_slam.types import Intrinsics, TrackingStatus, Trajectory

ODOMETRY_ONLY = ['loop_closure.enabled=false', 'mapping.enabled=false']


@pytest.fixture(scope='module')
def sweep():
    sequence = SyntheticSequence(num_frames=60, width=320, height=240, trajectory='sweep')
    return sequence, list(sequence)


def _track(frames, overrides):
    slam = Slam(Config().apply_overrides(overrides))
    return slam, [slam.process(frame) for frame in frames]


def _truth(sequence, index):
    """T_world_cam of frame `index` in the SLAM world (the first camera)."""
    return invert(sequence.groundtruth.poses[0]) @ sequence.groundtruth.poses[index]


@pytest.mark.parametrize('frame, other', [(20, 28), (20, 24), (30, 40), (30, 22)])
def test_a_swapped_colour_image_never_becomes_a_tracked_keyframe(sweep, frame, other):
    sequence, frames = sweep
    swapped = list(frames)
    swapped[frame] = dataclasses.replace(frames[frame], rgb=frames[other].rgb.copy(), _gray=None)
    slam, results = _track(swapped, ODOMETRY_ONLY)
    result = results[frame]
    assert result.status == TrackingStatus.WEAK and not result.is_keyframe
    assert result.cause == 'features and GICP disagree'
    assert slam.counters.weak_causes == {'features and GICP disagree': 1}
    # the frames after it are tracked as if nothing had happened
    trajectory = slam.trajectory()
    later = [translation_norm(invert(_truth(sequence, i)) @ trajectory.poses[i])
             for i in range(frame + 1, len(frames))]
    assert max(later) < 0.015
    assert all(r.status == TrackingStatus.TRACKED for r in results[frame + 1:])

    # the old behaviour (features kept whenever GICP disagrees, a frame with few inliers made
    # the keyframe itself) takes the wrong pose as a keyframe
    _, old = _track(swapped, ODOMETRY_ONLY + ['odometry.verify=false',
                                              'odometry.keyframe_from_previous=false'])
    error = invert(_truth(sequence, frame)) @ old[frame].T_world_cam
    assert old[frame].status == TrackingStatus.TRACKED and old[frame].is_keyframe
    assert translation_norm(error) > 0.03 or np.degrees(rotation_angle(error)) > 3


class _Frames(Sequence):
    """Frames in memory as a sequence with the ground truth of `of`."""

    def __init__(self, frames, of):
        super().__init__()
        self.frames, self.groundtruth = frames, of.groundtruth
        self.intrinsics, self.name = of.intrinsics, 'frames'

    def __len__(self):
        return self.limited(len(self.frames))

    def __iter__(self):
        return iter(self.frames[:len(self)])


def test_gross_steps_in_metrics(sweep):
    """metrics.json counts gross steps, and those between frames tracking vouched for. The
    swapped frame: the old tracking accepts its wrong pose (a gross step into it and one out
    of it, both tracked); the guard flags it weak and keeps GICP's pose, which is right.
    (Leaving flagged frames out: test_step_errors_and_gross_steps_against_interpolated_truth.)
    """
    sequence, frames = sweep
    swapped = list(frames[:30])
    swapped[20] = dataclasses.replace(frames[20], rgb=frames[28].rgb.copy(), _gray=None)
    old = run(_Frames(swapped, sequence), Config().apply_overrides(
        ODOMETRY_ONLY + ['odometry.verify=false'])).metrics
    assert (old['weak_frames'], old['gross_steps'], old['gross_steps_tracked']) == (0, 2, 2)
    new = run(_Frames(swapped, sequence), Config().apply_overrides(ODOMETRY_ONLY)).metrics
    assert (new['weak_frames'], new['gross_steps'], new['gross_steps_tracked']) == (1, 0, 0)


def test_features_without_geometry_need_enough_inliers(sweep):
    """GICP off: a frame is verified by its feature inliers alone, and weak below
    odometry.min_verified_inliers."""
    _, frames = sweep
    _, results = _track(frames[:10], ODOMETRY_ONLY + ['gicp.enabled=false'])
    assert all(r.status == TrackingStatus.TRACKED for r in results[1:])
    _, strict = _track(frames[:10], ODOMETRY_ONLY + ['gicp.enabled=false',
                                                     'odometry.min_verified_inliers=100000'])
    assert all(r.status == TrackingStatus.WEAK and not r.is_keyframe for r in strict[1:])
    assert strict[1].cause == 'few feature inliers, no usable geometry'


def test_the_local_map_matches_the_reference_and_its_neighbour(sweep):
    sequence, frames = sweep
    slam, results = _track(frames, ODOMETRY_ONLY + ['odometry.local_map_below_matches=0'])
    assert max(r.local_keyframes for r in results[1:]) == 2
    later = [r for r in results if r.keyframe_id >= 2]
    assert all(r.local_keyframes == 2 for r in later)
    # with local_map_below_matches the neighbour is matched only where the reference gives
    # fewer matches: a frame matched against the reference alone had at least that many
    rich_slam, rich = _track(frames, ODOMETRY_ONLY + ['odometry.local_map_below_matches=150'])
    alone = [r for r in rich if r.keyframe_id >= 1 and r.local_keyframes == 1]
    assert alone and all(r.matches >= 150 for r in alone)
    assert ate(sequence.groundtruth, rich_slam.trajectory()).rmse < 0.01
    local = slam.odometry.local_map(slam.keyframes[-1], slam.keyframes[-1].T_world_cam)
    reference, neighbour = local.keyframes
    # a neighbour's points are expressed in the reference keyframe: the same world points
    points = local.points[local.offsets[1]:]
    np.testing.assert_allclose(
        reference.T_world_cam[:3, :3] @ points.T + reference.T_world_cam[:3, 3:],
        neighbour.T_world_cam[:3, :3] @ neighbour.features.points_cam.T
        + neighbour.T_world_cam[:3, 3:], atol=1e-9)
    assert ate(sequence.groundtruth, slam.trajectory()).rmse < 0.01


@pytest.mark.slow
@pytest.mark.parametrize('trajectory, distortion, loop_closure', [
    ('sweep', 0.0, False), ('loop', 0.005, False), ('loop', 0.005, True)])
def test_the_window_never_makes_a_synthetic_trajectory_worse(trajectory, distortion,
                                                             loop_closure):
    """About 25 s each (320x240, 2026-12-17)."""
    sequence = SyntheticSequence(num_frames=300 if trajectory == 'loop' else 120, width=320,
                                 height=240, trajectory=trajectory, depth_distortion=distortion)
    base = ['mapping.enabled=false', f'loop_closure.enabled={str(loop_closure).lower()}']
    with_window = run(sequence, Config().apply_overrides(base)).metrics
    without = run(sequence, Config().apply_overrides(base + ['window.enabled=false'])).metrics
    assert with_window['window_edges'] > 0
    assert with_window['ate_rmse_m'] <= without['ate_rmse_m'] + 5e-4


FR1_DISTORTION = (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)  # TUM's freiburg1 colour camera


def test_keypoints_of_a_distorted_colour_image_are_undistorted(sweep):
    """fr1's lens moves image points by 3-5 px halfway to the corners and 15-20 px in them (at
    640x480). With its coefficients the feature geometry is as good as the pinhole camera's;
    without them (features alone, so that GICP cannot mend it) the error is several times
    larger.
    Measured 2026-12-18, features only: ATE 3.7 mm pinhole, 4.0 mm through the lens with its
    coefficients, 9.7 mm without; with GICP 3.4 and 5.0 mm."""
    sequence, frames = sweep
    distorted = list(SyntheticSequence(num_frames=60, width=320, height=240, trajectory='sweep',
                                       lens_distortion=FR1_DISTORTION))
    assert distorted[0].intrinsics.distortion == FR1_DISTORTION
    assert np.array_equal(distorted[0].depth_m, frames[0].depth_m)  # depth stays pinhole
    features_only = ODOMETRY_ONLY + ['gicp.enabled=false']

    def error(frames, overrides):
        slam, _ = _track(frames, overrides)
        return ate(sequence.groundtruth, slam.trajectory()).rmse

    pinhole = error(frames, features_only)
    undistorted = error(distorted, features_only)
    ignored = error(distorted, features_only + ['features.undistort=false'])
    assert undistorted < 1.5 * pinhole
    assert ignored > 2 * undistorted
    assert error(distorted, ODOMETRY_ONLY) < error(
        distorted, ODOMETRY_ONLY + ['features.undistort=false'])


def test_keypoints_move_to_the_pinhole_image():
    """A keypoint moves to where the pinhole camera K sees its ray."""
    intrinsics = Intrinsics(517.3, 516.5, 318.6, 255.3, distortion=FR1_DISTORTION)
    rays = np.array([[0.0, 0.0, 1.0], [0.3, -0.2, 1.0], [-0.5, 0.35, 1.0]])
    distorted_uv, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), intrinsics.K,
                                        np.array(FR1_DISTORTION))
    extractor = FeatureExtractor(Config().features)
    pinhole_uv = rays[:, :2] * [intrinsics.fx, intrinsics.fy] + [intrinsics.cx, intrinsics.cy]
    np.testing.assert_allclose(extractor.undistort(distorted_uv.reshape(-1, 2), intrinsics),
                               pinhole_uv, atol=1e-3)
    assert np.abs(distorted_uv.reshape(-1, 2) - pinhole_uv).max() > 4  # a real correction
    # without coefficients, or with the switch off, keypoints stay where they are
    plain = dataclasses.replace(intrinsics, distortion=())
    off = FeatureExtractor(Config().apply_overrides(['features.undistort=false']).features)
    for extractor_, camera in ((extractor, plain), (off, intrinsics)):
        assert extractor_.undistort(pinhole_uv, camera) is pinhole_uv


def test_a_saved_map_keeps_the_lens_distortion(tmp_path):
    """Localizing in the map uses the map camera: its distortion is saved with it and checked
    on loading."""
    import json

    from kinect_slam.errors import DataError
    lens = SyntheticSequence(num_frames=3, width=320, height=240, trajectory='sweep',
                             lens_distortion=FR1_DISTORTION)
    slam, _ = _track(list(lens), ODOMETRY_ONLY)
    folder = slam.save(tmp_path / 'map')
    assert Slam.load(folder).keyframes[0].intrinsics.distortion == FR1_DISTORTION
    document = json.loads((folder / 'map.json').read_text())
    assert document['version'] == 3
    # a map of version 2 (before distortion was saved) still loads, without distortion
    old = dict(document, version=2, keyframes=[
        {key: value for key, value in entry.items() if key != 'distortion'}
        for entry in document['keyframes']])
    (folder / 'map.json').write_text(json.dumps(old))
    assert Slam.load(folder).keyframes[0].intrinsics.distortion == ()
    document['keyframes'][0]['distortion'] = [0.1, 'x', 0, 0]
    (folder / 'map.json').write_text(json.dumps(document))
    with pytest.raises(DataError, match=r'keyframes\[0\]\.distortion'):
        Slam.load(folder)


def test_frames_csv_holds_the_diagnostics_of_every_frame(tmp_path, sweep):
    sequence, frames = sweep
    swapped = list(frames[:30])
    swapped[20] = dataclasses.replace(frames[20], rgb=frames[28].rgb.copy(), _gray=None)

    class Frames(type(sequence)):
        def __iter__(self):
            return iter(swapped)

    frames_only = Frames(num_frames=30, width=320, height=240, trajectory='sweep')
    result = run(frames_only, Config().apply_overrides(ODOMETRY_ONLY), tmp_path)
    with open(tmp_path / 'frames.csv') as handle:
        rows = list(csv.DictReader(handle))
    assert len(rows) == 30
    for column in ('stamp', 'status', 'cause', 'reason', 'keyframe', 'keyframe_id', 'matches',
                   'inliers', 'inlier_ratio', 'gicp_accepted', 'gicp_fitness', 'gicp_rmse_m',
                   'gicp_correction_m', 'gicp_correction_deg', 'hypothesis', 'local_keyframes',
                   'features_ms', 'matching_ms', 'ransac_ms', 'gicp_ms', 'decode_ms'):
        assert column in rows[0], column
    weak = rows[20]
    assert weak['status'] == 'weak' and weak['keyframe'] == 'False'
    assert weak['cause'] == 'features and GICP disagree' and weak['hypothesis'] == 'arbiter'
    assert float(weak['arbiter_ms']) > 0
    assert {row['hypothesis'] for row in rows[1:] if row['status'] == 'tracked'} <= {
        'fused', 'gicp', 'features', 'features+arbiter'}
    assert result.metrics['weak_frames'] == 1
    assert result.metrics['weak_causes'] == {'features and GICP disagree': 1}
    # a keyframe's back-end work (window, map) is its frame's time: only keyframes have it
    assert all(float(row['backend_ms']) > 0 for row in rows if row['keyframe'] == 'True')
    assert all(row['backend_ms'] == '' for row in rows if row['keyframe'] == 'False')
    # the per-frame time: every stage but decoding (the reader thread's), keyframes included
    totals = [sum(float(value) for key, value in row.items()
                  if key.endswith('_ms') and key != 'decode_ms' and value) for row in rows]
    assert result.metrics['tracking_ms'] == pytest.approx(np.median(totals), rel=1e-4)
    assert result.metrics['tracking_ms_p95'] == pytest.approx(np.percentile(totals, 95),
                                                              rel=1e-4)


def test_a_frame_with_few_inliers_leaves_the_keyframe_to_the_frame_before(tmp_path, sweep):
    """odometry.keyframe_from_previous, with the inlier rule made the only keyframe rule (half
    the features, no distance or angle rule) and no window (nothing moves a keyframe): each
    frame that fires the rule leaves the keyframe to the frame before, at that frame's own
    tracked pose, and is tracked against it; the back-end, the trajectory and frames.csv take
    the frame before as the keyframe; the poses stay within 2 cm of the truth. Off, the frames
    that fire the rule are the keyframes (fr1/rpy: docs/measurements.md, Tracking on hard data)."""
    sequence, frames = sweep
    rules = ODOMETRY_ONLY + ['window.enabled=false', 'odometry.keyframe_min_inlier_ratio=0.5',
                             'odometry.keyframe_rotation_deg=90',
                             'odometry.keyframe_translation_m=5']
    slam, results = _track(frames, rules)
    assert slam.odometry.keyframe_from_previous  # the default
    late = [i for i, result in enumerate(results) if result.keyframe_from_previous]
    assert len(late) >= 5
    by_frame = {keyframe.frame_index: keyframe for keyframe in slam.keyframes}
    trajectory = slam.trajectory()
    for i in late:
        before, keyframe = results[i - 1], by_frame[i - 1]
        assert before.is_keyframe and not results[i].is_keyframe
        assert results[i].keyframe_id == keyframe.id
        assert results[i].status == TrackingStatus.TRACKED
        np.testing.assert_allclose(keyframe.T_world_cam, before.T_world_cam, atol=1e-12)
        np.testing.assert_allclose(trajectory.poses[i - 1], keyframe.T_world_cam, atol=1e-12)
        np.testing.assert_allclose(trajectory.poses[i], keyframe.T_world_cam
                                   @ results[i].T_keyframe_cam, atol=1e-12)
        assert float(results[i].stage_ms['backend']) > 0  # the keyframe's back-end work
    assert sorted(by_frame) == [0] + [i - 1 for i in late]  # every later keyframe came so
    # (1.6 cm at most, 1.3 off: here the frames that fire the rule track as well as the ones
    # before them, so the switch only adds keyframes to the chain; on fr1/rpy they do not)
    errors = [translation_norm(invert(_truth(sequence, i)) @ trajectory.poses[i])
              for i in range(len(frames))]
    assert max(errors) < 0.02

    result = run(_Frames(frames, sequence), Config().apply_overrides(rules), tmp_path)
    with open(tmp_path / 'frames.csv') as handle:
        rows = list(csv.DictReader(handle))
    assert [i for i, row in enumerate(rows) if row['keyframe_from_previous'] == 'True'] == late
    assert [i for i, row in enumerate(rows) if row['keyframe'] == 'True'] == sorted(by_frame)
    assert result.metrics['keyframes'] == len(by_frame)

    off, old = _track(frames, rules + ['odometry.keyframe_from_previous=false'])
    assert not any(result.keyframe_from_previous for result in old)
    assert [keyframe.frame_index for keyframe in off.keyframes] == [0] + [
        i for i, result in enumerate(old) if result.is_keyframe and i > 0]


def test_step_errors_and_gross_steps_against_interpolated_truth():
    stamps = np.arange(0.0, 2.0, 0.01)
    truth = Trajectory(stamps, [make_pose(exp_so3([0, 0, 0.5 * t]), [t, 0, 0]) for t in stamps])
    frames = stamps[5::3]
    poses, valid = poses_at(truth, frames + 0.004)  # between two motion-capture samples
    assert valid.all()
    expected = [make_pose(exp_so3([0, 0, 0.5 * t]), [t, 0, 0]) for t in frames + 0.004]
    np.testing.assert_allclose(poses, expected, atol=1e-9)
    estimate = Trajectory(frames, poses_at(truth, frames)[0].copy())
    estimate.poses[40:, 0, 3] += 0.05  # one wrong step of 5 cm, the rest moved with it
    estimate.poses[60] = estimate.poses[60] @ make_pose(exp_so3([0.1, 0, 0]), [0, 0, 0])
    trans, rot = step_errors(truth, estimate)
    assert np.argmax(trans) == 39 and trans[39] == pytest.approx(0.05, abs=1e-9)
    assert rot[59] == pytest.approx(np.degrees(0.1), abs=1e-6)  # a spike: into frame 60
    assert rot[60] == pytest.approx(np.degrees(0.1), abs=1e-6)  # and out of it
    assert gross_steps(truth, estimate) == 3
    # frame 60 flagged (weak): the steps into and out of it do not count, the one from 59 to
    # 61 is right
    trusted = np.ones(len(estimate), bool)
    trusted[60] = False
    assert gross_steps(truth, estimate, trusted=trusted) == 1
    trusted[40] = False  # the wrong step now runs from 39 to 41: still counted
    assert gross_steps(truth, estimate, trusted=trusted) == 1
    outside = Trajectory(np.array([5.0, 5.1]), np.tile(np.eye(4), (2, 1, 1)))
    assert np.isnan(step_errors(truth, outside)[0]).all()


def test_keypoints_found_ahead_on_the_reader_track_as_found_inline(tmp_path, sweep,
                                                                    monkeypatch):
    """pipeline.run finds each frame's keypoints on its reader thread (Slam.preparer) while the
    caller tracks the frame before: the poses, statuses and keyframes are those of each frame's
    keypoints found inline, and a frame that cannot be used (no valid depth) is refused by the
    preparer (the reader hands on None) and skipped, as before."""
    sequence, frames = sweep
    given = list(frames[:25])
    given[12] = dataclasses.replace(frames[12], depth_m=np.zeros_like(frames[12].depth_m),
                                    _gray=None)

    class Frames(type(sequence)):
        def __iter__(self):
            return iter(given)

    prepared = []
    real = Slam.preparer

    def counting(slam):
        prepare = real(slam)

        def wrapped(frame):
            result = prepare(frame)  # FrameError for a frame that cannot be used
            prepared.append(frame.index)
            return result
        return wrapped

    def run_once(preparer, folder):
        monkeypatch.setattr(Slam, 'preparer', preparer)
        return run(Frames(num_frames=25, width=320, height=240, trajectory='sweep'),
                   Config().apply_overrides(ODOMETRY_ONLY), tmp_path / folder)
    ahead = run_once(counting, 'ahead')
    inline = run_once(lambda slam: (lambda frame: None), 'inline')
    assert sorted(prepared) == [i for i in range(25) if i != 12]  # the bad frame: not prepared
    assert ahead.metrics['skipped_frames'] == inline.metrics['skipped_frames'] == 1
    assert [r['status'] for r in ahead.frames] == [r['status'] for r in inline.frames]
    assert [r.get('keyframe') for r in ahead.frames] == [r.get('keyframe') for r in inline.frames]
    np.testing.assert_array_equal(ahead.slam.trajectory().poses, inline.slam.trajectory().poses)
    assert ahead.metrics['ate_rmse_m'] < 0.01


def test_process_checks_a_frame_its_preparer_did_not_check(sweep):
    """Slam.preparer checks the frame it prepares, so process() does not check it again; any
    other frame given with that preparation is checked (and an unusable one skipped)."""
    _, frames = sweep
    slam = Slam(Config().apply_overrides(ODOMETRY_ONLY))
    prepare = slam.preparer()
    first = prepare(frames[0])
    assert first.validated is frames[0]
    assert slam.process(frames[0], first).status == TrackingStatus.FIRST
    bad = dataclasses.replace(frames[1], depth_m=np.zeros_like(frames[1].depth_m), _gray=None)
    assert slam.process(bad, prepare(frames[1])) is None
    assert slam.counters.skipped == 1 and 'no valid pixel' in slam.counters.skip_reasons[-1]
    with pytest.raises(FrameError, match='no valid pixel'):
        prepare(bad)


@pytest.fixture(scope='module')
def shaken():
    """fr1/rpy's motion in miniature: 60 frames turning on the spot at 47 deg/s (median), seen
    through a global shutter and through a 30 ms rolling shutter (colour and depth)."""
    def frames(readout_s):
        sequence = SyntheticSequence(num_frames=60, width=320, height=240, trajectory='shake',
                                     seed=1, readout_s=readout_s)
        return sequence, list(sequence)
    return frames(0.0), frames(0.03)


def test_a_rolling_shutter_is_tracked_as_well_as_a_global_one(shaken, tmp_path):
    """Taking the rows for one instant makes the odometry drift several times more than
    through a global shutter; estimating each frame's angular velocity with its pose and
    deskewing the rows (the default for a camera with a readout) brings it back to within a
    third of the global shutter's."""
    (global_sequence, global_frames), (rolling, rolling_frames) = shaken
    assert rolling.intrinsics.readout_s == 0.03 and global_sequence.intrinsics.readout_s == 0

    def odometry_ate(sequence, frames, overrides=()):
        _, results = _track(frames, ODOMETRY_ONLY + list(overrides))
        estimate = Trajectory(np.array([r.stamp for r in results]),
                              np.array([r.T_world_cam for r in results]))
        return ate(sequence.groundtruth, estimate).rmse, results
    global_ate, _ = odometry_ate(global_sequence, global_frames)
    ignored_ate, _ = odometry_ate(rolling, rolling_frames, ['data.readout_s=0'])
    deskewed_ate, results = odometry_ate(rolling, rolling_frames)
    assert ignored_ate > 3 * global_ate, (ignored_ate, global_ate)
    assert deskewed_ate < 1.33 * global_ate, (deskewed_ate, global_ate)
    # the velocity each frame was deskewed with is in its diagnostics, near the true speed
    truth = [np.degrees(rotation_angle(invert(a) @ b)) * 30.0 for a, b in
             zip(rolling.groundtruth.poses[1:-1], rolling.groundtruth.poses[2:])]
    measured = [r.diagnostics()['deskew_deg_per_s'] for r in results[2:]]
    assert np.median(np.abs(np.subtract(measured, truth))) < 10.0
    assert all(r.diagnostics()['deskew_deg_per_s'] == 0.0 for r in
               _track(global_frames[:5], ODOMETRY_ONLY)[1])


def test_the_readout_comes_from_the_camera_or_the_config(tmp_path):
    """TUM's freiburg folders are a Kinect's (30.5 ms: 480 of 525 line times at 30 Hz); other
    folders, bags, ROS topics and synthetic sequences have none unless given; data.readout_s
    overrides the camera's; a readout beyond a second, or below 0, is refused."""
    from kinect_slam.datasets.synthetic import write_tum_folder
    from kinect_slam.datasets.tum import TumSequence
    from kinect_slam.errors import ConfigError, DataError
    from kinect_slam.frontend.odometry import Odometry
    from kinect_slam.types import KINECT_READOUT_S
    assert KINECT_READOUT_S == pytest.approx(0.0305, abs=1e-4)
    folder = tmp_path / 'rgbd_dataset_freiburg1_x'
    write_tum_folder(SyntheticSequence(num_frames=3, width=320, height=240), folder)
    frame = next(iter(TumSequence(folder)))
    assert frame.intrinsics.readout_s == KINECT_READOUT_S
    assert Odometry(Config()).readout_s(frame) == KINECT_READOUT_S
    assert Odometry(Config().apply_overrides(['data.readout_s=0'])).readout_s(frame) == 0
    assert SyntheticSequence(num_frames=2).intrinsics.readout_s == 0
    other = tmp_path / 'my_camera'
    write_tum_folder(SyntheticSequence(num_frames=3, width=320, height=240), other)
    assert TumSequence(other).intrinsics.readout_s == 0
    with pytest.raises(ConfigError, match='readout_s'):
        Config().apply_overrides(['data.readout_s=2'])
    with pytest.raises(DataError, match='readout'):
        Intrinsics(525, 525, 320, 240, readout_s=-0.01).validate('camera')


def test_tracking_state_keeps_the_recent_poses_for_the_angular_velocity(shaken):
    """state() / restore() carry the last two tracked poses: a restored tracker deskews the
    next frame with the same angular velocity and gives the same pose."""
    from kinect_slam.frontend.odometry import Odometry
    _, (rolling, frames) = shaken
    config = Config().apply_overrides(ODOMETRY_ONLY)
    first = Odometry(config)
    for frame in frames[:6]:
        first.track(frame)
    state = first.state()
    assert len(state['recent']) == 2
    second = Odometry(config)
    second.restore(state, first.keyframes)
    a, b = first.track(frames[6]), second.track(frames[6])
    assert a.deskew_deg_per_s == pytest.approx(b.deskew_deg_per_s)
    assert np.allclose(a.T_world_cam, b.T_world_cam)

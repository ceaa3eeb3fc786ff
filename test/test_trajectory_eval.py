"""Trajectory files, TUM-benchmark metrics (ATE, RPE, association), the trajectory plot, and the
median and percentile behind the run's figures (stats)."""
import io
import json
import logging
import math
import subprocess
import sys
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from kinect_slam import stats
from kinect_slam.errors import DataError
from kinect_slam.evaluation import (aligned_estimate, align_umeyama, ate, evaluate, rpe,
                                    transform_trajectory)
from kinect_slam.geometry import exp_so3, make_pose
from kinect_slam.io.association import associate
from kinect_slam.io.trajectory import read_tum_trajectory, write_tum_trajectory
from kinect_slam.plotting import plane_axes, plot_trajectory
from kinect_slam.types import Trajectory

T0 = 1341841873.4151  # a TUM-like epoch stamp, so float precision is tested at realistic size


def random_walk(n: int, rate_hz: float, seed: int = 0, step_m: float = 0.01,
                step_rad: float = 0.01) -> Trajectory:
    """Poses T_world_cam of a random walk: each step a random translation and rotation."""
    rng = np.random.default_rng(seed)
    poses = [np.eye(4)]
    for _ in range(n - 1):
        step = make_pose(exp_so3(rng.normal(0, step_rad, 3)), rng.normal(0, step_m, 3))
        poses.append(poses[-1] @ step)
    return Trajectory(T0 + np.arange(n) / rate_hz, np.array(poses))


def rigid(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return make_pose(exp_so3(rng.normal(0, 1.0, 3)), rng.normal(0, 2.0, 3))


def tum_associate(stamps_a, stamps_b, max_diff, offset=0.0):
    """associate.py of the TUM benchmark, transcribed (quadratic), returning stamp pairs."""
    a_keys, b_keys = list(stamps_a), list(stamps_b)
    matches = sorted((abs(a - (b + offset)), a, b) for a in a_keys for b in b_keys
                     if abs(a - (b + offset)) < max_diff)
    pairs = []
    for _, a, b in matches:
        if a in a_keys and b in b_keys:
            a_keys.remove(a)
            b_keys.remove(b)
            pairs.append((a, b))
    return sorted(pairs)


# ---------------------------------------------------------------- TUM trajectory files

def test_round_trip_through_string_io_and_files(tmp_path):
    trajectory = random_walk(50, 30.0, step_rad=0.3)
    trajectory.stamps[:] = np.round(trajectory.stamps, 6)
    buffer = io.StringIO()
    write_tum_trajectory(buffer, trajectory, header='estimate\nkinect_slam')
    text = buffer.getvalue()
    assert text.startswith('# estimate\n# kinect_slam\n')
    rows = [line.split() for line in text.splitlines() if not line.startswith('#')]
    assert all(len(row) == 8 and float(row[7]) >= 0 for row in rows)

    back = read_tum_trajectory(io.StringIO(text))
    np.testing.assert_allclose(back.stamps, trajectory.stamps, rtol=0, atol=1e-6)
    np.testing.assert_allclose(back.poses, trajectory.poses, rtol=0, atol=1e-8)

    path = tmp_path / 'trajectory.tum'
    write_tum_trajectory(path, trajectory)
    assert path.read_text().startswith('# timestamp tx ty tz qx qy qz qw\n')
    for source in (path, str(path)):
        np.testing.assert_allclose(read_tum_trajectory(source).poses, trajectory.poses, atol=1e-8)


def test_reader_sorts_tolerates_commas_and_drops_duplicates(caplog):
    text = ('# ground truth trajectory\n\n'
            '2.0 1 0 0 0 0 0 1\n'
            '1.0,0,0,0,0,0,0,1\n'
            '  \n'
            '3.0\t0 2 0 0 0 0.7071068 0.7071068\n'
            '2.0 9 9 9 0 0 0 1\n')
    with caplog.at_level(logging.WARNING):
        trajectory = read_tum_trajectory(io.StringIO(text))
    assert 'duplicate' in caplog.text
    np.testing.assert_array_equal(trajectory.stamps, [1.0, 2.0, 3.0])
    np.testing.assert_allclose(trajectory.positions, [[0, 0, 0], [1, 0, 0], [0, 2, 0]])
    np.testing.assert_allclose(trajectory.poses[2, :3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]],
                               atol=1e-7)


@pytest.mark.parametrize('row, message', [
    ('1.5 0 0 0 0', r'groundtruth\.txt:3: expected 8 values, got 5'),
    ('1.5 0 0 nan 0 0 0 1', r'groundtruth\.txt:3: non-finite'),
    ('1.5 0 0 0 0 0 0 abc', r"groundtruth\.txt:3: 'abc' is not a number"),
    ('1.5 0 0 0 0 0 0 0', r'groundtruth\.txt:3: quaternion'),
])
def test_malformed_row_names_file_and_line(tmp_path, row, message):
    path = tmp_path / 'groundtruth.txt'
    path.write_text(f'# timestamp tx ty tz qx qy qz qw\n1.0 0 0 0 0 0 0 1\n{row}\n')
    with pytest.raises(DataError, match=message):
        read_tum_trajectory(path)


def test_missing_file_is_a_data_error(tmp_path):
    with pytest.raises(DataError, match='missing.txt: cannot open'):
        read_tum_trajectory(tmp_path / 'missing.txt')


# ---------------------------------------------------------------- association

def test_associate_greedy_one_to_one_within_max_diff():
    # 1.03 is 0.03 away: no pair. 0.005 beats 0.015 for stamp 0.
    idx_a, idx_b = associate([0.0, 1.0, 2.0], [0.015, 0.005, 1.03, 2.01], max_diff=0.02)
    assert idx_a.tolist() == [0, 2] and idx_b.tolist() == [1, 3]
    # Greedy, not maximum matching: 0.012-0.010 (0.002) is taken first, which leaves 0.0
    # without a partner and 0.025 (0.013 from 0.012, 0.025 from 0.0) unused.
    idx_a, idx_b = associate([0.0, 0.012], [0.010, 0.025], max_diff=0.02)
    assert idx_a.tolist() == [1] and idx_b.tolist() == [0]


def test_associate_offset_unsorted_input_and_empty():
    idx_a, idx_b = associate([2.0, 1.0], [0.5, 1.51], max_diff=0.02, offset=0.5)
    assert idx_a.tolist() == [1, 0] and idx_b.tolist() == [0, 1]  # ordered by stamps_a
    assert associate([1.0], [5.0])[0].size == 0
    assert associate([], [1.0])[0].size == 0


def test_associate_matches_tum_script_and_is_fast():
    rng = np.random.default_rng(3)
    a = np.unique(np.round(T0 + rng.uniform(0, 4, 150), 4))  # the script keys a dict by stamp
    b = np.unique(np.round(T0 + rng.uniform(0, 4, 200), 4))
    for max_diff, offset in ((0.02, 0.0), (0.05, 0.01)):
        idx_a, idx_b = associate(a, b, max_diff, offset)
        assert list(zip(a[idx_a], b[idx_b])) == tum_associate(a, b, max_diff, offset)

    rgb = T0 + np.arange(9000) / 30.0 + rng.uniform(-0.005, 0.005, 9000)
    mocap = T0 + np.arange(30000) / 100.0
    start = time.perf_counter()
    idx_a, idx_b = associate(rgb, mocap)
    assert time.perf_counter() - start < 2.0
    assert len(idx_a) == 9000 and np.all(np.abs(rgb[idx_a] - mocap[idx_b]) <= 0.005)


# ---------------------------------------------------------------- ATE

def test_umeyama_recovers_similarity():
    rng = np.random.default_rng(1)
    model = rng.normal(size=(30, 3))
    T = rigid(2)
    R, t, s = align_umeyama(model, 1.7 * model @ T[:3, :3].T + T[:3, 3], with_scale=True)
    np.testing.assert_allclose(R, T[:3, :3], atol=1e-12)
    np.testing.assert_allclose(t, T[:3, 3], atol=1e-12)
    assert s == pytest.approx(1.7, rel=1e-12)


def test_ate_of_rigidly_moved_trajectory_is_zero_after_alignment():
    groundtruth = random_walk(200, 30.0, step_m=0.02, step_rad=0.05)
    T_est_gt = rigid(5)
    estimate = transform_trajectory(groundtruth, T_est_gt)
    result = ate(groundtruth, estimate)
    assert result.pairs == 200 and result.rmse < 1e-9 and result.max < 1e-9
    np.testing.assert_allclose(result.T_gt_est @ T_est_gt, np.eye(4), atol=1e-9)
    np.testing.assert_allclose(aligned_estimate(groundtruth, estimate).poses, groundtruth.poses,
                               atol=1e-9)
    assert ate(groundtruth, estimate, align=False).rmse > 0.1

    scaled = ate(groundtruth, transform_trajectory(groundtruth, T_est_gt, scale=0.5),
                 with_scale=True)
    assert scaled.rmse < 1e-9 and scaled.scale == pytest.approx(2.0, rel=1e-9)


def test_ate_of_offset_on_half_the_poses_matches_analytic_value():
    # Every position is visited twice (stop and go); the second visit is off by d along v.
    rng = np.random.default_rng(4)
    positions = np.repeat(rng.normal(0, 1.0, (40, 3)), 2, axis=0)
    stamps = np.arange(80) * 0.1
    groundtruth = Trajectory(stamps, [make_pose(np.eye(3), p) for p in positions])
    d, v = 0.3, np.array([0.6, 0.0, 0.8])
    shifted = positions + d * v * (np.arange(80) % 2)[:, None]
    estimate = Trajectory(stamps, [make_pose(np.eye(3), p) for p in shifted])

    raw = ate(groundtruth, estimate, align=False)
    assert (raw.rmse, raw.mean, raw.median, raw.std, raw.min, raw.max) == pytest.approx(
        (d / np.sqrt(2), d / 2, d / 2, d / 2, 0.0, d), abs=1e-12)
    # The alignment moves the estimate back by d v / 2: every pose is then d / 2 off.
    aligned = ate(groundtruth, estimate)
    assert aligned.rmse == pytest.approx(d / 2, abs=1e-12)
    np.testing.assert_allclose(aligned.T_gt_est[:3, 3], -d * v / 2, atol=1e-12)


def test_no_time_overlap_raises_data_error_naming_ranges():
    groundtruth = random_walk(30, 30.0)
    estimate = Trajectory(groundtruth.stamps + 100.0, groundtruth.poses)
    with pytest.raises(DataError, match=r'no time overlap between ground truth \[1341841873'):
        evaluate(groundtruth, estimate)
    with pytest.raises(DataError, match='only 1 pose pairs'):
        ate(groundtruth, Trajectory(groundtruth.stamps[:1], groundtruth.poses[:1]))


# ---------------------------------------------------------------- RPE

def straight_line(speed_m_s: float, yaw_rate_deg_s: float = 0.0, seconds: float = 10.0,
                  rate_hz: float = 30.0) -> Trajectory:
    stamps = np.arange(int(seconds * rate_hz) + 1) / rate_hz
    poses = [make_pose(exp_so3(np.radians([0, 0, yaw_rate_deg_s * t])), [speed_m_s * t, 0, 0])
             for t in stamps]
    return Trajectory(T0 + stamps, poses)


def test_rpe_of_known_drift_per_second():
    groundtruth = straight_line(1.0)
    result = rpe(groundtruth, straight_line(1.05))  # 5 cm/s too fast
    assert result.pairs == len(groundtruth) - 30  # pairs reaching past the end are dropped
    assert result.trans_rmse == pytest.approx(0.05, abs=1e-6)
    assert result.trans_median == pytest.approx(0.05, abs=1e-6)
    assert result.rot_rmse_deg == pytest.approx(0.0, abs=1e-6)
    np.testing.assert_allclose(result.stamps_j - result.stamps_i, 1.0, atol=1e-6)

    spinning = rpe(straight_line(0.0, 10.0), straight_line(0.0, 12.0))  # 2 deg/s too fast
    assert spinning.rot_rmse_deg == pytest.approx(2.0, abs=1e-9)
    assert spinning.trans_rmse == pytest.approx(0.0, abs=1e-12)

    gap = np.r_[0:100, 130:len(groundtruth)]  # no ground truth for frames 100..129
    holed = rpe(Trajectory(groundtruth.stamps[gap], groundtruth.poses[gap]), straight_line(1.05))
    assert holed.pairs == result.pairs - 60 and holed.trans_rmse == pytest.approx(0.05, abs=1e-6)

    in_frames = rpe(groundtruth, straight_line(1.05), delta=30, delta_unit='f')
    assert in_frames.pairs == result.pairs
    assert in_frames.trans_rmse == pytest.approx(result.trans_rmse, rel=1e-12)


def test_evaluate_summary_is_json_able():
    groundtruth = straight_line(1.0, 5.0, seconds=3.0)
    summary = evaluate(groundtruth, transform_trajectory(straight_line(1.1, 5.0, 3.0), rigid(1)))
    json.dumps(summary)
    assert set(summary) >= {'ate_rmse_m', 'ate_mean_m', 'ate_median_m', 'ate_max_m',
                            'rpe_trans_rmse_m_per_s', 'rpe_rot_rmse_deg_per_s', 'pairs'}
    assert summary['pairs'] == 91
    assert summary['rpe_trans_rmse_m_per_s'] == pytest.approx(0.1, abs=1e-6)
    short = evaluate(groundtruth, Trajectory(groundtruth.stamps[:20], groundtruth.poses[:20]))
    assert short['rpe_trans_rmse_m_per_s'] is None and short['ate_rmse_m'] < 1e-9


# ---------------------------------------------------------------- cross-check with evo

def test_ate_and_rpe_agree_with_evo():
    from evo.core import metrics, sync
    from evo.core.trajectory import PoseTrajectory3D
    from evo.main_ape import ape
    from evo.main_rpe import rpe as evo_rpe

    rng = np.random.default_rng(7)
    groundtruth = random_walk(1500, 100.0, seed=7)  # motion capture at 100 Hz
    chosen = np.arange(3, 1497, 3)  # camera at ~33 Hz, stamps jittered by up to 4 ms
    noise = [make_pose(exp_so3(rng.normal(0, 0.01, 3)), rng.normal(0, 0.01, 3)) for _ in chosen]
    estimate = transform_trajectory(
        Trajectory(groundtruth.stamps[chosen] + rng.uniform(-0.004, 0.004, len(chosen)),
                   groundtruth.poses[chosen] @ np.array(noise)), rigid(8))

    def to_evo(trajectory):
        return PoseTrajectory3D(timestamps=trajectory.stamps.copy(),
                                poses_se3=list(trajectory.poses.copy()))

    def synced():
        return sync.associate_trajectories(to_evo(groundtruth), to_evo(estimate), max_diff=0.02)

    evo_ate = ape(*synced(), metrics.PoseRelation.translation_part, align=True,
                  correct_scale=False).stats['rmse']
    assert ate(groundtruth, estimate).rmse == pytest.approx(evo_ate, rel=1e-9)

    for relation, field in ((metrics.PoseRelation.translation_part, 'trans_rmse'),
                            (metrics.PoseRelation.rotation_angle_deg, 'rot_rmse_deg')):
        expected = evo_rpe(*synced(), relation, delta=10, delta_unit=metrics.Unit.frames,
                           all_pairs=True).stats['rmse']
        ours = rpe(groundtruth, estimate, delta=10, delta_unit='f')
        assert getattr(ours, field) == pytest.approx(expected, rel=1e-9)


# ---------------------------------------------------------------- plot

def test_plot_writes_png_of_expected_size(tmp_path):
    import matplotlib.image

    groundtruth = random_walk(120, 30.0, step_m=0.03)
    estimate = transform_trajectory(groundtruth, rigid(3))
    keyframes = Trajectory(estimate.stamps[::20], estimate.poses[::20])
    path = tmp_path / 'trajectory.png'
    plot_trajectory(path, estimate, groundtruth, keyframes, title='synthetic')
    image = matplotlib.image.imread(path)
    assert image.shape[:2] == (640, 640) and image.std() > 0

    plot_trajectory(tmp_path / 'alone.png', estimate)
    assert matplotlib.image.imread(tmp_path / 'alone.png').shape[:2] == (640, 640)


def test_plane_axes_picks_largest_extents():
    flat = np.c_[np.linspace(0, 3, 10), np.zeros(10), np.linspace(0, 1, 10)]
    assert plane_axes(flat) == (0, 2)
    assert plane_axes(np.c_[np.linspace(0, 3, 10), np.linspace(0, 1, 10), np.linspace(0, 1, 10)]) \
        == (0, 1)  # y and z equally large: unclear, use x/y
    assert plane_axes(np.zeros((1, 3))) == (0, 1)



@settings(max_examples=300, deadline=None)
@given(st.lists(st.integers(-40, 40), min_size=1, max_size=60),
       st.sampled_from([np.float64, np.float32, np.int64, np.uint8]), st.floats(0.01, 100.0),
       st.sampled_from([0.0, 5.0, 50.0, 95.0, 99.5, 100.0, 37.3]), st.booleans())
def test_median_and_percentile_are_numpy_s(numbers, dtype, scale, q, with_nan):
    """stats.median and stats.percentile give np.median's and np.percentile's numbers to the
    bit (ties, even and odd counts, integers, float32), NaN when a value is NaN, as floats."""
    values = (np.abs(numbers) if dtype is np.uint8 else np.array(numbers) * scale).astype(dtype)
    if with_nan and values.dtype.kind == 'f':
        values[len(values) // 2] = np.nan
    got_median, got_percentile = stats.median(values), stats.percentile(values, q)
    assert type(got_median) is float and type(got_percentile) is float
    np.testing.assert_array_equal(got_median, np.median(values))
    np.testing.assert_array_equal(got_percentile, np.percentile(values.astype(np.float64), q))


def test_distinct_ids_are_numpy_s_unique():
    rng = np.random.default_rng(6)
    for ids in (rng.integers(0, 50, 300), np.array([7]), np.zeros(0, dtype=int),
                np.array([3, 3, 0, 12, 3])):
        np.testing.assert_array_equal(stats.distinct(ids), np.unique(ids))


def test_the_statistics_do_not_import_numpy_ma():
    """The reason they exist: numpy's median imports numpy.ma (30-60 ms) on its first call."""
    code = ('import sys; from kinect_slam import stats; stats.median([3.0, 1.0, 2.0, 7.0]); '
            'stats.percentile([1.0, 5.0], 95); stats.distinct([2, 0, 2]); '
            'print("numpy.ma" in sys.modules)')
    done = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                          check=True)
    assert done.stdout.split() == ['False']
    assert math.isnan(stats.median([])) and math.isnan(stats.median([1.0, np.nan, 2.0]))
    with pytest.raises(IndexError):
        stats.percentile([], 95)
    # numpy's sum makes a median of negative zeros +0.0; a percentile outside 0-100 is refused
    for zeros in ([-0.0], [-0.0, -0.0], [-0.0, 1.0, -0.0]):
        assert math.copysign(1.0, stats.median(zeros)) == math.copysign(1.0, np.median(zeros))
    for q in (-10, 150):
        with pytest.raises(ValueError, match='Percentiles must be in the range'):
            stats.percentile([1.0, 2.0, 3.0], q)

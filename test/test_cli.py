"""The `kinect-slam` command on small synthetic data: outputs, exit codes, one-line errors."""
import json
import re
import subprocess
import sys

import numpy as np
import pytest

from conftest import SMALL_INTRINSICS
from kinect_slam.cli import main
from kinect_slam.datasets.base import Sequence
from kinect_slam.datasets.synthetic import SyntheticSequence
from kinect_slam.io.trajectory import read_tum_trajectory


def test_run_writes_every_output(tmp_path, small_synthetic_folder, capsys):
    out = tmp_path / 'run'
    status = main(['run', str(small_synthetic_folder), '--out', str(out), '--intrinsics',
                   SMALL_INTRINSICS, '--no-loop-closure'])
    assert status == 0
    for name in ('trajectory.tum', 'keyframes.tum', 'metrics.json', 'config.yaml',
                 'trajectory.png'):
        assert (out / name).stat().st_size > 0, name
    metrics = json.loads((out / 'metrics.json').read_text())
    assert metrics['frames'] == 20 and metrics['lost_frames'] == 0
    assert metrics['skipped_frames'] == 0
    for key in ('fps', 'stage_ms', 'ate_rmse_m', 'rpe_trans_rmse_m_per_s'):
        assert key in metrics
    assert metrics['ate_rmse_m'] < 0.02
    trajectory = read_tum_trajectory(out / 'trajectory.tum')
    assert len(trajectory) == 20
    np.testing.assert_allclose(trajectory.poses[0], np.eye(4), atol=1e-9)
    summary = capsys.readouterr().out
    assert 'ATE RMSE' in summary
    assert metrics['gross_steps'] == metrics['gross_steps_tracked'] == 0
    assert re.search(r'^gross steps +0 \(0 between tracked frames\)$', summary, re.M)
    # frames.csv: one row per frame, in the trajectory's order, keyframes as keyframes.tum has them
    import csv
    with open(out / 'frames.csv') as handle:
        rows = list(csv.DictReader(handle))
    assert [float(row['stamp']) for row in rows] == pytest.approx(trajectory.stamps, abs=1e-6)
    assert [row['status'] for row in rows] == ['first'] + ['tracked'] * 19
    keyframes = read_tum_trajectory(out / 'keyframes.tum')
    assert [float(r['stamp']) for r in rows if r['keyframe'] == 'True'] == pytest.approx(
        keyframes.stamps, abs=1e-6)
    tracked = rows[1:]
    assert all(int(r['inliers']) <= int(r['matches']) for r in tracked)
    assert all(float(r['inlier_ratio']) == pytest.approx(int(r['inliers']) / int(r['matches']),
                                                         abs=1e-6) for r in tracked)
    assert all(float(r['features_ms']) > 0 and float(r['decode_ms']) > 0 for r in rows)


def test_eval_command_json(tmp_path, small_synthetic_folder, capsys):
    groundtruth = small_synthetic_folder / 'groundtruth.txt'
    assert main(['eval', str(groundtruth), str(groundtruth), '--json']) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary['ate_rmse_m'] == pytest.approx(0, abs=1e-6)


def test_max_frames_and_config_file(tmp_path, small_synthetic_folder):
    config = tmp_path / 'c.yaml'
    config.write_text('features:\n  type: sift\ngicp:\n  enabled: false\n')
    out = tmp_path / 'run'
    assert main(['run', str(small_synthetic_folder), '--out', str(out), '--config', str(config),
                 '--max-frames', '5', '--intrinsics', SMALL_INTRINSICS]) == 0
    assert json.loads((out / 'metrics.json').read_text())['frames'] == 5
    assert 'type: sift' in (out / 'config.yaml').read_text()


@pytest.mark.parametrize('args, message', [
    (['run', '/nonexistent/folder'], '/nonexistent/folder: no such file'),
    (['run', 'synthetic', '--intrinsics', '500,500'], '--intrinsics'),
    (['run', 'synthetic', '--intrinsics=-5,500,320,240'], 'focal lengths'),
    (['run', 'synthetic', '--set', 'ransac.sed=3'], "unknown config key 'ransac.sed'"),
    (['eval', '/nonexistent/gt.txt', '/nonexistent/est.txt'], '/nonexistent/gt.txt'),
])
def test_bad_input_is_one_line_and_exit_1(args, message, capsys):
    assert main(args) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err
    assert 'Traceback' not in err[0]


def test_bad_config_key_file(tmp_path, capsys):
    config = tmp_path / 'c.yaml'
    config.write_text('odometry:\n  keyframe_distance: 1\n')
    assert main(['run', 'synthetic', '--config', str(config)]) == 1
    err = capsys.readouterr().err
    assert "'odometry.keyframe_distance'" in err and str(config) in err


def test_python_m_entry_point(tmp_path):
    result = subprocess.run([sys.executable, '-m', 'kinect_slam', 'run', str(tmp_path / 'x')],
                            capture_output=True, text=True)
    assert result.returncode == 1
    assert result.stderr.strip() == f'kinect-slam: error: {tmp_path / "x"}: no such file or folder'


LEAVE = """
import atexit, ctypes, sys, threading, time
from pathlib import Path
from kinect_slam.__main__ import leave


class Teardown:  # says so when the interpreter's teardown frees it
    def __del__(self):
        print(' teardown', end='', flush=True)


kept = Teardown()
atexit.register(lambda: print('atexit ran ', end=''))
print('buffered ', end='')  # a pipe: held in the buffer until flushed
print('on stderr', end='', file=sys.stderr)
ctypes.CDLL(None).printf(b'native ')  # the C library's own buffer
if len(sys.argv) > 1:  # a thread of the command still working: its file is written
    threading.Thread(target=lambda: (time.sleep(0.3), Path(sys.argv[1]).write_text('done'))
                     ).start()
leave(3)
"""


def test_leave_ends_the_program_with_its_output_and_code(tmp_path):
    """What the console script does after the command (kinect_slam.__main__.program): the
    process ends with its code, stdout, stderr and the C library's buffer flushed and the
    atexit functions run, but without the interpreter's teardown; a non-daemon thread still
    running is waited for, as the interpreter would, teardown and all."""
    import os
    environment = {name: value for name, value in os.environ.items()
                   if name != 'PYTHONUNBUFFERED'}  # set on these machines: nothing buffered
    result = subprocess.run([sys.executable, '-c', LEAVE], capture_output=True, text=True,
                            timeout=60, env=environment)
    assert result.returncode == 3, result.stderr
    assert sorted(result.stdout.split()) == ['atexit', 'buffered', 'native', 'ran']
    assert result.stderr == 'on stderr'
    marker = tmp_path / 'thread.txt'
    result = subprocess.run([sys.executable, '-c', LEAVE, str(marker)], capture_output=True,
                            text=True, timeout=60, env=environment)
    assert result.returncode == 3, result.stderr
    assert sorted(result.stdout.split()) == ['atexit', 'buffered', 'native', 'ran', 'teardown']
    assert marker.read_text() == 'done'


def test_one_frame_run_says_its_summary_and_nothing_else(tmp_path):
    """`run synthetic --max-frames 1` (the start-up benchmark): every result and the report,
    and on stderr only the progress line and the table (no library warnings, e.g. matplotlib's
    about an axis without extent)."""
    out = tmp_path / 'one'
    result = subprocess.run([sys.executable, '-m', 'kinect_slam', 'run', 'synthetic',
                             '--max-frames', '1', '--out', str(out)],
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    assert 'warn' not in result.stderr.lower(), result.stderr
    assert result.stderr.splitlines()[0].startswith('synthetic-room-sweep-0: 1/1 frames')
    assert json.loads((out / 'metrics.json').read_text())['frames'] == 1
    assert (out / 'report.html').is_file() and not (out / 'mesh.ply').exists()
    assert 'mesh.ply' in result.stdout and '--mesh' in result.stdout  # optional, and said so


class InterruptedSequence(Sequence):
    """Yields some frames of a synthetic sequence, then raises KeyboardInterrupt (a Ctrl-C) or
    another exception."""

    def __init__(self, frames, exception=KeyboardInterrupt):
        super().__init__()
        self.exception = exception
        self.inner = SyntheticSequence(num_frames=20, width=320, height=240)
        self.intrinsics, self.groundtruth, self.name = (self.inner.intrinsics,
                                                        self.inner.groundtruth, 'interrupted')
        self.frames = frames

    def __len__(self):
        return len(self.inner)

    def __iter__(self):
        for i in range(self.frames):
            yield self.inner.render(i)
        raise self.exception


def test_results_written_after_ctrl_c(tmp_path):
    from kinect_slam.config import Config
    from kinect_slam.pipeline import run
    result = run(InterruptedSequence(8), Config(), tmp_path / 'out')
    assert result.interrupted
    assert len(read_tum_trajectory(tmp_path / 'out' / 'trajectory.tum')) == 8
    metrics = json.loads((tmp_path / 'out' / 'metrics.json').read_text())
    assert metrics['interrupted'] and metrics['frames'] == 8


def test_results_written_after_an_unexpected_error(tmp_path):
    """An error from below the library (here a RuntimeError, as GTSAM or Open3D raise) ends the
    run, but what was computed is written and the error is reported."""
    from kinect_slam.config import Config
    from kinect_slam.pipeline import run
    result = run(InterruptedSequence(8, RuntimeError('Indeterminate linear system')), Config(),
                 tmp_path / 'out')
    assert result.error == 'RuntimeError: Indeterminate linear system'
    assert len(read_tum_trajectory(tmp_path / 'out' / 'trajectory.tum')) == 8
    metrics = json.loads((tmp_path / 'out' / 'metrics.json').read_text())
    assert metrics['error'] == result.error and metrics['frames'] == 8


def test_bad_frames_inside_a_sequence_are_counted(tmp_path, small_synthetic_folder):
    import shutil
    folder = tmp_path / 'broken'
    shutil.copytree(small_synthetic_folder, folder)
    sorted((folder / 'rgb').iterdir())[4].write_bytes(b'garbage')
    depth = sorted((folder / 'depth').iterdir())[9]
    import cv2
    cv2.imwrite(str(depth), np.zeros((240, 320), np.uint16))  # all-invalid depth
    out = tmp_path / 'run'
    assert main(['run', str(folder), '--out', str(out), '--intrinsics', SMALL_INTRINSICS]) == 0
    metrics = json.loads((out / 'metrics.json').read_text())
    assert metrics['frames'] == 18 and metrics['skipped_frames'] == 2
    assert any('no valid pixel' in reason for reason in metrics['skip_reasons'])


def test_demo_command(tmp_path, capsys):
    assert main(['demo', str(tmp_path / 'demo'), '--frames', '12']) == 0
    out = capsys.readouterr().out
    assert 'ate_rmse_m' in out
    metrics = json.loads((tmp_path / 'demo' / 'run' / 'metrics.json').read_text())
    assert metrics['frames'] == 12 and metrics['ate_rmse_m'] < 0.02


def _copy_run(small_run, target):
    import shutil
    return shutil.copytree(small_run, target)


def _drop_array(path, name):
    with np.load(path) as arrays:
        kept = {key: arrays[key] for key in arrays.files if key != name}
    np.savez(path, **kept)


def test_map_save_leaves_no_partial_files_and_no_stale_vocabulary(tmp_path, small_run):
    from kinect_slam.slam import Slam
    slam = Slam.load(small_run)
    slam.counters.skipped, slam.counters.skip_reasons = 1, ['frame 7: unreadable depth']
    (tmp_path / 'vocabulary.npz').write_bytes(b'from an earlier save with loop closure')
    slam.save(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ['keyframes.npz', 'map.json']
    loaded = Slam.load(tmp_path)
    assert len(loaded.keyframes) == len(slam.keyframes)
    assert loaded.counters.skipped == 1
    assert list(loaded.counters.skip_reasons) == ['frame 7: unreadable depth']


@pytest.mark.parametrize('damage, message', [
    (lambda m: (m / 'keyframes.npz').write_bytes((m / 'keyframes.npz').read_bytes()[:200]),
     'keyframes.npz: unreadable'),
    (lambda m: (m / 'map.json').write_text(json.dumps(
        {k: v for k, v in json.loads((m / 'map.json').read_text()).items() if k != 'odometry'})),
     "map.json: the document: expected the field 'odometry'"),
    (lambda m: _drop_array(m / 'keyframes.npz', 'k0_points'),
     "keyframes.npz: k0_points: expected the array (the keyframe's features)"),
])
def test_damaged_map_is_one_line_and_exit_1(tmp_path, small_run, small_synthetic_folder,
                                            damage, message, capsys):
    run = _copy_run(small_run, tmp_path / 'run')
    damage(run / 'map')
    image = sorted((small_synthetic_folder / 'rgb').iterdir())[3]
    assert main(['localize', str(run), str(image)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err


def test_map_files_from_two_saves_are_refused(tmp_path, small_run):
    """A save interrupted between its renames can leave keyframes.npz of one save beside
    map.json of another: loading says so instead of mixing them."""
    from kinect_slam.errors import DataError
    from kinect_slam.slam import Slam
    slam = Slam.load(small_run)
    first, second = slam.save(tmp_path / 'first'), slam.save(tmp_path / 'second')
    (first / 'keyframes.npz').write_bytes((second / 'keyframes.npz').read_bytes())
    assert len(Slam.load(second).keyframes) == len(slam.keyframes)
    with pytest.raises(DataError, match='come from different saves'):
        Slam.load(first)


def test_map_loaded_with_other_descriptors_is_a_config_error(small_run):
    from kinect_slam.config import Config
    from kinect_slam.errors import ConfigError
    from kinect_slam.slam import Slam
    config = Config()
    config.set('features.type', 'sift')
    with pytest.raises(ConfigError, match="'sift' but the map .* holds 'orb'"):
        Slam.load(small_run, config)


def test_localize_image_of_another_size_needs_intrinsics(tmp_path, small_run,
                                                         small_synthetic_folder, capsys):
    import cv2
    image = cv2.imread(str(sorted((small_synthetic_folder / 'rgb').iterdir())[3]))
    big = tmp_path / 'big.png'
    cv2.imwrite(str(big), cv2.resize(image, (640, 480)))
    assert main(['localize', str(small_run), str(big)]) == 1
    err = capsys.readouterr().err.strip()
    assert "640x480 differs from the map camera's 320x240" in err and '--intrinsics' in err
    status = main(['localize', str(small_run), str(big), '--json',
                   '--intrinsics', '525,525,319.5,239.5'])
    summary = json.loads(capsys.readouterr().out)
    assert status == 0 and summary['localized'], summary


def test_intrinsics_of_a_camera_larger_than_640x480(tmp_path):
    from kinect_slam.datasets import open_sequence
    from kinect_slam.datasets.synthetic import write_tum_folder
    from kinect_slam.errors import DataError
    from kinect_slam.types import Intrinsics
    folder = tmp_path / 'hd'
    write_tum_folder(SyntheticSequence(num_frames=2, width=1280, height=720), folder)
    sequence = open_sequence(folder, intrinsics=Intrinsics.parse('1000,1000,639.5,359.5'))
    assert (sequence.intrinsics.width, sequence.intrinsics.height) == (1280, 720)
    with pytest.raises(DataError, match='principal point'):
        open_sequence(folder, intrinsics=Intrinsics.parse('1000,1000,1500,359.5'))


def test_folder_named_like_synthetic_is_opened_as_a_folder(tmp_path, small_synthetic_folder,
                                                          monkeypatch):
    import shutil
    from kinect_slam.datasets import open_sequence
    from kinect_slam.datasets.tum import TumSequence
    monkeypatch.chdir(tmp_path)
    shutil.copytree(small_synthetic_folder, 'synthetic_room')
    shutil.copytree(small_synthetic_folder, 'synthetic')
    assert isinstance(open_sequence('synthetic_room'), TumSequence)
    assert isinstance(open_sequence('synthetic'), TumSequence)
    assert isinstance(open_sequence('synthetic:loop'), SyntheticSequence)


def test_non_utf8_text_files_are_one_line(tmp_path, capsys):
    bad = tmp_path / 'gt.txt'
    bad.write_bytes(b'\xff\xfe1 2 3\n')
    assert main(['eval', str(bad), str(bad)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and 'gt.txt: not a UTF-8 text file' in err[0], err


def test_synth_renders_a_rolling_shutter_and_says_how_to_track_it(tmp_path, capsys):
    """`synth --trajectory shake --readout R` writes the frames SyntheticSequence renders
    through that rolling shutter (row bands from their own poses, not one global pose), and
    says that the folder needs data.readout_s, which a TUM folder cannot carry."""
    import cv2
    out = tmp_path / 'shake'
    assert main(['synth', str(out), '--frames', '3', '--trajectory', 'shake',
                 '--readout', '0.0305', '-q']) == 0
    assert capsys.readouterr().out.splitlines()[-1] == (
        'rolling shutter: track it with --set data.readout_s=0.0305')
    rolling = list(SyntheticSequence(num_frames=3, trajectory='shake', readout_s=0.0305))
    global_ = list(SyntheticSequence(num_frames=3, trajectory='shake'))
    names = [line.split()[1] for line in (out / 'rgb.txt').read_text().splitlines()
             if not line.startswith('#')]
    for name, frame, other in zip(names, rolling, global_):
        written = cv2.cvtColor(cv2.imread(str(out / name)), cv2.COLOR_BGR2RGB)
        assert np.array_equal(written, frame.rgb)
        assert np.mean(np.abs(written.astype(int) - other.rgb)) > 1.0  # the rows were skewed


def test_synthetic_shake_carries_a_kinect_readout():
    from kinect_slam.datasets import open_sequence
    from kinect_slam.types import KINECT_READOUT_S
    sequence = open_sequence('synthetic:shake')
    assert isinstance(sequence, SyntheticSequence)
    assert (len(sequence), sequence.trajectory_kind) == (150, 'shake')
    assert sequence.intrinsics.readout_s == KINECT_READOUT_S
    assert open_sequence('synthetic').intrinsics.readout_s == 0.0


# ------------------------------------------------ what a new user's walk-through found (12-25)

def test_a_negative_coordinate_list_is_an_option_s_value(small_run, capsys):
    """argparse took `--goal -0.5,-1.5` for an option and said `expected one argument`."""
    from kinect_slam.cli import build_parser, number_lists_joined
    args = build_parser().parse_args(number_lists_joined(
        ['plan', 'run', '--start', '-1.5,0.5', '--goal', '-0.5,-1.5']))
    assert (args.start, args.goal) == ('-1.5,0.5', '-0.5,-1.5')
    assert main(['plan', str(small_run), '--start', '1.5,-0.5', '--goal', '-0.5,-1.5']) == 1
    err = capsys.readouterr().err.strip().splitlines()  # the planner's word on the goal
    assert len(err) == 1 and err[0].startswith('kinect-slam: error: goal (-0.50, -1.50) is '), err


def test_plan_and_compare_check_their_picture_first_and_print_before_drawing(small_run,
                                                                             tmp_path, capsys):
    """An unwritable --png named the hidden temporary file (`.79502ea05b36.partial.png`) after
    the work, and the path or table computed was not printed."""
    missing = tmp_path / 'no' / 'plan.png'
    for args in (['plan', str(small_run), '--start', '1.5,-0.5', '--goal', '2.0,0.5'],
                 ['compare', str(small_run), str(small_run)]):
        assert main(args + ['--png', str(missing)]) == 1
        out, err = capsys.readouterr()
        assert out == '' and err.strip() == (f'kinect-slam: error: --png {missing}: no '
                                              f'folder {missing.parent}'), err
    png = tmp_path / 'plan.png'
    assert main(['plan', str(small_run), '--start', '1.5,-0.5', '--goal', '2.0,0.5',
                 '--robot-radius', '0.05', '--png', str(png)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith('path length ') and lines[-1] == f'picture: {png}'
    waypoints = np.loadtxt(lines[1:-1])
    np.testing.assert_allclose(waypoints[0], [1.5, -0.5], atol=0.05)
    np.testing.assert_allclose(waypoints[-1], [2.0, 0.5], atol=0.05)
    assert png.stat().st_size > 1000


def test_an_atomic_write_that_cannot_begin_names_the_file(tmp_path):
    from kinect_slam.files import write_bytes_atomic
    target = tmp_path / 'no' / 'x.png'
    with pytest.raises(FileNotFoundError) as caught:
        write_bytes_atomic(target, b'data')
    assert caught.value.filename == str(target)


def test_eval_of_an_empty_estimate_names_it(small_run, tmp_path, capsys):
    empty = tmp_path / 'empty.tum'
    empty.write_text('# no poses\n')
    assert main(['eval', str(small_run / 'groundtruth.tum'), str(empty)]) == 1
    err = capsys.readouterr().err.strip()
    assert err == f'kinect-slam: error: {empty}: no poses (TUM lines: stamp tx ty tz qx qy qz qw)'


def test_a_closed_stdout_ends_the_command_without_an_error_line(small_run):
    """`kinect-slam plan ... | head -1` printed `kinect-slam: error: Broken pipe`."""
    import os
    read, write = os.pipe()
    os.close(read)
    done = subprocess.run([sys.executable, '-m', 'kinect_slam', 'eval',
                           str(small_run / 'groundtruth.tum'), str(small_run / 'trajectory.tum')],
                          stdout=write, stderr=subprocess.PIPE, text=True, timeout=120)
    os.close(write)
    assert done.returncode == 141 and 'error' not in done.stderr, done.stderr


@pytest.mark.parametrize('command', ['plan', 'compare'])
def test_with_stdout_closed_plan_and_compare_still_draw_their_picture(small_run, tmp_path,
                                                                      command):
    """Printing before drawing (so that a picture that fails loses nothing) must not leave the
    picture undrawn when what reads stdout has ended (a review found exit 141, no picture)."""
    import os
    png = tmp_path / f'{command}.png'
    args = (['plan', str(small_run), '--start', '1.5,-0.5', '--goal', '2.0,0.5',
             '--robot-radius', '0.05'] if command == 'plan'
            else ['compare', str(small_run), str(small_run)])
    read, write = os.pipe()
    os.close(read)
    done = subprocess.run([sys.executable, '-m', 'kinect_slam', *args, '--png', str(png)],
                          stdout=write, stderr=subprocess.PIPE, text=True, timeout=120)
    os.close(write)
    assert done.returncode == 141 and 'error' not in done.stderr, done.stderr
    assert png.stat().st_size > 1000


def test_synth_over_a_longer_sequence_leaves_only_its_own_images(tmp_path, capsys):
    out = tmp_path / 'seq'
    stray = out / 'rgb' / 'notes.txt'
    assert main(['synth', str(out), '--frames', '6', '-q']) == 0
    stray.write_text('mine')
    assert main(['synth', str(out), '--frames', '3', '-q']) == 0
    for folder, listing in (('rgb', 'rgb.txt'), ('depth', 'depth.txt')):
        listed = {line.split()[1] for line in (out / listing).read_text().splitlines()
                  if not line.startswith('#')}
        images = {f'{folder}/{p.name}' for p in (out / folder).glob('*.png')}
        assert len(listed) == 3 and images == listed
    assert stray.read_text() == 'mine'  # what no listing named stays


def test_synth_over_a_recorded_folder_removes_none_of_its_images(tmp_path, capsys):
    """A review found a recorded TUM folder's images deleted by `synth` into it: only lists
    this program wrote say which images may go."""
    out = tmp_path / 'recorded'
    (out / 'rgb').mkdir(parents=True)
    names = [f'rgb/1305031102.{k:06d}.png' for k in range(5)]
    for name in names:
        (out / name).write_bytes(b'a recorded image')
    (out / 'rgb.txt').write_text('# color images\n# file: \'rgbd_dataset_freiburg1_xyz.bag\'\n'
                                 '# timestamp filename\n' + ''.join(
                                     f'1305031102.{k:06d} {n}\n' for k, n in enumerate(names)))
    assert main(['synth', str(out), '--frames', '3', '-q']) == 0
    assert all((out / name).read_bytes() == b'a recorded image' for name in names)


def test_a_new_run_removes_the_plan_drawn_from_the_old_map(small_synthetic_folder, tmp_path):
    out = tmp_path / 'run'
    arguments = ['run', str(small_synthetic_folder), '--out', str(out), '--intrinsics',
                 SMALL_INTRINSICS, '--no-loop-closure', '-q', '--max-frames', '8']
    assert main(arguments) == 0
    (out / 'plan.png').write_bytes(b'a plan of this map')
    assert main(arguments) == 0
    assert not (out / 'plan.png').exists()
    assert 'plan.png' not in (out / 'report.html').read_text()

"""What a user sees while a command runs: a progress bar in a real terminal (tmux), lines every
few seconds in a pipe, -q / -v on every command, repeated warnings held back per cause."""
import io
import json
import logging
import os
import re
import shutil
import subprocess
import sys
import time
import uuid

import cv2
import numpy as np
import pytest

from conftest import SMALL_INTRINSICS
from kinect_slam.cli import build_parser, main
from kinect_slam.io.trajectory import read_tum_trajectory
from kinect_slam.geometry import invert
from kinect_slam.progress import WarningThrottle, _TqdmHandler, configure_logging

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# a pipe line: "small: 7/20 frames (35 %), 6.1 frames/s, lost 0, keyframes 2, loops 0, ..."
LINE = re.compile(r'^small: (\d+)/20 frames \((\d+) %\), [\d.]+ frames/s, lost (\d+), '
                  r'keyframes (\d+), loops (\d+), \d+ s elapsed')
# the tqdm bar: "small:  45%|####      | 9/20 [00:01<00:01, 6.5frame/s, lost=0, keyframes=2, ...]"
BAR = re.compile(r'small:\s+\d+%\|.*\| (\d+)/20 \[[\d:]+<[\d:?]+, +[\d.?]+(?:frame/s|s/frame), '
                 r'lost=(\d+), keyframes=(\d+), loops=(\d+)\]')


def _command(*args):
    return [sys.executable, '-m', 'kinect_slam', *map(str, args)]


def test_a_pipe_gets_a_line_every_few_seconds(tmp_path, small_synthetic_folder):
    out = tmp_path / 'run'
    result = subprocess.run(_command('run', small_synthetic_folder, '--out', out, '--intrinsics',
                                     SMALL_INTRINSICS, '--no-loop-closure',
                                     '--progress-every', '0.05'),
                            capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert result.returncode == 0, result.stderr
    assert '\r' not in result.stderr and '|' not in result.stderr  # no bar in a pipe
    lines = [LINE.match(line) for line in result.stderr.splitlines()]
    counts = [int(match.group(1)) for match in lines if match]
    # 20 frames take well over 0.1 s (0.39 s on the CI machine type, 2026-12-25: at 0.2 s
    # between lines, one line)
    assert len(counts) >= 2, result.stderr
    assert counts == sorted(set(counts)) and counts[0] < 20  # counting up, one line each
    final = result.stderr.strip().splitlines()[-1]
    keyframes = len(read_tum_trajectory(out / 'keyframes.tum'))
    assert re.match(rf'small: 20/20 frames, [\d.]+ frames/s, lost 0, keyframes {keyframes}, '
                    rf'loops 0, \d+ s in all$', final), final
    assert 'ATE RMSE' in result.stdout  # the results table stays on stdout


def _capture(session: str) -> str:
    return subprocess.run(['tmux', 'capture-pane', '-p', '-t', session], capture_output=True,
                          text=True).stdout


@pytest.mark.skipif(shutil.which('tmux') is None, reason='tmux is not installed')
def test_a_terminal_gets_a_bar_with_the_counts(tmp_path, small_synthetic_folder):
    """The command runs in a real terminal (a tmux pane, 150x40); the screen is read while it
    runs: a tqdm bar with frames, rate, lost, keyframes and loops, no periodic lines."""
    out, done = tmp_path / 'run', tmp_path / 'exit_status'
    session = f'kinect_slam_{uuid.uuid4().hex[:8]}'
    command = ' '.join(_command('run', small_synthetic_folder, '--out', out, '--intrinsics',
                                SMALL_INTRINSICS, '--no-loop-closure', '--progress-every', '0.2'))
    subprocess.run(['tmux', 'new-session', '-d', '-s', session, '-x', '150', '-y', '40',
                    f'cd {ROOT} && {command}; echo $? > {done}; sleep 60'], check=True)
    screens = []
    try:
        deadline = time.monotonic() + 240
        while not done.exists() and time.monotonic() < deadline:
            screens.append(_capture(session))
            time.sleep(0.02)  # the 20 frames take 0.4 s here: the bar must be seen between
        time.sleep(0.3)
        final = _capture(session)
    finally:
        subprocess.run(['tmux', 'kill-session', '-t', session], capture_output=True)
    assert done.read_text().strip() == '0', final
    bars = [match for screen in screens for match in BAR.finditer(screen)]
    counts = sorted({int(match.group(1)) for match in bars})
    assert any(0 < count < 20 for count in counts), screens[-5:]  # seen while it ran
    assert all(match.group(2) == '0' and match.group(4) == '0' for match in bars)
    last = list(BAR.finditer(final))[-1]  # the finished bar stays, above the table
    keyframes = len(read_tum_trajectory(out / 'keyframes.tum'))
    assert last.group(1) == '20' and int(last.group(3)) == keyframes, final
    assert 'ATE RMSE' in final
    assert not any(LINE.search(screen) for screen in screens + [final])


@pytest.fixture(scope='module')
def lossy_folder(tmp_path_factory, small_synthetic_folder):
    """The small sequence with colour frames 6-13 blank (no features: 8 lost frames)."""
    folder = tmp_path_factory.mktemp('lossy') / 'small'
    shutil.copytree(small_synthetic_folder, folder)
    for image in sorted((folder / 'rgb').iterdir())[6:14]:
        cv2.imwrite(str(image), np.full((240, 320, 3), 128, np.uint8))
    return folder


def test_repeated_warnings_are_held_back_with_a_count_at_the_end(tmp_path, lossy_folder,
                                                                 capsys):
    out = tmp_path / 'run'
    assert main(['run', str(lossy_folder), '--out', str(out), '--intrinsics', SMALL_INTRINSICS,
                 '--no-loop-closure']) == 0
    err = capsys.readouterr().err.splitlines()
    lost = json.loads((out / 'metrics.json').read_text())['lost_frames']
    assert lost >= 6
    shown = [line for line in err if line.startswith('WARNING:') and 'tracking lost' in line]
    assert len(shown) == 3, err
    summary = [line for line in err
               if line.startswith('kinect-slam: ') and 'tracking lost' in line]
    assert len(summary) == 1, err
    assert re.search(rf'{lost} warnings like ".*tracking lost.*" \({lost - 3} not shown\)',
                     summary[0]), summary


def test_quiet_shows_nothing_and_verbose_shows_information(tmp_path, lossy_folder, capsys):
    arguments = ['run', str(lossy_folder), '--out', str(tmp_path / 'run'), '--intrinsics',
                 SMALL_INTRINSICS, '--no-loop-closure', '--progress-every', '0']
    assert main(arguments + ['-q']) == 0
    quiet = capsys.readouterr()
    assert quiet.err == '' and 'ATE RMSE' in quiet.out
    assert main(['-v'] + arguments) == 0
    verbose = capsys.readouterr().err.splitlines()
    assert any(line.startswith('INFO: ') for line in verbose), verbose
    assert not any(line.startswith('DEBUG: ') for line in verbose)
    assert sum(bool(LINE.match(line)) for line in verbose) >= 19  # --progress-every 0: each


@pytest.mark.parametrize('command', ['run synthetic', 'eval a b', 'demo', 'synth x',
                                     'localize m i', 'plan d --start 0,0 --goal 1,1',
                                     'eval-map a b', 'report r', 'compare a b'])
def test_every_command_takes_quiet_and_verbose(command):
    parser = build_parser()
    for flags, quiet, verbose in ((['-q'], 1, 0), (['-vv'], 0, 2), (['-v', '-q'], 1, 1)):
        args = parser.parse_args(command.split()[:1] + flags + command.split()[1:])
        assert (args.quiet, args.verbose) == (quiet, verbose)
        before = parser.parse_args(flags + command.split())  # before the command, too
        assert (before.quiet, before.verbose) == (quiet, verbose)


def test_the_throttle_counts_per_cause_and_shows_held_back_ones_again():
    stream = io.StringIO()
    logger = logging.getLogger('kinect_slam.test_throttle')
    throttle = configure_logging(stream=stream)
    throttle.report_s = 0.2
    try:
        for frame in range(40):
            logger.warning('frame %d: tracking lost (%s)', frame, 'no matches')
        logger.warning('map: %s', 'one of its kind')
        time.sleep(0.25)
        logger.warning('frame %d: tracking lost (%s)', 99, 'no matches')
        logger.error('errors are never held back')
    finally:
        root = logging.getLogger()
        for handler in [h for h in root.handlers if isinstance(h, _TqdmHandler)]:
            root.removeHandler(handler)
    lines = stream.getvalue().splitlines()
    assert lines[:3] == [f'WARNING: frame {i}: tracking lost (no matches)' for i in range(3)]
    assert lines[3] == 'WARNING: map: one of its kind'
    assert lines[4] == ('WARNING: frame 99: tracking lost (no matches) '
                        '[37 more like this held back]')
    assert lines[5] == 'ERROR: errors are never held back'
    assert throttle.summary() == ['41 warnings like "frame 99: tracking lost (no matches)" '
                                  '(37 not shown)']
    assert isinstance(throttle, WarningThrottle)


def test_debug_shows_ours_not_matplotlib_s_font_search():
    """-vv: kinect_slam's debug messages, not the 270 lines of matplotlib's font search that a
    fr1/rpy run's report printed (its information and warnings still show)."""
    stream = io.StringIO()
    configure_logging(verbose=2, stream=stream)
    try:
        logging.getLogger('kinect_slam.test_debug').debug('ours')
        logging.getLogger('matplotlib.font_manager').debug('findfont: score(...)')
        logging.getLogger('matplotlib.font_manager').warning('no such font')
        logging.getLogger('PIL.PngImagePlugin').debug('STREAM b"IHDR"')
    finally:
        root = logging.getLogger()
        for handler in [h for h in root.handlers if isinstance(h, _TqdmHandler)]:
            root.removeHandler(handler)
    assert stream.getvalue().splitlines() == ['DEBUG: ours', 'WARNING: no such font']


def test_the_summary_counts_what_the_library_sampled_itself(small_synthetic_folder, tmp_path,
                                                             capsys):
    """A reader skips a frame 12 times and logs the 1st-3rd and the 10th (worth_logging),
    each with its occurrence count, and the 12th at the end of the run: the command's summary
    says 12 skips, 9 of them not shown (it said '4 warnings like ...' at first, then 10)."""
    folder = shutil.copytree(small_synthetic_folder, tmp_path / 'half')
    depth = sorted((folder / 'depth').iterdir())
    for path in depth[::2] + [depth[1], depth[3]]:
        cv2.imwrite(str(path), np.zeros((240, 320), np.uint16))
    assert main(['run', str(folder), '--out', str(tmp_path / 'out'), '--intrinsics',
                 SMALL_INTRINSICS, '--no-loop-closure']) == 0
    err = capsys.readouterr().err.splitlines()
    assert sum(line.startswith('WARNING: skipping frame') for line in err) == 3
    summary = [line for line in err if ' warnings like ' in line]
    assert len(summary) == 1 and summary[0].startswith(
        'kinect-slam: 12 warnings like "skipping frame (12 in all): ') \
        and summary[0].endswith('(9 not shown)'), err
    assert json.loads((tmp_path / 'out' / 'metrics.json').read_text())['skipped_frames'] == 12
    # the progress counts the source's frames, those its reader skipped too
    last = [line for line in err if line.startswith('half: ')][-1]
    assert re.match(r'half: 20/20 frames, [\d.]+ frames/s, lost \d+, keyframes \d+, loops 0, '
                    r'skipped 12, \d+ s in all$', last), last


def test_synth_and_localize_over_several_images_show_progress(tmp_path, small_synthetic_folder,
                                                              capsys):
    assert main(['synth', str(tmp_path / 'synthetic'), '--frames', '6',
                 '--progress-every', '0']) == 0
    err = capsys.readouterr().err
    assert re.findall(r'^synth: (\d)/6 frames \(', err, re.M) == [str(i) for i in range(1, 7)]
    assert re.search(r'^synth: 6/6 frames, [\d.]+ frames/s, \d+ s in all$', err, re.M), err
    run = tmp_path / 'run'
    assert main(['run', str(small_synthetic_folder), '--out', str(run), '--intrinsics',
                 SMALL_INTRINSICS, '--no-loop-closure', '-q']) == 0
    capsys.readouterr()
    images = sorted((small_synthetic_folder / 'rgb').iterdir())[2:5]
    broken = tmp_path / 'broken.png'
    broken.write_bytes(b'not an image')
    assert main(['localize', str(run), *map(str, images), str(broken), '--json',
                 '--progress-every', '0']) == 1  # one image could not be read
    captured = capsys.readouterr()
    results = [json.loads(line) for line in captured.out.splitlines()]
    assert [r['image'] for r in results] == [str(image) for image in images]
    groundtruth = read_tum_trajectory(small_synthetic_folder / 'groundtruth.txt')
    for result, index in zip(results, (2, 3, 4)):  # the map's world is the first camera
        assert result['localized']
        T_world_cam = invert(groundtruth.poses[0]) @ groundtruth.poses[index]
        np.testing.assert_allclose(result['pose_tum'][:3], T_world_cam[:3, 3], atol=0.02)
    assert 'broken.png' in captured.err and '1 of 4 images could not be localized' in captured.err
    assert re.findall(r'^localize: (\d)/4 images \(', captured.err, re.M) == ['1', '2', '3', '4']

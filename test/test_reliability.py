"""Reliability, one test per failure class of issue 14: bad values, outputs that cannot be
written, signals, paths that are not UTF-8, runs without a usable frame, damaged saved maps, bad
input through the Python API, and native libraries' noise around the one error line.

Signals are real (sent to a real `kinect-slam` process); read-only folders and full disks are
real mounts (tmpfs, as root; skipped where mounting is not allowed).
"""
from __future__ import annotations

import contextlib
import csv
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import SMALL_INTRINSICS
from kinect_slam.cli import main
from kinect_slam.errors import DataError, KinectSlamError
from kinect_slam.types import Intrinsics

PYTHON = sys.executable


def cli(capfd, *args) -> tuple[int, list[str]]:
    """(exit code, stderr lines) of `kinect-slam args` run in this process; stderr is read at
    the file descriptor, so what native libraries print counts too."""
    capfd.readouterr()
    try:
        status = main([os.fspath(a) if isinstance(a, Path) else a for a in args])
    except SystemExit as exit_:  # argparse
        status = exit_.code
    return status, capfd.readouterr().err.strip().splitlines()


def one_line(lines: list[str], *expected: str) -> str:
    assert len(lines) == 1, lines
    assert 'Traceback' not in lines[0]
    for text in expected:
        assert text in lines[0], lines[0]
    return lines[0]


# ------------------------------------------------------------------------------ bad values

@pytest.mark.parametrize('args, message', [
    (['--association', '-0.5'], 'data.association_max_diff must be > 0, got -0.5'),
    (['--set', 'octree.resolution=0'], 'octree.resolution must be >= 0.01, got 0.0'),
    (['--set', 'mapping.depth_stride=0'], 'mapping.depth_stride must be >= 1, got 0'),
    (['--depth-scale', 'nan'], 'data.depth_scale must be a finite number > 0, got nan'),
    (['--depth-scale', 'inf'], 'data.depth_scale must be a finite number > 0, got inf'),
    (['--max-frames', '-1'], 'data.max_frames must be >= 1, got -1'),
    (['--set', 'octree.prob_hit=1.5'], 'octree.prob_hit must be in (0.5, 1), got 1.5'),
    (['--set', 'octree.clamp_min=0.99'],
     'octree.clamp_min (0.99) must be below octree.clamp_max (0.97)'),
    (['--set', 'grid.floor_clearance=2'],
     'grid.floor_clearance (2.0) must be below grid.robot_height (1.0)'),
    (['--set', 'ransac.max_iterations=99999999999'], 'must be a 32-bit integer'),
])
def test_bad_values_are_refused_in_one_line_before_any_work(tmp_path, small_synthetic_folder,
                                                            capfd, args, message):
    """Fails on the code before issue 14: tracebacks, or runs that end with an empty map."""
    out = tmp_path / 'out'
    status, err = cli(capfd, 'run', small_synthetic_folder, '--out', out, *args)
    assert status == 1
    one_line(err, message)
    assert not out.exists()


def test_bad_values_in_a_config_file_name_the_file_and_line(tmp_path, capfd):
    """Fails before issue 14: a 7-line YAML parser message, and prob_hit 2 accepted."""
    config = tmp_path / 'c.yaml'
    config.write_text('octree:\n  resolution: 0.1\n  prob_hit: 2\n')
    status, err = cli(capfd, 'run', 'synthetic', '--config', config)
    assert status == 1
    one_line(err, f'{config}:3: octree.prob_hit must be in (0.5, 1), got 2.0')
    config.write_text('octree:\n  resolution: 0.1\n   prob_hit: 2\n')
    status, err = cli(capfd, 'run', 'synthetic', '--config', config)
    assert status == 1
    one_line(err, f'{config}:3:12: not valid YAML (mapping values are not allowed here)')


def test_attribute_assigned_values_are_checked_by_slam():
    from kinect_slam.config import Config
    from kinect_slam.errors import ConfigError
    from kinect_slam.slam import Slam
    config = Config()
    config.octree.resolution = float('nan')
    with pytest.raises(ConfigError, match='octree.resolution must be a finite number >= 0.01'):
        Slam(config)


@pytest.mark.parametrize('args, message', [
    (['eval', 'gt.txt', 'gt.txt', '--max-diff', '-1'],
     'kinect-slam eval: error: argument --max-diff: must be > 0'),
    (['run', 'synthetic', '--max-frames', 'abc'],
     "kinect-slam run: error: argument --max-frames: invalid int value: 'abc'"),
    (['synth', 'x', '--frames', '0'], 'argument --frames: must be >= 1'),
    (['synth', 'x', '--progress-every', 'nan'], "argument --progress-every: must be >= 0"),
    (['synth', 'x', '--readout', '1.5'], "argument --readout: must be <= 1, got '1.5'"),
])
def test_command_line_errors_are_one_line(capfd, args, message):
    """Fails before issue 14: argparse's usage block (8 lines), and a traceback for
    --max-diff -1."""
    status, err = cli(capfd, *args)
    assert status == 2
    one_line(err, message)


def test_synth_into_an_existing_file_is_one_line(tmp_path, capfd):
    """Fails before issue 14: a FileExistsError traceback."""
    existing = tmp_path / 'existing'
    existing.write_text('keep me')
    status, err = cli(capfd, 'synth', existing, '--frames', '2')
    assert status == 1
    one_line(err, f'{existing}: exists and is not a folder')
    assert existing.read_text() == 'keep me'


# ------------------------------------------------------------------------------ outputs

@contextlib.contextmanager
def mounted_tmpfs(folder: Path, options: str):
    """A tmpfs at `folder` (root only); skips the test where mounting is not allowed."""
    folder.mkdir(parents=True, exist_ok=True)
    if os.geteuid() != 0 or shutil.which('mount') is None:
        pytest.skip('mounting a tmpfs needs root')
    done = subprocess.run(['mount', '-t', 'tmpfs', '-o', options, 'tmpfs', str(folder)],
                          capture_output=True)
    if done.returncode != 0:
        pytest.skip(f'cannot mount a tmpfs here: {done.stderr.decode().strip()}')
    try:
        yield folder
    finally:
        subprocess.run(['umount', '-l', str(folder)], check=False)


def _existing_file(out: Path) -> Path:
    out.write_text('a file')
    return out


def _map_file_inside(out: Path) -> Path:
    out.mkdir()
    (out / 'map').write_text('not a folder')
    return out


def _folder_where_a_file_goes(out: Path) -> Path:
    (out / 'trajectory.tum').mkdir(parents=True)
    return out


@pytest.mark.parametrize('make, message', [
    (_existing_file, 'exists and is not a folder'),
    (_map_file_inside, "holds a file 'map' where the folder map/ goes"),
    (_folder_where_a_file_goes, "holds a folder 'trajectory.tum' where the result file"),
])
def test_unusable_output_folders_are_refused_before_the_first_frame(
        tmp_path, small_synthetic_folder, capfd, make, message):
    """Fails before issue 14: a traceback after the whole run, nothing or part saved."""
    out = make(tmp_path / 'out')
    before = sorted(p.name for p in out.iterdir()) if out.is_dir() else None
    status, err = cli(capfd, 'run', small_synthetic_folder, '--out', out, '--intrinsics',
                      SMALL_INTRINSICS)
    assert status == 1
    one_line(err, f'--out {out}', message)
    assert (sorted(p.name for p in out.iterdir()) if out.is_dir() else None) == before


def test_a_read_only_output_folder_is_refused_before_the_first_frame(
        tmp_path, small_synthetic_folder, capfd):
    with mounted_tmpfs(tmp_path / 'ro', 'ro,size=1m') as folder:
        status, err = cli(capfd, 'run', small_synthetic_folder, '--out', folder / 'run',
                          '--intrinsics', SMALL_INTRINSICS)
        assert status == 1
        one_line(err, 'cannot write results there (Read-only file system)')
        status, err = cli(capfd, 'run', small_synthetic_folder, '--out', folder)
        one_line(err, 'cannot write results there (Read-only file system)')


def test_a_full_disk_leaves_whole_files_and_an_incomplete_marker(
        tmp_path, small_synthetic_folder, capfd):
    """A disk that fills up while results are written: each file is whole or absent, the
    folder holds INCOMPLETE naming what is missing, and the run reports it in one line."""
    with mounted_tmpfs(tmp_path / 'small_disk', 'size=200k') as disk:
        out = disk / 'run'
        status, err = cli(capfd, 'run', small_synthetic_folder, '--out', out, '--intrinsics',
                          SMALL_INTRINSICS, '--no-loop-closure')
        assert status == 1
        # which file meets the full disk first depends on the timing of map/'s thread beside
        # the map files; OctoMap's writer says it its own way (a CI run got that one first)
        full = ('No space left on device', 'cannot write the octree map (is the disk full?)')
        assert 'result(s) not written' in err[-1] and any(text in err[-1] for text in full)
        missing = (out / 'INCOMPLETE').read_text()
        assert any(text in missing for text in full)
        _assert_whole_results(out)
        assert not [p.name for p in out.iterdir() if '.partial' in p.name]


def test_a_folder_where_a_result_goes_is_named_not_the_temporary(tmp_path):
    """Before, the message named the hidden temporary ('.99269e02c1a2.partial: Is a
    directory', compare --png DIR)."""
    from kinect_slam.files import write_text_atomic
    (tmp_path / 'plot.png').mkdir()
    with pytest.raises(IsADirectoryError, match=r"Is a directory: '.*/plot\.png'$"):
        write_text_atomic(tmp_path / 'plot.png', 'x')
    assert [p.name for p in tmp_path.iterdir()] == ['plot.png']


def test_an_interrupted_write_keeps_the_previous_file(tmp_path):
    from kinect_slam.files import atomic_output, write_text_atomic
    target = write_text_atomic(tmp_path / 'metrics.json', '{"frames": 1}\n')
    with pytest.raises(KeyboardInterrupt):
        with atomic_output(target) as temporary:
            Path(temporary).write_text('{"fra')
            raise KeyboardInterrupt
    assert target.read_text() == '{"frames": 1}\n'
    assert sorted(p.name for p in tmp_path.iterdir()) == ['metrics.json']


def _assert_whole_results(out: Path) -> None:
    """Every result file present in `out` reads back completely."""
    from kinect_slam.config import load_config
    from kinect_slam.io import map_store
    from kinect_slam.io.trajectory import read_tum_trajectory
    for name in ('trajectory.tum', 'keyframes.tum'):
        if (out / name).exists():
            read_tum_trajectory(out / name)
    if (out / 'metrics.json').exists():
        json.loads((out / 'metrics.json').read_text())
    if (out / 'config.yaml').exists():
        load_config(out / 'config.yaml')
    if (out / 'map' / 'map.json').exists():
        try:
            map_store.load_map(out / 'map')
        except DataError as error:  # a save cut between its renames is refused, not mixed
            assert 'come from different saves' in str(error)
    if (out / 'map.bt').exists():
        from kinect_slam.mapping.octree import OctreeMap
        OctreeMap.load(out / 'map.bt')
    for name in ('cloud.ply', 'mesh.ply'):
        if (out / name).exists():
            from kinect_slam.mapping.dense import read_geometry
            read_geometry(out / name)
    for name in ('trajectory.png', 'map.png'):
        if (out / name).exists():
            assert cv2.imdecode(np.fromfile(out / name, np.uint8), cv2.IMREAD_COLOR) is not None


# ------------------------------------------------------------------------------ signals

@pytest.fixture(scope='module')
def signal_folder(tmp_path_factory) -> Path:
    """A 90-frame 320x240 synthetic TUM folder: long enough to be signalled mid-run."""
    from kinect_slam.datasets.synthetic import SyntheticSequence, write_tum_folder
    return write_tum_folder(SyntheticSequence(num_frames=90, width=320, height=240),
                            tmp_path_factory.mktemp('signals') / 'seq')


def _start(folder: Path, out: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([PYTHON, '-m', 'kinect_slam', 'run', str(folder), '--out', str(out),
                             '--intrinsics', SMALL_INTRINSICS, *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for(condition, process: subprocess.Popen, timeout: float = 300.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert process.poll() is None, process.communicate()
        assert time.monotonic() < deadline, 'timed out'
        time.sleep(0.01)


def _has_mapped(process: subprocess.Popen, library: str) -> bool:
    """Whether the process has a shared library whose path holds `library` loaded (Linux)."""
    try:
        return library in Path(f'/proc/{process.pid}/maps').read_text()
    except OSError:
        return False


class _Watched:
    """A `kinect-slam run` with a progress line per frame (--progress-every 0), its stderr read
    on a thread, so a test can act after a number of frames rather than after a sleep (a fixed
    2 s was past the end of the 90 frames on a faster machine)."""

    def __init__(self, folder: Path, out: Path, *extra: str):
        self.process = _start(folder, out, '--progress-every', '0', *extra)
        self.lines: list[str] = []
        self.frames = 0
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.process.stderr:
            self.lines.append(line)
            done = re.search(r': (\d+)/\d+ frames', line)
            if done:
                self.frames = int(done.group(1))

    def wait_for_frames(self, count: int) -> None:
        _wait_for(lambda: self.frames >= count, self.process)

    def finish(self, timeout: float = 300.0) -> str:
        """Wait for the process; its stderr."""
        self.process.wait(timeout=timeout)
        self._reader.join(timeout=30)
        self.process.stdout.close()
        return ''.join(self.lines)


@pytest.mark.parametrize('signum', [signal.SIGINT, signal.SIGTERM, signal.SIGHUP],
                         ids=lambda signum: signum.name)
def test_a_signal_ends_the_run_with_its_results_saved(tmp_path, signal_folder, signum):
    """Fails before issue 14: SIGTERM and SIGHUP saved nothing and printed nothing."""
    out = tmp_path / 'out'
    run = _Watched(signal_folder, out)
    run.wait_for_frames(10)
    run.process.send_signal(signum)
    stderr = run.finish()
    assert run.process.returncode == 128 + signum, stderr
    assert 'Traceback' not in stderr
    assert not (out / 'INCOMPLETE').exists()
    metrics = json.loads((out / 'metrics.json').read_text())
    assert metrics['interrupted'] and 10 <= metrics['frames'] < 90
    from kinect_slam.io.trajectory import read_tum_trajectory
    assert len(read_tum_trajectory(out / 'trajectory.tum')) == metrics['frames']
    _assert_whole_results(out)
    for name in ('map.bt', 'cloud.ply', 'metrics.json', 'map/map.json'):
        assert (out / name).is_file(), name


@pytest.mark.parametrize('signum', [signal.SIGINT, signal.SIGTERM], ids=lambda signum: signum.name)
def test_a_signal_during_start_up_exits_quietly(tmp_path, signal_folder, signum):
    """Fails before issue 14: Ctrl-C during the imports printed a 22-line ImportError."""
    out = tmp_path / 'out'
    process = _start(signal_folder, out)
    # importing: numpy is mapped (the command line's imports began, after the handlers), and
    # the run is a few tenths of a second away (a fixed sleep was past its start on a quiet
    # machine once a run stopped importing open3d)
    _wait_for(lambda: _has_mapped(process, '_multiarray_umath'), process, timeout=60)
    process.send_signal(signum)
    stdout, stderr = process.communicate(timeout=60)
    assert process.returncode == 128 + signum
    assert stderr.strip().splitlines() == [f'kinect-slam: interrupted ({signum.name})']
    assert not out.exists()


def test_a_second_signal_while_writing_leaves_whole_files_marked_incomplete(
        tmp_path, signal_folder):
    """Fails before issue 14: no metrics.json, map/ empty or map.bt missing."""
    out = tmp_path / 'out'
    run = _Watched(signal_folder, out)
    run.wait_for_frames(10)
    run.process.send_signal(signal.SIGINT)
    _wait_for(lambda: (out / 'INCOMPLETE').exists(), run.process)
    run.process.send_signal(signal.SIGINT)
    stderr = run.finish()
    assert run.process.returncode == 130, stderr
    assert 'Traceback' not in stderr
    # the small files are always written; whatever else is there is whole
    for name in ('trajectory.tum', 'metrics.json', 'keyframes.tum', 'config.yaml',
                 'frames.csv'):
        assert (out / name).is_file(), name
    _assert_whole_results(out)
    if (out / 'INCOMPLETE').exists():  # unless the writer was already past the slow files
        assert 'not written (interrupted while writing)' in (out / 'INCOMPLETE').read_text()


def test_a_kill_while_writing_over_a_complete_run_leaves_whole_files(tmp_path, signal_folder):
    """SIGKILL (nothing can be handled) while a second run writes over a complete first one:
    every file is the first run's or the second's, whole; the folder says INCOMPLETE."""
    out = tmp_path / 'out'
    first = _start(signal_folder, out, '--max-frames', '30')
    first.communicate(timeout=300)
    assert first.returncode == 0 and not (out / 'INCOMPLETE').exists()
    second = _start(signal_folder, out)

    def second_run_writing() -> bool:
        """Its metrics.json (written whole, early) is there: the map and the report are not
        (a fixed 0.2 s after INCOMPLETE appeared is close to a whole write on a fast machine)."""
        if not (out / 'INCOMPLETE').exists():
            return False
        with contextlib.suppress(OSError, ValueError):
            return json.loads((out / 'metrics.json').read_text())['frames'] == 90
        return False
    _wait_for(second_run_writing, second)
    second.kill()
    second.communicate(timeout=60)
    assert second.returncode == -signal.SIGKILL
    assert (out / 'INCOMPLETE').exists()
    _assert_whole_results(out)


def test_a_signal_after_the_last_frame_says_all_results_were_written(
        tmp_path, small_synthetic_folder, monkeypatch, caplog):
    """A signal once the frames are done (while the results are written) changes the exit
    status to 128 + the signal; before, nothing said why: the run was complete, every result
    written, metrics.json not 'interrupted'. Now one warning says so."""
    from kinect_slam import interrupts, pipeline
    from kinect_slam.config import Config
    from kinect_slam.datasets import open_sequence
    from kinect_slam.types import Intrinsics
    monkeypatch.setattr(interrupts, 'received', lambda: signal.SIGTERM)
    sequence = open_sequence(small_synthetic_folder,
                             intrinsics=Intrinsics(262.5, 262.5, 159.5, 119.5))
    result = pipeline.run(sequence, Config().apply_overrides(['loop_closure.enabled=false']),
                          tmp_path / 'out')
    assert not result.interrupted and result.metrics['frames'] == 20
    assert ('SIGTERM while the results were written, after the last frame: all of them were '
            'written') in caplog.text


def test_a_reader_stuck_in_a_read_does_not_hold_the_run(monkeypatch, caplog):
    """A read that never returns (a FIFO named like a PNG, a stalled network file system):
    a stop still ends prefetch; it waits READER_JOIN_S for the reader, then goes on without it.
    Before, it waited for ever, and neither Ctrl-C nor SIGTERM ended the run."""
    from kinect_slam import pipeline
    from kinect_slam.datasets.synthetic import SyntheticSequence
    monkeypatch.setattr(pipeline, 'READER_JOIN_S', 0.2)
    release = threading.Event()
    good = list(SyntheticSequence(num_frames=2, width=64, height=48))

    def frames():
        yield from good
        release.wait(60)  # the third read never returns
    got: list = []
    start = time.monotonic()
    try:
        for item in pipeline.prefetch(frames(), should_stop=lambda: len(got) >= 2):
            got.append(item)
        elapsed = time.monotonic() - start
    finally:
        release.set()
    assert [frame for frame, _ in got] == good
    assert elapsed < 5.0
    assert 'a frame reader is still reading after 0.2 s; the run ends without it' in caplog.text


# ------------------------------------------------------------------------------ paths

@pytest.mark.slow  # 22 s on two shared cores when written; 6.6 s on 2026-12-24
def test_paths_that_are_not_utf8_work_everywhere(tmp_path, small_synthetic_folder):
    """A TUM folder, an output folder, a config file and a query image whose names hold bytes
    that are not UTF-8. Fails before issue 14: a segfault in the TUM reader (cv2.imread), then
    UnicodeEncodeError in OctoMap's writer and matplotlib's title."""
    name = os.fsdecode(b'rgbd_dataset_freiburg3_\xff\xe9')
    folder = Path(shutil.copytree(small_synthetic_folder, tmp_path / name))
    out = tmp_path / os.fsdecode(b'out_\xff')
    config = tmp_path / os.fsdecode(b'c\xfe.yaml')
    config.write_text('mapping:\n  mesh: true\n')
    query = tmp_path / os.fsdecode(b'q\xff.png')
    shutil.copy(sorted((folder / 'rgb').iterdir())[5], query)

    def command(*args):
        return subprocess.run([PYTHON, '-m', 'kinect_slam', *map(os.fsencode, args)],
                              capture_output=True, timeout=600)

    done = command('run', folder, '--out', out, '--intrinsics', SMALL_INTRINSICS, '--config',
                   config, '--no-loop-closure')
    assert done.returncode == 0, done.stderr.decode(errors='replace')
    for result in ('trajectory.tum', 'map.bt', 'cloud.ply', 'mesh.ply', 'map.png',
                   'trajectory.png', 'map/map.json'):
        assert (out / result).is_file(), result
    assert not (out / 'INCOMPLETE').exists()
    done = command('localize', out, query, '--json')
    assert done.returncode == 0 and json.loads(done.stdout)['localized'], done.stderr
    done = command('plan', out, '--start', '0.5,0', '--goal', '0.6,0')
    assert done.returncode in (0, 1) and b'Traceback' not in done.stderr, done.stderr
    done = command('eval-map', out / 'cloud.ply', out / 'cloud.ply', '--json')
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout)['rmse'] == pytest.approx(0, abs=1e-9)


# ------------------------------------------------------------------- unusable runs, counts

def _error_line(err: list[str]) -> str:
    """The one error line of a run's stderr, its last line: after the warnings, the progress
    line and the command's count of the warnings it held back (kinect_slam.progress)."""
    errors = [k for k, line in enumerate(err) if line.startswith('kinect-slam: error: ')]
    assert errors == [len(err) - 1], err
    assert all(line.startswith('WARNING: skipping frame') or ' frames/s, ' in line
               or ' warnings like ' in line for line in err[:-1]), err
    return err[-1]


def _folder_with_depth(tmp_path: Path, source: Path, make_depth) -> Path:
    folder = Path(shutil.copytree(source, tmp_path / 'broken'))
    for path in (folder / 'depth').iterdir():
        raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        cv2.imwrite(str(path), make_depth(raw))
    return folder


@pytest.mark.parametrize('make_depth, reason', [
    (lambda raw: (raw // 256).astype(np.uint8), 'depth must be a single-channel 16-bit'),
    (np.zeros_like, 'depth image has no valid pixel'),
])
def test_a_run_without_a_usable_frame_is_exit_1_with_the_counts(
        tmp_path, small_synthetic_folder, capfd, make_depth, reason):
    """Fails before issue 14: 0 frames and exit 0 (and --max-frames ignored)."""
    folder = _folder_with_depth(tmp_path, small_synthetic_folder, make_depth)
    out = tmp_path / 'out'
    status, err = cli(capfd, 'run', folder, '--out', out, '--intrinsics', SMALL_INTRINSICS)
    assert status == 1
    error = _error_line(err)
    assert 'no usable frame in broken: 20 frames skipped (20 by the reader, 0 by tracking)' \
        in error and reason in error and '/depth/' in error, err
    assert len(err) <= 6, err  # the first few skips, the error, the count of those held back
    status, err = cli(capfd, 'run', folder, '--out', out, '--intrinsics', SMALL_INTRINSICS,
                      '--max-frames', '5')
    assert status == 1 and '5 frames skipped' in _error_line(err), err
    assert json.loads((out / 'metrics.json').read_text())['skipped_frames'] == 5


def test_max_frames_counts_the_source_frames_usable_or_not(tmp_path, small_synthetic_folder):
    """--max-frames 6 with frames 1 and 2 unreadable: 6 frames read, 4 tracked. Fails before
    issue 14: reader skips were not counted (6 tracked, 8 read)."""
    folder = Path(shutil.copytree(small_synthetic_folder, tmp_path / 'seq'))
    for path in sorted((folder / 'rgb').iterdir())[1:3]:
        path.write_bytes(b'not a png')
    out = tmp_path / 'out'
    assert main(['run', str(folder), '--out', str(out), '--intrinsics', SMALL_INTRINSICS,
                 '--no-loop-closure', '--set', 'mapping.enabled=false',
                 '--max-frames', '6']) == 0
    metrics = json.loads((out / 'metrics.json').read_text())
    assert (metrics['frames'], metrics['skipped_frames']) == (4, 2)
    # frames.csv: a row for each frame read, the two the reader skipped in their place, named
    with open(out / 'frames.csv') as handle:
        rows = list(csv.DictReader(handle))
    assert [int(row['frame']) for row in rows] == list(range(6))
    stamps = [line.split()[0] for line in (folder / 'rgb.txt').read_text().splitlines()
              if not line.startswith('#')]
    assert [float(row['stamp']) for row in rows] == pytest.approx([float(s) for s in stamps[:6]])
    assert [row['status'] for row in rows] == ['first', 'skipped', 'skipped', 'tracked',
                                               'tracked', 'tracked']
    for row, name in zip(rows[1:3], sorted((folder / 'rgb').iterdir())[1:3]):
        assert name.name in row['cause'] and row['decode_ms'] == ''


def test_frames_csv_ends_at_the_last_frame_tracked_when_a_run_stops(
        tmp_path, small_synthetic_folder):
    """Ctrl-C while frame 10 is tracked, the reader ahead of it past the unreadable frames 13
    and 14: frames.csv ends with frame 10 (no rows for frames tracking never got to), and
    metrics.json does not count those skips either."""
    from kinect_slam.config import Config
    from kinect_slam.datasets.tum import TumSequence
    from kinect_slam.pipeline import run
    from kinect_slam.types import Intrinsics
    folder = Path(shutil.copytree(small_synthetic_folder, tmp_path / 'seq'))
    for path in sorted((folder / 'rgb').iterdir())[13:15]:
        path.write_bytes(b'not a png')
    sequence = TumSequence(folder, intrinsics=Intrinsics.parse(SMALL_INTRINSICS))

    class StopAtTen:
        def on_frame(self, frame, result, slam):
            if frame.index == 10:
                deadline = time.monotonic() + 30.0
                while len(sequence.skipped_frames) < 2 and time.monotonic() < deadline:
                    time.sleep(0.01)  # the reader reads ahead of tracking
                assert len(sequence.skipped_frames) == 2
                raise KeyboardInterrupt

        def on_finish(self, result):
            pass
    result = run(sequence, Config().apply_overrides(['mapping.enabled=false']),
                 tmp_path / 'out', observers=[StopAtTen()])
    assert result.interrupted
    with open(tmp_path / 'out' / 'frames.csv') as handle:
        rows = list(csv.DictReader(handle))
    assert [int(row['frame']) for row in rows] == list(range(11))
    assert 'skipped' not in {row['status'] for row in rows}
    metrics = json.loads((tmp_path / 'out' / 'metrics.json').read_text())
    assert metrics['skipped_frames'] == 0 and metrics['skip_reasons'] == []
    assert len(sequence.skipped) == 2  # the reader did skip them


def test_metrics_count_the_skips_of_opening_in_every_run(tmp_path, small_synthetic_folder):
    """A row rgb.txt repeats is dropped when the folder is opened: metrics.json counts it in
    each run of that Sequence, with the skips of the run's own frames (the unreadable frame
    3), and a second run does not count the first one's skips again."""
    from kinect_slam.config import Config
    from kinect_slam.datasets.tum import TumSequence
    from kinect_slam.pipeline import run
    from kinect_slam.types import Intrinsics
    folder = Path(shutil.copytree(small_synthetic_folder, tmp_path / 'seq'))
    lines = (folder / 'rgb.txt').read_text().splitlines(keepends=True)
    rows = [n for n, line in enumerate(lines) if line.strip() and not line.startswith('#')]
    lines.insert(rows[5] + 1, lines[rows[5]])  # frame 5's row again
    (folder / 'rgb.txt').write_text(''.join(lines))
    sorted((folder / 'rgb').iterdir())[3].write_bytes(b'not a png')
    sequence = TumSequence(folder, intrinsics=Intrinsics.parse(SMALL_INTRINSICS))
    config = Config().apply_overrides(['mapping.enabled=false', 'loop_closure.enabled=false',
                                       'data.max_frames=8'])
    for n in (1, 2):
        metrics = run(sequence, config, tmp_path / f'out{n}').metrics
        assert metrics['skipped_frames'] == 2, metrics['skip_reasons']
        dropped, unreadable = metrics['skip_reasons']
        assert 'seen before, row dropped' in dropped and 'rgb.txt' in dropped
        assert sorted((folder / 'rgb').iterdir())[3].name in unreadable
    assert len(sequence.skipped) == 3  # the opening's, and frame 3 in each run


def test_a_skipped_all_zero_depth_frame_is_named_by_its_depth_file(
        tmp_path, small_synthetic_folder):
    from kinect_slam.datasets.tum import TumSequence
    folder = Path(shutil.copytree(small_synthetic_folder, tmp_path / 'seq'))
    depth = sorted((folder / 'depth').iterdir())[3]
    cv2.imwrite(str(depth), np.zeros((240, 320), np.uint16))
    sequence = TumSequence(folder)
    assert len(list(sequence)) == 19
    assert sequence.skipped == [f'{depth}: depth image has no valid pixel']


# ------------------------------------------------------------------------------ saved maps

def _edit_document(edit):
    def damage(folder: Path):
        document = json.loads((folder / 'map.json').read_text())
        (folder / 'map.json').write_text(json.dumps(edit(document)))
    return damage


def _set(document, path, value):
    target = document
    for key in path[:-1]:
        target = target[key]
    target[path[-1]] = value
    return document


def _edit_arrays(edit):
    def damage(folder: Path):
        with np.load(folder / 'keyframes.npz') as stored:
            arrays = {name: stored[name] for name in stored.files}
        edit(arrays)
        np.savez(folder / 'keyframes.npz', **arrays)
    return damage


@pytest.mark.parametrize('damage, message', [
    (_edit_document(lambda d: _set(d, ('keyframes', 1, 'T_world_cam', 0, 3), float('nan'))),
     'map.json: keyframes[1].T_world_cam: expected a 4x4 matrix of finite numbers'),
    (lambda folder: (folder / 'map.json').write_text('[1, 2]'),
     'map.json: not a kinect_slam map'),
    (_edit_document(lambda d: _set(d, ('keyframes',), [])),
     'map.json: keyframes: expected at least one keyframe'),
    (_edit_document(lambda d: _set(d, ('frames', 0, 1), 99)),
     'map.json: frames[0] keyframe: expected a keyframe id'),
    (_edit_document(lambda d: _set(d, ('frames', 2, 2), [[1, 0], [0, 1]])),
     'map.json: frames[2] T_keyframe_cam: expected a 4x4 matrix'),
    (_edit_document(lambda d: _set(d, ('odometry', 'velocity'), np.diag([2, 2, 2, 1]).tolist())),
     'map.json: odometry.velocity: expected a rigid transform'),
    (_edit_document(lambda d: _set(d, ('odometry', 'lever', 'normal'), (-np.eye(3)).tolist())),
     'map.json: odometry.lever.normal: expected a symmetric positive definite 3x3 matrix'),
    (_edit_document(lambda d: _set(d, ('version',), '3')),  # read "version 3 is not supported"
     "map.json: map format version '3' is not supported"),
    (_edit_document(lambda d: _set(d, ('config', 'octree', 'resolution'), -1)),
     'map.json: octree.resolution must be >= 0.01, got -1'),
    (_edit_arrays(lambda a: a.update(k0_points=np.full_like(a['k0_points'], np.nan))),
     'keyframes.npz: k0_points: expected a'),
    (_edit_arrays(lambda a: a.update(k0_uv=np.array([None, 'x'], dtype=object))),
     'keyframes.npz: damaged or not a kinect_slam map file (it holds Python objects'),
    # the rest passed the checks and ended localize in a traceback (a fault-injection pass)
    (_edit_arrays(lambda a: a.update(k1_descriptors=np.tile(a['k1_descriptors'], 2))),
     "keyframes.npz: k1_descriptors: expected "),  # keyframes of two descriptor widths
    (_edit_arrays(lambda a: a.update(k0_descriptors=a['k0_descriptors'].astype(np.float32))),
     'keyframes.npz: k0_descriptors: expected '),  # float descriptors in an ORB map
    (_edit_arrays(lambda a: a.update({f'k{i}_{n}': a[f'k{i}_{n}'][:0] for i in range(2) for n
                                      in ('uv', 'descriptors', 'points', 'level_scale')})),
     'keyframes.npz: k*_descriptors: expected the features of at least one keyframe'),
    (_edit_document(lambda d: _set(d, ('config', 'features', 'type'), 'sift')),
     "map.json: config.features.type: expected 'orb', the descriptors' type, got 'sift'"),
    (_edit_document(lambda d: _set(d, ('descriptor', 'binary'), False)),
     'map.json: descriptor: expected a type (orb, sift, surf) and its binary flag'),
    (_edit_document(lambda d: _set(d, ('keyframes', 1, 'T_world_cam', 0, 3), 1e300)),
     'map.json: keyframes[1].T_world_cam: expected a rigid transform (rotation and translation, '
     'within 1e+09 m)'),
    (lambda folder: ((folder / 'keyframes.npz').unlink(), os.mkfifo(folder / 'keyframes.npz')),
     'keyframes.npz: not a regular file'),  # np.load waited for ever
    (_edit_document(lambda d: _set(d, ('loop_closure',), {
        'loops': [], 'pending_loops': [], 'vocabulary_trained_on': 0,
        'vocabulary_training_on': 999})),
     'map.json: loop_closure.vocabulary_training_on: expected 1 to '),  # beyond the keyframes
])
def test_a_damaged_map_is_refused_in_one_line(tmp_path, small_run, small_synthetic_folder,
                                              capfd, damage, message):
    """Fails before issue 14: a 31-line GTSAM traceback for a NaN pose, AttributeError for a
    JSON list, IndexError for no keyframes, numpy's allow_pickle hint."""
    from kinect_slam.slam import Slam
    run = Path(shutil.copytree(small_run, tmp_path / 'run'))
    damage(run / 'map')
    image = sorted((small_synthetic_folder / 'rgb').iterdir())[3]
    status, err = cli(capfd, 'localize', run, image)
    assert status == 1
    one_line(err, message)
    with pytest.raises(KinectSlamError, match=message.split(': ', 1)[1][:30].replace('(', r'\(')
                       .replace('[', r'\[').replace(']', r'\]')):
        Slam.load(run)


# ------------------------------------------------------------------------------ Python API

def test_slam_process_skips_and_counts_bad_frames():
    """Fails before issue 14: AttributeError for rgb=None / depth_m=None; a NaN stamp was
    accepted, written as nan, and switched the order check off."""
    import dataclasses

    from kinect_slam.config import Config
    from kinect_slam.datasets.synthetic import SyntheticSequence
    from kinect_slam.slam import Slam
    config = Config()
    config.set('loop_closure.enabled', False)
    config.set('mapping.enabled', False)
    frames = list(SyntheticSequence(num_frames=4, width=320, height=240))
    slam = Slam(config)
    assert slam.process(frames[0]) is not None
    template = frames[1]
    bad = [dataclasses.replace(template, rgb=None), dataclasses.replace(template, depth_m=None),
           dataclasses.replace(template, stamp=float('nan')),
           dataclasses.replace(template, stamp=float('inf')),
           dataclasses.replace(template, rgb=template.rgb.astype(np.float64)),
           dataclasses.replace(template, depth_m=template.depth_m[:, :10]),
           dataclasses.replace(template, depth_m=np.full_like(template.depth_m, np.nan)),
           dataclasses.replace(template, intrinsics=None), None, 'a frame']
    for frame in bad:
        assert slam.process(frame) is None
    assert slam.counters.skipped == len(bad) and slam.counters.frames == 1
    assert slam.process(frames[2]) is not None
    # the order check still holds after the NaN stamp
    assert slam.process(dataclasses.replace(frames[3], stamp=frames[1].stamp)) is None
    trajectory = slam.trajectory()
    assert np.all(np.isfinite(trajectory.stamps)) and len(trajectory) == 2
    assert [reason.split(': ', 1)[-1][:25] for reason in list(slam.counters.skip_reasons)[:4]] \
        == ['rgb must be a HxWx3 uint8', 'depth_m must be a HxW flo', 'stamp must be a finite '
            'nu', 'stamp must be a finite nu']


def test_localization_refuses_images_that_are_not_images(small_run):
    """Fails before issue 14: AttributeError for rgb=None."""
    from kinect_slam.errors import FrameError
    from kinect_slam.localization import Localizer, localize_image
    from kinect_slam.slam import Slam
    with pytest.raises(FrameError, match='rgb must be an HxWx3 uint8 array, got NoneType'):
        localize_image(small_run, None)
    localizer = Localizer(Slam.load(small_run))
    camera = localizer.slam.keyframes[0].intrinsics
    rgb = np.zeros((camera.height, camera.width, 3), np.uint8)
    with pytest.raises(FrameError, match='rgb must be an HxWx3 uint8 array, got \\(240, 320\\)'):
        localizer.localize(rgb[:, :, 0], camera)
    with pytest.raises(FrameError, match='depth_m must be an HxW float32 array'):
        localizer.localize(rgb, camera, np.zeros((2, 2)))


def test_intrinsics_of_another_image_size_are_refused_not_tracked(small_run):
    """A researcher's walk-through: teddy resized to 320x240 with its 640x480 intrinsics was
    tracked without a word (ATE 2.0 cm against 0.3), and Localizer.localize returned a pose
    0.9 m off with confidence 1.0; localize_image refused the same input."""
    from kinect_slam.errors import FrameError
    from kinect_slam.localization import Localizer
    from kinect_slam.slam import Slam
    from kinect_slam.types import RgbdFrame
    vga = Intrinsics(535.4, 539.2, 320.1, 247.6, 640, 480)
    rgb, depth = np.zeros((240, 320, 3), np.uint8), np.ones((240, 320), np.float32)
    for camera in (vga, Intrinsics(525.0, 525.0, 319.5, 239.5)):  # given 640x480, or default
        with pytest.raises(FrameError, match=r'frame 0: image is 320x240, its intrinsics '
                                             r'\(principal point [\d.]+, [\d.]+\) are for '
                                             r'640x480 \(Intrinsics.scaled\(320, 240\)'):
            RgbdFrame(1.0, rgb, depth, camera).validate()
    for camera in (vga.scaled(320, 240), Intrinsics(262.5, 262.5, 159.5, 119.5)):
        RgbdFrame(1.0, rgb, depth, camera).validate()  # its own size; a centred default
    localizer = Localizer(Slam.load(small_run))
    camera = localizer.slam.keyframes[0].intrinsics  # 320x240
    image = np.zeros((camera.height * 2, camera.width * 2, 3), np.uint8)
    with pytest.raises(FrameError, match=r'image is 640x480, its intrinsics .* are for 320x240'):
        localizer.localize(image, camera)


def test_numpy_stamps_are_seconds_and_float32_ones_are_refused():
    """np.int64 stamps were refused as not finite, np.float32 ones compared in float32
    (`1341841920.000000 is not after the previous 1341841873.473830`)."""
    from kinect_slam.errors import FrameError
    from kinect_slam.types import RgbdFrame
    rgb, depth = np.zeros((240, 320, 3), np.uint8), np.ones((240, 320), np.float32)
    camera = Intrinsics(262.5, 262.5, 159.5, 119.5, 320, 240)
    for stamp in (np.int64(1341841874), np.float64(1341841873.5), 7, np.float32(12.5)):
        frame = RgbdFrame(stamp, rgb, depth, camera).validate()
        assert type(frame.stamp) is float and frame.stamp == float(stamp)
    with pytest.raises(FrameError, match=r'stamp is float32 .*too coarse for seconds'):
        RgbdFrame(np.float32(1341841873.47), rgb, depth, camera).validate()
    with pytest.raises(FrameError, match='stamp must be a finite number'):
        RgbdFrame(np.bool_(True), rgb, depth, camera).validate()


def test_a_map_without_keyframes_or_over_a_file_is_one_line(tmp_path, small_run):
    """Slam().save wrote a map Slam.load refuses (`expected at least one keyframe`), and a
    save over a file raised FileExistsError."""
    from kinect_slam.errors import DataError
    from kinect_slam.slam import Slam
    with pytest.raises(DataError, match='empty: no keyframe to save yet'):
        Slam().save(tmp_path / 'empty')
    assert not (tmp_path / 'empty').exists()
    (tmp_path / 'file').write_text('not a folder')
    with pytest.raises(DataError, match=r'file: exists and is not a folder'):
        Slam.load(small_run).save(tmp_path / 'file')


# ------------------------------------------------------------------------------ noise

def test_a_damaged_png_is_one_line_with_libpng_s_reason(tmp_path, small_run,
                                                        small_synthetic_folder, capfd):
    """Fails before issue 14: libpng's own `libpng error:` line before the error line."""
    data = np.fromfile(sorted((small_synthetic_folder / 'rgb').iterdir())[3], np.uint8)
    data[len(data) // 2] ^= 0xFF
    damaged = tmp_path / 'damaged.png'
    data.tofile(damaged)
    status, err = cli(capfd, 'localize', small_run, damaged)
    assert status == 1
    one_line(err, 'damaged.png: not a readable image (libpng error:')


def test_a_damaged_octree_is_one_line_with_octomap_s_reason(tmp_path, small_run, capfd):
    """Fails before issue 14: OctoMap's `ERROR:` lines before the error line."""
    run = Path(shutil.copytree(small_run, tmp_path / 'run'))
    (run / 'map.bt').write_bytes((run / 'map.bt').read_bytes()[:3000])
    status, err = cli(capfd, 'plan', run, '--start', '0,0', '--goal', '1,0')
    assert status == 1
    one_line(err, 'map.bt: not an OctoMap OcTree file (ERROR:')


def test_a_damaged_ply_is_refused_in_one_line(tmp_path, small_run, capfd):
    """Fails before issue 14: RPly's lines, and the garbage points of the damaged file were
    evaluated (exit 0)."""
    damaged = tmp_path / 'cloud.ply'
    damaged.write_bytes((small_run / 'cloud.ply').read_bytes()[:3000])
    status, err = cli(capfd, 'eval-map', damaged, small_run / 'cloud.ply')
    assert status == 1
    one_line(err, 'cloud.ply: damaged file (RPly: Error reading')


def test_numbers_too_large_to_align_are_one_line_not_a_hang(tmp_path, capfd):
    """Fails before issue 14: numpy's overflow warnings, then LAPACK's SVD never returned."""
    big = tmp_path / 'big.txt'
    big.write_text('1 0 0 0 0 0 0 1\n2 1e300 1e300 0 0 0 0 1\n3 -1e300 0 0 0 0 0 1\n')
    status, err = cli(capfd, 'eval', big, big)
    assert status == 1
    one_line(err, 'big.txt:2: position beyond 1e+09 m')


# ------------------------------------------------------------------------------ bags

def _chunk_checksums(path: Path) -> None:
    """Write each uncompressed mcap chunk's CRC-32, as `ros2 bag record` (the mcap library)
    does; rosbags' writer leaves them 0 (unchecked)."""
    data = bytearray(path.read_bytes())
    position = 8  # magic
    while position < len(data) - 8:
        opcode, length = data[position], int.from_bytes(data[position + 1:position + 9],
                                                        'little')
        body = position + 9
        if opcode == 0x06:  # Chunk: start, end, uncompressed size, crc, compression, records
            compression_length = int.from_bytes(data[body + 28:body + 32], 'little')
            assert compression_length == 0, 'the test writes uncompressed chunks'
            records_at = body + 32 + 8
            records_length = int.from_bytes(data[body + 32:body + 40], 'little')
            crc = zlib.crc32(bytes(data[records_at:records_at + records_length]))
            data[body + 24:body + 28] = crc.to_bytes(4, 'little')
        position = body + length
    path.write_bytes(bytes(data))


def test_corrupted_bytes_in_an_mcap_with_checksums_are_detected(tmp_path):
    """Fails before issue 14 only in that nothing tested it: rosbags checks chunk CRCs, so a
    bag that carries them (as `ros2 bag record` writes) is refused in one line naming it.
    Bags without checksums (rosbags' own writer) cannot be checked for flipped pixel bytes."""
    from test_bag import Messages, scene, write_bag

    from kinect_slam.datasets.bag import BagSequence
    messages = Messages(ros1=False)
    records, _ = scene(messages, frames=3)
    bag = write_bag(tmp_path / 'scene', 'ros2-mcap', messages, records)
    mcap = next(bag.glob('*.mcap'))
    _chunk_checksums(mcap)
    assert len(list(BagSequence(bag))) == 3
    data = bytearray(mcap.read_bytes())
    data[len(data) // 3] ^= 0xFF
    mcap.write_bytes(bytes(data))
    with pytest.raises(DataError, match=f'{bag}: cannot read the bag .*checksum'):
        list(BagSequence(bag))


# ------------------------------------------- report, viewer and batch (merged from main)

def test_the_viewer_recording_is_written_whole_or_not_at_all(tmp_path, small_synthetic_folder,
                                                             capfd):
    """The default recording (RUN/recording.rrd) of --viewer is checked with the run folder and
    goes there under a temporary name; a complete run renames it, a run refused before its first
    frame leaves nothing (no partial file, no progress line)."""
    pytest.importorskip('rerun')
    from kinect_slam.viewer import RECORDING
    out = tmp_path / 'out'
    (out / 'trajectory.tum').mkdir(parents=True)  # an unusable run folder
    status, err = cli(capfd, 'run', small_synthetic_folder, '--out', out, '--intrinsics',
                      SMALL_INTRINSICS, '--viewer', 'rerun', '--set', 'data.max_frames=3')
    assert status == 1
    one_line(err, "holds a folder 'trajectory.tum' where the result file")
    assert sorted(p.name for p in out.iterdir()) == ['trajectory.tum']
    (out / 'trajectory.tum').rmdir()
    recording = tmp_path / 'live.rrd'
    status, err = cli(capfd, 'run', small_synthetic_folder, '--out', out, '--intrinsics',
                      SMALL_INTRINSICS, '--viewer', f'rerun:{recording}', '--no-loop-closure',
                      '--set', 'data.max_frames=5', '-q')
    assert status == 0, err
    assert recording.stat().st_size > 0
    assert [p.name for p in tmp_path.iterdir() if '.partial' in p.name] == []
    assert not (out / RECORDING).exists() and (out / 'report.html').is_file()
    assert not [p.name for p in out.iterdir() if p.name.startswith('.')]


def test_a_run_folder_marked_incomplete_is_not_a_finished_batch_task(tmp_path):
    """metrics.json is written before the slow results: a folder whose writing stopped (a
    killed worker) has a metrics.json that says done, and INCOMPLETE."""
    pytest.importorskip('distributed')
    from kinect_slam.batch import run_finished
    (tmp_path / 'metrics.json').write_text('{"frames": 3, "interrupted": false}')
    assert run_finished(tmp_path)
    (tmp_path / 'INCOMPLETE').write_text('map/: not written\n')
    assert not run_finished(tmp_path)


@pytest.mark.slow  # a local Dask cluster, one 30-frame run: 17 s when written, 8 s on 2026-12-24
def test_sigterm_cancels_a_batch_like_ctrl_c(tmp_path):
    """SIGTERM to `kinect-slam batch` on its local cluster: the unfinished tasks are cancelled,
    the tables written for what finished, exit 143, no traceback. Before, the handlers for
    `run` ended the batch at once (no tables, the cluster not shut down)."""
    pytest.importorskip('distributed')
    import yaml
    spec = tmp_path / 'spec.yaml'
    spec.write_text(yaml.safe_dump({
        'set': {'mapping.mesh': False},
        'sequences': [{'synthetic': 'sweep', 'seed': seed, 'frames': 30, 'size': '320x240'}
                      for seed in range(4)]}))
    out = tmp_path / 'batch'
    with open(tmp_path / 'stderr', 'w') as stderr:
        process = subprocess.Popen([PYTHON, '-m', 'kinect_slam', 'batch', str(spec), '--out',
                                    str(out), '--workers', '1'], stdout=subprocess.PIPE,
                                   stderr=stderr, text=True)
        _wait_for(lambda: '[1/4] done' in (tmp_path / 'stderr').read_text(), process)
        process.send_signal(signal.SIGTERM)
        stdout, _ = process.communicate(timeout=120)
    err = (tmp_path / 'stderr').read_text()
    assert process.returncode == 143, err
    assert 'Traceback' not in err
    assert 'kinect-slam: interrupted:' in err and 'runs not computed' in err
    assert (out / 'results.md').is_file() and (out / 'results.csv').is_file()
    assert not [p for p in out.rglob('.*partial*')]

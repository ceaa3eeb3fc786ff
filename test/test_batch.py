"""Batch evaluation (kinect_slam.batch, `kinect-slam batch`) on real Dask: a LocalCluster of two
worker processes, and a scheduler and a worker started as their own processes."""
from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from kinect_slam.batch import load_spec, run_batch, run_finished
from kinect_slam.cli import main
from kinect_slam.errors import ConfigError

pytest.importorskip('distributed')

SMALL = {'frames': 40, 'size': '320x240'}  # about 3 s a run on an idle core


def write_spec(folder: Path, spec: dict) -> Path:
    path = folder / 'spec.yaml'
    path.write_text(yaml.safe_dump(spec, sort_keys=False))
    return path


# ------------------------------------------------------------------------------ SPEC, no Dask

def test_grid_and_named_configurations_combine(tmp_path):
    spec = load_spec(write_spec(tmp_path, {
        'sequences': ['synthetic', {'synthetic': 'loop', 'frames': 30, 'size': '160x120',
                                    'seed': 3}],
        'set': {'mapping.cloud_voxel_m': 0.02},
        'configurations': {'default': {}, 'no-loops': {'loop_closure.enabled': False}},
        'grid': {'features.type': ['orb', 'sift'], 'gicp.enabled': [True, False]}}))
    assert [s.name for s in spec.sequences] == ['synthetic-sweep-120f-640x480-seed0',
                                                'synthetic-loop-30f-160x120-seed3']
    names = [c.name for c in spec.configurations]
    assert len(names) == 2 * 4 and names[0] == 'default,features.type=orb,gicp.enabled=true'
    assert names[-1] == 'no-loops,features.type=sift,gicp.enabled=false'
    last = spec.configurations[-1].config
    assert (last.loop_closure.enabled, last.features.type, last.gicp.enabled) == \
        (False, 'sift', False)
    assert all(c.config.mapping.cloud_voxel_m == 0.02 for c in spec.configurations)  # `set`
    assert spec.out == (Path('results') / 'spec').resolve()
    tasks = spec.tasks()
    assert len(tasks) == 16 and tasks[0].run_dir == spec.out / spec.sequences[0].name / names[0]
    assert [c.name for c in load_spec(write_spec(tmp_path, {'sequences': ['synthetic']}))
            .configurations] == ['default']


def test_a_grid_value_twice_or_a_grid_too_large_is_refused(tmp_path):
    """[orb, orb] made two tasks of one name writing one run folder (two workers at once);
    10 keys of 10 values hung while their 10^10 combinations were made."""
    with pytest.raises(ConfigError, match=r'spec.yaml: grid.features.type: the value orb twice'):
        load_spec(write_spec(tmp_path, {'sequences': ['synthetic'],
                                        'grid': {'features.type': ['orb', 'orb']}}))
    grid = {'ransac.max_iterations': list(range(1, 11)), 'ransac.min_inliers': list(range(3, 13)),
            'gicp.max_iterations': list(range(1, 11)), 'odometry.local_keyframes': [1, 2, 3],
            'features.max_features': list(range(500, 510)), 'window.size': list(range(2, 12))}
    with pytest.raises(ConfigError, match=r'spec.yaml: grid: 300000 combinations; at most 10000'):
        load_spec(write_spec(tmp_path, {'sequences': ['synthetic'], 'grid': grid}))


def test_paths_and_globs_resolve_from_the_spec_folder(tmp_path, small_synthetic_folder):
    (tmp_path / 'data').mkdir()
    for name in ('a.bag', 'b.bag'):
        (tmp_path / 'data' / name).write_bytes(b'')
    spec = load_spec(write_spec(tmp_path, {'out': 'batch', 'sequences': [
        'data/*.bag', {'path': str(small_synthetic_folder), 'name': 'small',
                       'intrinsics': '262.5,262.5,159.5,119.5'}]}))
    assert [(s.name, s.path) for s in spec.sequences[:2]] == [
        ('a.bag', str(tmp_path / 'data' / 'a.bag')), ('b.bag', str(tmp_path / 'data' / 'b.bag'))]
    assert spec.sequences[2].intrinsics == '262.5,262.5,159.5,119.5'
    assert spec.out == tmp_path / 'batch'


@pytest.mark.parametrize('spec, message', [
    ({'sequence': ['synthetic']}, "unknown key 'sequence'"),
    ({'sequences': []}, 'sequences: expected a non-empty list'),
    ({'sequences': ['nowhere/*.bag']}, r'sequences\[0\].path: nowhere/\*.bag matches nothing'),
    ({'sequences': ['missing_folder']}, r'sequences\[0\].path: .*missing_folder: no such file'),
    ({'sequences': ['synthetic:spiral']}, r"sequences\[0\].synthetic: unknown kind 'spiral'"),
    ({'sequences': [{'synthetic': 'sweep', 'size': '320'}]}, r'sequences\[0\].size: expected '
                                                             'WIDTHxHEIGHT'),
    ({'sequences': [{'synthetic': 'sweep', 'frames': 1}]}, r'sequences\[0\].frames'),
    # these passed and failed in the task (a negative seed) or made the poses of 10^12 frames
    ({'sequences': [{'synthetic': 'sweep', 'seed': -1}]},
     r'sequences\[0\].seed: expected an integer >= 0, got -1'),
    ({'sequences': [{'synthetic': 'sweep', 'frames': 10 ** 12}]},
     r'sequences\[0\].frames: expected an integer from 2 to 1000000'),
    ({'sequences': [{'synthetic': 'sweep', 'size': '100000x100000'}]},
     r'sequences\[0\].size: expected WIDTHxHEIGHT in pixels, each at most 8192'),
    ({'sequences': [{'synthetic': 'sweep', 'rgb_topic': '/x'}]}, r'sequences\[0\].rgb_topic: '
                                                                 'unknown option'),
    ({'sequences': ['synthetic', 'synthetic:sweep']}, "two sequences are named"),
    ({'sequences': ['synthetic'], 'configurations': {'a': {'loop_closure.enabld': True}}},
     "configurations.a: unknown config key 'loop_closure.enabld'"),
    ({'sequences': ['synthetic'], 'configurations': {'a/b': {}}},
     "configurations.a/b: 'a/b' cannot be a folder name"),
    ({'sequences': ['synthetic'], 'grid': {'features.type': 'orb'}},
     'grid.features.type: expected a non-empty list'),
    ({'sequences': ['synthetic'], 'grid': {'features.type': ['orb', 'brief']}},
     'grid: features.type must be one of'),
    ({'sequences': ['synthetic'], 'set': {'gicp.enabled': 'yes please'}},
     'set: gicp.enabled must be true or false'),
])
def test_a_bad_spec_is_one_line_naming_the_file_and_key(tmp_path, capsys, spec, message):
    path = write_spec(tmp_path, spec)
    with pytest.raises(ConfigError, match=message) as raised:
        load_spec(path)
    assert str(raised.value).startswith(f'{path}: ')
    assert main(['batch', str(path)]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith('kinect-slam: error: ') and '\n' not in err


def test_the_shipped_spec_names_the_shared_data(teddy_folder, teddy_bag):
    spec = load_spec(Path(__file__).parents[1] / 'benchmarks' / 'batch_shared_data.yaml')
    assert [s.name for s in spec.sequences] == [
        teddy_folder.name, 'rgbd_dataset_freiburg1_rpy_0-199', teddy_bag.name]
    assert spec.sequences[0].path == str(teddy_folder.resolve())
    assert [c.name for c in spec.configurations] == ['default', 'odometry-only', 'sift']


def test_a_spec_that_is_not_yaml_or_not_there(tmp_path, capsys):
    assert main(['batch', str(tmp_path / 'none.yaml')]) == 1
    assert 'none.yaml: cannot read a batch SPEC' in capsys.readouterr().err
    (tmp_path / 'bad.yaml').write_text('sequences: [synthetic\n')
    assert main(['batch', str(tmp_path / 'bad.yaml')]) == 1
    assert 'bad.yaml:2:1: not valid YAML' in capsys.readouterr().err


@pytest.mark.parametrize('options, message', [
    (['--workers', '0'], '--workers: expected at least 1, got 0'),
    (['--workers', '2', '--scheduler', 'tcp://127.0.0.1:8786'], 'with --scheduler the cluster '
                                                                'has its own workers')])
def test_cluster_options_are_checked_before_anything_starts(tmp_path, capsys, options, message):
    path = write_spec(tmp_path, {'sequences': ['synthetic']})
    assert main(['batch', str(path), '--out', str(tmp_path / 'out'), *options]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith('kinect-slam: error: ') and message in err and '\n' not in err
    assert not (tmp_path / 'out').exists()


def test_a_finished_run_is_one_whose_metrics_say_so(tmp_path):
    assert not run_finished(tmp_path)
    metrics = tmp_path / 'metrics.json'
    for text, finished in (('{"frames": 3', False), ('[]', False),
                           ('{"frames": 3, "interrupted": true}', False),
                           ('{"frames": 3, "interrupted": false, "error": "x"}', False),
                           ('{"interrupted": false}', False),
                           ('{"frames": 3, "interrupted": false}', True)):
        metrics.write_text(text)
        assert run_finished(tmp_path) is finished, text


def test_a_finished_run_of_other_values_is_computed_again(tmp_path):
    """A user's walk-through: after the SPEC's values changed, the batch reused the runs made
    with the old ones and tabled them under the new. A run counts as finished for a task only
    when its config.yaml is the task's configuration (as the run wrote it: the same dict)."""
    from kinect_slam.batch import run_task

    def tasks(frames, features):
        return load_spec(write_spec(tmp_path, {
            'sequences': [{'synthetic': 'sweep', 'frames': 8, 'size': '160x120'}],
            'set': {'data.max_frames': frames, 'mapping.enabled': False},
            'configurations': {'few': {'features.max_features': features}},
            'out': str(tmp_path / 'out')})).tasks()

    [task] = tasks(6, 300)
    assert run_task(task)['status'] == 'done'
    assert run_finished(task.run_dir, task.configuration.config)
    assert run_task(task)['status'] == 'skipped'  # unchanged: not computed again
    for frames, features in ((5, 300), (6, 400)):
        [changed] = tasks(frames, features)
        assert changed.run_dir == task.run_dir and run_finished(changed.run_dir)
        assert not run_finished(changed.run_dir, changed.configuration.config)
    [changed] = tasks(5, 300)
    assert run_task(changed)['status'] == 'done'
    assert json.loads((changed.run_dir / 'metrics.json').read_text())['frames'] == 5
    (changed.run_dir / 'config.yaml').unlink()
    assert not run_finished(changed.run_dir, changed.configuration.config)


# ------------------------------------------------------------------------ LocalCluster

@pytest.mark.slow  # 33-123 s on 2 shared cores (load 1-15): 8 tasks, one killed, a re-run
def test_local_cluster_batch_survives_a_killed_worker_and_reruns_nothing(tmp_path):
    from distributed import Client, LocalCluster

    broken = tmp_path / 'broken'  # passes the SPEC check, fails when a worker opens it
    broken.mkdir()
    (broken / 'rgb.txt').write_text('# no depth.txt beside me\n')
    path = write_spec(tmp_path, {
        'out': 'batch', 'set': {'mapping.mesh': False},
        'sequences': [{'synthetic': 'sweep', 'seed': 0, **SMALL},
                      {'synthetic': 'sweep', 'seed': 1, **SMALL},
                      {'synthetic': 'repeated', **SMALL}, 'broken'],
        'configurations': {'default': {}, 'no-loops': {'loop_closure.enabled': False}}})
    spec = load_spec(path)
    tasks = spec.tasks()
    good = [task for task in tasks if task.sequence.name != 'broken']
    killed: dict = {}

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                      dashboard_address=None) as cluster, Client(cluster) as client:
        def kill_a_busy_worker(outcome, done, total):
            """After the first task ends, SIGKILL a worker process in the middle of a run."""
            if killed:
                return
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline:
                busy = [(address, tasks[int(keys[0].rsplit('-', 1)[1])])
                        for address, keys in client.processing().items() if keys]
                busy = [(address, task) for address, task in busy if task in good]
                if busy:
                    break
                time.sleep(0.05)
            address, task = busy[0]
            time.sleep(0.5)  # into the run, past the sequence's opening
            pid = client.run(os.getpid, workers=[address])[address]
            os.kill(pid, signal.SIGKILL)
            killed.update(pid=pid, task=task)

        outcomes = []
        result = run_batch(spec, client=client, on_task=lambda o, d, t: (
            outcomes.append(o), kill_a_busy_worker(o, d, t)))

        # the worker died; its task was given to another worker and finished
        with pytest.raises(ProcessLookupError):
            os.kill(killed['pid'], 0)
        retried = next(o for o in result.outcomes if o.task.label == killed['task'].label)
        assert retried.status == 'done' and retried.worker != f'{os.uname().nodename}:' \
            f'{killed["pid"]}'
        status = {outcome.task.label: outcome.status for outcome in result.outcomes}
        assert len(outcomes) == 8 and not result.interrupted
        assert all(status[task.label] == 'done' for task in good), status
        assert all(run_finished(task.run_dir) for task in good)
        failed = result.failed
        assert [o.task.sequence.name for o in failed] == ['broken', 'broken']
        assert all('depth.txt: missing' in o.error and '\n' not in o.error for o in failed)
        workers = {outcome.worker.rsplit(':', 1)[1] for outcome in outcomes if outcome.worker}
        assert len(workers) >= 2 and str(os.getpid()) not in workers

        check_table(spec, result)

        # again: nothing finished is computed, the failed tasks are tried again
        mtimes = {task.label: (task.run_dir / 'metrics.json').stat().st_mtime_ns
                  for task in good}
        again = []
        rerun = run_batch(spec, client=client, on_task=lambda o, d, t: again.append(o))
        assert sorted(o.task.label for o in again) == sorted(o.task.label for o in failed)
        assert all(o.status == 'skipped' for o in rerun.outcomes
                   if o.task.sequence.name != 'broken')
        assert mtimes == {task.label: (task.run_dir / 'metrics.json').stat().st_mtime_ns
                          for task in good}
        check_table(spec, rerun)
        assert [row['ate_rmse_m'] for row in rerun.rows] == \
            [row['ate_rmse_m'] for row in result.rows]
        assert [row['wall_s'] for row in rerun.rows] == [row['wall_s'] for row in result.rows]


def check_table(spec, result) -> None:
    """results.csv and results.md agree with the run folders they were made from."""
    with open(result.files['csv'], newline='') as handle:
        rows = list(csv.DictReader(handle))
    assert [(row['sequence'], row['configuration']) for row in rows] == \
        [(task.sequence.name, task.configuration.name) for task in spec.tasks()]
    markdown = result.files['md'].read_text()
    for row in rows:
        run = Path(row['run'])
        if row['status'] == 'failed':
            assert row['ate_rmse_m'] == '' and row['error']
            assert f'failed: {row["error"]}' in markdown
            continue
        metrics = json.loads((run / 'metrics.json').read_text())
        config = yaml.safe_load((run / 'config.yaml').read_text())
        assert metrics['sequence'].startswith('synthetic-')
        for column, key in (('ate_rmse_m', 'ate_rmse_m'), ('ate_max_m', 'ate_max_m'),
                            ('rpe_trans_rmse_m_per_s', 'rpe_trans_rmse_m_per_s'),
                            ('fps', 'fps')):
            assert float(row[column]) == pytest.approx(metrics[key], rel=1e-12), column
        for column, key in (('frames', 'frames'), ('lost_frames', 'lost_frames'),
                            ('keyframes', 'keyframes'),
                            ('loop_closures', 'loop_closures_accepted')):
            assert int(row[column]) == metrics[key], column
        assert row['weak_frames'] == str(metrics.get('weak_frames', ''))
        assert metrics['frames'] == 40 and float(row['ate_rmse_m']) < 0.05  # exact truth
        # the override column is the value the run used
        assert row['loop_closure.enabled'] == str(config['loop_closure']['enabled'])
        assert config['mapping']['mesh'] is False and not (run / 'mesh.ply').exists()
        if (run / 'batch.json').is_file():
            recorded = json.loads((run / 'batch.json').read_text())
            assert float(row['wall_s']) == pytest.approx(recorded['wall_s'])
        else:  # the killed worker's run had written metrics.json, not yet batch.json
            assert row['wall_s'] == ''
        start = f'| {row["configuration"]} | {float(row["ate_rmse_m"]):.4f} |'
        line = next(line for line in markdown.splitlines() if line.startswith(start))
        assert f'| {int(row["frames"])} |' in line
    for sequence in spec.sequences:
        assert f'## {sequence.name}\n' in markdown
    assert result.files['png'].stat().st_size > 10_000


# -------------------------------------------------- `dask scheduler` and `dask worker` processes

def _dask(*args) -> list[str]:
    return [str(Path(sys.executable).with_name('dask')), *args]


@pytest.mark.slow  # 29-36 s: a scheduler, a worker, two runs one after the other
def test_cli_batch_on_a_scheduler_and_worker_of_their_own(tmp_path):
    import psutil

    scheduler_file = tmp_path / 'scheduler.json'
    processes = [subprocess.Popen(_dask('scheduler', '--host', '127.0.0.1', '--port', '0',
                                        '--no-dashboard', '--scheduler-file',
                                        str(scheduler_file)),
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        deadline = time.monotonic() + 60
        while not scheduler_file.is_file() and time.monotonic() < deadline:
            time.sleep(0.2)
        address = json.loads(scheduler_file.read_text())['address']
        worker = subprocess.Popen(_dask('worker', '--scheduler-file', str(scheduler_file),
                                        '--nworkers', '1', '--nthreads', '1', '--no-dashboard'),
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        processes.append(worker)
        path = write_spec(tmp_path, {
            'set': {'mapping.mesh': False},
            'sequences': [{'synthetic': 'sweep', 'seed': 2, **SMALL}],
            'grid': {'features.max_features': [500, 1000]}})
        run = subprocess.run([sys.executable, '-m', 'kinect_slam', 'batch', str(path),
                              '--scheduler', address, '--out', str(tmp_path / 'out')],
                             capture_output=True, text=True, timeout=300)
        assert run.returncode == 0, run.stderr
        spec = load_spec(path, tmp_path / 'out')
        assert [c.name for c in spec.configurations] == ['features.max_features=500',
                                                         'features.max_features=1000']
        for task in spec.tasks():
            assert run_finished(task.run_dir)
            assert f'done {task.label}' in run.stderr
            # the run happened in the worker process that `dask worker` started
            pid = int(json.loads((task.run_dir / 'batch.json').read_text())['worker']
                      .rsplit(':', 1)[1])
            assert worker.pid in [parent.pid for parent in psutil.Process(pid).parents()]
            config = yaml.safe_load((task.run_dir / 'config.yaml').read_text())
            assert config['features']['max_features'] == task.configuration.overrides[
                'features.max_features']
        assert '## synthetic-sweep-40f-320x240-seed2' in run.stdout
        assert '| features.max_features=500 |' in run.stdout
        assert 'Traceback' not in run.stderr
    finally:
        for process in reversed(processes):
            process.send_signal(signal.SIGINT)
        for process in reversed(processes):
            try:
                process.wait(timeout=20)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()

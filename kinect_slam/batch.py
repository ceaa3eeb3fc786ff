"""Batch evaluation: every sequence of a SPEC under every configuration, one Dask task each.

A SPEC (YAML, see load_spec) lists sequences and configurations. Each (sequence, configuration)
pair is one task that calls the ordinary pipeline.run into its own run folder,
OUT/<sequence>/<configuration>, so every result is a normal run folder. The tasks run on a
dask.distributed cluster: a LocalCluster sized to the machine by default, or the cluster behind
a scheduler address. A run folder that already holds a finished run is not computed again, so a
batch that failed or was interrupted is finished by running it again. A failed task is reported
with its one-line error while the others go on; a task whose worker dies is given to another
worker by the scheduler. At the end one table across all tasks is written into OUT:
results.csv, results.md (grouped by sequence) and results.png.

Dask (PyPI `distributed`, the `batch` extra) is imported only when a batch runs.
"""
from __future__ import annotations

import copy
import csv
import glob
import io
import itertools
import json
import logging
import math
import os
import socket
import time
import uuid
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

import yaml

from kinect_slam.config import Config, load_config, read_yaml
from kinect_slam.datasets import SYNTHETIC_KINDS, open_configured, synthetic_sequence
from kinect_slam.datasets.base import Sequence
from kinect_slam.errors import ConfigError, KinectSlamError, first_line
from kinect_slam.files import write_text_atomic
from kinect_slam.types import Intrinsics

log = logging.getLogger(__name__)

SPEC_KEYS = ('out', 'config', 'set', 'sequences', 'configurations', 'grid')
MAX_GRID_POINTS = 10_000  # configurations a grid may make (each is a run per sequence)
PATH_OPTIONS = ('intrinsics', 'rgb_topic', 'depth_topic', 'info_topic')
SYNTHETIC_OPTIONS = ('frames', 'size', 'seed')
# a synthetic sequence's poses are made when it opens (128 bytes a frame), its frames as they
# are read: a million frames is 9 hours of a 30 Hz camera, 8192 pixels twice a Kinect's width
MAX_SYNTHETIC_FRAMES = 1_000_000
MAX_SYNTHETIC_SIDE = 8192
TASK_FILE = 'batch.json'  # what the batch adds to a run folder: task, worker, wall time
RUN_LOG = 'run.log'  # and the library's warnings during the run
WORKER_TIMEOUT_S = 60.0  # for the first worker of an existing cluster to be there


@dataclass(frozen=True)
class SequenceSource:
    """One sequence of a SPEC: a TUM folder or bag (an absolute path) or a synthetic kind.

    frames, seed and width x height (pixels) apply to synthetic kinds (frames None: the kind's
    default length); intrinsics ('fx,fy,cx,cy[,k1,k2,p1,p2[,k3]]') and the topics to paths, as
    in `kinect-slam run`.
    """

    name: str
    path: str | None = None
    synthetic: str | None = None
    frames: int | None = None
    seed: int = 0
    width: int = 640
    height: int = 480
    intrinsics: str | None = None
    rgb_topic: str | None = None
    depth_topic: str | None = None
    info_topic: str | None = None

    def open(self, config: Config) -> Sequence:
        """The sequence, opened where this is called (a worker: the path must be visible)."""
        if self.synthetic is not None:
            return synthetic_sequence(self.synthetic, self.frames, self.seed, self.width,
                                      self.height)
        intrinsics = Intrinsics.parse(self.intrinsics) if self.intrinsics else None
        return open_configured(self.path, config.data, intrinsics=intrinsics,
                               rgb_topic=self.rgb_topic, depth_topic=self.depth_topic,
                               info_topic=self.info_topic)


@dataclass
class Configuration:
    """A named configuration: the overrides that set it apart (dotted key -> value; the table's
    columns) and the resolved Config (SPEC `config` file, then `set`, then the overrides)."""

    name: str
    overrides: dict[str, Any]
    config: Config


@dataclass
class Task:
    """One (sequence, configuration) pair and the run folder it writes."""

    sequence: SequenceSource
    configuration: Configuration
    run_dir: Path

    @property
    def label(self) -> str:
        return f'{self.sequence.name} / {self.configuration.name}'


@dataclass
class BatchSpec:
    """A loaded SPEC: sequences and configurations in SPEC order; out is absolute."""

    path: Path
    out: Path
    sequences: list[SequenceSource]
    configurations: list[Configuration]
    common_overrides: dict[str, Any] = field(default_factory=dict)  # SPEC `set`

    def tasks(self) -> list[Task]:
        """Sequence-major: every configuration of the first sequence, then of the next."""
        return [Task(sequence, configuration, self.out / sequence.name / configuration.name)
                for sequence in self.sequences for configuration in self.configurations]


@dataclass
class TaskOutcome:
    """status: 'done' (computed now), 'skipped' (finished before), 'failed' or 'not run'
    (the batch was interrupted first). wall_s: the task's wall time on its worker (open,
    run, write), also for skipped runs when their batch.json has it."""

    task: Task
    status: str
    error: str | None = None
    wall_s: float | None = None
    worker: str | None = None


@dataclass
class BatchResult:
    spec: BatchSpec
    outcomes: list[TaskOutcome]  # in task order
    rows: list[dict]  # results.csv's rows
    files: dict[str, Path]  # 'csv', 'md', 'png'
    interrupted: bool = False

    @property
    def failed(self) -> list[TaskOutcome]:
        return [outcome for outcome in self.outcomes if outcome.status == 'failed']


# ---------------------------------------------------------------------------------------- SPEC

def load_spec(path: str | Path, out: str | Path | None = None) -> BatchSpec:
    """Read and check a SPEC file; ConfigError names the file and the key at fault.

    Keys (relative paths are relative to the SPEC's folder):
      out: the batch folder (default results/<SPEC name> in the current folder; `out` wins)
      config: a configuration YAML file every run starts from
      set: {section.key: value} applied to every run
      sequences: a list; each a path (TUM folder, bag), a glob of them, `synthetic`,
        `synthetic:KIND` (sweep, loop, repeated) or a mapping: {path: P, name: N, intrinsics,
        rgb_topic, depth_topic, info_topic} or {synthetic: KIND, name, frames, size: WxH, seed}
      configurations: {name: {section.key: value, ...}, ...} (an empty mapping = the defaults)
      grid: {section.key: [value, ...], ...}: every combination, named `key=value,key=value`
    With both configurations and grid, every configuration is combined with every grid point;
    with neither, one configuration `default`.
    """
    path = Path(path)
    spec = read_yaml(path, ConfigError, 'a batch SPEC')
    if not isinstance(spec, dict):
        raise ConfigError(f'{path}: expected a mapping with sequences and configurations')
    unknown = [key for key in spec if key not in SPEC_KEYS]
    if unknown:
        raise ConfigError(f'{path}: unknown key {unknown[0]!r} (expected: {", ".join(SPEC_KEYS)})')
    here = path.resolve().parent
    if out is not None:
        out_dir = Path(out).resolve()
    elif spec.get('out') is not None:
        out_dir = (here / _string(spec['out'], path, 'out')).resolve()
    else:
        out_dir = (Path('results') / path.stem).resolve()

    base = load_config(here / _string(spec['config'], path, 'config')) if spec.get('config') \
        else Config()
    common = _mapping(spec.get('set'), path, 'set')
    _apply(base, common, path, 'set')
    sequences = _sequences(spec.get('sequences'), path, here)
    configurations = _configurations(spec.get('configurations'), spec.get('grid'), base, path)
    return BatchSpec(path, out_dir, sequences, configurations, common)


def _where(path: Path, key: str) -> str:
    return f'{path}: {key}'


def _string(value: Any, path: Path, key: str) -> str:
    if not isinstance(value, str) or not value:
        raise ConfigError(f'{_where(path, key)}: expected a string, got {value!r}')
    return value


def _mapping(value: Any, path: Path, key: str) -> dict:
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise ConfigError(f'{_where(path, key)}: expected a mapping of section.key: value')
    return value


def _folder_name(name: Any, path: Path, key: str) -> str:
    """A sequence or configuration name, used as a folder name."""
    text = str(name) if isinstance(name, (str, int, float, bool)) else ''
    if not text or text in ('.', '..') or '/' in text or '\0' in text:
        raise ConfigError(f'{_where(path, key)}: {name!r} cannot be a folder name')
    return text


def _apply(config: Config, overrides: dict, path: Path, key: str) -> None:
    for dotted, value in overrides.items():
        try:
            config.set(str(dotted), value)
        except ConfigError as error:
            raise ConfigError(f'{_where(path, key)}: {error}') from None


def _sequences(entries: Any, path: Path, here: Path) -> list[SequenceSource]:
    if not isinstance(entries, list) or not entries:
        raise ConfigError(f'{_where(path, "sequences")}: expected a non-empty list')
    sequences: list[SequenceSource] = []
    for index, entry in enumerate(entries):
        key = f'sequences[{index}]'
        if isinstance(entry, str):
            entry = ({'synthetic': entry.partition(':')[2] or 'sweep'}
                     if entry == 'synthetic' or entry.startswith('synthetic:') else
                     {'path': entry})
        if not isinstance(entry, dict):
            raise ConfigError(f'{_where(path, key)}: expected a path, synthetic[:KIND] or a '
                              f'mapping, got {entry!r}')
        sequences += (_synthetic_source(entry, path, key) if 'synthetic' in entry
                      else _path_sources(entry, path, here, key))
    names = [sequence.name for sequence in sequences]
    for name in names:
        if names.count(name) > 1:
            raise ConfigError(f'{_where(path, "sequences")}: two sequences are named {name!r} '
                              f'(give one a name:)')
    return sequences


def _check_options(entry: dict, allowed: tuple[str, ...], path: Path, key: str) -> None:
    for option in entry:
        if option not in allowed:
            raise ConfigError(f'{_where(path, f"{key}.{option}")}: unknown option (expected: '
                              f'{", ".join(allowed)})')


def _synthetic_source(entry: dict, path: Path, key: str) -> list[SequenceSource]:
    _check_options(entry, ('synthetic', 'name') + SYNTHETIC_OPTIONS, path, key)
    kind = entry['synthetic']
    if kind not in SYNTHETIC_KINDS:
        raise ConfigError(f'{_where(path, f"{key}.synthetic")}: unknown kind {kind!r} '
                          f'(expected: {", ".join(SYNTHETIC_KINDS)})')
    frames, seed = entry.get('frames'), entry.get('seed', 0)
    if frames is not None and (isinstance(frames, bool) or not isinstance(frames, int)
                               or not 2 <= frames <= MAX_SYNTHETIC_FRAMES):
        raise ConfigError(f'{_where(path, f"{key}.frames")}: expected an integer from 2 to '
                          f'{MAX_SYNTHETIC_FRAMES}, got {frames!r}')
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        # (numpy's generators take no negative seed: the task would fail, not the SPEC)
        raise ConfigError(f'{_where(path, f"{key}.seed")}: expected an integer >= 0, '
                          f'got {seed!r}')
    width, height = _size(entry.get('size', '640x480'), path, f'{key}.size')
    length = len(synthetic_sequence(kind, frames, seed, width, height)) if frames is None \
        else frames
    name = entry.get('name') or f'synthetic-{kind}-{length}f-{width}x{height}-seed{seed}'
    return [SequenceSource(_folder_name(name, path, f'{key}.name'), synthetic=kind,
                           frames=frames, seed=seed, width=width, height=height)]


def _size(value: Any, path: Path, key: str) -> tuple[int, int]:
    width, sep, height = str(value).partition('x')
    if not (sep and width.isdigit() and height.isdigit()
            and 0 < int(width) <= MAX_SYNTHETIC_SIDE and 0 < int(height) <= MAX_SYNTHETIC_SIDE):
        raise ConfigError(f'{_where(path, key)}: expected WIDTHxHEIGHT in pixels, each at most '
                          f'{MAX_SYNTHETIC_SIDE}, got {value!r}')
    return int(width), int(height)


def _path_sources(entry: dict, path: Path, here: Path, key: str) -> list[SequenceSource]:
    _check_options(entry, ('path', 'name') + PATH_OPTIONS, path, key)
    if 'path' not in entry:
        raise ConfigError(f'{_where(path, key)}: expected path: or synthetic:')
    pattern = os.path.expanduser(_string(entry['path'], path, f'{key}.path'))
    pattern = str(here / pattern)  # an absolute pattern stays as it is
    options = {option: _string(entry[option], path, f'{key}.{option}')
               for option in PATH_OPTIONS if entry.get(option) is not None}
    if glob.has_magic(pattern):
        matches = sorted(glob.glob(pattern))
        if not matches:
            raise ConfigError(f'{_where(path, f"{key}.path")}: {entry["path"]} matches nothing')
        if entry.get('name') and len(matches) > 1:
            raise ConfigError(f'{_where(path, f"{key}.name")}: {entry["path"]} matches '
                              f'{len(matches)} sequences, name: fits one')
    elif not Path(pattern).exists():
        raise ConfigError(f'{_where(path, f"{key}.path")}: {pattern}: no such file or folder')
    else:
        matches = [pattern]
    sources = []
    for match in matches:
        resolved = Path(match).resolve()
        name = entry.get('name') or resolved.name
        sources.append(SequenceSource(_folder_name(name, path, f'{key}.name'),
                                      path=str(resolved), **options))
    return sources


def _configurations(named: Any, grid: Any, base: Config, path: Path) -> list[Configuration]:
    """Named configurations x grid points (either alone when the other is absent)."""
    variants: list[tuple[str, dict, str]] = []  # name, overrides, the SPEC key they come from
    if named is not None:
        if not isinstance(named, dict) or not named:
            raise ConfigError(f'{_where(path, "configurations")}: expected a mapping of '
                              f'name: {{section.key: value}}')
        for name, overrides in named.items():
            key = f'configurations.{name}'
            variants.append((_folder_name(name, path, key), _mapping(overrides, path, key), key))
    points = [(name, point, 'grid') for name, point in _grid_points(grid, path)]
    if variants and points:
        variants = [(f'{name},{point_name}', {**overrides, **point}, key)
                    for name, overrides, key in variants for point_name, point, _ in points]
    configurations = []
    for name, overrides, key in variants or points or [('default', {}, 'configurations')]:
        config = copy.deepcopy(base)
        _apply(config, overrides, path, key)
        configurations.append(Configuration(name, overrides, config))
    return configurations


def _grid_points(grid: Any, path: Path) -> list[tuple[str, dict]]:
    """(name, overrides) of every combination of the grid's values, first key slowest."""
    if grid is None:
        return []
    if not isinstance(grid, dict) or not grid:
        raise ConfigError(f'{_where(path, "grid")}: expected a mapping of section.key: '
                          f'[value, ...]')
    for key, values in grid.items():
        if not isinstance(values, list) or not values:
            raise ConfigError(f'{_where(path, f"grid.{key}")}: expected a non-empty list of '
                              f'values')
        texts = [_scalar_text(value) for value in values]
        twice = next((text for n, text in enumerate(texts) if text in texts[:n]), None)
        if twice is not None:  # two tasks of one name would write one run folder
            raise ConfigError(f'{_where(path, f"grid.{key}")}: the value {twice} twice')
    combinations = math.prod(len(values) for values in grid.values())
    if combinations > MAX_GRID_POINTS:  # before they are made: 10 keys of 10 values hung
        raise ConfigError(f'{_where(path, "grid")}: {combinations} combinations; at most '
                          f'{MAX_GRID_POINTS}')
    keys = [str(key) for key in grid]
    points = []
    for values in itertools.product(*grid.values()):
        name = ','.join(f'{key}={_scalar_text(value)}' for key, value in zip(keys, values))
        points.append((_folder_name(name, path, 'grid'), dict(zip(keys, values))))
    return points


def _scalar_text(value: Any) -> str:
    """A value as YAML writes it (true, 0.5, orb, null)."""
    return yaml.safe_dump(value, default_flow_style=True).strip().removesuffix('...').strip()


# ------------------------------------------------------------------------------- one task

def run_finished(run_dir: Path, config: Config | None = None) -> bool:
    """Whether run_dir holds a finished run: its metrics.json parses, counts `frames`, says
    `interrupted: false` and records no `error`, and no INCOMPLETE marks the folder (results
    not all written). A partial run (a worker killed while writing, an error, Ctrl-C) is
    computed again. config: the run's config.yaml must hold it too (a SPEC whose values
    changed since the run: computed again, not credited to the new values)."""
    from kinect_slam.pipeline import INCOMPLETE
    metrics = read_metrics(run_dir)
    return (metrics is not None and not (run_dir / INCOMPLETE).exists()
            and 'frames' in metrics and metrics.get('interrupted') is False
            and 'error' not in metrics and (config is None or ran_with(run_dir, config)))


def ran_with(run_dir: Path, config: Config) -> bool:
    """Whether the run folder's config.yaml is `config` (False when it is missing or not a
    valid config)."""
    try:
        return load_config(run_dir / 'config.yaml').to_dict() == config.to_dict()
    except KinectSlamError:
        return False


def read_metrics(run_dir: Path) -> dict | None:
    """metrics.json of a run folder, None when it is missing or does not parse."""
    try:
        metrics = json.loads((run_dir / 'metrics.json').read_text())
    except (OSError, ValueError):
        return None
    return metrics if isinstance(metrics, dict) else None


def run_task(task: Task) -> dict:
    """Run one task where this is called (a Dask worker): open the sequence, pipeline.run into
    the run folder, record batch.json. Returns {'status', 'error', 'wall_s', 'worker'}.

    The library's warnings during the task go to run.log in the run folder rather than the
    worker's stderr, where tasks running side by side would mix them without saying whose they
    are (a worker with several threads still mixes its concurrent tasks' lines in each file).
    OpenCV is held to one thread: a worker runs one task per thread, and the nanny already
    holds OpenMP and BLAS (open3d, numpy) to one thread per process.
    """
    import cv2

    from kinect_slam.pipeline import run

    cv2.setNumThreads(1)
    worker = f'{socket.gethostname()}:{os.getpid()}'
    # finished by an earlier attempt that Dask did not see end
    if run_finished(task.run_dir, task.configuration.config):
        return {'status': 'skipped', 'error': None, 'wall_s': _recorded_wall_s(task.run_dir),
                'worker': worker}
    start = time.perf_counter()
    task.run_dir.mkdir(parents=True, exist_ok=True)
    library_log = logging.getLogger('kinect_slam')
    handler = logging.FileHandler(task.run_dir / RUN_LOG, mode='w', encoding='utf-8')
    handler.setLevel(logging.WARNING)
    handler.setFormatter(logging.Formatter('%(asctime)s %(levelname)s %(name)s: %(message)s'))
    library_log.addHandler(handler)
    try:
        sequence = task.sequence.open(task.configuration.config)
        error = run(sequence, task.configuration.config, task.run_dir).error
    except KinectSlamError as failure:  # the sequence cannot be opened: nothing was computed
        error = str(failure)
    finally:
        library_log.removeHandler(handler)
        handler.close()
    wall_s = time.perf_counter() - start
    if error is None:
        record = {'sequence': task.sequence.name, 'configuration': task.configuration.name,
                  'overrides': task.configuration.overrides, 'worker': worker, 'wall_s': wall_s}
        write_text_atomic(task.run_dir / TASK_FILE,
                          json.dumps(record, indent=2, default=str) + '\n')
    return {'status': 'failed' if error else 'done', 'error': error, 'wall_s': wall_s,
            'worker': worker}


def _recorded_wall_s(run_dir: Path) -> float | None:
    try:
        return float(json.loads((run_dir / TASK_FILE).read_text())['wall_s'])
    except (OSError, ValueError, KeyError, TypeError):
        return None


# --------------------------------------------------------------------------------- the batch

def run_batch(spec: BatchSpec, *, scheduler: str | None = None, workers: int | None = None,
              client=None, on_start: Callable[[int, int], None] | None = None,
              on_task: Callable[[TaskOutcome, int, int], None] | None = None) -> BatchResult:
    """Compute every task of `spec` whose run folder is not finished, then write the table.

    Tasks go to `client` (a distributed.Client) when given, else to the cluster of
    `scheduler` ('tcp://HOST:PORT'), else to a LocalCluster of `workers` processes (default:
    one per usable core) with one thread each. on_start(to_compute, finished_before) is called
    before the cluster starts, on_task(outcome, done, to_compute) as each task ends, both on
    this thread. Ctrl-C cancels the remaining tasks and still writes the table.
    """
    if scheduler is not None and workers is not None:
        raise ConfigError('--workers sizes the local cluster; with --scheduler the cluster has '
                          'its own workers')
    if workers is not None and workers < 1:
        raise ConfigError(f'--workers: expected at least 1, got {workers}')
    tasks = spec.tasks()
    outcomes: dict[int, TaskOutcome] = {}
    pending = []
    for index, task in enumerate(tasks):
        if run_finished(task.run_dir, task.configuration.config):
            outcomes[index] = TaskOutcome(task, 'skipped', wall_s=_recorded_wall_s(task.run_dir))
        else:
            pending.append(index)
    log.info('%d of %d runs already finished, %d to compute', len(tasks) - len(pending),
             len(tasks), len(pending))
    if on_start is not None:
        on_start(len(pending), len(tasks) - len(pending))
    interrupted = False
    if pending:
        with _dask_client(client, scheduler, workers) as dask_client:
            interrupted = _compute(dask_client, tasks, pending, outcomes, on_task)
    ordered = [outcomes.get(index) or _unreported(task) for index, task in enumerate(tasks)]
    rows = result_rows(ordered)
    files = write_tables(spec, ordered, rows)
    return BatchResult(spec, ordered, rows, files, interrupted)


def _compute(client, tasks: list[Task], pending: list[int], outcomes: dict[int, TaskOutcome],
             on_task) -> bool:
    """Submit the pending tasks and collect them as they end; True when interrupted."""
    from distributed import as_completed

    _check_workers(client)
    token = uuid.uuid4().hex[:8]
    futures = {client.submit(run_task, tasks[index], pure=False,
                             key=f'kinect-slam-batch-{token}-{index}'): index
               for index in pending}
    try:
        for done, future in enumerate(as_completed(futures), start=1):
            index = futures.pop(future)
            outcome = _outcome(future, tasks[index])
            # forgotten at once: a result still held would be computed again, run and all,
            # when the worker holding it dies
            future.release()
            outcomes[index] = outcome
            log.info('[%d/%d] %s %s%s', done, len(pending), outcome.status, tasks[index].label,
                     f': {outcome.error}' if outcome.error else '')
            if on_task is not None:
                on_task(outcome, done, len(pending))
    except KeyboardInterrupt:
        client.cancel(list(futures))
        return True
    return False


def _unreported(task: Task) -> TaskOutcome:
    """A task the batch was interrupted before it heard of: a cancelled task that was already
    running may still have finished its run."""
    if run_finished(task.run_dir, task.configuration.config):
        return TaskOutcome(task, 'done', wall_s=_recorded_wall_s(task.run_dir))
    return TaskOutcome(task, 'not run')


def _outcome(future, task: Task) -> TaskOutcome:
    """The task's result, or its failure as one line (an exception raised on the worker, or
    distributed's KilledWorker once workers died running it more than allowed-failures
    times)."""
    if future.status == 'finished':
        result = future.result()
        # 'skipped' from a worker: an earlier attempt of this batch finished the run, and its
        # result was lost with its worker before it got here
        status = 'done' if result['status'] == 'skipped' else result['status']
        return TaskOutcome(task, status, result['error'], result['wall_s'], result['worker'])
    if future.status == 'cancelled':
        return TaskOutcome(task, 'failed', 'cancelled')
    failure = future.exception()
    return TaskOutcome(task, 'failed', f'{type(failure).__name__}: {first_line(failure)}')


@contextmanager
def _dask_client(client, scheduler: str | None, workers: int | None) -> Iterator:
    if client is not None:
        yield client
        return
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise ConfigError('kinect-slam batch needs Dask: pip install "kinect_slam[batch]" '
                          '(PyPI distributed)') from None
    if scheduler is not None:
        try:
            remote = Client(scheduler, timeout=10)
        except (OSError, TimeoutError, ValueError) as failure:
            raise ConfigError(f'--scheduler {scheduler}: cannot connect '
                              f'({first_line(failure)})') from None
        with remote:
            try:
                remote.wait_for_workers(1, timeout=WORKER_TIMEOUT_S)
            except TimeoutError:
                raise ConfigError(f'--scheduler {scheduler}: no worker connected within '
                                  f'{WORKER_TIMEOUT_S:.0f} s') from None
            yield remote
        return
    # one single-threaded process per core: SLAM holds the GIL for much of a frame, and the
    # nanny holds OpenMP/BLAS to one thread in each worker
    with LocalCluster(n_workers=workers or usable_cores(), threads_per_worker=1,
                      processes=True, dashboard_address=':0') as cluster, \
            Client(cluster) as local:
        yield local


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity, where the OS tells it)."""
    if hasattr(os, 'sched_getaffinity'):
        return max(len(os.sched_getaffinity(0)), 1)
    return os.cpu_count() or 1


def package_version() -> str:
    """The installed kinect_slam version (what every worker must run too)."""
    from importlib.metadata import PackageNotFoundError, version
    try:
        return version('kinect_slam')
    except PackageNotFoundError:
        return 'not installed'


def _check_workers(client) -> None:
    """Every worker imports kinect_slam at this client's version; ConfigError names the first
    that does not."""
    mine = package_version()
    try:
        theirs = client.run(package_version)
    except Exception as failure:  # e.g. a worker without kinect_slam cannot unpickle the call
        raise ConfigError(f'the workers cannot run kinect_slam ({type(failure).__name__}: '
                          f'{first_line(failure)}): install it on every worker') from None
    for address, version in sorted(theirs.items()):
        if version != mine:
            raise ConfigError(f'worker {address} runs kinect_slam {version}, this client '
                              f'{mine}: install the same version on every worker')


# ------------------------------------------------------------------------------------ table

# (column, heading in results.md, format); numbers left empty where a run has no value
METRIC_COLUMNS = (
    ('ate_rmse_m', 'ATE RMSE [m]', '.4f'),
    ('ate_max_m', 'ATE max [m]', '.4f'),
    ('rpe_trans_rmse_m_per_s', 'RPE [m/s]', '.4f'),
    ('rpe_rot_rmse_deg_per_s', 'RPE [deg/s]', '.2f'),
    ('fps', 'fps', '.1f'),
    ('frames', 'frames', 'd'),
    ('lost_frames', 'lost', 'd'),
    ('weak_frames', 'weak', 'd'),
    ('keyframes', 'keyframes', 'd'),
    ('loop_closures', 'loops', 'd'),
    ('wall_s', 'wall [s]', '.1f'),
)
METRIC_SOURCES = {'loop_closures': 'loop_closures_accepted'}  # column -> metrics.json key


def override_keys(outcomes: list[TaskOutcome]) -> list[str]:
    """The keys any configuration overrides, in first-seen order."""
    keys: dict[str, None] = {}
    for outcome in outcomes:
        keys.update(dict.fromkeys(outcome.task.configuration.overrides))
    return list(keys)


def result_rows(outcomes: list[TaskOutcome]) -> list[dict]:
    """One row per task, in task order (sequence-major, SPEC order): the metrics of its run
    folder (finished runs only; keys a run does not have stay None), wall time, every
    overridden key's value in that configuration, the error of a failed task."""
    keys = override_keys(outcomes)
    rows = []
    for outcome in outcomes:
        task = outcome.task
        finished = outcome.status in ('done', 'skipped')
        metrics = (read_metrics(task.run_dir) or {}) if finished else {}
        row = {'sequence': task.sequence.name, 'configuration': task.configuration.name,
               'status': outcome.status}
        for column, _, _ in METRIC_COLUMNS:
            row[column] = metrics.get(METRIC_SOURCES.get(column, column))
        row['wall_s'] = outcome.wall_s if finished else None
        flat = task.configuration.config.flat()
        for key in keys:
            row[key] = flat.get(key)
        row['error'] = outcome.error or ''
        row['run'] = str(task.run_dir)
        rows.append(row)
    return rows


def write_tables(spec: BatchSpec, outcomes: list[TaskOutcome], rows: list[dict]
                 ) -> dict[str, Path]:
    """results.csv (every row), results.md (one table per sequence) and results.png in
    spec.out; returns their paths."""
    spec.out.mkdir(parents=True, exist_ok=True)
    files = {'csv': spec.out / 'results.csv', 'md': spec.out / 'results.md',
             'png': spec.out / 'results.png'}
    table = io.StringIO(newline='')
    writer = csv.DictWriter(table, fieldnames=list(rows[0]) if rows else ['sequence'])
    writer.writeheader()
    writer.writerows({key: '' if value is None else value for key, value in row.items()}
                     for row in rows)
    write_text_atomic(files['csv'], table.getvalue())
    write_text_atomic(files['md'], markdown_table(spec, outcomes, rows))
    from kinect_slam.plotting import plot_batch_results
    plot_batch_results(files['png'], rows, [c.name for c in spec.configurations],
                       title=spec.path.name)
    return files


def markdown_table(spec: BatchSpec, outcomes: list[TaskOutcome], rows: list[dict]) -> str:
    """The table grouped as evo_res groups results: one block per sequence (evo_res: per
    title, the reference and metric compared), one row per configuration in SPEC order
    (evo_res: the order of the result files)."""
    counts = {status: sum(o.status == status for o in outcomes)
              for status in ('done', 'skipped', 'failed', 'not run')}
    lines = [f'# Batch {spec.path.name}', '',
             f'{len(outcomes)} runs: {counts["done"]} computed, {counts["skipped"]} finished '
             f'before, {counts["failed"]} failed' + (f', {counts["not run"]} not run'
                                                     if counts['not run'] else '') + '.']
    if spec.common_overrides:
        lines.append('Every run: ' + ', '.join(f'{key}={_scalar_text(value)}'
                                                for key, value in spec.common_overrides.items())
                     + '.')
    keys = override_keys(outcomes)
    headings = ['configuration'] + [heading for _, heading, _ in METRIC_COLUMNS] + keys + ['note']
    for sequence in spec.sequences:
        lines += ['', f'## {sequence.name}', '', '| ' + ' | '.join(headings) + ' |',
                  '|' + '---|' * len(headings)]
        for row in rows:
            if row['sequence'] != sequence.name:
                continue
            cells = [row['configuration']]
            cells += [_format(row[column], form) for column, _, form in METRIC_COLUMNS]
            cells += [_scalar_text(row[key]) for key in keys]
            cells.append(f'{row["status"]}: {row["error"]}' if row['error'] else
                         '' if row['status'] in ('done', 'skipped') else row['status'])
            lines.append('| ' + ' | '.join(cell.replace('|', '\\|') for cell in cells) + ' |')
    return '\n'.join(lines) + '\n'


def _format(value: Any, form: str) -> str:
    if value is None:
        return ''
    if form == 'd':
        return str(int(value))
    return format(float(value), form)

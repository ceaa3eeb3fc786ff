#!/usr/bin/env python3
"""Speed benchmark: the project against Open3D's RGB-D odometry on the same frames, one process.

    .venv/bin/python benchmarks/bench_speed.py [--open3d-frames N] [--skip-cli]

Data: TUM fr3/teddy 0-149 and its 40-frame ROS 1 bag (bz2 chunks) in ../shared/data; without
them the benchmark says so and exits 0. Everything below runs in one invocation, so the ratios
compare figures taken under the same load (absolute figures on a shared 2-core machine move by
up to 1.5x between runs):

- Open3D: `compute_rgbd_odometry` with the hybrid (photometric + geometric) term between
  consecutive frames of the first N frames (default 11: 10 pairs, about 4 s). Its time counts
  the RGBDImage creation and the odometry, not the file decoding (the frames are decoded
  beforehand): a ratio in Open3D's favour. It runs those same pairs just before each project
  run below, each time in a process of its own (open3d_pass), and each run is taken over the
  Open3D pass before it: the machine's load, which moves both by a quarter within minutes,
  then moves them together. The ratios are the median of the runs' ratios.
- warm-up: full SLAM on the first 45 teddy frames (7 keyframes: a place vocabulary is
  trained), not counted: the process's one-time costs (lazy imports such as GTSAM's, the
  native helpers' load checks) would otherwise land in whichever run comes
  first. They are start-up, which the command-line rows measure; the runs below measure
  throughput.
- odometry: `pipeline.run` with loop closure off (map on), decoding included (reader thread).
- full SLAM: `pipeline.run` with the default configuration (loop closure and octree on).
  Each of the two runs `--repeats` times (default 3), alternating with the other; the table
  shows the median run of each, and every run's fps and ratio is printed.
- bag vs folder: the default pipeline on the 40-frame bag against the same 40 frames read from
  the folder.
- command line: `kinect-slam run` on teddy as a user runs it (imports, start-up, final
  optimization, every output), wall time against its tracking time (metrics.json elapsed_s:
  the frame loop and the final optimization), the median of `--cli-repeats` runs (default 3),
  the same with the optional `--mesh`, and `kinect-slam run synthetic --max-frames 1`. Each
  command runs once untimed first, without PYTHONDONTWRITEBYTECODE (these machines set it):
  the timed runs find their modules compiled in __pycache__ as any run after the first does
  (pip compiles them on install; an editable install or a colcon build on the first run).
- `--long 3000`: only full SLAM on a 3000-frame synthetic loop: frame times per tenth of the
  run (median, 95th percentile) and resident memory per keyframe.
"""
from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
import platform
import resource
import subprocess
import sys
import tempfile
import time

import numpy as np

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / 'shared' / 'data'
STAGES = ('decode', 'features', 'cloud', 'matching', 'ransac', 'refine', 'gicp')


def open3d_odometry(frames: list, count: int) -> dict:
    """Seconds per pair of Open3D's hybrid RGB-D odometry over the first `count` frames."""
    import open3d as o3d
    odometry = o3d.pipelines.odometry
    K = frames[0].intrinsics
    camera = o3d.camera.PinholeCameraIntrinsic(K.width, K.height, K.fx, K.fy, K.cx, K.cy)
    option = odometry.OdometryOption()
    jacobian = odometry.RGBDOdometryJacobianFromHybridTerm()

    def rgbd(frame):
        return o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.ascontiguousarray(frame.rgb)),
            o3d.geometry.Image(np.ascontiguousarray(frame.depth_m)), depth_scale=1.0,
            depth_trunc=4.0, convert_rgb_to_intensity=True)

    start = time.perf_counter()
    target, successes = rgbd(frames[0]), 0
    for frame in frames[1:count]:
        source = rgbd(frame)
        success, _, _ = odometry.compute_rgbd_odometry(source, target, camera, np.eye(4),
                                                       jacobian, option)
        successes += bool(success)
        target = source
    elapsed = time.perf_counter() - start
    pairs = max(1, min(count, len(frames)) - 1)
    return {'pairs': pairs, 's_per_pair': elapsed / pairs, 'fps': pairs / elapsed,
            'successes': successes}


def open3d_pass(teddy: Path, count: int) -> dict:
    """open3d_odometry on the first `count` frames of teddy in a process of its own (`--open3d
    COUNT`), as a user runs Open3D: in this one, after the project's runs, its per-pair time
    fell from 0.41 to 0.28-0.39 s (glibc's mmap threshold, raised by the runs' large frees,
    spares it the page faults of its buffers: MALLOC_MMAP_THRESHOLD_=64 MiB did the same in a
    fresh process; 2026-12-25)."""
    done = subprocess.run([sys.executable, __file__, '--open3d', str(count), '--data',
                           str(teddy.parent)], capture_output=True, text=True, check=True)
    return json.loads(done.stdout.splitlines()[-1])


def project_run(data: str | Path, overrides: dict, max_frames: int | None = None) -> dict:
    """metrics of pipeline.run (no output folder) with the default config and `overrides`."""
    from kinect_slam.config import Config
    from kinect_slam.datasets import open_sequence
    from kinect_slam.pipeline import run
    config = Config()
    for key, value in overrides.items():
        config.set(key, value)
    if max_frames is not None:
        config.set('data.max_frames', max_frames)
    return run(open_sequence(data), config).metrics


def median_run(taken: list[dict]) -> dict:
    """The run of median fps (the lower middle one of an even count)."""
    return sorted(taken, key=lambda metrics: metrics['fps'])[(len(taken) - 1) // 2]


def command_line(arguments: list[str], warm: bool = True) -> tuple[float, float, dict | None]:
    """Wall time and CPU time (s, user + system, the command and its children) of
    `kinect-slam run ARGUMENTS --out TMP -q`, and its metrics.json. On a shared machine the CPU
    time moves less than the wall time. warm: run it once untimed first (the bytecode)."""
    executable = Path(sys.executable).with_name('kinect-slam')
    environment = {name: value for name, value in os.environ.items()
                   if name != 'PYTHONDONTWRITEBYTECODE'}
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / 'run'
        command = [str(executable), 'run', *arguments, '--out', str(out), '-q']
        if warm:
            subprocess.run(command, capture_output=True, env=environment)  # the bytecode
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        start = time.perf_counter()
        done = subprocess.run(command, capture_output=True, text=True, env=environment)
        wall = time.perf_counter() - start
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
        if done.returncode != 0:
            raise SystemExit(f'kinect-slam run {" ".join(arguments)} failed: '
                             f'{done.stderr.strip()}')
        metrics_file = out / 'metrics.json'
        return wall, cpu, json.loads(metrics_file.read_text()) if metrics_file.is_file() else None


RUN_IMPORTS = {  # what `kinect-slam run` imports before and after tracking
    'open3d (only with --mesh or gicp.backend open3d)': ['open3d'],
    'the whole run': ['kinect_slam.cli', 'kinect_slam.pipeline', 'kinect_slam.backend.pose_graph',
                      'kinect_slam.mapping.mapper', 'kinect_slam.mapping.export'],
    'the report process (while the run goes on; the second is forked from it)':
        ['kinect_slam.report', 'kinect_slam.plotting'],
}


def import_seconds(modules: list[str]) -> float:
    """Seconds a fresh interpreter takes to import `modules` (the interpreter's own start not
    counted)."""
    code = ('import time; start = time.perf_counter(); '
            + '; '.join(f'import {module}' for module in modules)
            + '; print(time.perf_counter() - start)')
    done = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                          check=True)
    return float(done.stdout.split()[-1])


class FrameClock:
    """A RunObserver: wall time between consecutive frames (ms; decoding, tracking, back-end and
    mapping of the frame) and the process's resident memory (MiB) after each."""

    def __init__(self) -> None:
        self.times_ms: list[float] = []
        self.rss_mib: list[float] = []
        self.keyframes: list[int] = []
        self._last = time.perf_counter()
        self._page_mib = os.sysconf('SC_PAGE_SIZE') / 2**20

    def on_frame(self, frame, result, slam) -> None:
        now = time.perf_counter()
        self.times_ms.append((now - self._last) * 1e3)
        self._last = now
        with open('/proc/self/statm') as statm:
            self.rss_mib.append(int(statm.read().split()[1]) * self._page_mib)
        self.keyframes.append(len(slam.keyframes))

    def on_finish(self, result) -> None:
        pass


def long_run(frames: int) -> None:
    """Full SLAM on the synthetic loop of `frames` frames: frame-time percentiles over each
    tenth of the run (flat means the cost does not grow with the map) and memory per keyframe."""
    from kinect_slam.config import Config
    from kinect_slam.datasets import synthetic_sequence
    from kinect_slam.pipeline import run
    clock = FrameClock()
    metrics = run(synthetic_sequence('loop', frames=frames), Config(), observers=[clock]).metrics
    times, tenth = np.array(clock.times_ms), max(1, len(clock.times_ms) // 10)
    print(f'\nFull SLAM on synthetic:loop, {metrics["frames"]} frames, '
          f'{metrics["keyframes"]} keyframes, {metrics["fps"]:.1f} fps, ATE '
          f'{metrics.get("ate_rmse_m", float("nan")) * 100:.2f} cm\n')
    print('| frames | keyframes at the end | median [ms] | 95th percentile [ms] | RSS [MiB] |')
    print('|---|---|---|---|---|')
    for start in range(0, len(times) - tenth + 1, tenth):
        part = slice(start, start + tenth)
        print(f'| {start}-{start + tenth - 1} | {clock.keyframes[part][-1]} | '
              f'{np.median(times[part]):.1f} | {np.percentile(times[part], 95):.1f} | '
              f'{clock.rss_mib[part][-1]:.0f} |')
    first = len(times) // 10
    grown = clock.keyframes[-1] - clock.keyframes[first]
    if grown > 0:
        print(f'\nmemory per keyframe (RSS from frame {first} to the end / keyframes added): '
              f'{(clock.rss_mib[-1] - clock.rss_mib[first]) / grown:.2f} MiB')


def stage_row(name: str, metrics: dict) -> str:
    ms = metrics['stage_ms']
    ate = metrics.get('ate_rmse_m')
    return (f"| {name} | {metrics['frames']} | {metrics['fps']:.1f} | "
            f"{'-' if ate is None else f'{ate * 100:.2f}'} | "
            + ' | '.join(f'{ms[s]:.1f}' if s in ms else '-' for s in STAGES) + ' |')


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--open3d-frames', type=int, default=11,
                        help='frames of teddy Open3D runs on before each project run '
                        '(default 11: 10 pairs)')
    parser.add_argument('--cli-repeats', type=int, default=3,
                        help='timed `kinect-slam run` teddy runs (the median; default 3)')
    parser.add_argument('--skip-cli', action='store_true', help='no `kinect-slam run` timings')
    parser.add_argument('--repeats', type=int, default=3,
                        help='runs of odometry and of full SLAM, alternating, each after an '
                        "Open3D pass; the table shows each one's median run and the median "
                        'ratio (default 3)')
    parser.add_argument('--data', type=Path, default=DATA, help=f'data folder (default {DATA})')
    parser.add_argument('--long', type=int, default=0, metavar='FRAMES',
                        help='only the flat-cost run: full SLAM on a synthetic loop of FRAMES '
                        'frames (issue 13 asks for 3000)')
    parser.add_argument('--open3d', type=int, default=0, metavar='FRAMES',
                        help='only one Open3D pass on the first FRAMES teddy frames, printed '
                        'as JSON (what each pass of the benchmark runs in a process of its own)')
    args = parser.parse_args()
    if args.open3d:
        from kinect_slam.datasets import open_sequence
        frames = []
        for frame in open_sequence(args.data / 'rgbd_dataset_freiburg3_teddy_0-149'):
            frames.append(frame)
            if len(frames) >= args.open3d:
                break
        open3d_odometry(frames, 2)  # its one-time costs (a long sequence pays them once)
        print(json.dumps(open3d_odometry(frames, args.open3d)))
        return 0
    if args.long:
        long_run(args.long)
        return 0
    teddy = args.data / 'rgbd_dataset_freiburg3_teddy_0-149'
    teddy_bag = args.data / 'rgbd_dataset_freiburg3_teddy_0-39.bag'
    if not (teddy / 'rgb.txt').is_file():
        print(f'bench_speed: {teddy} not found, nothing to measure')
        return 0
    import kinect_slam
    from kinect_slam.datasets import open_sequence
    print(f'machine: {platform.machine()}, {os.cpu_count()} cores, Python '
          f'{platform.python_version()}; load average {os.getloadavg()[0]:.2f}; '
          f'{time.strftime("%Y-%m-%d %H:%M")}; kinect_slam from '
          f'{Path(kinect_slam.__file__).parent}')

    passes = []
    warm_up = project_run(teddy, {}, max_frames=45)
    print(f'warm-up (full SLAM, 45 frames, the one-time costs included): {warm_up["fps"]:.1f} '
          f'fps')
    runs: dict[str, list[dict]] = {'odometry': [], 'full': []}
    ratios: dict[str, list[float]] = {'odometry': [], 'full': []}
    for _ in range(args.repeats):  # alternating: a slow minute of the machine hits both
        for name, overrides in (('odometry', {'loop_closure.enabled': False}), ('full', {})):
            passes.append(open3d_pass(teddy, args.open3d_frames))  # just before the run
            runs[name].append(project_run(teddy, overrides))
            ratios[name].append(runs[name][-1]['fps'] / passes[-1]['fps'])
    odometry, full = (median_run(runs[name]) for name in ('odometry', 'full'))
    ratio = {name: float(np.median(values)) for name, values in ratios.items()}
    open3d = {'pairs': passes[0]['pairs'], 'passes': len(passes),
              'successes': passes[-1]['successes'],
              's_per_pair': float(np.median([p['s_per_pair'] for p in passes])),
              'range': (min(p['s_per_pair'] for p in passes),
                        max(p['s_per_pair'] for p in passes))}
    rows = [('odometry (no loop closure, map on)', odometry), ('full SLAM (default)', full)]
    bag = folder = None
    if teddy_bag.is_file():
        start = time.perf_counter()
        open_sequence(teddy_bag)  # the pass over the bag that learns stamps, topics, tf
        bag_open_s = time.perf_counter() - start
        bag = project_run(teddy_bag, {})
        folder = project_run(teddy, {}, max_frames=bag['frames'])
        rows += [(f'teddy bag ({bag["frames"]} frames, bz2)', bag),
                 (f'teddy folder, same {folder["frames"]} frames', folder)]

    for name, taken in runs.items():
        print(f'{name} fps, {len(taken)} runs alternating (the row: the median run): '
              + ' / '.join(f'{metrics["fps"]:.1f}' for metrics in taken)
              + '; over the Open3D pass before each: '
              + ' / '.join(f'{value:.1f}x' for value in ratios[name]))
    print('\nStage medians [ms] (decode: reader thread, overlapping tracking)\n')
    print('| run | frames | fps | ATE [cm] | ' + ' | '.join(STAGES) + ' |')
    print('|---' * (4 + len(STAGES)) + '|')
    for name, metrics in rows:
        print(stage_row(name, metrics))

    print(f'\nOpen3D RGB-D odometry (hybrid term), teddy frames 0-{open3d["pairs"]} '
          f'({open3d["pairs"]} pairs, {open3d["successes"]} converged), {open3d["passes"]} '
          f'passes, one before each project run: {open3d["s_per_pair"]:.3f} s per pair '
          f'(median; {open3d["range"][0]:.3f}-{open3d["range"][1]:.3f})\n')
    print('| measure | value | target |')
    print('|---|---|---|')
    print(f"| odometry incl. decoding / Open3D | {ratio['odometry']:.1f}x "
          f"({odometry['fps']:.1f} fps; runs {min(ratios['odometry']):.1f}-"
          f"{max(ratios['odometry']):.1f}x) | >= 30x |")
    print(f"| full SLAM / Open3D | {ratio['full']:.1f}x ({full['fps']:.1f} fps; runs "
          f"{min(ratios['full']):.1f}-{max(ratios['full']):.1f}x) | >= 25x |")
    if bag is not None:
        print(f"| bag fps / folder fps (same frames) | {bag['fps'] / folder['fps']:.2f} "
              f"({bag['fps']:.1f} / {folder['fps']:.1f}) | >= 0.80 |")
        print(f'| opening the bag (before the first frame) | {bag_open_s:.1f} s | - |')
    if not args.skip_cli:
        for name, modules in RUN_IMPORTS.items():
            print(f'| imports: {name} | {import_seconds(modules):.2f} s | - |')
        timed = [command_line([str(teddy)], warm=n == 0) for n in range(args.cli_repeats)]
        timed.sort(key=lambda run: run[0] / run[2]['elapsed_s'])
        wall, cpu, metrics = timed[(len(timed) - 1) // 2]
        tracking = metrics['elapsed_s']
        print(f'| `kinect-slam run` teddy: wall / tracking time | {wall / tracking:.2f} '
              f'({wall:.1f} s / {tracking:.1f} s, {metrics["frames"]} frames; CPU {cpu:.1f} s; '
              f'median of {len(timed)}: '
              + ' / '.join(f'{w / m["elapsed_s"]:.2f}' for w, _, m in timed) + ') | <= 1.3 |')
        wall, cpu, _ = command_line([str(teddy), '--mesh'])
        print(f'| the same with `--mesh` (the optional Poisson mesh) | {wall / tracking:.2f} '
              f'({wall:.1f} s) | - |')
        wall, cpu, _ = command_line(['synthetic', '--max-frames', '1'])
        print(f'| `kinect-slam run synthetic --max-frames 1` | {wall:.2f} s (CPU {cpu:.1f} s) '
              f'| <= 2.5 s |')
    return 0


if __name__ == '__main__':
    sys.exit(main())

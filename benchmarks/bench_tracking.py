#!/usr/bin/env python3
"""Tracking benchmark: the gross-error guard, local map and keyframe window against the tracking
before them, on every real sequence in ../shared/data, a synthetic loop with depth distortion, a
synthetic sweep through fr1's lens (colour distorted, depth registered to K, exact truth) and a
synthetic turn on the spot through a 30 ms rolling shutter.

For each sequence, odometry alone (what `rgbd_odometry` publishes) and full SLAM (loop closure),
each with today's defaults ('new') and with the earlier tracking ('old': features kept whenever
GICP disagrees, keypoints not undistorted, matching into the reference keyframe only, no
window, a 1-sigma loop kernel, loop edges that GICP may correct by up to 5 cm / 3 degrees, the
rows of a rolling shutter taken for one instant, a frame with few inliers made the keyframe
even where the frame before tracked better, GICP fused without its lever, no bundle
adjustment at the end).
Prints one markdown table: ATE RMSE of the final trajectory and of the poses as they were
published frame by frame (before the window and loop closures moved them: what a robot got),
RPE over 1 s, gross steps (per-frame motion wrong by more than 3 cm or 3 degrees against the
ground truth) and of them those tracking accepted (from one tracked frame to the next tracked
one, weak and lost frames left out), lost and weak frames, keyframes, loops, fps and the CPU
time of the run (all threads: steadier than fps on a shared machine). Below it, for each
sequence and mode, new against old run by run: old and new alternate seed by seed, and each new
run's fps and CPU are taken over those of the old run just before it (median of the seeds), so
a change in the machine's load between blocks of runs does not decide the comparison.

`--seeds N` runs each row with the RANSAC seeds 0..N-1 and shows each figure as the mean, with
the smallest and largest in brackets. On fr1/rpy a change in the third decimal of one frame's
pose moves the 200-frame ATE by up to a centimetre, so one seed cannot tell a better tracker
from a lucky one; compare means over seeds.
Usage: python benchmarks/bench_tracking.py [--only NAME ...] [--no-synthetic] [--seeds N]
       [--set SECTION.KEY=VALUE ...]
"""
from __future__ import annotations

import argparse
import datetime
import os
import platform
import statistics
import time
from pathlib import Path

from kinect_slam.config import Config
from kinect_slam.datasets import open_sequence
from kinect_slam.datasets.synthetic import SyntheticSequence
from kinect_slam.pipeline import run
from kinect_slam.progress import RunProgress
from kinect_slam.types import TUM_INTRINSICS

DATA = Path(__file__).resolve().parents[2] / 'shared' / 'data'

# the loop gate was gicp.max_correction_*; the rows were taken for one instant
OLD = ['odometry.verify=false', 'features.undistort=false', 'odometry.local_keyframes=1',
       'window.enabled=false', 'loop_closure.cauchy_scale=1.0',
       'loop_closure.max_gicp_correction_m=0.05', 'loop_closure.max_gicp_correction_deg=3.0',
       'data.readout_s=0', 'odometry.keyframe_from_previous=false', 'gicp.lever=false',
       'bundle.enabled=false']
MODES = {'odometry': ['loop_closure.enabled=false'], 'full': []}


def sequences(names: list[str] | None, synthetic: bool) -> dict:
    """name -> a callable opening the sequence afresh (a sequence is read once per run)."""
    found = {}
    if DATA.is_dir():
        for path in sorted(DATA.iterdir()):
            if path.name.startswith('rgbd_dataset') and (path.is_dir() or path.suffix == '.bag'):
                found[path.name.removeprefix('rgbd_dataset_')] = (
                    lambda path=path: open_sequence(str(path)))
    if synthetic:
        found['synthetic loop, 0.5 % depth distortion'] = lambda: SyntheticSequence(
            num_frames=300, width=320, height=240, trajectory='loop', depth_distortion=0.005)
        found['synthetic sweep, fr1 lens'] = lambda: SyntheticSequence(
            num_frames=150, trajectory='sweep', seed=1,
            lens_distortion=TUM_INTRINSICS['freiburg1'].distortion)
        found['synthetic shake, 30 ms rolling shutter'] = lambda: SyntheticSequence(
            num_frames=150, width=320, height=240, trajectory='shake', seed=1,
            readout_s=0.03)
    if names:
        found = {name: opener for name, opener in found.items()
                 if any(wanted in name for wanted in names)}
    return found


def cell(value, fmt: str) -> str:
    return '-' if value is None else format(value, fmt)


def spread(values: list, fmt: str, scale: float = 1.0) -> str:
    """One figure over the seeds: the value, or the mean (smallest-largest); '-' if missing."""
    known = [scale * v for v in values if v is not None]
    if not known:
        return '-'
    if len(known) == 1:
        return format(known[0], fmt)
    return (f'{format(sum(known) / len(known), fmt)} ({format(min(known), fmt)}-'
            f'{format(max(known), fmt)})')


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--only', nargs='*', help='sequences whose name holds one of these')
    parser.add_argument('--no-synthetic', action='store_true')
    parser.add_argument('--seeds', type=int, default=1,
                        help='RANSAC seeds 0..N-1 per row: mean (smallest-largest)')
    parser.add_argument('--set', nargs='*', default=[], metavar='SECTION.KEY=VALUE',
                        help='config overrides for every row (after the old tracking\'s)')
    args = parser.parse_args()
    found = sequences(args.only, not args.no_synthetic)
    print(f'{datetime.date.today()}; {platform.node()} ({os.cpu_count()} cores, load '
          f'{os.getloadavg()[0]:.1f}); Python {platform.python_version()}; ground truth: '
          'motion capture (TUM), exact (synthetic)'
          + (f'; RANSAC seeds 0-{args.seeds - 1}' if args.seeds > 1 else '')
          + (f'; --set {" ".join(args.set)}' if args.set else ''))
    print('| sequence | mode | tracking | ATE [cm] | ATE as published [cm] | RPE [cm/s] | '
          'RPE [deg/s] | gross steps | of them tracked | lost | weak | keyframes | loops | fps | '
          'CPU [s] |')
    print('|---' * 15 + '|')
    pairs = []
    for name, opener in found.items():
        for mode, overrides in MODES.items():
            # old and new alternate seed by seed, so a change in the machine's load between
            # them (these machines are shared) falls on both: fps is compared run by run
            runs: dict[str, list[dict]] = {'old': [], 'new': []}
            for seed in range(args.seeds):
                for tracking, extra in (('old', OLD), ('new', [])):
                    config = Config().apply_overrides(['mapping.enabled=false', *overrides,
                                                       *extra, *args.set,
                                                       f'ransac.seed={seed}'])
                    sequence = opener()
                    progress = RunProgress(len(sequence), f'{name} {mode} {tracking} {seed}')
                    cpu = time.process_time()
                    metrics = run(sequence, config, observers=[progress]).metrics
                    metrics['cpu_s'] = time.process_time() - cpu
                    runs[tracking].append(metrics)
            for tracking in ('old', 'new'):
                print(row(name, mode, tracking, runs[tracking]), flush=True)
            pairs.append((name, mode, runs['old'], runs['new']))
    print()
    print('new against old, run by run (each seed\'s new run over the old run just before it): '
          'fps and CPU change, median (smallest to largest)')
    for name, mode, old, new in pairs:
        print(f'- {name}, {mode}: fps {ratios(new, old, "fps")}, CPU {ratios(new, old, "cpu_s")}')


def row(name: str, mode: str, tracking: str, runs: list[dict]) -> str:
    """One table row: each figure over the seeds' runs (spread)."""
    def column(key: str, fmt: str, scale: float = 1.0) -> str:
        return spread([metrics.get(key) for metrics in runs], fmt, scale)
    return (f"| {name} | {mode} | {tracking} | {column('ate_rmse_m', '.2f', 100)} | "
            f"{column('online_ate_rmse_m', '.2f', 100)} | "
            f"{column('rpe_trans_rmse_m_per_s', '.2f', 100)} | "
            f"{column('rpe_rot_rmse_deg_per_s', '.2f')} | "
            f"{column('gross_steps', '.3g')} | {column('gross_steps_tracked', '.3g')} | "
            f"{column('lost_frames', '.3g')} | {column('weak_frames', '.3g')} | "
            f"{column('keyframes', '.3g')} | "
            f"{column('loop_closures_accepted', '.3g')} | "
            f"{column('fps', '.1f')} | {column('cpu_s', '.1f')} |")


def ratios(new: list[dict], old: list[dict], key: str) -> str:
    """new / old of `key`, pair by pair: the median (smallest-largest), as a percentage change."""
    values = sorted(n[key] / o[key] - 1.0 for n, o in zip(new, old) if o.get(key))
    if not values:
        return '-'
    median = statistics.median(values)
    return (f'{100 * median:+.1f} %' if len(values) == 1 else
            f'{100 * median:+.1f} % ({100 * values[0]:+.1f} to {100 * values[-1]:+.1f} %)')


if __name__ == '__main__':
    main()

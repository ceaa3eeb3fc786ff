#!/usr/bin/env python3
"""Odometry benchmark: ATE, fps and median per-stage times for the pipeline's configurations.

Runs the offline pipeline (image decoding included, as `kinect-slam run` does) on the TUM
fr3/teddy frames in ../shared/data when present, else on the synthetic sequence, for:
RANSAC only; + reprojection refinement; + GICP (the default odometry); + loop closure (default).
Prints a markdown table. Usage: python benchmarks/bench_odometry.py [DATA] [--features orb]
"""
from __future__ import annotations

import argparse
import platform
from pathlib import Path

from kinect_slam.config import Config
from kinect_slam.datasets import open_sequence
from kinect_slam.pipeline import run
from kinect_slam.progress import RunProgress

TEDDY = (Path(__file__).resolve().parents[2] / 'shared' / 'data'
         / 'rgbd_dataset_freiburg3_teddy_0-149')

VARIANTS = {
    'RANSAC only': {'refinement.enabled': False, 'gicp.enabled': False,
                    'loop_closure.enabled': False},
    '+ reprojection refinement': {'gicp.enabled': False, 'loop_closure.enabled': False},
    '+ GICP (odometry default)': {'loop_closure.enabled': False},
    '+ loop closure (default)': {},
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('data', nargs='?', default=str(TEDDY) if TEDDY.is_dir() else 'synthetic')
    parser.add_argument('--features', default='orb', choices=('orb', 'sift', 'surf'))
    parser.add_argument('--repeat', type=int, default=1, help='runs per variant (best fps kept)')
    args = parser.parse_args()
    print(f'data: {args.data}; machine: {platform.machine()}, {platform.python_version()}')
    stages = ('decode', 'features', 'cloud', 'matching', 'ransac', 'refine', 'gicp')
    print('| variant | ATE RMSE [m] | lost | keyframes | fps | '
          + ' | '.join(f'{s} [ms]' for s in stages) + ' |')
    print('|---' * (5 + len(stages)) + '|')
    for name, overrides in VARIANTS.items():
        config = Config()
        config.set('features.type', args.features)
        for key, value in overrides.items():
            config.set(key, value)
        best = None
        for _ in range(args.repeat):
            sequence = open_sequence(args.data)
            progress = RunProgress(len(sequence), name)  # on stderr: the table stays clean
            metrics = run(sequence, config, observers=[progress]).metrics
            if best is None or metrics['fps'] > best['fps']:
                best = metrics
        ms = best['stage_ms']
        print(f"| {name} | {best.get('ate_rmse_m', float('nan')):.4f} | {best['lost_frames']} | "
              f"{best['keyframes']} | {best['fps']:.1f} | "
              + ' | '.join(f"{ms[s]:.1f}" if s in ms else '-' for s in stages) + ' |')


if __name__ == '__main__':
    main()

"""Octree benchmark: time per keyframe insert, memory and node counts (OctoMap via pyoctomap).

What is inserted: each keyframe's 640x480 depth image, back-projected every `stride` pixels
(stride 1, 2, 4 compared), moved into the world with its exact or ground-truth pose, and
inserted with ray casting from the camera centre. OctreeMap's prefilter keeps one endpoint per
voxel first (rays longer than max_range are merged by direction), so the ray count depends on
the scene's surface area in voxels, not on the stride. Two ways to insert, each setting run with
both: `sorted` (the default: the native helper, kinect_slam/octree_native.py, applying the
updates in the tree's order) and `octomap` (OctoMap's insertPointCloud through pyoctomap); the
`same` column says whether the two final trees serialize to the same bytes. The time is per
keyframe, back-projection excluded, prefilter and insertion included: CPU time of the inserting
thread (both ways are single-threaded; process time would also count OpenBLAS's idle worker
threads, which spin after each numpy product and doubled the figure in one run). The very first
keyframe of a map is left out (the helper leaves an empty tree to OctoMap; the first use also
checks the helper). Since the machine is shared, the sequence is built `--repeat` times and each
keyframe keeps its fastest time; median and 90th percentile over the keyframes, and for `sorted`
the median split into rays / sort / tree (wall ms).

Sequences:
- synthetic: kinect_slam.datasets.synthetic room, 'sweep' trajectory with Kinect noise, every
  10th of 300 frames (30 keyframes; surfaces 1-4.5 m away).
- teddy: TUM fr3/teddy frames 0-149 (../shared/data; skipped when absent), every 10th depth
  frame, depth PNG / 5000, fr3 intrinsics, ground-truth pose interpolated to the depth stamp.

Usage: python benchmarks/bench_octree.py [--quick] [--repeat 3]
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from kinect_slam.datasets.synthetic import SyntheticSequence
from kinect_slam.geometry import depth_to_points, interpolate_pose, transform_points
from kinect_slam.io.trajectory import read_tum_trajectory
from kinect_slam.mapping import octree_native
from kinect_slam.mapping.octree import OctreeConfig, OctreeMap
from kinect_slam.progress import Progress
from kinect_slam.types import TUM_INTRINSICS

TEDDY = (Path(__file__).resolve().parents[2] / 'shared' / 'data'
         / 'rgbd_dataset_freiburg3_teddy_0-149')
TARGET_MS = 15.0


def synthetic_keyframes(num_frames: int, step: int):
    """[(depth_m, K, T_world_cam)] of the synthetic sweep."""
    sequence = SyntheticSequence(num_frames=num_frames, noise=True)
    return [(frame.depth_m, frame.intrinsics.K, sequence.groundtruth.poses[frame.index])
            for frame in (sequence.render(i) for i in range(0, num_frames, step))]


def teddy_keyframes(step: int):
    """[(depth_m, K, T_world_cam)] of every `step`-th teddy depth frame with ground truth."""
    groundtruth = read_tum_trajectory(TEDDY / 'groundtruth.txt')
    rows = [line.split() for line in (TEDDY / 'depth.txt').read_text().splitlines()
            if line.strip() and not line.startswith('#')]
    K = TUM_INTRINSICS['freiburg3'].K
    keyframes = []
    for stamp_text, name in rows[::step]:
        stamp = float(stamp_text)
        after = int(np.searchsorted(groundtruth.stamps, stamp))
        if after == 0 or after == len(groundtruth):
            continue  # no ground truth on both sides of this stamp
        t0, t1 = groundtruth.stamps[after - 1], groundtruth.stamps[after]
        T_world_cam = interpolate_pose(groundtruth.poses[after - 1], groundtruth.poses[after],
                                       (stamp - t0) / (t1 - t0))
        depth = cv2.imread(str(TEDDY / name), cv2.IMREAD_UNCHANGED).astype(np.float32) / 5000.0
        keyframes.append((depth, K, T_world_cam))
    return keyframes


def run(keyframes, config: OctreeConfig, stride: int, repeat: int) -> dict:
    """Insert every keyframe into a fresh map, `repeat` times; timing, memory and sizes."""
    clouds = [(depth_to_points(depth, K, stride=stride), T) for depth, K, T in keyframes]
    times = np.full(len(clouds), np.inf)
    phases = []
    for _ in range(repeat):
        octree_map = OctreeMap(config)
        rays = []
        for i, (points_cam, T_world_cam) in enumerate(clouds):
            points_world = transform_points(T_world_cam, points_cam)
            start = time.thread_time()
            rays.append(octree_map.insert(points_world, T_world_cam[:3, 3]))
            times[i] = min(times[i], time.thread_time() - start)
            if octree_map.last_insert is not None:
                phases.append(list(octree_map.last_insert.seconds.values()))
    times = times[1:]  # the first keyframe meets an empty tree
    tree_bytes = octree_map._tree.write()
    rebuild_s = octree_map.rebuild(clouds)
    with tempfile.TemporaryDirectory() as directory:
        bt_bytes = octree_map.save(Path(directory) / 'map.bt').stat().st_size
    ms = 1e3 * times
    return {'points': int(np.mean([len(p) for p, _ in clouds])), 'rays': int(np.mean(rays)),
            'median_ms': float(np.median(ms)), 'p90_ms': float(np.percentile(ms, 90)),
            'memory_mb': octree_map.memory_bytes() / 1e6, 'nodes': octree_map.num_nodes(),
            'leaves': octree_map.num_leaves(), 'occupied': len(octree_map.occupied_centers()),
            'bt_kb': bt_bytes / 1e3, 'rebuild_s': rebuild_s, 'keyframes': len(clouds),
            'tree': tree_bytes,
            'phases_ms': np.median(1e3 * np.array(phases), axis=0) if phases else None}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--quick', action='store_true', help='fewer keyframes and settings')
    parser.add_argument('--repeat', type=int, default=3, help='builds per setting (min time)')
    args = parser.parse_args()
    sequences = {'synthetic': synthetic_keyframes(150 if args.quick else 300, 10)}
    if TEDDY.is_dir():
        sequences['teddy'] = teddy_keyframes(10)
    else:
        print(f'teddy: {TEDDY} not found, skipped')
    settings = [(0.05, 4.0, 2)] if args.quick else [
        (0.05, 4.0, 1), (0.05, 4.0, 2), (0.05, 4.0, 4), (0.05, 3.0, 2), (0.05, 2.0, 2),
        (0.10, 4.0, 2)]
    if octree_native.helper() is None:
        print('native helper unavailable (see the warning above): octomap rows only')
    methods = ['sorted', 'octomap'] if octree_native.helper() is not None else ['octomap']
    header = (f'{"sequence":<10} {"res m":>5} {"range":>5} {"stride":>6} {"insert":>7} '
              f'{"kf":>3} {"points":>7} {"rays":>6} {"med ms":>7} {"p90 ms":>7} {"<=15":>4} '
              f'{"MB":>6} {"nodes":>8} {"leaves":>8} {"occupied":>8} {"bt kB":>7} '
              f'{"rebuild s":>9} {"same":>4} {"rays/sort/tree ms":>17}')
    print(header)
    print('-' * len(header))
    progress = Progress(len(sequences) * len(settings) * len(methods), 'octree', 'setting')
    for name, keyframes in sequences.items():
        for resolution, max_range, stride in settings:
            trees = {}
            for method in methods:
                config = OctreeConfig(resolution=resolution, max_range=max_range,
                                      sorted_insert=method == 'sorted')
                r = run(keyframes, config, stride, args.repeat)
                trees[method] = r['tree']
                ok = 'yes' if r['median_ms'] <= TARGET_MS else 'no'
                same = '' if len(trees) < 2 else ('yes' if len(set(trees.values())) == 1
                                                  else 'NO')
                split = '' if r['phases_ms'] is None else '/'.join(
                    f'{ms:.1f}' for ms in r['phases_ms'])
                print(f'{name:<10} {resolution:>5.2f} {max_range:>5.1f} {stride:>6} '
                      f'{method:>7} {r["keyframes"]:>3} {r["points"]:>7} {r["rays"]:>6} '
                      f'{r["median_ms"]:>7.1f} {r["p90_ms"]:>7.1f} {ok:>4} '
                      f'{r["memory_mb"]:>6.2f} {r["nodes"]:>8} {r["leaves"]:>8} '
                      f'{r["occupied"]:>8} {r["bt_kb"]:>7.0f} {r["rebuild_s"]:>9.2f} {same:>4} '
                      f'{split:>17}')
                progress.update(1)
    progress.close()


if __name__ == '__main__':
    main()

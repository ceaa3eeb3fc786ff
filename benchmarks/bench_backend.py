#!/usr/bin/env python3
"""Back-end cost as the map grows: iSAM2 update time per keyframe and retrieval time per query.

A synthetic keyframe graph grows to 500 keyframes along a random walk with odometry edges and a
loop edge every 25 keyframes; iSAM2 is updated once per keyframe. Place-recognition queries run
against an index of 100-500 keyframes of ORB descriptors from synthetic renders (each keyframe a
render's descriptors with a few flipped bits, so sizes and statistics are realistic).
Prints markdown tables.
"""
from __future__ import annotations

import time

import numpy as np

from kinect_slam.backend.place_recognition import PlaceIndex, Vocabulary
from kinect_slam.backend.pose_graph import LOOP, PoseGraph
from kinect_slam.config import FeaturesConfig
from kinect_slam.datasets.synthetic import SyntheticSequence
from kinect_slam.frontend.features import FeatureExtractor
from kinect_slam.geometry import exp_so3, invert, make_pose
from kinect_slam.progress import track

CHECKPOINTS = (100, 200, 300, 400, 500)


def bench_isam2(rng) -> None:
    graph = PoseGraph()
    information = np.diag([1e4] * 3 + [1e4] * 3)
    T = np.eye(4)
    step = np.eye(4)  # T_previous_current of the walk
    poses = []
    times = []
    for key in track(range(500), 'iSAM2', unit='keyframe'):
        graph.add_keyframe(key, T)
        if key > 0:
            graph.add_edge(key - 1, key, step, information)
        if key >= 50 and key % 25 == 0:
            j = int(rng.integers(0, key - 40))
            graph.add_edge(j, key, invert(poses[j]) @ T, information, LOOP)
        start = time.perf_counter()
        graph.update()
        times.append((time.perf_counter() - start) * 1e3)
        poses.append(T)
        step = make_pose(exp_so3(rng.normal(0, 0.02, 3)), rng.normal([0.05, 0, 0], 0.01))
        T = T @ step
    print('| keyframes | iSAM2 update [ms] median of last 100 | max |')
    print('|---|---|---|')
    for n in CHECKPOINTS:
        window = times[n - 100:n]
        print(f'| {n} | {np.median(window):.2f} | {np.max(window):.2f} |')
    start = time.perf_counter()
    graph.optimize_batch()
    print(f'\nfinal batch optimization of 500 keyframes: '
          f'{(time.perf_counter() - start) * 1e3:.0f} ms')


def bench_retrieval(rng) -> None:
    sequence = SyntheticSequence(num_frames=60, width=640, height=480)
    extractor = FeatureExtractor(FeaturesConfig())
    renders = [extractor.detect(sequence.render(i).gray)[1] for i in range(0, 60, 2)]

    def keyframe_descriptors():
        descriptors = renders[rng.integers(len(renders))].copy()
        flips = rng.integers(0, 32, len(descriptors))
        descriptors[np.arange(len(descriptors)), flips] ^= np.uint8(1 << int(rng.integers(8)))
        return descriptors

    start = time.perf_counter()
    vocabulary = Vocabulary.train(np.concatenate(renders), 500, binary=True)
    print(f'\nvocabulary training (500 words, {sum(map(len, renders))} descriptors): '
          f'{(time.perf_counter() - start) * 1e3:.0f} ms')
    index = PlaceIndex(vocabulary)
    print('| keyframes in index | add [ms] | query [ms] (median of 20) |')
    print('|---|---|---|')
    for n in track(CHECKPOINTS, 'retrieval', unit='checkpoint'):
        while len(index) < n - 20:
            index.add(len(index), keyframe_descriptors())
        adds, queries = [], []
        for _ in range(20):  # as in mapping: each new keyframe is added, then queried
            descriptors = keyframe_descriptors()
            start = time.perf_counter()
            index.add(len(index), descriptors)
            adds.append((time.perf_counter() - start) * 1e3)
            start = time.perf_counter()
            index.query(descriptors, top_k=5, exclude={len(index) - 1})
            queries.append((time.perf_counter() - start) * 1e3)
        print(f'| {n} | {np.median(adds):.2f} | {np.median(queries):.2f} |')


if __name__ == '__main__':
    generator = np.random.default_rng(0)
    bench_isam2(generator)
    bench_retrieval(generator)

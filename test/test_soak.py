"""Long runs: thousands of synthetic frames through the pipeline (odometry only, full SLAM), the
rgbd_odometry node under a flood of ten minutes' worth of camera frames, and determinism (the
same input twice gives the identical trajectory).

Memory is the process's resident set, reported five times per run (every 1000 frames of the
5000; printed, `-s` shows it) and bounded where it must be: odometry with
`odometry.keep_keyframes` (what rgbd_odometry runs) and the node. The suite runs 1000 frames
of odometry and 500 of full SLAM (minutes); KINECT_SLAM_SOAK_FRAMES=5000 runs 5000 of each.
Durations are on this machine's two cores, shared, 2026-12-17.
"""
from __future__ import annotations

import dataclasses
import os
import threading
import time

import numpy as np
import pytest

from kinect_slam.config import Config
from kinect_slam.datasets.base import Sequence
from kinect_slam.datasets.synthetic import FRAME_RATE_HZ, START_STAMP, SyntheticSequence
from kinect_slam.pipeline import run
from kinect_slam.types import Trajectory

# the suite's default: odometry 1000 frames, full SLAM 500 (past its first revisit)
SOAK_FRAMES = int(os.environ.get('KINECT_SLAM_SOAK_FRAMES', '0')) or None
LAP_FRAMES = 250  # rendered once; the camera sweeps them forwards and back


def rss_bytes() -> int:
    with open('/proc/self/statm') as statm:
        return int(statm.read().split()[1]) * os.sysconf('SC_PAGE_SIZE')


class BackAndForth(Sequence):
    """`frames` frames of a 320x240 synthetic sweep whose first LAP_FRAMES poses the camera
    travels forwards, then back, and so on (a continuous motion, 30 Hz stamps throughout); the
    images are rendered once and shared, so memory growth is the pipeline's own."""

    def __init__(self, frames: int):
        super().__init__()
        lap = SyntheticSequence(num_frames=LAP_FRAMES, width=320, height=240)
        self.rendered = list(lap)
        self.intrinsics, self.name = lap.intrinsics, 'back-and-forth'
        period = 2 * (LAP_FRAMES - 1)
        self.lap_index = [k % period if k % period < LAP_FRAMES else period - k % period
                          for k in range(frames)]
        stamps = START_STAMP + np.arange(frames) / FRAME_RATE_HZ
        self.groundtruth = Trajectory(stamps, lap.groundtruth.poses[self.lap_index])

    def __len__(self) -> int:
        return self.limited(len(self.lap_index))

    def __iter__(self):
        for k in range(len(self)):
            yield dataclasses.replace(self.rendered[self.lap_index[k]],
                                      stamp=float(self.groundtruth.stamps[k]), index=k,
                                      _gray=None)


def soak(config: Config, frames: int, capsys) -> tuple[dict, list[tuple[int, float]]]:
    """Run `frames` frames; (metrics, [(frames, RSS MB)] five times, evenly spaced)."""
    sequence, sample_every = BackAndForth(frames), max(1, frames // 5)
    samples, count, start = [], [0], time.monotonic()

    def on_frame(_):
        count[0] += 1
        if count[0] % sample_every == 0:
            samples.append((count[0], rss_bytes() / 1e6))
    result = run(sequence, config, None, on_frame=on_frame)
    with capsys.disabled():
        print(f'\n{sequence.name}, {frames} frames 320x240, '
              f'{time.monotonic() - start:.0f} s: ' + ', '.join(
                  f'{frames} frames {mb:.0f} MB' for frames, mb in samples)
              + f'; keyframes {result.metrics["keyframes"]}, ATE '
                f'{result.metrics.get("ate_rmse_m", float("nan")):.3f} m')
    return result.metrics, samples


@pytest.mark.slow  # 1000 frames: 52-97 s (load 2-8); 5000: 8.5 min (load 7-10), 2026-12-17
def test_odometry_soak_in_bounded_memory(capsys):
    config = Config()
    config.set('loop_closure.enabled', False)
    config.set('mapping.enabled', False)
    config.set('odometry.keep_keyframes', 30)  # as rgbd_odometry runs
    frames = SOAK_FRAMES or 1000
    metrics, samples = soak(config, frames, capsys)
    assert metrics['frames'] == frames and metrics['lost_frames'] == 0
    assert metrics['keyframes'] > frames // 25  # it kept making keyframes and tracking
    assert metrics['ate_rmse_m'] < 0.15
    growth_mb = samples[-1][1] - samples[0][1]
    # a keyframe keeps ~1 MB of features and cloud at 320x240: frames // 25 of them
    # would be tens to hundreds of MB; what grows is the trajectory (bounded at 10 000
    # frames) and the keyframe poses
    assert growth_mb < 20, samples


@pytest.mark.slow  # 500 frames: 62 s (load 2-6); 5000: 15.5 min (load 7-10), 2026-12-17
def test_full_slam_soak(capsys):
    config = Config()
    config.set('mapping.keep_images', False)  # the images only serve cloud.ply and mesh.ply
    frames = SOAK_FRAMES or 500
    metrics, samples = soak(config, frames, capsys)
    assert metrics['frames'] == frames and metrics['lost_frames'] == 0
    assert metrics['loop_closures_accepted'] > 0
    assert metrics['ate_rmse_m'] < 0.05
    # every keyframe stays (features, cloud, map points): memory grows with them, reported
    # above; a sanity bound only
    assert samples[-1][1] - samples[0][1] < 2000, samples


# ---------------------------------------------------------------------------- determinism

def _trajectory(folder, config: Config) -> np.ndarray:
    from kinect_slam.datasets import open_sequence
    return run(open_sequence(folder), config, None, evaluate=False).slam.trajectory().poses


def test_the_same_input_twice_gives_the_identical_trajectory(teddy_folder):
    """Full SLAM (loop closure, mapping on worker threads) on real data, twice. Fails before
    issue 14: the runs differed by ~1e-16 m from the first GICP on (open3d's threads summed in
    a varying order)."""
    config = Config()
    config.set('data.max_frames', 10)
    assert np.array_equal(_trajectory(teddy_folder, config), _trajectory(teddy_folder, config))


def test_synthetic_input_twice_gives_the_identical_trajectory(small_synthetic_folder):
    """The same without the real data (this sequence was reproducible before issue 14 too)."""
    config = Config()
    config.set('data.max_frames', 12)
    first = _trajectory(small_synthetic_folder, config)
    assert np.array_equal(first, _trajectory(small_synthetic_folder, config))


# ---------------------------------------------------------------------------- the node

FLOOD_PAIRS = 18_000  # ten minutes of a 30 Hz camera
FLOOD_HZ = 200.0


@pytest.mark.slow  # 1.5 min (90 s of flood at 200 Hz)
def test_rgbd_odometry_under_ten_minutes_of_frames_keeps_a_bounded_queue_and_memory(capsys):
    """18 000 colour/depth/CameraInfo triples published as fast as DDS carries them (~200 Hz)
    at a node that tracks at 10-30 Hz: the queue never exceeds queue_size, drops are counted,
    odometry keeps coming in every tenth of the flood, and memory stops growing."""
    import ros_env
    ros_env.require_rclpy()
    import rclpy
    from nav_msgs.msg import Odometry
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import CameraInfo, Image
    from std_msgs.msg import Header

    from kinect_slam_ros import messages
    from kinect_slam_ros.rgbd_odometry import RgbdOdometryNode

    frames = list(SyntheticSequence(num_frames=8, width=320, height=240))
    topics = dict(rgb_topic='soak/rgb', depth_topic='soak/depth', info_topic='soak/info')
    context = rclpy.context.Context()
    rclpy.init(context=context)
    executor = SingleThreadedExecutor(context=context)
    node = RgbdOdometryNode(context=context, parameter_overrides=[
        Parameter(name, value=value) for name, value in topics.items()])
    ears = rclpy.create_node('soak_listener', context=context)
    received = []
    ears.create_subscription(Odometry, 'odom', lambda msg: received.append(time.monotonic()),
                             10)
    source = rclpy.create_node('soak_source', context=context)
    publishers = {name: source.create_publisher(CameraInfo if name == 'info_topic' else Image,
                                                topic, 5) for name, topic in topics.items()}
    # the same few messages, restamped: building them is not what is measured
    built = [(messages.camera_info_msg(Header(frame_id='cam'), f.intrinsics),
              messages.depth_image_msg(Header(frame_id='cam'), f.depth_m),
              messages.rgb_image_msg(Header(frame_id='cam'), f.rgb)) for f in frames]
    memory, progress = [], []

    def flood():
        start = time.monotonic()
        for k in range(FLOOD_PAIRS):
            stamp = messages.sec_to_stamp(1000.0 + k / 30.0)  # camera time: ten minutes
            for msg, name in zip(built[k % len(built)], ('info_topic', 'depth_topic',
                                                         'rgb_topic')):
                msg.header.stamp = stamp
                publishers[name].publish(msg)
            if k % (FLOOD_PAIRS // 10) == FLOOD_PAIRS // 10 - 1:
                memory.append(rss_bytes() / 1e6)
                progress.append(time.monotonic())
            delay = start + (k + 1) / FLOOD_HZ - time.monotonic()
            if delay > 0:
                time.sleep(delay)

    for each in (node, ears, source):
        executor.add_node(each)
    try:
        deadline = time.monotonic() + 10
        while any(p.get_subscription_count() == 0 for p in publishers.values()):
            executor.spin_once(timeout_sec=0.05)
            assert time.monotonic() < deadline, 'no subscription matched'
        started = time.monotonic()
        thread = threading.Thread(target=flood, daemon=True)
        thread.start()
        while thread.is_alive():
            executor.spin_once(timeout_sec=0.05)
        elapsed = time.monotonic() - started
        end = time.monotonic() + 2.0
        while time.monotonic() < end:  # the last pairs in the queue
            executor.spin_once(timeout_sec=0.05)
        stats = node.stats()
    finally:
        for each in (node, ears, source):
            executor.remove_node(each)
            each.destroy_node()
        executor.shutdown()
        rclpy.shutdown(context=context)
    with capsys.disabled():
        print(f'\nrgbd_odometry flood: {FLOOD_PAIRS} pairs in {elapsed:.0f} s '
              f'({FLOOD_PAIRS / elapsed:.0f} Hz), {stats}, RSS per tenth: '
              + ', '.join(f'{mb:.0f}' for mb in memory) + ' MB')
    assert stats['queue_high_water'] <= node.queue_size
    assert stats['dropped'] > 0 and stats['dropped'] + stats['processed'] <= stats['received']
    # best-effort (sensor-data) QoS may lose some at this rate; most arrive
    assert stats['received'] >= FLOOD_PAIRS / 2
    tenths = np.searchsorted(received, [started] + progress)
    assert np.all(np.diff(tenths) > 0), 'odometry stopped during a tenth of the flood'
    assert memory[-1] - memory[1] < 50, memory  # after warm-up, no growth

"""Message converters and BagSequence: synthetic bags in every format, then the real TUM bag."""
from __future__ import annotations

import csv
import dataclasses
import threading
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
from rosbags.rosbag1 import Reader as Reader1, Writer as Writer1
from rosbags.rosbag2 import StoragePlugin, Writer as Writer2
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from kinect_slam.config import Config
from kinect_slam.datasets import chunks, open_configured, open_sequence
from kinect_slam.datasets.bag import BagSequence
from kinect_slam.errors import DataError, FrameError
from kinect_slam.geometry import (exp_so3, invert, make_pose, quat_to_rotation, rotation_angle,
                                  rotation_to_quat)
from kinect_slam.io.messages import (camera_info_to_intrinsics, image_to_depth, image_to_rgb,
                                     stamp_to_sec)
from kinect_slam.io.trajectory import read_tum_trajectory, write_tum_trajectory
from kinect_slam.types import Intrinsics, Trajectory

RGB, DEPTH = '/camera/rgb/image_color', '/camera/depth/image'
RGB_INFO, DEPTH_INFO = '/camera/rgb/camera_info', '/camera/depth/camera_info'
WIDTH, HEIGHT = 64, 48
T0_NS = 1_341_841_873_273_798_000
FRAME_NS = 33_333_333
T_KINECT_OPTICAL = make_pose(quat_to_rotation([-0.5, 0.5, -0.5, 0.5]), [0.0, 0.0, 0.0])
INTRINSICS = Intrinsics(50.0, 51.0, 31.5, 23.5, WIDTH, HEIGHT)


# ---------------------------------------------------------------- synthetic bags

class Messages:
    """Builds ROS 1 or ROS 2 messages with rosbags' typestores."""

    def __init__(self, ros1: bool):
        self.ros1 = ros1
        self.store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_JAZZY)
        if ros1:  # ROS 1 bags carry tf/tfMessage, which the noetic store lacks
            self.store.register(get_types_from_msg('geometry_msgs/TransformStamped[] transforms',
                                                   'tf/msg/tfMessage'))
        self.tf_type = 'tf/msg/tfMessage' if ros1 else 'tf2_msgs/msg/TFMessage'
        self.types = self.store.types

    def frame(self, name: str) -> str:
        return '/' + name if self.ros1 else name

    def header(self, stamp_ns: int, frame_id: str):
        time = self.types['builtin_interfaces/msg/Time'](stamp_ns // 10**9, stamp_ns % 10**9)
        header = self.types['std_msgs/msg/Header']
        return header(0, time, frame_id) if self.ros1 else header(time, frame_id)

    def image(self, stamp_ns: int, array: np.ndarray, encoding: str, frame: str = 'optical'):
        height, width = array.shape[:2]
        data = np.frombuffer(array.tobytes(), dtype=np.uint8)
        return self.types['sensor_msgs/msg/Image'](
            self.header(stamp_ns, self.frame(frame)), height, width, encoding, 0,
            data.size // height, data)

    def camera_info(self, stamp_ns: int, intrinsics: Intrinsics, frame: str = 'optical'):
        i = intrinsics
        K = np.array([i.fx, 0, i.cx, 0, i.fy, i.cy, 0, 0, 1], dtype=float)
        P = np.array([i.fx, 0, i.cx, 0, 0, i.fy, i.cy, 0, 0, 0, 1, 0], dtype=float)
        d, k, r, p = ('D', 'K', 'R', 'P') if self.ros1 else ('d', 'k', 'r', 'p')
        roi = self.types['sensor_msgs/msg/RegionOfInterest'](0, 0, 0, 0, False)
        return self.types['sensor_msgs/msg/CameraInfo'](
            header=self.header(stamp_ns, self.frame(frame)), height=i.height, width=i.width,
            distortion_model='plumb_bob', binning_x=0, binning_y=0, roi=roi,
            **{d: np.pad(np.array(i.distortion, float), (0, 5 - len(i.distortion))), k: K,
               r: np.eye(3).ravel(), p: P})

    def tf(self, links):
        """links: [(stamp_ns, parent, child, T_parent_child)]."""
        t = self.types
        transforms = []
        for stamp_ns, parent, child, T in links:
            qx, qy, qz, qw = rotation_to_quat(T[:3, :3])
            transform = t['geometry_msgs/msg/Transform'](
                t['geometry_msgs/msg/Vector3'](*T[:3, 3]),
                t['geometry_msgs/msg/Quaternion'](qx, qy, qz, qw))
            transforms.append(t['geometry_msgs/msg/TransformStamped'](
                self.header(stamp_ns, self.frame(parent)), self.frame(child), transform))
        return t[self.tf_type](transforms)


def write_bag(path: Path, kind: str, messages: Messages, records,
              chunk_bytes: int | None = None) -> Path:
    """Write records [(topic, msgtype, record_ns, msg)] as `kind`:
    ros1, ros1-bz2, ros1-lz4, ros2-sqlite3 or ros2-mcap (ROS 1: a chunk ends past chunk_bytes).
    Returns the bag path."""
    if kind.startswith('ros1'):
        path = path.with_suffix('.bag')
        writer = Writer1(path)
        if chunk_bytes is not None:
            writer.chunk_threshold = chunk_bytes
        if kind != 'ros1':
            writer.set_compression(Writer1.CompressionFormat[kind.split('-')[1].upper()])
        serialize = messages.store.serialize_ros1
    else:
        plugin = StoragePlugin.MCAP if kind == 'ros2-mcap' else StoragePlugin.SQLITE3
        writer = Writer2(path, version=9, storage_plugin=plugin)
        serialize = messages.store.serialize_cdr
    with writer:
        connections = {}
        for topic, msgtype, record_ns, msg in sorted(records, key=lambda r: r[2]):
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, msgtype,
                                                           typestore=messages.store)
            writer.write(connections[topic], record_ns, serialize(msg, msgtype))
    return path


def world_kinect(m: int) -> np.ndarray:
    """Motion-capture pose of the m-th tf sample: a slow turn and drift."""
    return make_pose(exp_so3(np.array([0.01, 0.02, 0.3]) * m), [0.1 * m, -0.05 * m, 1.5])


def scene(messages: Messages, color_encoding='rgb8', depth_encoding='16UC1', frames=4,
          with_tf=True):
    """TUM-like records plus what BagSequence should read back from them."""
    rng = np.random.default_rng(7)
    records, expected = [], {'rgb': [], 'depth': [], 'stamps': [], 'depth_stamps': []}
    image, info = 'sensor_msgs/msg/Image', 'sensor_msgs/msg/CameraInfo'
    for k in range(frames):
        stamp = T0_NS + k * FRAME_NS
        depth_stamp = stamp + 4_000_000  # 4 ms after the colour image, as a Kinect does
        rgb = rng.integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8)
        millimetres = rng.integers(400, 5000, (HEIGHT, WIDTH)).astype(np.uint16)
        millimetres[0, :7] = 0
        color = rgb if color_encoding == 'rgb8' else rgb[:, :, ::-1]
        if depth_encoding == '16UC1':
            depth_data = millimetres
            depth_m = millimetres.astype(np.float32) / np.float32(1000)
        else:
            depth_m = millimetres.astype(np.float32) / np.float32(1000)
            depth_data = depth_m.copy()
            depth_data[0, :7] = [np.nan, np.nan, np.inf, -np.inf, -1.0, 0.0, np.nan]
        # the depth image is recorded first: pairs must not depend on bag order
        records += [(RGB, image, stamp + 2_000_000, messages.image(stamp, color, color_encoding)),
                    (DEPTH, image, stamp + 1_000_000,
                     messages.image(depth_stamp, depth_data, depth_encoding)),
                    (RGB_INFO, info, stamp + 2_000_000, messages.camera_info(stamp, INTRINSICS)),
                    (DEPTH_INFO, info, stamp + 1_000_000,  # same frame, wrong numbers
                     messages.camera_info(depth_stamp, Intrinsics(40, 40, 30, 20, WIDTH, HEIGHT)))]
        expected['rgb'].append(rgb)
        expected['depth'].append(depth_m)
        expected['stamps'].append(stamp_sec(stamp))
        expected['depth_stamps'].append(stamp_sec(depth_stamp))
    lonely_depth = T0_NS + frames * FRAME_NS + 500_000_000  # no colour image near it
    records.append((DEPTH, image, lonely_depth, messages.image(
        lonely_depth, np.ones((HEIGHT, WIDTH), np.uint16), '16UC1')))
    if with_tf:
        tf_stamps = [T0_NS + 10_000_000 + m * 10_000_000 for m in range(12)]
        for m, stamp in enumerate(tf_stamps):
            links = [(stamp, 'world', 'kinect', world_kinect(m))]
            if messages.ros1:  # TUM bags repeat the camera link in every /tf message
                links.append((stamp, 'kinect', 'optical', T_KINECT_OPTICAL))
            records.append(('/tf', messages.tf_type, stamp, messages.tf(links)))
        if not messages.ros1:  # ROS 2 style: the camera link once, on /tf_static
            records.append(('/tf_static', messages.tf_type, T0_NS, messages.tf(
                [(0, 'kinect', 'optical', T_KINECT_OPTICAL)])))
        expected['groundtruth'] = Trajectory(
            [stamp_sec(s) for s in tf_stamps],
            [world_kinect(m) @ T_KINECT_OPTICAL for m in range(len(tf_stamps))])
    return records, expected


def stamp_sec(stamp_ns: int) -> float:
    return stamp_ns // 10**9 + (stamp_ns % 10**9) * 1e-9


@pytest.mark.parametrize('kind, color_encoding, depth_encoding', [
    ('ros1', 'rgb8', '16UC1'),
    ('ros1-bz2', 'bgr8', '32FC1'),
    ('ros1-lz4', 'rgb8', '32FC1'),
    ('ros2-sqlite3', 'bgr8', '16UC1'),
    ('ros2-mcap', 'rgb8', '32FC1'),
])
def test_bag_round_trip(tmp_path, kind, color_encoding, depth_encoding):
    messages = Messages(ros1=kind.startswith('ros1'))
    records, expected = scene(messages, color_encoding, depth_encoding)
    path = write_bag(tmp_path / 'scene', kind, messages, records)

    sequence = BagSequence(path)
    assert (sequence.rgb_topic, sequence.depth_topic, sequence.info_topic) == (
        RGB, DEPTH, RGB_INFO)
    assert sequence.intrinsics == INTRINSICS
    assert len(sequence) == 4
    frames = list(sequence)
    assert sequence.skipped == []
    assert [f.index for f in frames] == [0, 1, 2, 3]
    for frame, rgb, depth_m, stamp, depth_stamp in zip(
            frames, expected['rgb'], expected['depth'], expected['stamps'],
            expected['depth_stamps']):
        np.testing.assert_array_equal(frame.rgb, rgb)
        assert frame.depth_m.dtype == np.float32
        np.testing.assert_array_equal(frame.depth_m, np.where(depth_m > 0, depth_m, 0))
        assert frame.stamp == pytest.approx(stamp, abs=1e-9)
        assert frame.depth_stamp == pytest.approx(depth_stamp, abs=1e-9)
        assert frame.source == f'{path.name}:{RGB}@{stamp:.6f}'
    if depth_encoding == '32FC1':  # NaN, inf, -inf, negative and 0 are all invalid
        assert np.all(frames[0].depth_m[0, :7] == 0)

    groundtruth = sequence.groundtruth
    np.testing.assert_allclose(groundtruth.stamps, expected['groundtruth'].stamps, atol=1e-9)
    np.testing.assert_allclose(groundtruth.poses, expected['groundtruth'].poses, atol=1e-9)


@pytest.mark.parametrize('kind', ['ros1-bz2', 'ros2-mcap'])
def test_camera_info_distortion_of_a_raw_camera(tmp_path, kind):
    """A bag's CameraInfo d reaches the keypoints only with data.camera_info_distortion (the
    CLI's `--set data.camera_info_distortion=true`)."""
    messages = Messages(ros1=kind.startswith('ros1'))
    records, _ = scene(messages, frames=2, with_tf=False)
    lens = (0.2, -0.5, 0.001, -0.002, 0.3)
    raw = dataclasses.replace(INTRINSICS, distortion=lens)
    records = [(topic, msgtype, ns, messages.camera_info(ns - 2_000_000, raw))
               if topic == RGB_INFO else (topic, msgtype, ns, msg)
               for topic, msgtype, ns, msg in records]
    path = write_bag(tmp_path / 'raw', kind, messages, records)
    assert BagSequence(path).intrinsics == INTRINSICS
    assert BagSequence(path, camera_info_distortion=True).intrinsics == raw
    assert open_sequence(path, camera_info_distortion=True).intrinsics.distortion == lens
    on = Config().apply_overrides(['data.camera_info_distortion=true', 'data.bag_cache_mb=0'])
    opened = open_configured(path, on.data)  # as the CLI, batch runs and rgbd_player open it
    assert opened.intrinsics.distortion == lens and opened._chunk_cache.max_bytes == 0


def _chunk_threads() -> list:
    return [t for t in threading.enumerate() if t.name.startswith('kinect_slam-bag-chunks')]


@pytest.mark.parametrize('kind', ['ros1-bz2', 'ros1-lz4', 'ros1', 'ros2-mcap'])
def test_compressed_chunks_are_decompressed_ahead(tmp_path, kind):
    """A compressed ROS 1 bag's chunks, one message each, go through ChunksAhead's pool in
    the reader's order (every chunk the pool's, none decompressed inline), reading back the
    exact frames; uncompressed and ROS 2 bags are read as rosbags reads them. No pool thread
    is left afterwards."""
    messages = Messages(ros1=kind.startswith('ros1'))
    records, expected = scene(messages, frames=6)
    path = write_bag(tmp_path / 'scene', kind, messages, records, chunk_bytes=1)
    taken = []
    original = chunks._Plan.take

    def take(plan, chunk, raw, decompress):
        with plan.lock:
            taken.append(chunk in plan.futures)
        return original(plan, chunk, raw, decompress)

    chunks._Plan.take = take
    try:
        sequence = BagSequence(path, chunk_cache_mb=0)  # playback decompresses again
        frames = list(sequence)
    finally:
        chunks._Plan.take = original
    assert [f.index for f in frames] == list(range(6))
    for frame, rgb, depth_m in zip(frames, expected['rgb'], expected['depth']):
        np.testing.assert_array_equal(frame.rgb, rgb)
        np.testing.assert_array_equal(frame.depth_m, np.where(depth_m > 0, depth_m, 0))
    if kind in ('ros1-bz2', 'ros1-lz4'):
        # the opening pass reads every message (images, infos, tf), iterating the 12 images
        assert len(taken) > 12 + 6 and all(taken)
    else:
        assert taken == []
    assert _chunk_threads() == []


def _count_decompressions(monkeypatch) -> list:
    """Chunks decompressed from here on, on the pool or inline."""
    done = []
    pooled, original = chunks._Plan._decompress, chunks._Plan.take

    def on_pool(plan, chunk):
        done.append(chunk)
        return pooled(plan, chunk)

    def take(plan, chunk, raw, decompress):
        def inline(data):
            done.append(chunk)
            return decompress(data)
        return original(plan, chunk, raw, inline)

    monkeypatch.setattr(chunks._Plan, '_decompress', on_pool)
    monkeypatch.setattr(chunks._Plan, 'take', take)
    return done


def test_playback_takes_the_opening_pass_chunks(tmp_path, monkeypatch):
    """bz2 is paid once: the chunks the opening pass decompressed serve the first playback,
    within the cache's budget; the bag changed since opening is read afresh."""
    messages = Messages(ros1=True)
    records, expected = scene(messages, frames=6)
    path = write_bag(tmp_path / 'scene', 'ros1-bz2', messages, records, chunk_bytes=1)
    with Reader1(path) as reader:
        image_chunks = {entry.chunk_pos for c in reader.connections if c.topic in (RGB, DEPTH)
                        for entry in reader.indexes[c.id]}
    done = _count_decompressions(monkeypatch)
    sequence = BagSequence(path)
    assert set(done) >= image_chunks  # the opening pass decompressed each once
    done.clear()
    frames = list(sequence)
    assert done == [] and len(frames) == 6
    for frame, rgb, depth_m in zip(frames, expected['rgb'], expected['depth']):
        np.testing.assert_array_equal(frame.rgb, rgb)
        np.testing.assert_array_equal(frame.depth_m, np.where(depth_m > 0, depth_m, 0))
    assert sequence._chunk_cache.bytes == 0  # given out once, the rest dropped
    again = list(sequence)
    assert sorted(done) == sorted(image_chunks)
    assert all(np.array_equal(a.rgb, b.rgb) for a, b in zip(frames, again))
    # a budget of about two chunks: the first ones only
    budget = 2.5 * max(len(frame.rgb.tobytes()) + len(frame.depth_m.tobytes())
                       for frame in frames) / 2**20
    small = BagSequence(path, chunk_cache_mb=budget)
    done.clear()
    assert len(list(small)) == 6 and 0 < len(done) < len(image_chunks)
    # the file rewritten after opening (same size, newer mtime): nothing is taken from before
    changed = BagSequence(path)
    path.write_bytes(path.read_bytes())
    done.clear()
    assert len(list(changed)) == 6 and sorted(done) == sorted(image_chunks)


def _damage_chunk_of(path: Path, topic: str, message: int) -> None:
    """Overwrite 64 bytes of the compressed data of the chunk holding a topic's n-th message."""
    with Reader1(path) as reader:
        connection = next(c for c in reader.connections if c.topic == topic)
        chunk = reader.chunks[reader.indexes[connection.id][message].chunk_pos]
    data = bytearray(path.read_bytes())
    data[chunk.datapos + 10:chunk.datapos + 74] = bytes(64)
    path.write_bytes(bytes(data))


@pytest.mark.parametrize('when', ['before opening', 'while playing'])
def test_a_damaged_compressed_chunk_costs_only_its_frames(tmp_path, caplog, when):
    """A bz2 chunk that no longer decompresses (one colour image in it): that frame is skipped
    and counted with the chunk named, every other frame is read exactly, and the pool ends.
    Before, the first damaged chunk ended the reading of the whole bag."""
    messages = Messages(ros1=True)
    records, expected = scene(messages, frames=6)
    path = write_bag(tmp_path / 'scene', 'ros1-bz2', messages, records, chunk_bytes=1)
    if when == 'before opening':
        _damage_chunk_of(path, RGB, 2)
    sequence = BagSequence(path)
    if when == 'while playing':
        _damage_chunk_of(path, RGB, 2)
    frames = list(sequence)
    assert [f.index for f in frames] == [0, 1, 3, 4, 5] if when == 'while playing' \
        else [f.stamp for f in frames] == pytest.approx([expected['stamps'][k]
                                                         for k in (0, 1, 3, 4, 5)])
    for frame in frames:
        k = expected['stamps'].index(min(expected['stamps'], key=lambda t: abs(t - frame.stamp)))
        np.testing.assert_array_equal(frame.rgb, expected['rgb'][k])
    assert len(sequence.skipped) == 1 and 'is damaged' in sequence.skipped[0] \
        and 'chunk at byte' in sequence.skipped[0], sequence.skipped
    assert any('1 message(s) in it skipped' in r.getMessage() for r in caplog.records)
    assert _chunk_threads() == []


def test_a_frame_in_damaged_chunks_is_one_skip_in_its_place(tmp_path, caplog):
    """Both messages of frame 2 in chunks that no longer decompress, found by the opening pass:
    one skipped frame (not one per message), with its place and stamp among the frames (its
    header stamp estimated from the record time) for frames.csv, and each chunk's warning
    once, though both passes read it."""
    messages = Messages(ros1=True)
    records, expected = scene(messages, frames=6)
    path = write_bag(tmp_path / 'scene', 'ros1-bz2', messages, records, chunk_bytes=1)
    _damage_chunk_of(path, RGB, 2)
    _damage_chunk_of(path, DEPTH, 2)
    sequence = BagSequence(path)
    assert len(sequence) == 6 and sequence.skipped == []
    frames = list(sequence)
    assert [f.index for f in frames] == [0, 1, 3, 4, 5]
    assert len(sequence.skipped) == 1 and 'is damaged' in sequence.skipped[0]
    [(index, stamp, _)] = sequence.skipped_frames
    assert index == 2 and stamp == pytest.approx(expected['stamps'][2], abs=1e-6)
    warnings = [r.getMessage() for r in caplog.records if 'in it skipped' in r.getMessage()]
    assert len(warnings) == 2, warnings  # the two chunks, each once


def _index_pos(whole: bytes) -> tuple[int, int]:
    """Where the bag header's index_pos field is, and its value."""
    at = whole.index(b'index_pos=') + len(b'index_pos=')
    return at, int.from_bytes(whole[at:at + 8], 'little')


def _without_index(whole: bytes) -> bytes:
    """The bag as a killed `rosbag record` leaves it: its chunks, no index, index_pos 0."""
    at, index_pos = _index_pos(whole)
    return whole[:at] + bytes(8) + whole[at + 8:index_pos]


@pytest.mark.parametrize('kind', ['ros1', 'ros1-bz2', 'ros1-lz4'])
def test_a_bag_without_its_index_is_read_by_a_scan_of_its_chunks(tmp_path, caplog, kind,
                                                                monkeypatch):
    """A killed recording (index_pos 0) and a copy cut short (index_pos past the end): before,
    rosbags refused both and nothing was read. Now every chunk that is there in full is: the
    same frames, stamps, camera and tf ground truth as the whole bag's, one warning saying what
    was lost; the scan (every chunk decompressed) is done once for both passes over the file."""
    from kinect_slam.datasets import ros1_scan
    messages = Messages(ros1=True)
    records, expected = scene(messages, frames=6)
    whole = write_bag(tmp_path / 'whole', kind, messages, records, chunk_bytes=1)
    reference = BagSequence(whole)
    frames = list(reference)
    scans = []
    original = ros1_scan.UnindexedReader._scan
    monkeypatch.setattr(ros1_scan.UnindexedReader, '_scan',
                        lambda reader, size: (scans.append(size), original(reader, size))[1])
    killed = tmp_path / 'killed.bag'
    killed.write_bytes(_without_index(whole.read_bytes()))
    sequence = BagSequence(killed)
    read = list(sequence)
    assert len(scans) == 1  # the opening pass's scan, kept for playback
    assert [f.stamp for f in read] == [f.stamp for f in frames] == expected['stamps']
    for got, want in zip(read, frames):
        np.testing.assert_array_equal(got.rgb, want.rgb)
        np.testing.assert_array_equal(got.depth_m, want.depth_m)
    assert sequence.intrinsics == reference.intrinsics
    np.testing.assert_array_equal(sequence.groundtruth.poses, reference.groundtruth.poses)
    said = [r.getMessage() for r in caplog.records if 'read by a scan' in r.getMessage()]
    assert len(said) == 1 and 'it has no index (its recording did not end cleanly)' in said[0] \
        and '(none lost)' in said[0], said
    # cut inside the last colour image's chunk: the frames before it
    data = whole.read_bytes()
    with Reader1(whole) as reader:
        connection = next(c for c in reader.connections if c.topic == RGB)
        last = reader.chunks[reader.indexes[connection.id][-1].chunk_pos]
    cut = tmp_path / 'cut.bag'
    cut.write_bytes(data[:last.datapos + last.datasize // 2])
    caplog.clear()
    assert [f.stamp for f in BagSequence(cut)] == expected['stamps'][:5]
    said = [r.getMessage() for r in caplog.records if 'read by a scan' in r.getMessage()]
    assert len(said) == 1 and 'it is cut short: its index starts at byte' in said[0] \
        and '1 lost, its last' in said[0], said


def _scanned_frames(path: Path, expected: dict, caplog) -> tuple[list, list[str]]:
    caplog.clear()
    frames = list(BagSequence(path))
    for frame in frames:
        k = expected['stamps'].index(frame.stamp)
        np.testing.assert_array_equal(frame.rgb, expected['rgb'][k])
    return frames, [r.getMessage() for r in caplog.records if 'read by a scan' in r.getMessage()]


def test_what_a_scan_of_a_bag_without_its_index_gets_past(tmp_path, caplog):
    """A review's cases: a killed recording's tail of zeros (a power loss) ended the scan with
    an error, a copy cut inside the index section was refused, and the messages of a
    connection named only by the index were dropped."""
    messages = Messages(ros1=True)
    records, expected = scene(messages, frames=6)
    whole = write_bag(tmp_path / 'whole', 'ros1-bz2', messages, records, chunk_bytes=1)
    data = whole.read_bytes()
    _, index_pos = _index_pos(data)
    zeros = tmp_path / 'zeros.bag'
    zeros.write_bytes(_without_index(data) + bytes(65536))
    frames, said = _scanned_frames(zeros, expected, caplog)
    assert len(frames) == 6 and len(said) == 1 and 'its last 65536 bytes unread' in said[0]
    in_index = tmp_path / 'in_index.bag'  # cut inside the index: its connections are there
    in_index.write_bytes(data[:index_pos + 300])
    frames, said = _scanned_frames(in_index, expected, caplog)
    assert len(frames) == 6 and len(said) == 1 \
        and f'its index at byte {index_pos} cannot be read' in said[0], said
    # the colour topic's first chunk lost: the index section still names the connection ...
    _damage_chunk_of(whole, RGB, 0)
    data = whole.read_bytes()
    named = tmp_path / 'named.bag'
    at, _ = _index_pos(data)
    named.write_bytes(data[:at] + bytes(8) + data[at + 8:])
    frames, said = _scanned_frames(named, expected, caplog)
    assert [f.stamp for f in frames] == expected['stamps'][1:] and '1 lost' in said[0], said
    # ... a killed recording has no index section: the topic's other messages are counted
    killed = tmp_path / 'killed.bag'
    killed.write_bytes(_without_index(data))
    caplog.clear()
    with pytest.raises(DataError, match='colour'):
        BagSequence(killed)
    said = [r.getMessage() for r in caplog.records if 'read by a scan' in r.getMessage()]
    assert '1 lost, 5 messages of connections whose record was in those' in said[0], said


def test_a_scanned_bag_damaged_after_opening_keeps_its_frames_in_place(tmp_path):
    """Playback uses the opening pass's scan: a chunk that stops decompressing meanwhile is a
    skipped frame in its place (a review found each later frame given the next one's colour
    image when playback scanned the changed file again)."""
    messages = Messages(ros1=True)
    records, expected = scene(messages, frames=6)
    whole = write_bag(tmp_path / 'whole', 'ros1-bz2', messages, records, chunk_bytes=1)
    killed = tmp_path / 'killed.bag'
    killed.write_bytes(_without_index(whole.read_bytes()))
    sequence = BagSequence(killed)
    _damage_chunk_of(whole, RGB, 2)  # the same bytes as killed.bag's chunk
    killed.write_bytes(_without_index(whole.read_bytes()))
    frames = list(sequence)
    assert [f.index for f in frames] == [0, 1, 3, 4, 5]
    for frame in frames:
        np.testing.assert_array_equal(frame.rgb, expected['rgb'][frame.index])
    assert [index for index, _, _ in sequence.skipped_frames] == [2]


def test_a_bag_cut_before_its_first_chunk_is_one_line(tmp_path):
    messages = Messages(ros1=True)
    records, _ = scene(messages)
    whole = write_bag(tmp_path / 'whole', 'ros1-bz2', messages, records).read_bytes()
    cut = tmp_path / 'cut.bag'
    cut.write_bytes(whole[:5000])
    with pytest.raises(DataError, match=r'cut\.bag: cannot read the bag: it is cut short: its '
                       r'index starts at byte \d+, past its end \(5000 bytes\), and no chunk '
                       r'of it could be read; `rosbag reindex`'):
        BagSequence(cut)


def test_unreadable_frame_is_skipped(tmp_path):
    messages = Messages(ros1=True)
    records, expected = scene(messages, with_tf=False)
    broken = records[4][3]  # the second colour image loses its last row
    broken.data = broken.data[:-WIDTH * 3]
    path = write_bag(tmp_path / 'broken', 'ros1', messages, records)
    sequence = BagSequence(path)
    assert len(sequence) == 4
    frames = list(sequence)
    assert [f.index for f in frames] == [0, 2, 3]
    assert len(sequence.skipped) == 1
    assert RGB in sequence.skipped[0] and 'height*step' in sequence.skipped[0]
    np.testing.assert_array_equal(frames[1].rgb, expected['rgb'][2])
    # its row in frames.csv: the pair's index and colour stamp, with the message
    (index, stamp, message), = sequence.skipped_frames
    assert (index, message) == (1, sequence.skipped[0])
    assert frames[0].stamp < stamp < frames[1].stamp


def test_ambiguous_colour_topics_need_a_choice(tmp_path):
    messages = Messages(ros1=False)
    records, expected = scene(messages, with_tf=False)
    records.append(('/camera/ir/image', 'sensor_msgs/msg/Image', T0_NS, messages.image(
        T0_NS, np.zeros((HEIGHT, WIDTH), np.uint8), 'mono8', frame='ir')))
    path = write_bag(tmp_path / 'two_cameras', 'ros2-sqlite3', messages, records)
    with pytest.raises(DataError, match='--rgb-topic') as error:
        BagSequence(path)
    assert RGB in str(error.value) and '/camera/ir/image' in str(error.value)

    sequence = BagSequence(path, rgb_topic=RGB)
    assert sequence.info_topic == RGB_INFO  # both infos share the frame: namespace decides
    np.testing.assert_array_equal(next(iter(sequence)).rgb, expected['rgb'][0])


def test_explicit_topic_not_in_bag(tmp_path):
    messages = Messages(ros1=True)
    path = write_bag(tmp_path / 'scene', 'ros1', messages, scene(messages, with_tf=False)[0])
    with pytest.raises(DataError, match='/camera/nope') as error:
        BagSequence(path, depth_topic='/camera/nope')
    assert '--depth-topic' in str(error.value) and RGB in str(error.value)


def compressed_scene(messages: Messages, colour_format: str, damaged_first: bool = False):
    """scene()'s records with the images as image_transport records them: colour on
    <topic>/compressed (PNG or JPEG of bgr8), depth on <topic>/compressedDepth (the 12-byte
    header, then a 16-bit PNG of millimetres). damaged_first: the first colour message's bytes
    are cut short."""
    import struct
    records, expected = scene(messages)
    compressed_type = 'sensor_msgs/msg/CompressedImage'
    make = messages.types[compressed_type]
    out, first = [], True
    for topic, msgtype, record_ns, msg in records:
        if msgtype != 'sensor_msgs/msg/Image':
            out.append((topic, msgtype, record_ns, msg))
            continue
        pixels = np.frombuffer(msg.data, np.uint8)
        if topic == RGB:
            bgr = cv2.cvtColor(pixels.reshape(HEIGHT, WIDTH, 3), cv2.COLOR_RGB2BGR)
            data = cv2.imencode('.png' if colour_format == 'png' else '.jpg', bgr)[1].tobytes()
            if damaged_first and first:
                data, first = data[:40], False
            out.append((RGB + '/compressed', compressed_type, record_ns,
                        make(msg.header, f'rgb8; {colour_format} compressed bgr8',
                             np.frombuffer(data, np.uint8))))
        else:
            millimetres = pixels.view(np.uint16).reshape(msg.height, msg.width)
            data = (struct.pack('<iff', 0, 0.0, 0.0)
                    + cv2.imencode('.png', millimetres)[1].tobytes())
            out.append((DEPTH + '/compressedDepth', compressed_type, record_ns,
                        make(msg.header, '16UC1; compressedDepth png',
                             np.frombuffer(data, np.uint8))))
    return out, expected


@pytest.mark.parametrize('kind, colour_format', [('ros2-mcap', 'png'), ('ros1-bz2', 'jpeg')])
def test_a_bag_of_compressed_and_compressed_depth_topics(tmp_path, kind, colour_format):
    """Bags recorded with image_transport hold sensor_msgs/CompressedImage: colour (PNG, or
    JPEG as OpenCV decodes it) and compressedDepth (millimetres exact) read as raw images are,
    their topics and size found from the first message. Before, 'no sensor_msgs/msg/Image
    topic'."""
    messages = Messages(ros1=kind.startswith('ros1'))
    records, expected = compressed_scene(messages, colour_format)
    sequence = BagSequence(write_bag(tmp_path / 'compressed', kind, messages, records))
    assert (sequence.rgb_topic, sequence.depth_topic) == (RGB + '/compressed',
                                                          DEPTH + '/compressedDepth')
    assert sequence.intrinsics == INTRINSICS and sequence.info_topic == RGB_INFO
    frames = list(sequence)
    assert len(frames) == 4 and sequence.skipped == []
    for frame, rgb, depth_m, stamp in zip(frames, expected['rgb'], expected['depth'],
                                          expected['stamps']):
        if colour_format == 'jpeg':  # what OpenCV decodes of the same JPEG, in RGB order
            jpeg = cv2.imencode('.jpg', cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))[1]
            rgb = cv2.cvtColor(cv2.imdecode(jpeg, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        np.testing.assert_array_equal(frame.rgb, rgb)
        np.testing.assert_array_equal(frame.depth_m, depth_m)
        assert frame.stamp == pytest.approx(stamp, abs=1e-9)


def test_frames_csv_has_the_skipped_pairs_in_frame_order(tmp_path):
    """Pairs 3 and 5 unreadable, and pair 3's depth recorded after pair 6's colour: the reader
    skips pair 5 first (both its messages came), yet frames.csv rows go 0-7 in order."""
    from kinect_slam.pipeline import run
    messages = Messages(ros1=True)
    records, _ = scene(messages, frames=8, with_tf=False)
    for pair in (3, 5):  # each pair's records: colour, depth and their CameraInfos
        records[4 * pair][3].data = records[4 * pair][3].data[:-WIDTH * 3]
    topic, msgtype, record_ns, msg = records[4 * 3 + 1]
    records[4 * 3 + 1] = (topic, msgtype, record_ns + 4 * FRAME_NS, msg)
    sequence = BagSequence(write_bag(tmp_path / 'late', 'ros1', messages, records))
    run(sequence, Config().apply_overrides(['mapping.enabled=false']), tmp_path / 'run',
        evaluate=False)
    assert [index for index, _, _ in sequence.skipped_frames] == [5, 3]
    with open(tmp_path / 'run' / 'frames.csv') as handle:
        rows = list(csv.DictReader(handle))
    assert [int(row['frame']) for row in rows] == list(range(8))
    assert [row['frame'] for row in rows if row['status'] == 'skipped'] == ['3', '5']


def test_an_undecodable_first_compressed_message_is_a_skipped_frame(tmp_path):
    messages = Messages(ros1=False)
    records, expected = compressed_scene(messages, 'png', damaged_first=True)
    sequence = BagSequence(write_bag(tmp_path / 'damaged', 'ros2-mcap', messages, records))
    frames = list(sequence)
    assert (sequence.intrinsics.width, sequence.intrinsics.height) == (WIDTH, HEIGHT)
    assert len(frames) == 3 and len(sequence.skipped) == 1
    # the frame is skipped in play, with its place among the frames (a frames.csv row)
    assert [index for index, _, _ in sequence.skipped_frames] == [0]
    assert f'{RGB}/compressed: cannot decode the compressed' in sequence.skipped[0]
    np.testing.assert_array_equal(frames[0].rgb, expected['rgb'][1])


def test_bag_without_images(tmp_path):
    messages = Messages(ros1=True)
    records = [('/tf', messages.tf_type, T0_NS,
                messages.tf([(T0_NS, 'world', 'kinect', np.eye(4))]))]
    path = write_bag(tmp_path / 'only_tf', 'ros1', messages, records)
    with pytest.raises(DataError, match='only_tf.bag.*no sensor_msgs/msg/Image or '
                                        'sensor_msgs/msg/CompressedImage topic'):
        BagSequence(path)


def test_groundtruth_file_beside_the_bag(tmp_path):
    messages = Messages(ros1=True)
    path = write_bag(tmp_path / 'scene', 'ros1', messages, scene(messages, with_tf=False)[0])
    assert BagSequence(path).groundtruth is None
    truth = Trajectory([1.0, 2.0], [np.eye(4), world_kinect(3)])
    write_tum_trajectory(tmp_path / 'groundtruth.txt', truth)
    groundtruth = BagSequence(path).groundtruth
    np.testing.assert_allclose(groundtruth.poses, truth.poses, atol=1e-8)


def test_overrides(tmp_path):
    messages = Messages(ros1=False)
    records, expected = scene(messages, with_tf=False)
    path = write_bag(tmp_path / 'scene', 'ros2-mcap', messages, records)
    override = Intrinsics(60.0, 60.0, 32.0, 24.0)  # 640x480 as parsed from the CLI
    sequence = BagSequence(path, depth_scale=5000, intrinsics=override)
    assert sequence.intrinsics == override.with_size(WIDTH, HEIGHT)
    millimetres = np.round(expected['depth'][0] * 1000)
    np.testing.assert_allclose(next(iter(sequence)).depth_m, millimetres / 5000, rtol=1e-6)
    with pytest.raises(DataError, match='--depth-scale'):
        BagSequence(path, depth_scale=0)


# ---------------------------------------------------------------- converters

def image_msg(array: np.ndarray, encoding: str, pad: int = 0, bigendian: bool = False):
    """An rclpy-like Image: plain fields only, rows padded with `pad` bytes."""
    height, width = array.shape[:2]
    if bigendian:
        array = array.astype(array.dtype.newbyteorder('>'))
    rows = array.reshape(height, -1).view(np.uint8).reshape(height, -1)
    rows = np.hstack([rows, np.full((height, pad), 0xAB, np.uint8)])
    return SimpleNamespace(height=height, width=width, encoding=encoding,
                           is_bigendian=int(bigendian), step=rows.shape[1],
                           data=rows.tobytes())


def test_rgb_encodings():
    rgb = np.random.default_rng(1).integers(0, 256, (5, 7, 3), dtype=np.uint8)
    msg = image_msg(rgb, 'rgb8')
    out = image_to_rgb(msg, RGB)
    np.testing.assert_array_equal(out, rgb)
    assert np.shares_memory(out, np.frombuffer(msg.data, np.uint8))  # zero-copy view
    np.testing.assert_array_equal(image_to_rgb(image_msg(rgb[:, :, ::-1], 'bgr8'), RGB), rgb)
    np.testing.assert_array_equal(image_to_rgb(image_msg(rgb, 'rgb8', pad=3), RGB), rgb)
    alpha = np.full((5, 7, 1), 9, np.uint8)
    np.testing.assert_array_equal(
        image_to_rgb(image_msg(np.concatenate([rgb, alpha], 2), 'rgba8'), RGB), rgb)
    np.testing.assert_array_equal(
        image_to_rgb(image_msg(np.concatenate([rgb[:, :, ::-1], alpha], 2), 'bgra8', pad=2),
                     RGB), rgb)
    gray = rgb[:, :, 0].copy()
    np.testing.assert_array_equal(image_to_rgb(image_msg(gray, 'mono8', pad=1), RGB),
                                  np.dstack([gray] * 3))


def test_depth_encodings():
    millimetres = np.array([[0, 1, 1000], [65535, 4321, 7]], np.uint16)
    expected = millimetres.astype(np.float32) / np.float32(1000)
    for pad, bigendian in ((0, False), (4, False), (0, True), (6, True)):
        np.testing.assert_array_equal(
            image_to_depth(image_msg(millimetres, '16UC1', pad, bigendian), DEPTH), expected)
    np.testing.assert_array_equal(
        image_to_depth(image_msg(millimetres, '16UC1'), DEPTH, depth_scale_16u=5000),
        millimetres.astype(np.float32) / np.float32(5000))
    metres = np.array([[np.nan, 1.5, np.inf], [-np.inf, -0.2, 0.25]], np.float32)
    valid = np.array([[0, 1.5, 0], [0, 0, 0.25]], np.float32)
    for pad, bigendian in ((0, False), (2, True)):
        np.testing.assert_array_equal(
            image_to_depth(image_msg(metres, '32FC1', pad, bigendian), DEPTH), valid)


def test_converter_errors_name_topic_and_field():
    with pytest.raises(FrameError, match="^/camera/depth/image: unsupported encoding 'yuv422'"):
        image_to_depth(image_msg(np.zeros((2, 2, 2), np.uint8), 'yuv422'), DEPTH)
    with pytest.raises(FrameError, match="^/camera/rgb/image_color: unsupported encoding '16UC1'"):
        image_to_rgb(image_msg(np.zeros((2, 2), np.uint16), '16UC1'), RGB)
    msg = image_msg(np.zeros((4, 3, 3), np.uint8), 'rgb8')
    msg.data = msg.data[:-1]
    with pytest.raises(FrameError, match=r'^/camera/rgb/image_color: data has 35 bytes but '
                                         r'height\*step = 4\*9 = 36'):
        image_to_rgb(msg, RGB)
    msg = image_msg(np.zeros((4, 3), np.uint16), '16UC1')
    msg.step = 4
    with pytest.raises(FrameError, match='^/camera/depth/image: step 4 is shorter'):
        image_to_depth(msg, DEPTH)


def test_camera_info_and_stamps():
    K = [535.4, 0, 320.1, 0, 539.2, 247.6, 0, 0, 1]
    ros2 = SimpleNamespace(k=K, d=[0.0] * 5, width=640, height=480)
    ros1 = SimpleNamespace(K=K, D=[], width=640, height=480)
    expected = Intrinsics(535.4, 539.2, 320.1, 247.6, 640, 480)
    assert camera_info_to_intrinsics(ros2, RGB_INFO) == expected
    assert camera_info_to_intrinsics(ros1, RGB_INFO) == expected
    uncalibrated = SimpleNamespace(k=[0.0] * 9, d=[], width=640, height=480)
    with pytest.raises(DataError, match=f'^{RGB_INFO}: focal lengths must be positive'):
        camera_info_to_intrinsics(uncalibrated, RGB_INFO)
    # a raw camera's distortion: ignored (with a warning) unless asked for
    fr1 = (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)
    raw = SimpleNamespace(k=K, d=list(fr1), width=640, height=480, distortion_model='plumb_bob')
    assert camera_info_to_intrinsics(raw, RGB_INFO) == expected
    assert camera_info_to_intrinsics(raw, RGB_INFO, distortion=True).distortion == fr1
    rational = SimpleNamespace(k=K, d=[0.1] * 8, width=640, height=480,
                               distortion_model='rational_polynomial')
    assert camera_info_to_intrinsics(rational, RGB_INFO, distortion=True) == expected
    with pytest.raises(DataError, match=f'^{RGB_INFO}: CameraInfo d must be numbers'):
        camera_info_to_intrinsics(SimpleNamespace(k=K, d=['x'], width=640, height=480),
                                  RGB_INFO)
    broken = SimpleNamespace(k=K, d=[0.1, float('nan'), 0, 0, 0], width=640, height=480)
    with pytest.raises(DataError, match=f'^{RGB_INFO}: distortion must be 4 or 5 finite'):
        camera_info_to_intrinsics(broken, RGB_INFO, distortion=True)
    assert stamp_to_sec(SimpleNamespace(sec=12, nanosec=500_000_000)) == 12.5
    assert stamp_to_sec(SimpleNamespace(secs=12, nsecs=250_000_000)) == 12.25


# ---------------------------------------------------------------- the real TUM bag

DATA = Path(__file__).parents[1].parent / 'shared' / 'data'
TUM_BAG = DATA / 'rgbd_dataset_freiburg3_teddy_0-39.bag'
TUM_FOLDER = DATA / 'rgbd_dataset_freiburg3_teddy_0-149'


def read_list(path: Path) -> list[tuple[float, str]]:
    rows = [line.split() for line in path.read_text().splitlines() if not line.startswith('#')]
    return [(float(stamp), name) for stamp, name in rows]


@pytest.fixture(scope='module')
def tum_bag():
    """The sequence, every frame's stamps, and frames 0, 17 and 39 (one pass over the bag)."""
    if not TUM_BAG.is_file():
        pytest.skip(f'{TUM_BAG} not available')
    sequence = BagSequence(TUM_BAG)
    stamps, kept = [], {}
    for frame in sequence:
        stamps.append((frame.stamp, frame.depth_stamp))
        if frame.index in (0, 17, 39):
            kept[frame.index] = frame
    return sequence, stamps, kept


def test_tum_bag_layout(tum_bag):
    sequence, stamps, _ = tum_bag
    assert (sequence.rgb_topic, sequence.depth_topic, sequence.info_topic) == (
        RGB, DEPTH, RGB_INFO)
    assert sequence.intrinsics == Intrinsics(535.4, 539.2, 320.1, 247.6, 640, 480)
    assert len(sequence) == len(stamps) == 40 and sequence.skipped == []
    rgb_list, depth_list = read_list(TUM_FOLDER / 'rgb.txt'), read_list(TUM_FOLDER / 'depth.txt')
    np.testing.assert_allclose([s for s, _ in stamps], [s for s, _ in rgb_list[:40]], atol=1e-6)
    np.testing.assert_allclose([d for _, d in stamps], [s for s, _ in depth_list[:40]], atol=1e-6)


def test_tum_bag_pixels_match_the_folder(tum_bag):
    _, _, frames = tum_bag
    rgb_names = dict(read_list(TUM_FOLDER / 'rgb.txt'))
    depth_names = dict(read_list(TUM_FOLDER / 'depth.txt'))
    for frame in frames.values():
        name = min(rgb_names, key=lambda s: abs(s - frame.stamp))
        bgr = cv2.imread(str(TUM_FOLDER / rgb_names[name]), cv2.IMREAD_COLOR)
        np.testing.assert_array_equal(frame.rgb, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
        name = min(depth_names, key=lambda s: abs(s - frame.depth_stamp))
        png = cv2.imread(str(TUM_FOLDER / depth_names[name]), cv2.IMREAD_UNCHANGED)
        # the bag's 32FC1 is the PNG / 5000 correctly rounded to float32, bit for bit
        np.testing.assert_array_equal(frame.depth_m, png.astype(np.float32) / np.float32(5000))


def test_tum_bag_groundtruth_matches_the_folder(tum_bag):
    sequence, _, _ = tum_bag
    from_tf = sequence.groundtruth
    assert len(from_tf) == 122
    from_file = read_tum_trajectory(TUM_FOLDER / 'groundtruth.txt')
    inside = (from_file.stamps >= from_tf.stamps[0]) & (from_file.stamps <= from_tf.stamps[-1])
    assert np.count_nonzero(inside) == 122
    for stamp, T_world_cam in zip(from_file.stamps[inside], from_file.poses[inside]):
        k = np.argmin(np.abs(from_tf.stamps - stamp))
        assert abs(from_tf.stamps[k] - stamp) < 1e-6
        error = invert(T_world_cam) @ from_tf.poses[k]
        # measured: 0 m and 2e-6 degrees (the file rounds quaternions to 4 decimals)
        assert np.linalg.norm(error[:3, 3]) < 1e-6
        assert np.degrees(rotation_angle(error[:3, :3])) < 1e-3

"""ROS bags (ROS 1 .bag incl. bz2/lz4 chunks, ROS 2 sqlite3 and mcap) read through rosbags.

Opening a bag makes one light pass over its image, CameraInfo and tf messages to learn topics,
header stamps, intrinsics and ground truth; iterating streams the image messages once more and
yields one RgbdFrame per associated colour/depth pair, holding only the few messages whose
partner has not arrived yet.
"""
from __future__ import annotations

import contextlib
import functools
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.rosbag1 import ReaderError as Rosbag1Error
from rosbags.rosbag2 import ReaderError as Rosbag2Error
from rosbags.typesys import Stores, get_typestore

from kinect_slam.datasets.base import Sequence
from kinect_slam.datasets.chunks import ChunkCache, ChunksAhead
from kinect_slam.errors import DataError, FrameError
from kinect_slam.geometry import make_pose, quat_to_rotation
from kinect_slam.io.association import associate
from kinect_slam.io.messages import (camera_info_to_intrinsics, compressed_depth_to_metres,
                                     compressed_to_rgb, encoding_kind, image_to_depth,
                                     image_to_rgb, stamp_to_sec)
from kinect_slam.io.trajectory import read_tum_trajectory
from kinect_slam.stats import median
from kinect_slam.types import Intrinsics, RgbdFrame, Trajectory

log = logging.getLogger(__name__)

IMAGE_TYPE = 'sensor_msgs/msg/Image'
# image_transport's `compressed` (JPEG or PNG colour) and `compressedDepth` (PNG depth) messages
COMPRESSED_TYPE = 'sensor_msgs/msg/CompressedImage'
IMAGE_TYPES = (IMAGE_TYPE, COMPRESSED_TYPE)
CAMERA_INFO_TYPE = 'sensor_msgs/msg/CameraInfo'
TF_TYPES = ('tf/msg/tfMessage', 'tf2_msgs/msg/TFMessage')
GROUNDTRUTH_ROOT = 'world'  # root frame of the motion-capture chain in TUM bags
DEFAULT_DEPTH_SCALE = 1000.0  # 16UC1 units per metre (millimetres)
_READ_ERRORS = (AnyReaderError, Rosbag1Error, Rosbag2Error, OSError)
# MiB of decompressed ROS 1 chunks the opening pass keeps for playback (data.bag_cache_mb):
# about 120 VGA frames (colour and float depth), whose bz2 is then paid once, not twice
CHUNK_CACHE_MB = 256.0


def _frame_name(frame_id: str) -> str:
    """tf frame name without the leading slash of ROS 1 ('/kinect' -> 'kinect')."""
    return frame_id.lstrip('/')


def _transform_to_pose(transform) -> np.ndarray:
    """4x4 T_parent_child of a geometry_msgs/Transform."""
    t, q = transform.translation, transform.rotation
    return make_pose(quat_to_rotation([q.x, q.y, q.z, q.w]), [t.x, t.y, t.z])


@functools.cache
def _fallback_typestore():
    """Message definitions for ROS 2 bags that do not embed their own."""
    return get_typestore(Stores.LATEST)


def _unindexed(path: Path, error: Exception) -> str | None:
    """Why a ROS 1 bag that rosbags could not open (`error`) has no usable index (a recording
    that did not end cleanly, a copy cut short), from its header; None when it is no ROS 1 bag
    or its header cannot be read either."""
    try:
        from kinect_slam.datasets.ros1_scan import index_position
    except ImportError:  # another rosbags, whose record types are elsewhere (ros1_scan.py)
        return None
    index_pos = index_position(path) if path.is_file() else None
    if index_pos is None:
        return None
    if index_pos == 0:
        return 'it has no index (its recording did not end cleanly)'
    size = path.stat().st_size
    if index_pos >= size:
        return (f'it is cut short: its index starts at byte {index_pos}, past its end '
                f'({size} bytes)')
    if 'index' not in str(error).lower():  # another problem (encryption, a type): rosbags'
        return None
    return f'its index at byte {index_pos} cannot be read ({error})'


def _scanned(path: Path, why: str, kept: dict) -> AnyReader:
    """An open AnyReader of a ROS 1 bag without a usable index, by a scan of its chunks
    (ros1_scan.py): the scan in kept['scan'] when there is one (then quietly), else a new one
    (kept there; what it read and lost is warned about). DataError when that fails too."""
    hint = '`rosbag reindex` (ROS 1) rebuilds the index of what it holds'
    try:
        from kinect_slam.datasets.ros1_scan import UnindexedReader
        reader = AnyReader([path], default_typestore=_fallback_typestore())
        scanner = reader.readers[0] = UnindexedReader(path, kept.get('scan'))
        reader.open()
    except (ImportError, *_READ_ERRORS) as error:
        raise DataError(f'{path}: cannot read the bag: {why}, and a scan of its chunks failed '
                        f'({error}); {hint}') from None
    scan = scanner.scan
    if not scan.chunks_read:
        reader.close()
        raise DataError(f'{path}: cannot read the bag: {why}, and no chunk of it could be '
                        f'read; {hint}')
    if kept.get('scan') is None:
        kept['scan'] = scan
        lost = [f'{scan.chunks_lost} lost'] if scan.chunks_lost else []
        lost += [f'{scan.messages_lost} messages of connections whose record was in those'
                 ] if scan.messages_lost else []
        lost += [f'its last {scan.lost_bytes} bytes unread'] if scan.lost_bytes else []
        log.warning('%s: %s: read by a scan of its %d chunks (%s); %s', path.name, why,
                    scan.chunks_read, ', '.join(lost) or 'none lost', hint)
    return reader


@contextlib.contextmanager
def _open_bag(path: Path, kept: dict | None = None) -> Iterator[AnyReader]:
    """An open AnyReader of `path`. A ROS 1 bag without a usable index is read by a scan of
    its chunks, kept in `kept` for the next opening of the same bag (_scanned)."""
    try:
        reader = AnyReader([path], default_typestore=_fallback_typestore())
        reader.open()
    except _READ_ERRORS as error:
        why = _unindexed(path, error)
        if why is None:
            raise DataError(f'{path}: cannot read the bag ({error})') from None
        reader = _scanned(path, why, {} if kept is None else kept)
    try:
        yield reader
    finally:
        reader.close()


def _messages(reader: AnyReader, path: Path, connections, cache: ChunkCache | None = None,
              fill: bool = False) -> Iterator[tuple]:
    """(connection, record time in ns, raw bytes, damage) in bag order. Compressed ROS 1
    chunks are decompressed ahead on other threads (ChunksAhead), or taken from `cache` (with
    fill: kept there); the messages of one that does not decompress come with no data and
    `damage` saying why (else it is ''). A bag that cannot be read on is a DataError naming it."""
    try:
        with ChunksAhead(connections, cache=cache, fill=fill) as ahead:
            for connection, time_ns, raw in reader.messages(connections=connections):
                yield connection, time_ns, raw, ahead.damage(connection, time_ns)
    except _READ_ERRORS as error:
        raise DataError(f'{path}: cannot read the bag ({error})') from None


@dataclass
class _ImageTopic:
    """What the light pass learns of one image topic, from its first readable message.

    stamps: header stamps (s) in bag order, NaN for an unreadable message; keys: the matching
    (connection id, position among that connection's messages), which locate it again;
    received: the bag's record times (s), known for every message, its data read or not;
    unreadable: why, by position, for the messages the pass could not read (the stamp NaN when
    not even their header was read).
    """

    encoding: str | None = None  # a CompressedImage's `format`
    kind: str | None = None  # 'colour', 'depth' or None (not one this reader converts)
    compressed: bool = False  # CompressedImage, on image_transport's <base topic>/<transport>
    frame_id: str = ''
    width: int = 0
    height: int = 0
    stamps: list[float] = field(default_factory=list)
    keys: list[tuple[int, int]] = field(default_factory=list)
    received: list[float] = field(default_factory=list)
    unreadable: dict[int, str] = field(default_factory=dict)

    def header_stamps(self) -> np.ndarray:
        """stamps, with the unreadable messages' estimated from their record time: less the
        median delay (record time - header stamp) of the topic's readable messages. So a
        frame whose messages cannot be read still has its place among the pairs, and is
        skipped and counted once, as a frame, when the bag is played."""
        stamps, received = np.array(self.stamps, float), np.array(self.received, float)
        known = np.isfinite(stamps)
        if known.any() and not known.all():
            delay = median(received[known] - stamps[known])
            stamps[~known] = received[~known] - delay
        return stamps


class BagSequence(Sequence):
    """RGB-D frames from a ROS 1 or ROS 2 bag.

    Topics are detected when not given: image topics are sensor_msgs/Image, colour or depth by
    the encoding of their first message, or sensor_msgs/CompressedImage as image_transport
    records them (`compressedDepth` formats depth, the others colour); the CameraInfo is the
    one sharing the colour image's frame_id (or else its topic namespace). Colour and depth
    are associated by header stamp (nearest within `max_diff` seconds); a frame's stamp is its
    colour header stamp.

    intrinsics: overrides the CameraInfo. depth_scale: 16UC1 units per metre (default 1000);
    32FC1 depth is always metres. Ground truth (T_world_optical, optical = the colour image's
    frame_id) comes from the tf chain up to the `world` frame, else from a TUM
    `groundtruth.txt` beside the bag, else None.
    """

    def __init__(self, path: str | Path, rgb_topic: str | None = None,
                 depth_topic: str | None = None, info_topic: str | None = None,
                 max_diff: float = 0.02, depth_scale: float | None = None,
                 intrinsics: Intrinsics | None = None, camera_info_distortion: bool = False,
                 chunk_cache_mb: float | None = None):
        super().__init__()
        # the opening pass's decompressed ROS 1 chunks, for the first playback (chunks.py)
        self._chunk_cache = ChunkCache(int(
            (CHUNK_CACHE_MB if chunk_cache_mb is None else chunk_cache_mb) * 2**20))
        self.path = Path(path)
        if not self.path.exists():
            raise DataError(f'{self.path}: no such bag file or folder')
        if self.path.is_file() and self.path.suffix in ('.db3', '.mcap') \
                and (self.path.parent / 'metadata.yaml').is_file():
            self.path = self.path.parent  # a ROS 2 bag is its folder
        self.name = self.path.stem
        self.depth_scale = DEFAULT_DEPTH_SCALE if depth_scale is None else float(depth_scale)
        if not self.depth_scale > 0:
            raise DataError(f'--depth-scale must be positive, got {self.depth_scale}')

        self._index_scan: dict = {}  # a bag without its index: its scan, for playback
        with _open_bag(self.path, self._index_scan) as reader:
            topic_types = {c.topic: c.msgtype for c in reader.connections}
            self._check_topics(topic_types, rgb_topic, depth_topic, info_topic)
            images, infos, tf_edges = self._scan(reader, rgb_topic, depth_topic)
        self.rgb_topic = self._choose_image('colour', '--rgb-topic', rgb_topic, images)
        self.depth_topic = self._choose_image('depth', '--depth-topic', depth_topic, images)
        rgb, depth = images[self.rgb_topic], images[self.depth_topic]

        if intrinsics is not None:
            self.info_topic = None
            self.intrinsics = intrinsics.with_size(rgb.width, rgb.height).validate('--intrinsics')
        else:
            self.info_topic = self._choose_info(info_topic, infos, rgb)
            self.intrinsics = camera_info_to_intrinsics(infos[self.info_topic], self.info_topic,
                                                        camera_info_distortion)
            if (self.intrinsics.width, self.intrinsics.height) != (rgb.width, rgb.height):
                raise DataError(f'{self.info_topic}: camera info is {self.intrinsics.width}x'
                                f'{self.intrinsics.height} but {self.rgb_topic} images are '
                                f'{rgb.width}x{rgb.height}')

        self._rgb_stamps, self._depth_stamps = rgb.header_stamps(), depth.header_stamps()
        rgb_index, depth_index = associate(self._rgb_stamps, self._depth_stamps, max_diff)
        self._pairs = list(zip(rgb_index.tolist(), depth_index.tolist()))  # by colour stamp
        # an unreadable message in no pair is a frame no run reads (in one: skipped in play)
        for scan, paired in ((rgb, set(rgb_index.tolist())), (depth, set(depth_index.tolist()))):
            for position, message in scan.unreadable.items():
                if position not in paired:
                    self.skip(message)
        if not self._pairs:
            raise DataError(f'{self.path}: no {self.rgb_topic} / {self.depth_topic} pair within '
                            f'{max_diff} s')
        # (connection id, position) of a colour or depth message -> its pair
        self._pair_of = {rgb.keys[i]: p for p, (i, _) in enumerate(self._pairs)}
        self._pair_of.update({depth.keys[j]: p for p, (_, j) in enumerate(self._pairs)})
        self.groundtruth = (self._tf_groundtruth(tf_edges, _frame_name(rgb.frame_id))
                            or self._file_groundtruth())

    def __len__(self) -> int:
        return self.limited(len(self._pairs))

    def _check_topics(self, topic_types: dict[str, str], rgb_topic, depth_topic, info_topic):
        listing = ', '.join(f'{t} ({m})' for t, m in sorted(topic_types.items())) or 'none'
        if not set(IMAGE_TYPES) & set(topic_types.values()):
            raise DataError(f'{self.path}: no {IMAGE_TYPE} or {COMPRESSED_TYPE} topic in the '
                            f'bag; topics: {listing}')
        for flag, topic, msgtypes in (('--rgb-topic', rgb_topic, IMAGE_TYPES),
                                      ('--depth-topic', depth_topic, IMAGE_TYPES),
                                      ('--info-topic', info_topic, (CAMERA_INFO_TYPE,))):
            if topic is not None and topic_types.get(topic) not in msgtypes:
                problem = ('is not in the bag' if topic not in topic_types
                           else f'is {topic_types[topic]}, not {" or ".join(msgtypes)}')
                raise DataError(f'{self.path}: {flag} {topic} {problem}; topics: {listing}')

    def _scan(self, reader: AnyReader, rgb_topic, depth_topic):
        """Light pass: per image topic its stamps and first message's layout, the first
        CameraInfo of each topic, and the tf edges {child: [(stamp, parent, T_parent_child)]}."""
        wanted = {rgb_topic, depth_topic} if rgb_topic and depth_topic else None
        connections = [c for c in reader.connections
                       if (c.msgtype in IMAGE_TYPES and (wanted is None or c.topic in wanted))
                       or c.msgtype == CAMERA_INFO_TYPE or c.msgtype in TF_TYPES]
        images: dict[str, _ImageTopic] = {}
        infos, tf_edges, counts = {}, {}, {}
        for connection, time_ns, raw, damage in _messages(reader, self.path, connections,
                                                          self._chunk_cache, fill=True):
            topic, msgtype = connection.topic, connection.msgtype
            if msgtype in IMAGE_TYPES:
                scan = images.setdefault(topic, _ImageTopic())
                scan.keys.append((connection.id, counts.setdefault(connection.id, 0)))
                scan.received.append(time_ns * 1e-9)
                counts[connection.id] += 1
            elif msgtype == CAMERA_INFO_TYPE and topic in infos:
                continue
            if damage and msgtype not in IMAGE_TYPES:
                continue  # ChunksAhead said which chunk and why, once
            try:
                if damage:
                    raise AnyReaderError(damage)
                msg = reader.deserialize(raw, msgtype)
            except AnyReaderError as error:
                message = f'{self.path.name}: unreadable {topic} message ({error})'
                if msgtype in IMAGE_TYPES:  # a skipped frame once the topic is chosen
                    scan.unreadable[len(scan.stamps)] = message
                    scan.stamps.append(np.nan)
                else:
                    log.warning('%s', message)
                continue
            if msgtype == IMAGE_TYPE:
                if scan.encoding is None:
                    scan.encoding, scan.frame_id = msg.encoding, msg.header.frame_id
                    scan.kind = encoding_kind(msg.encoding)
                    scan.width, scan.height = int(msg.width), int(msg.height)
                scan.stamps.append(stamp_to_sec(msg.header.stamp))
            elif msgtype == COMPRESSED_TYPE:
                if scan.encoding is None:  # undecodable: its frame is skipped, the topic
                    self._learn_compressed(scan, msg, topic)  # learns from the next
                scan.stamps.append(stamp_to_sec(msg.header.stamp))
            elif msgtype == CAMERA_INFO_TYPE:
                infos[topic] = msg
            else:
                for transform in msg.transforms:
                    tf_edges.setdefault(_frame_name(transform.child_frame_id), []).append(
                        (stamp_to_sec(transform.header.stamp),
                         _frame_name(transform.header.frame_id),
                         _transform_to_pose(transform.transform)))
        return images, infos, tf_edges

    @staticmethod
    def _learn_compressed(scan: _ImageTopic, msg, topic: str) -> bool:
        """A compressed topic's kind and size from its first message, decoded (its header
        says neither); False (recorded as a skipped frame) when it cannot be decoded."""
        kind = 'depth' if 'compresseddepth' in msg.format.lower() else 'colour'
        try:
            image = (compressed_depth_to_metres if kind == 'depth' else compressed_to_rgb)(
                msg, topic)
        except FrameError as error:
            scan.unreadable[len(scan.stamps)] = str(error)
            return False
        scan.encoding, scan.kind, scan.frame_id = msg.format, kind, msg.header.frame_id
        scan.compressed = True
        scan.height, scan.width = (int(n) for n in image.shape[:2])
        return True

    def _choose_image(self, kind: str, flag: str, topic: str | None,
                      images: dict[str, _ImageTopic]) -> str:
        """The image topic of `kind` ('colour' or 'depth'): `topic` if given and of that kind,
        else the only topic whose first message has such an encoding."""
        listing = ', '.join(f'{t} ({s.encoding})' for t, s in sorted(images.items()))
        if topic is not None:
            scan = images.get(topic, _ImageTopic())
            if scan.kind != kind:
                raise DataError(f'{self.path}: {flag} {topic}: encoding {scan.encoding!r} is '
                                f'not a {kind} encoding this reader converts; image topics: '
                                f'{listing}')
            return topic
        candidates = [t for t, s in sorted(images.items()) if s.kind == kind]
        if len(candidates) == 1:
            return candidates[0]
        if not candidates:
            raise DataError(f'{self.path}: no {kind} image topic; image topics: {listing}; '
                            f'choose one with {flag}')
        raise DataError(f'{self.path}: {len(candidates)} {kind} image topics: '
                        f'{", ".join(candidates)}; choose one with {flag}')

    def _choose_info(self, topic: str | None, infos: dict, rgb: _ImageTopic) -> str:
        """The CameraInfo topic of the colour images: by frame_id, then by topic namespace."""
        if topic is not None:
            if topic not in infos:
                raise DataError(f'{self.path}: --info-topic {topic} has no readable message')
            return topic
        if not infos:
            raise DataError(f'{self.path}: no {CAMERA_INFO_TYPE} topic; give the intrinsics '
                            f'(--intrinsics fx,fy,cx,cy)')
        frame = _frame_name(rgb.frame_id)
        candidates = sorted(t for t, m in infos.items() if _frame_name(m.header.frame_id) == frame)
        if len(candidates) != 1:  # the CameraInfo beside the (base) image topic
            base = self.rgb_topic.rsplit('/', 1)[0] if rgb.compressed else self.rgb_topic
            namespace = base.rsplit('/', 1)[0]
            in_namespace = [t for t in (candidates or sorted(infos))
                            if t.rsplit('/', 1)[0] == namespace]
            candidates = in_namespace or candidates
        if len(candidates) == 1:
            return candidates[0]
        raise DataError(f'{self.path}: cannot tell which CameraInfo describes {self.rgb_topic} '
                        f'(frame {rgb.frame_id!r}); candidates: '
                        f'{", ".join(candidates or sorted(infos))}; choose one with --info-topic')

    def _tf_groundtruth(self, tf_edges: dict, optical: str) -> Trajectory | None:
        """T_world_optical at each stamp of the link below `world` (motion capture).

        The links below it (kinect -> optical in TUM bags, static) are taken at their latest
        value at or before each stamp.
        """
        chain = [optical]
        while chain[-1] in tf_edges and chain[-1] != GROUNDTRUTH_ROOT:
            parent = tf_edges[chain[-1]][-1][1]
            if parent in chain:
                break
            chain.append(parent)
        if len(chain) < 2 or chain[-1] != GROUNDTRUTH_ROOT:
            if len(chain) > 1:
                log.info('%s: tf chain %s does not reach %r; no tf ground truth', self.path,
                         ' <- '.join(reversed(chain)), GROUNDTRUTH_ROOT)
            return None
        links = []  # (stamps, T_parent_child) per link, from the top of the chain down
        for child, parent in zip(reversed(chain[:-1]), reversed(chain[1:])):
            samples = sorted(((s, T) for s, p, T in tf_edges[child] if p == parent),
                             key=lambda sample: sample[0])
            stamps, first = np.unique([s for s, _ in samples], return_index=True)
            links.append((stamps, np.array([samples[k][1] for k in first])))
        stamps, T_world_optical = links[0]
        for link_stamps, link_poses in links[1:]:
            latest = np.clip(np.searchsorted(link_stamps, stamps, side='right') - 1, 0, None)
            T_world_optical = T_world_optical @ link_poses[latest]
        log.info('%s: ground truth from tf %s, %d poses', self.path.name,
                 ' -> '.join(reversed(chain)), len(stamps))
        return Trajectory(stamps, T_world_optical)

    def _file_groundtruth(self) -> Trajectory | None:
        """A TUM groundtruth.txt beside the bag (or inside a ROS 2 bag folder)."""
        places = [self.path.parent / 'groundtruth.txt']
        if self.path.is_dir():
            places.insert(0, self.path / 'groundtruth.txt')
        for place in places:
            if place.is_file():
                log.info('%s: ground truth from %s', self.path.name, place)
                return read_tum_trajectory(place)
        return None

    def __iter__(self) -> Iterator[RgbdFrame]:
        with _open_bag(self.path, self._index_scan) as reader:
            connections = [c for c in reader.connections
                           if c.topic in (self.rgb_topic, self.depth_topic)]
            counts = {c.id: 0 for c in connections}
            parts: dict[int, dict] = {}  # pair -> {'rgb' | 'depth': array or error text}
            ready: dict[int, RgbdFrame | None] = {}  # complete pairs waiting for earlier ones
            next_pair, wanted = 0, len(self)
            for connection, _, raw, damage in _messages(reader, self.path, connections,
                                                        self._chunk_cache):
                if next_pair >= wanted:  # the limit is reached: the rest of the bag is not read
                    break
                pair = self._pair_of.get((connection.id, counts[connection.id]))
                counts[connection.id] += 1
                if pair is None or pair >= wanted:
                    continue
                slot = parts.setdefault(pair, {})
                slot['rgb' if connection.topic == self.rgb_topic else 'depth'] = (
                    f'{connection.topic}: {damage}' if damage
                    else self._decode(reader, connection, raw))
                if len(slot) == 2:
                    ready[pair] = self._make_frame(pair, parts.pop(pair))
                while next_pair in ready:
                    frame = ready.pop(next_pair)
                    next_pair += 1
                    if frame is not None:
                        yield frame
            for pair in sorted(set(ready) | set(parts)):  # only if the bag changed since opening
                if pair in parts:
                    stamp = float(self._rgb_stamps[self._pairs[pair][0]])
                    self.skip(f'{self.path.name}@{stamp:.6f}: colour or depth message missing',
                              pair, stamp)
                elif ready[pair] is not None:
                    yield ready[pair]

    def _decode(self, reader: AnyReader, connection, raw) -> np.ndarray | str:
        """Colour (HxWx3 uint8 RGB) or depth (HxW float32 m) array, or the error text."""
        try:
            msg = reader.deserialize(raw, connection.msgtype)
            compressed = connection.msgtype == COMPRESSED_TYPE
            if connection.topic == self.rgb_topic:
                return (compressed_to_rgb if compressed else image_to_rgb)(msg, connection.topic)
            return (compressed_depth_to_metres if compressed else image_to_depth)(
                msg, connection.topic, self.depth_scale)
        except FrameError as error:
            return str(error)
        except AnyReaderError as error:
            return f'{connection.topic}: unreadable message ({error})'

    def _make_frame(self, pair: int, slot: dict) -> RgbdFrame | None:
        """The frame of one pair, or None after recording why it is skipped."""
        i, j = self._pairs[pair]
        stamp = float(self._rgb_stamps[i])
        source = f'{self.path.name}:{self.rgb_topic}@{stamp:.6f}'
        rgb, depth = slot['rgb'], slot['depth']
        try:
            for part in (rgb, depth):
                if isinstance(part, str):
                    raise FrameError(part)
            if (rgb.shape[1], rgb.shape[0]) != (self.intrinsics.width, self.intrinsics.height):
                raise FrameError(f'{self.rgb_topic}: image is {rgb.shape[1]}x{rgb.shape[0]}, '
                                 f'the camera {self.intrinsics.width}x{self.intrinsics.height}')
            return RgbdFrame(stamp, rgb, depth, self.intrinsics, index=pair, source=source,
                             depth_stamp=float(self._depth_stamps[j])).validate()
        except FrameError as error:
            self.skip(f'{source}: {error}', pair, stamp)
            return None

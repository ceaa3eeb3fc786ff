"""What rgbd_odometry and rgbd_slam share: subscriptions, synchronization, the worker thread,
message conversion and the handling of bad messages.

Data flow: colour / depth callbacks (executor thread) -> ApproximateSync -> FrameQueue (bounded,
drops the oldest) -> worker thread: messages -> RgbdFrame -> Slam.process -> on_result().
The callbacks never block and never touch the tracker.
"""
from __future__ import annotations

import logging
import threading
import time
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.clock import Clock, ClockType
from rclpy.exceptions import NameValidationException
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import CameraInfo, CompressedImage, Image
from std_msgs.msg import Header

from kinect_slam.config import Config
from kinect_slam.errors import ConfigError, DataError, FrameError, KinectSlamError
from kinect_slam.frontend.odometry import TrackingResult
from kinect_slam.io.messages import (camera_info_to_intrinsics, compressed_depth_to_metres,
                                     compressed_to_rgb, encoding_kind, image_to_depth,
                                     image_to_rgb, stamp_to_sec)
from kinect_slam.slam import Slam
from kinect_slam.types import Intrinsics, RgbdFrame
from kinect_slam_ros.frames import OPTICAL_MOUNT, FrameTree, pose_from_xyz_quat
from kinect_slam_ros.params import (choice, declare_config, node_parameter, positive,
                                    reject_unknown_overrides, topic_error,
                                    transport_topic)
from kinect_slam_ros.sync import ApproximateSync, FrameQueue, SkipLog
from kinect_slam_ros.tf import TfListener


def steady_clock() -> Clock:
    """For timers of publication cadence: wall time, whatever use_sim_time says."""
    return Clock(clock_type=ClockType.STEADY_TIME)


# Causes of skipped frames (the keys of `skips.counts`).
UNKNOWN_ENCODING = 'unknown encoding'
SIZE_MISMATCH = 'size mismatch'
MISSING_CAMERA_INFO = 'missing CameraInfo'
BAD_CAMERA_INFO = 'bad CameraInfo'
NO_VALID_DEPTH = 'no valid depth'
UNDECODABLE = 'cannot decode'
STAMP_ORDER = 'stamp not increasing'
REJECTED = 'rejected by the tracker'
INTERNAL_ERROR = 'internal error'
STALE = 'stale first frame'
STALE_AFTER_S = 0.1  # a first pair that waited longer for TF is stale when newer ones wait

# Stamps this far before the previous frame's, on TIME_JUMP_FRAMES pairs in a row, are a clock
# jump (a bag played again, a simulator reset): tracking starts over instead of skipping every
# frame until time passes the old one. A single stale pair (another publisher) is only skipped.
TIME_JUMP_BACK_S = 1.0
TIME_JUMP_FRAMES = 3
NO_INPUT_WARN_S = 10.0  # until the first image pair, what arrived is said this often

DEFAULT_TOPICS = {'rgb_topic': 'camera/rgb/image_color', 'depth_topic': 'camera/depth/image',
                  'info_topic': 'camera/rgb/camera_info'}
# image_transport: the transport's subtopic of the base topic, and its message
COLOUR_TRANSPORTS = {'raw': ('', Image), 'compressed': ('/compressed', CompressedImage)}
DEPTH_TRANSPORTS = {'raw': ('', Image), 'compressedDepth': ('/compressedDepth', CompressedImage)}
DIAGNOSTIC_LEVELS = {'first': DiagnosticStatus.OK, 'tracked': DiagnosticStatus.OK,
                     'recovered': DiagnosticStatus.OK, 'lost': DiagnosticStatus.WARN}


def _diagnostic_text(value: Any) -> str:
    """A diagnostics value as text: floats to the microsecond or micrometre (a stamp keeps its
    digits), booleans as YAML writes them."""
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, float):
        return repr(round(value, 6))
    return str(value)


class Skip(Exception):
    """A frame that cannot be used: `cause` (one of the constants above) and a message."""

    def __init__(self, cause: str, message: str):
        super().__init__(message)
        self.cause = cause


def image_qos(reliable: bool) -> QoSProfile:
    """Sensor-data QoS (best effort, keeps the last 5) or its reliable variant."""
    if not reliable:
        return qos_profile_sensor_data
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=5,
                      reliability=ReliabilityPolicy.RELIABLE)


class RosLogHandler(logging.Handler):
    """Forwards the library's Python logging to the node's ROS logger."""

    def __init__(self, logger):
        super().__init__()
        self._logger = logger

    def emit(self, record: logging.LogRecord) -> None:
        try:
            message = self.format(record)
            level = record.levelno
            if level >= logging.ERROR:
                self._logger.error(message)
            elif level >= logging.WARNING:
                self._logger.warning(message)
            elif level >= logging.INFO:
                self._logger.info(message)
            else:
                self._logger.debug(message)
        except Exception:  # noqa: BLE001 - logging must never raise into the library
            self.handleError(record)


class _LibraryLogging:
    """Routes the `kinect_slam` Python loggers to ROS loggers while nodes exist in the process;
    the last node to go restores the previous level and propagation."""

    _lock = threading.Lock()
    _handlers: list[logging.Handler] = []
    _saved: tuple[int, bool] | None = None

    @classmethod
    def attach(cls, handler: logging.Handler) -> None:
        library = logging.getLogger('kinect_slam')
        with cls._lock:
            if not cls._handlers:
                cls._saved = (library.level, library.propagate)
                library.setLevel(logging.INFO)
                library.propagate = False  # else Python's last-resort handler prints it again
            cls._handlers.append(handler)
            library.addHandler(handler)

    @classmethod
    def detach(cls, handler: logging.Handler) -> None:
        library = logging.getLogger('kinect_slam')
        with cls._lock:
            if handler not in cls._handlers:
                return
            cls._handlers.remove(handler)
            library.removeHandler(handler)
            if not cls._handlers and cls._saved is not None:
                library.setLevel(cls._saved[0])
                library.propagate = cls._saved[1]


class RgbdTrackerNode(Node):
    """Base of the tracking nodes. Subclasses build the tracker and publish its results."""

    # {config key: (value, why)}: a subclass's defaults where they differ from the library's
    CONFIG_DEFAULTS: dict[str, tuple[Any, str]] = {}

    def __init__(self, node_name: str, **kwargs):
        super().__init__(node_name, **kwargs)
        self._log_handler = RosLogHandler(self.get_logger().get_child('kinect_slam'))
        _LibraryLogging.attach(self._log_handler)
        self.queue: FrameQueue | None = None
        try:
            self.config = declare_config(self, defaults=self.CONFIG_DEFAULTS)
            self._declare_common()
            self.declare_node_parameters()
            reject_unknown_overrides(self)
            self.configure(self.config)
            self.slam = self.make_slam(self.config)
            self.skips = SkipLog()
            self._slam_lock = threading.RLock()
            self._info: CameraInfo | None = None
            self._info_event = threading.Event()
            self._info_deadline: float | None = None  # the first pair's wait for CameraInfo
            self._received = {'colour': 0, 'depth': 0, 'info': 0}  # messages (the watchdog)
            self._paired = False
            self._intrinsics_cache: tuple[tuple, Intrinsics] | None = None
            self._last_stamp: float | None = None
            self._jumped_back = 0  # pairs in a row stamped well before the last tracked one
            self._frame_index = 0
            self.sync = ApproximateSync(self.config.data.association_max_diff)
            self.queue = FrameQueue(self._process, self.queue_size, self._worker_error,
                                    name=f'{node_name}-tracking')
            self.tf_listener = TfListener(self)
            self._mount_pending = self.mount_from_tf and bool(self.base_frame)
            self._mount_deadline = time.monotonic() + self.mount_wait
            self.diagnostics_pub = (self.create_publisher(DiagnosticArray, '/diagnostics', 10)
                                    if self.publish_diagnostics else None)
            qos = image_qos(self.reliable)
            colour_suffix, colour_type = COLOUR_TRANSPORTS[self.image_transport]
            depth_suffix, depth_type = DEPTH_TRANSPORTS[self.depth_transport]
            suffixes = {'rgb_topic': colour_suffix, 'depth_topic': depth_suffix,
                        'info_topic': ''}
            self.subscribed = {}
            for name, msg_type, callback in (
                    ('rgb_topic', colour_type, lambda msg: self._on_image('colour', msg)),
                    ('depth_topic', depth_type, lambda msg: self._on_image('depth', msg)),
                    ('info_topic', CameraInfo, self._on_info)):
                try:  # the log and the messages name what is subscribed to, remapped
                    subscription = self.create_subscription(
                        msg_type, transport_topic(self, self.topics[name], suffixes[name]),
                        callback, qos)
                except (NameValidationException, RuntimeError) as error:  # rcl's RCLError
                    raise topic_error(name, self.topics[name], error) from None
                self.subscribed[name] = subscription.topic_name
            self._watchdog = self.create_timer(  # wall time: a /clock may be what is missing
                NO_INPUT_WARN_S, self._check_input, clock=steady_clock())
        except BaseException:
            if self.queue is not None:
                self.queue.stop()
            _LibraryLogging.detach(self._log_handler)
            Node.destroy_node(self)
            raise
        self.get_logger().info(
            f'tracking {self.subscribed["rgb_topic"]} + {self.subscribed["depth_topic"]} '
            f'({self.subscribed["info_topic"]}), {"reliable" if self.reliable else "sensor-data"}'
            f' QoS, queue {self.queue_size}, slop {self.sync.slop:g} s')

    # ---- parameters --------------------------------------------------------------------

    def _declare_common(self) -> None:
        self.topics = {name: node_parameter(self, name, default, f'{name.split("_")[0]} topic')
                       for name, default in DEFAULT_TOPICS.items()}
        self.reliable = node_parameter(self, 'reliable', False,
                                       'subscribe to images with reliable QoS (default: sensor '
                                       'data, best effort)')
        self.queue_size = node_parameter(self, 'queue_size', 2,
                                         'image pairs waiting for the tracker; when full the '
                                         'oldest is dropped')
        if self.queue_size < 1:
            raise ConfigError(f'parameter queue_size must be at least 1, got {self.queue_size}')
        self.odom_frame = node_parameter(self, 'odom_frame', 'odom', 'odometry frame')
        self.base_frame = node_parameter(
            self, 'base_frame', 'base_link',
            'child frame of the odometry, REP 105 (the camera driver\'s TF tree hangs below it '
            'through the robot description); empty: the camera frame itself, only where no '
            'driver publishes TF for it')
        self.camera_frame = node_parameter(self, 'camera_frame', '',
                                           'camera frame; empty: the colour images\' frame_id')
        mount = node_parameter(self, 'base_to_camera', list(OPTICAL_MOUNT),
                               'pose of the camera optical frame in the base frame, x y z qx qy '
                               'qz qw (default: REP 103 optical axes, no offset)')
        self.frames = FrameTree(pose_from_xyz_quat(mount, 'parameter base_to_camera'),
                                child_is_base=bool(self.base_frame))
        self.mount_source = 'parameter'  # or 'tf', once the first frame found it there
        self.camera_info_wait = positive('camera_info_wait', node_parameter(
            self, 'camera_info_wait', 5.0, 'seconds an image pair waits for the first CameraInfo '
            '(a just-matched publisher may deliver it late)'), allow_zero=True)
        self.mount_from_tf = node_parameter(
            self, 'mount_from_tf', True,
            'take base_frame -> camera frame from TF (robot description, static transforms) '
            'when TF has it by the first frame; base_to_camera is the fallback')
        self.mount_wait = positive('mount_wait', node_parameter(
            self, 'mount_wait', 2.0, 'seconds from start-up the first frame waits for the camera '
            'mounting in TF'), allow_zero=True)
        self.publish_tf = node_parameter(self, 'publish_tf', True,
                                         'broadcast TF at all (when tf2_ros is installed)')
        self.publish_odom_tf = node_parameter(
            self, 'publish_odom_tf', True,
            'broadcast odom_frame -> child (the odometry)') and self.publish_tf
        self.publish_diagnostics = node_parameter(
            self, 'publish_diagnostics', True, 'publish each frame\'s tracking diagnostics on '
            '/diagnostics (diagnostic_msgs/DiagnosticArray)')
        self.image_transport = choice('image_transport', node_parameter(
            self, 'image_transport', 'raw', 'colour input: raw (sensor_msgs/Image on rgb_topic) '
            'or compressed (CompressedImage on rgb_topic/compressed)'), COLOUR_TRANSPORTS)
        self.depth_transport = choice('depth_transport', node_parameter(
            self, 'depth_transport', 'raw', 'depth input: raw (Image on depth_topic) or '
            'compressedDepth (CompressedImage on depth_topic/compressedDepth)'), DEPTH_TRANSPORTS)
        positive('data.association_max_diff', self.config.data.association_max_diff)

    def declare_node_parameters(self) -> None:
        """Subclasses declare their own parameters here."""

    def configure(self, config: Config) -> None:
        """Subclasses adjust the config before the tracker is built."""

    def make_slam(self, config: Config) -> Slam:
        return Slam(config)

    def reset(self) -> None:
        """Start again with a new Slam: the next frame is the origin."""
        with self._slam_lock:
            self.queue.clear()
            self.sync.clear()
            self._start_over()

    def _start_over(self, stamp=None) -> None:
        """A new Slam and no published state of the old one (caller holds the tracker lock);
        stamp: of the frame that starts the new run, if any."""
        self.slam = self.make_slam(self.config)
        self._last_stamp = None
        self._jumped_back = 0
        self.clear_outputs(stamp)

    def clear_outputs(self, stamp=None) -> None:
        """Subclasses forget what they published about the old map (called under the lock);
        stamp: for the messages that say so (default: now)."""

    @property
    def depth_scale_16u(self) -> float:
        scale = self.config.data.depth_scale
        return 1000.0 if scale is None else float(scale)

    def child_frame(self, header: Header) -> str:
        return self.base_frame or self.camera_frame or header.frame_id or 'camera'

    # ---- executor thread ---------------------------------------------------------------

    def _on_image(self, stream: str, msg: Image) -> None:
        self._received[stream] += 1
        pair = self.sync.add(stream, stamp_to_sec(msg.header.stamp), msg)
        self._paired = self._paired or pair is not None
        if pair is not None and self.queue is not None and not self.queue.put(pair):
            self.get_logger().warning(
                f'tracking is slower than the input: dropped {self.queue.stats.dropped} of '
                f'{self.queue.stats.received} image pairs so far (oldest first)',
                throttle_duration_sec=5.0)

    def _on_info(self, msg: CameraInfo) -> None:
        self._received['info'] += 1
        self._info = msg
        self._info_event.set()

    def _check_input(self) -> None:
        """Every NO_INPUT_WARN_S until the first image pair: say what has arrived on which
        topic (a wrong topic or remap was silent: nothing tracked, nothing said)."""
        if self._paired:
            self._watchdog.cancel()
            return
        counts = (f'{self.subscribed["rgb_topic"]} {self._received["colour"]}, '
                  f'{self.subscribed["depth_topic"]} {self._received["depth"]}, '
                  f'{self.subscribed["info_topic"]} {self._received["info"]}')
        if any(self._received[stream] for stream in ('colour', 'depth')):
            self.get_logger().warning(f'no colour / depth pair yet; messages so far: {counts} '
                                      f'(a topic or remap not the camera\'s, or stamps further '
                                      f'apart than the slop, {self.sync.slop:g} s)')
        else:
            self.get_logger().warning(f'no image received yet; messages so far: {counts} '
                                      f'(`ros2 topic list`: are these the camera\'s topics?)')

    # ---- worker thread -----------------------------------------------------------------

    def _process(self, pair: tuple[Any, Any]) -> None:
        rgb_msg, depth_msg = pair
        if self._mount_pending:
            asked = time.monotonic()
            self._resolve_mount(rgb_msg.header)
            waited = time.monotonic() - asked
            if waited > STALE_AFTER_S and self.queue is not None and len(self.queue):
                # a live camera moved on while this pair waited for TF: as the first frame it
                # would be a keyframe a second behind the next pair, too far to track from
                # (every later frame was lost); the newest pair waiting starts tracking
                self.skip(STALE, f'the first image pair waited {waited:.1f} s for the camera '
                                 f'mounting in TF; tracking starts with a newer one',
                          rgb_msg.header)
                return
        try:
            frame = self.to_frame(rgb_msg, depth_msg)
            with self._slam_lock:
                jumped = (self._last_stamp is not None
                          and frame.stamp < self._last_stamp - TIME_JUMP_BACK_S)
                self._jumped_back = self._jumped_back + 1 if jumped else 0
                if self._jumped_back >= TIME_JUMP_FRAMES:
                    self.get_logger().warning(
                        f'{self.topics["rgb_topic"]}: time jumped back by '
                        f'{self._last_stamp - frame.stamp:.1f} s for {TIME_JUMP_FRAMES} frames '
                        f'(a bag played again?): starting over, this frame is the new origin')
                    self._start_over(rgb_msg.header.stamp)
                if self._last_stamp is not None and frame.stamp <= self._last_stamp:
                    raise Skip(STAMP_ORDER, f'{self.topics["rgb_topic"]}: stamp '
                                            f'{frame.stamp:.6f} is not after the previous '
                                            f'{self._last_stamp:.6f}')
                result = self.slam.process(frame)
                if result is None:
                    reasons = self.slam.counters.skip_reasons
                    raise Skip(REJECTED, reasons[-1] if reasons else 'frame rejected')
                self._last_stamp = frame.stamp
                self.on_result(frame, result, rgb_msg.header)
                if self.diagnostics_pub is not None:
                    self._publish_frame_diagnostics(rgb_msg.header, result)
        except Skip as skip:
            self.skip(skip.cause, str(skip), rgb_msg.header)

    def _publish_frame_diagnostics(self, header: Header, result: TrackingResult) -> None:
        record = result.diagnostics()
        odometry = self.slam.odometry
        if odometry.gicp_lever:  # the estimate so far, as metrics.json has it offline
            record['depth_offset_m'] = ' '.join(f'{value:.4f}'
                                                for value in odometry.lever.offset_m)
        status = str(record.get('status', ''))
        self.publish_diagnostics_of(
            header, DIAGNOSTIC_LEVELS.get(status, DiagnosticStatus.WARN),
            status + (f': {record["cause"]}' if record.get('cause') else ''), record)

    def _resolve_mount(self, header: Header) -> None:
        """The camera mounting from TF, once, before the first frame is tracked (the odom and
        map frames are the first base pose, so it cannot change later); else the parameter."""
        self._mount_pending = False
        camera = self.camera_frame or header.frame_id
        T_base_cam, why = self.tf_listener.lookup(
            self.base_frame, camera, None, max(0.0, self._mount_deadline - time.monotonic()))
        if T_base_cam is None:
            self.get_logger().info(f'camera mounting from parameter base_to_camera (TF has no '
                                   f'{self.base_frame} -> {camera}: {why})')
            return
        x, y, z = T_base_cam[:3, 3]
        self.get_logger().info(f'camera mounting from TF: {self.base_frame} -> {camera} at '
                               f'({x:.3f}, {y:.3f}, {z:.3f}) m')
        with self._slam_lock:
            self.frames = FrameTree(T_base_cam, child_is_base=True)
            self.mount_source = 'tf'
            self.slam = self.make_slam(self.config)  # nothing tracked yet: its map frame moves

    def to_frame(self, rgb_msg, depth_msg) -> RgbdFrame:
        """RgbdFrame of one synchronized pair (Image or CompressedImage messages); raises Skip
        with the cause."""
        rgb_topic, depth_topic = self.subscribed['rgb_topic'], self.subscribed['depth_topic']
        for msg, topic, kind in ((rgb_msg, rgb_topic, 'colour'),
                                 (depth_msg, depth_topic, 'depth')):
            if not isinstance(msg, CompressedImage) and encoding_kind(msg.encoding) != kind:
                raise Skip(UNKNOWN_ENCODING, f'{topic}: encoding {msg.encoding!r} is not a {kind} '
                                             f'encoding this node converts')
        try:
            if isinstance(rgb_msg, CompressedImage):
                rgb = self._decoded(compressed_to_rgb, rgb_msg, rgb_topic)
            else:
                rgb = image_to_rgb(rgb_msg, rgb_topic)
            if isinstance(depth_msg, CompressedImage):
                depth = self._decoded(compressed_depth_to_metres, depth_msg, depth_topic,
                                      self.depth_scale_16u)
            else:
                depth = image_to_depth(depth_msg, depth_topic, self.depth_scale_16u)
        except FrameError as error:
            raise Skip(SIZE_MISMATCH, str(error)) from None
        if rgb.shape[:2] != depth.shape:
            raise Skip(SIZE_MISMATCH, f'{rgb_topic} is {rgb.shape[1]}x{rgb.shape[0]} but '
                                      f'{depth_topic} is {depth.shape[1]}x{depth.shape[0]}')
        intrinsics = self._intrinsics()
        if (intrinsics.width, intrinsics.height) != (rgb.shape[1], rgb.shape[0]):
            raise Skip(SIZE_MISMATCH, f'{self.topics["info_topic"]} is {intrinsics.width}x'
                                      f'{intrinsics.height} but {rgb_topic} is '
                                      f'{rgb.shape[1]}x{rgb.shape[0]}')
        if not np.any(depth > 0):
            raise Skip(NO_VALID_DEPTH, f'{depth_topic}: no valid depth pixel (all zero, NaN or '
                                       f'out of range)')
        stamp = stamp_to_sec(rgb_msg.header.stamp)
        index = self._frame_index
        self._frame_index += 1
        return RgbdFrame(stamp, rgb, depth, intrinsics, index=index,
                         source=f'{rgb_topic}@{stamp:.6f}',
                         depth_stamp=stamp_to_sec(depth_msg.header.stamp))

    @staticmethod
    def _decoded(decode, msg, topic: str, *args) -> np.ndarray:
        try:
            return decode(msg, topic, *args)
        except FrameError as error:
            raise Skip(UNDECODABLE, str(error)) from None

    def _intrinsics(self) -> Intrinsics:
        """Intrinsics of the latest CameraInfo (converted again only when it changes). Until
        the first one, the first pair waits up to camera_info_wait and the later ones what is
        left of that wait (each waiting as long made every pair block, the input dropped
        while the log blamed tracking's speed)."""
        if self._info is None:
            if self._info_deadline is None:
                self._info_deadline = time.monotonic() + self.camera_info_wait
            if not self._info_event.wait(max(0.0, self._info_deadline - time.monotonic())):
                raise Skip(MISSING_CAMERA_INFO, f'no CameraInfo received on '
                                                f'{self.subscribed["info_topic"]} yet')
        info = self._info
        key = (tuple(info.k), int(info.width), int(info.height), tuple(info.d))
        if self._intrinsics_cache is None or self._intrinsics_cache[0] != key:
            try:
                intrinsics = camera_info_to_intrinsics(
                    info, self.topics['info_topic'], self.config.data.camera_info_distortion)
            except DataError as error:
                raise Skip(BAD_CAMERA_INFO, str(error)) from None
            self._intrinsics_cache = (key, intrinsics)
        return self._intrinsics_cache[1]

    def skip(self, cause: str, message: str, header: Header | None = None) -> None:
        if self.skips.record(cause):
            self.get_logger().warning(f'skipped a frame ({cause}): {message}; further frames '
                                      f'skipped for this cause are counted, not logged')
        self.publish_diagnostics_of(header, DiagnosticStatus.WARN, f'skipped: {cause}',
                                    {'status': 'skipped', 'cause': message})

    def publish_diagnostics_of(self, header: Header | None, level: bytes, message: str,
                               record: dict) -> None:
        """One DiagnosticStatus for one frame on /diagnostics: every key of `record` (the
        library's TrackingResult.diagnostics(), whatever it holds) as a KeyValue."""
        if self.diagnostics_pub is None:
            return
        stamp = header.stamp if header is not None else self.get_clock().now().to_msg()
        status = DiagnosticStatus(
            level=level, name=f'{self.get_fully_qualified_name()}: tracking', message=message,
            hardware_id=(header.frame_id if header is not None else '') or self.camera_frame,
            values=[KeyValue(key=str(key), value=_diagnostic_text(value))
                    for key, value in record.items()])
        self.diagnostics_pub.publish(DiagnosticArray(header=Header(stamp=stamp),
                                                     status=[status]))

    def _worker_error(self, pair: Any, error: BaseException) -> None:
        if isinstance(error, KinectSlamError):
            self.skip(REJECTED, str(error))
            return
        if self.skips.record(INTERNAL_ERROR):
            self.get_logger().error(f'frame processing failed: {type(error).__name__}: {error}; '
                                    f'the frame is skipped (further failures are counted)')

    def on_result(self, frame: RgbdFrame, result: TrackingResult, header: Header) -> None:
        """Publish one result (worker thread, tracker lock held)."""
        raise NotImplementedError

    # ---- state -------------------------------------------------------------------------

    def stats(self) -> dict:
        """Counters: image pairs received, dropped, processed; skipped frames per cause."""
        queue = self.queue.stats
        return {'received': queue.received, 'dropped': queue.dropped,
                'processed': queue.processed, 'queue_high_water': queue.high_water,
                'unmatched_images': self.sync.unmatched, 'skipped': dict(self.skips.counts),
                'tracked': self.slam.counters.frames}

    def wait_idle(self, timeout: float) -> bool:
        """Block until the queue is empty and the worker idle (for tests and shutdown)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.queue.idle():
                return True
            time.sleep(0.01)
        return self.queue.idle()

    def destroy_node(self) -> None:
        if self.queue is not None:
            stopped = self.queue.stop()
            stats = self.stats()
            self.get_logger().info(
                f'stopped: {stats["tracked"]} frames tracked, {stats["dropped"]} dropped, '
                f'skipped {stats["skipped"] or "none"}')
            if stopped:
                self.after_tracking()
            else:  # it may still take a frame: nothing may build on the state it leaves
                self.get_logger().warning('the tracking worker did not stop in time (a frame '
                                          'still in progress): no work after the tracking')
        _LibraryLogging.detach(self._log_handler)
        super().destroy_node()

    def after_tracking(self) -> None:
        """A subclass's last work on the library's state, from destroy_node once the queue's
        worker has ended (not called when it did not within the queue's stop timeout): no
        frame is tracked any more, the library still logs to the node's logger, and the
        node's publishers are still there."""

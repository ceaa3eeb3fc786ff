"""rgbd_player: publishes a TUM folder, a ROS 1 / ROS 2 bag or a synthetic sequence as topics.

Publishes on rgb_topic (rgb8), depth_topic (32FC1 metres, or 16UC1 millimetres) and info_topic
(CameraInfo), the defaults being those rgbd_odometry and rgbd_slam subscribe to, with frame_id
camera_frame. Parameters:
  source       TUM folder, .bag / ROS 2 bag, or synthetic[:loop|:repeated|:shake] (shake
               has a Kinect's rolling shutter, which a CameraInfo cannot name: track it with
               data.readout_s:=0.0305)
  intrinsics   fx,fy,cx,cy[,k1,k2,p1,p2[,k3]] of a TUM folder or bag camera (the CLI's
               --intrinsics; empty: the source's, for a TUM folder the freiburg1/2/3
               calibration its name gives, fr1/fr2 with their lens distortion, which the
               CameraInfo carries)
  rate         speed factor on the recorded stamps (1: real time, 0: as fast as possible)
  start, stop  seconds from the first frame (stop 0: to the end)
  delay        seconds to wait after the consumers are found, before the first frame (as
               `ros2 bag play --delay`: lets other subscribers, e.g. a recorder, discover the
               consumer's outputs too)
  loop         start again at the end (stamps keep increasing)
  lockstep     after each frame wait for the consumer's message on lockstep_topic (nav_msgs/
               Odometry, default odom) with the frame's stamp, at most lockstep_timeout s
  publish_clock  publish /clock (rosgraph_msgs/Clock) at each frame's stamp, so that nodes with
               use_sim_time:=true run on the recording's time at any rate
  image_transport  raw (sensor_msgs/Image) or compressed: CompressedImage on rgb_topic/compressed
               (compressed_format jpeg or png) and depth_topic/compressedDepth (PNG after the
               12-byte header, in depth_encoding), as image_transport's plugins publish them
  data.*       the kinect_slam config keys of the readers (association window, depth scale,
               max_frames)
Without loop the node exits after the last frame.

    python -m kinect_slam_ros.rgbd_player --ros-args -p source:=/data/teddy.bag -p lockstep:=true
"""
from __future__ import annotations

import sys
import threading
import time

from nav_msgs.msg import Odometry
from rclpy.exceptions import NameValidationException
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.task import Future
from sensor_msgs.msg import CameraInfo, CompressedImage, Image
from std_msgs.msg import Header

from kinect_slam.datasets import (SYNTHETIC_KINDS, SYNTHETIC_SOURCES, names_synthetic,
                                  open_configured, synthetic_sequence)
from kinect_slam.datasets.base import Sequence
from kinect_slam.errors import ConfigError, DataError
from kinect_slam.pipeline import prefetch
from kinect_slam.types import Intrinsics, RgbdFrame
from kinect_slam_ros.messages import (COMPRESSED_FORMATS, DEPTH_ENCODINGS, camera_info_msg,
                                      compressed_depth_msg, compressed_rgb_msg, depth_image_msg,
                                      rgb_image_msg, sec_to_stamp, stamp_key)
from kinect_slam_ros.params import (choice, declare_config, node_parameter, positive,
                                    reject_unknown_overrides, topic_error,
                                    transport_topic)
from kinect_slam_ros.runner import run_node
from kinect_slam_ros.tracker import DEFAULT_TOPICS

NAME = 'rgbd_player'


class RgbdPlayerNode(Node):
    """Replays a sequence on image topics from a background thread; `done` completes at the end.

    sequence: play this instead of the `source` parameter (tests, embedding).
    """

    def __init__(self, node_name: str = NAME, sequence: Sequence | None = None, **kwargs):
        super().__init__(node_name, **kwargs)
        try:
            self._configure(sequence)
        except BaseException:
            Node.destroy_node(self)
            raise
        qos = QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE)
        compressed = self.image_transport == 'compressed'
        try:
            self.rgb_pub = self._publisher(CompressedImage if compressed else Image, 'rgb_topic',
                                           '/compressed' if compressed else '', qos)
            self.depth_pub = self._publisher(CompressedImage if compressed else Image,
                                             'depth_topic',
                                             '/compressedDepth' if compressed else '', qos)
            self.info_pub = self._publisher(CameraInfo, 'info_topic', '', qos)
        except BaseException:
            Node.destroy_node(self)
            raise
        self.clock_pub = (self.create_publisher(Clock, '/clock', 10) if self.publish_clock
                          else None)
        self._acknowledged: set[tuple[int, int]] = set()
        self._awaited: set[tuple[int, int]] = set()  # published, acknowledgement awaited
        self._ack_condition = threading.Condition()
        self.ack_sub = None
        if self.lockstep:
            self.ack_sub = self.create_subscription(Odometry, self.lockstep_topic, self._on_ack,
                                                    10)
        self.published = 0
        self.lockstep_timeouts = 0
        self.done = Future()
        self._stopping = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f'{node_name}-play', daemon=True)
        self._thread.start()

    def _publisher(self, msg_type, name: str, suffix: str, qos):
        """The publisher of topic parameter `name` (a transport's subtopic of the remapped
        base topic, as the tracking nodes subscribe to it); ConfigError in one line naming the
        parameter when it is no valid topic name."""
        topic = self.topics[name]
        try:
            return self.create_publisher(msg_type, transport_topic(self, topic, suffix), qos)
        except (NameValidationException, RuntimeError) as error:  # rcl's RCLError
            raise topic_error(name, topic, error) from None

    def _configure(self, sequence: Sequence | None) -> None:
        self.config = declare_config(self, sections=['data'])
        p = self._declare
        source = p('source', 'synthetic', 'TUM folder, bag, or synthetic[:loop|:repeated|:shake]')
        self.intrinsics = p('intrinsics', '', 'fx,fy,cx,cy[,k1,k2,p1,p2[,k3]] of a TUM folder '
                            'or bag camera (empty: the source\'s)')
        self.rate = positive('rate', p('rate', 1.0, 'speed factor (0: as fast as possible)'),
                             allow_zero=True)
        self.start = positive('start', p('start', 0.0, 'seconds from the first frame'),
                              allow_zero=True)
        self.stop = positive('stop', p('stop', 0.0, 'seconds from the first frame (0: end)'),
                             allow_zero=True)
        self.delay = positive('delay', p('delay', 0.0, 'seconds to wait before the first frame, '
                                         'after the consumers are found'), allow_zero=True)
        self.loop = p('loop', False, 'start again after the last frame')
        self.lockstep = p('lockstep', False, 'wait for the consumer after each frame')
        self.lockstep_topic = p('lockstep_topic', 'odom',
                                'nav_msgs/Odometry topic whose stamps acknowledge frames')
        self.lockstep_timeout = positive('lockstep_timeout', p(
            'lockstep_timeout', 10.0, 'seconds to wait for the acknowledgement of a frame'))
        self.wait_for_subscribers = positive('wait_for_subscribers', p(
            'wait_for_subscribers', 10.0, 'seconds to wait for image subscribers before playing '
            '(0: do not wait)'), allow_zero=True)
        self.depth_encoding = choice('depth_encoding', p('depth_encoding', '32FC1',
                                                         'depth image encoding'), DEPTH_ENCODINGS)
        self.camera_frame = p('camera_frame', 'openni_rgb_optical_frame', 'frame_id of the images')
        self.publish_clock = p('publish_clock', False, 'publish /clock at the frames\' stamps')
        self.image_transport = choice('image_transport', p(
            'image_transport', 'raw', 'raw, or compressed (colour and compressedDepth)'),
            ('raw', 'compressed'))
        self.compressed_format = choice('compressed_format', p(
            'compressed_format', 'jpeg', 'colour compression with image_transport:=compressed'),
            COMPRESSED_FORMATS)
        self.topics = {name: p(name, default, f'{name.split("_")[0]} topic')
                       for name, default in DEFAULT_TOPICS.items()}
        synthetic = {'num_frames': p('synthetic.frames', 120, 'frames of a synthetic source'),
                     'width': p('synthetic.width', 640, 'image width of a synthetic source'),
                     'height': p('synthetic.height', 480, 'image height of a synthetic source'),
                     'seed': p('synthetic.seed', 0, 'seed of a synthetic source')}
        reject_unknown_overrides(self)
        self.sequence = sequence if sequence is not None else self._open(source, synthetic)
        if self.stop and self.stop <= self.start:
            raise ConfigError(f'parameter stop ({self.stop} s) must be after start '
                              f'({self.start} s), or 0 for the end')

    def _declare(self, name, default, description):
        return node_parameter(self, name, default, description)

    def _open(self, source: str, synthetic: dict) -> Sequence:
        data = self.config.data
        if names_synthetic(source):
            kind = source.partition(':')[2] or 'sweep'
            if kind not in SYNTHETIC_KINDS:  # the kinds `kinect-slam run` knows
                raise ConfigError(f'parameter source: unknown synthetic sequence {source!r} '
                                  f'({SYNTHETIC_SOURCES})')
            return synthetic_sequence(kind, synthetic['num_frames'], synthetic['seed'],
                                      synthetic['width'], synthetic['height'])
        intrinsics = None
        if self.intrinsics:
            try:
                intrinsics = Intrinsics.parse(self.intrinsics)
            except DataError as error:
                raise ConfigError(f'parameter intrinsics: '
                                  f'{str(error).removeprefix("--intrinsics: ")}') from None
        return open_configured(source, data, intrinsics=intrinsics)

    # ---- playing (own thread) ------------------------------------------------------------

    def _run(self) -> None:
        try:
            self._wait_for_consumers()
            if self.delay and self._stopping.wait(self.delay):
                return
            offset = 0.0
            while not self._stopping.is_set():
                published = self.published
                last_relative = self._play_once(offset)
                if self.published == published and not self._stopping.is_set():
                    self.get_logger().warning(f'nothing to play: start {self.start:g} s is past '
                                              f'the end of the sequence (or max_frames is 0)')
                    break
                if not self.loop or last_relative is None:
                    break
                offset += last_relative + 1.0 / 30.0  # stamps keep increasing across loops
            self.get_logger().info(f'played {self.published} frames'
                                   + (f', {self.lockstep_timeouts} lockstep timeouts'
                                      if self.lockstep_timeouts else ''))
        except Exception as error:  # noqa: BLE001 - reported, then the node ends
            self.get_logger().error(f'playback failed: {error}')
        finally:
            if not self.done.done():
                self.done.set_result(self.published)  # wakes spin_until_future_complete

    def _wait_for_consumers(self) -> None:
        if not self.wait_for_subscribers:
            return
        deadline = time.monotonic() + self.wait_for_subscribers

        def ready() -> bool:
            if self.ack_sub is None:  # someone watches the colour images
                return self.rgb_pub.get_subscription_count() > 0
            # lockstep: the consumer takes all three topics and publishes the acknowledgements
            return (all(pub.get_subscription_count() > 0
                        for pub in (self.rgb_pub, self.depth_pub, self.info_pub))
                    and self.ack_sub.get_publisher_count() > 0)

        start = time.monotonic()
        while not ready() and not self._stopping.is_set():
            if time.monotonic() > deadline:
                self.get_logger().warning(f'no consumer after {self.wait_for_subscribers:g} s; '
                                          f'playing anyway')
                return
            time.sleep(0.02)
        self.get_logger().info(f'consumer found after {time.monotonic() - start:.1f} s'
                               + (f'; playing in {self.delay:g} s' if self.delay else ''))

    def _play_once(self, offset: float) -> float | None:
        """One pass over the sequence; the last frame's seconds from the first, None if none."""
        first_stamp = wall_start = None
        relative = None
        max_frames = self.config.data.max_frames
        for count, (frame, _) in enumerate(prefetch(self.sequence)):
            if self._stopping.is_set() or (max_frames is not None and count >= max_frames):
                break
            if first_stamp is None:
                first_stamp = frame.stamp
            relative = frame.stamp - first_stamp
            if relative < self.start:
                continue
            if self.stop and relative > self.stop:
                break
            if self.rate > 0:
                if wall_start is None:
                    wall_start = time.monotonic() - (relative - self.start) / self.rate
                delay = wall_start + (relative - self.start) / self.rate - time.monotonic()
                if delay > 0 and self._stopping.wait(delay):
                    break
            if self.lockstep:
                self._wait_for_ack(self.publish_frame(frame, offset, awaited=True))
            else:
                self.publish_frame(frame, offset)
        return relative

    def publish_frame(self, frame: RgbdFrame, offset: float = 0.0,
                      awaited: bool = False) -> tuple[int, int]:
        """Publish CameraInfo, depth and colour of one frame; returns the colour stamp key.
        awaited: its acknowledgement will be waited for (lockstep)."""
        header = Header(stamp=sec_to_stamp(frame.stamp + offset), frame_id=self.camera_frame)
        if awaited:
            with self._ack_condition:
                self._awaited.add(stamp_key(header.stamp))
        depth_stamp = frame.depth_stamp if frame.depth_stamp is not None else frame.stamp
        depth_header = Header(stamp=sec_to_stamp(depth_stamp + offset), frame_id=self.camera_frame)
        if self.clock_pub is not None:
            self.clock_pub.publish(Clock(clock=header.stamp))
        self.info_pub.publish(camera_info_msg(header, frame.intrinsics))
        if self.image_transport == 'compressed':
            self.depth_pub.publish(compressed_depth_msg(depth_header, frame.depth_m,
                                                        self.depth_encoding))
            self.rgb_pub.publish(compressed_rgb_msg(header, frame.rgb, self.compressed_format))
        else:
            self.depth_pub.publish(depth_image_msg(depth_header, frame.depth_m,
                                                   self.depth_encoding))
            self.rgb_pub.publish(rgb_image_msg(header, frame.rgb))
        self.published += 1
        return stamp_key(header.stamp)

    def _on_ack(self, msg: Odometry) -> None:
        key = stamp_key(msg.header.stamp)
        with self._ack_condition:
            if key in self._awaited:  # not other odometry on the topic, nor a late one
                self._acknowledged.add(key)
                self._ack_condition.notify_all()

    def _wait_for_ack(self, key: tuple[int, int]) -> None:
        deadline = time.monotonic() + self.lockstep_timeout
        with self._ack_condition:
            while key not in self._acknowledged and not self._stopping.is_set():
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    self.lockstep_timeouts += 1
                    self.get_logger().warning(
                        f'lockstep: no {self.lockstep_topic} message for the frame stamped '
                        f'{key[0]}.{key[1]:09d} within {self.lockstep_timeout:g} s; going on '
                        f'(a consumer in another process should subscribe with reliable QoS: '
                        f'best-effort images can be lost there)',
                        throttle_duration_sec=5.0)
                    break
                self._ack_condition.wait(min(remaining, 0.1))
            self._acknowledged.discard(key)
            self._awaited.discard(key)

    def destroy_node(self) -> None:
        self._stopping.set()
        with self._ack_condition:
            self._ack_condition.notify_all()
        if self._thread is not threading.current_thread():
            self._thread.join(5.0)
        super().destroy_node()


def main(args: list[str] | None = None) -> None:
    sys.exit(run_node(NAME, RgbdPlayerNode, args))


if __name__ == '__main__':
    main()

"""rgbd_slam: odometry + loop closure / pose graph + OctoMap map on ROS topics.

Subscribes like rgbd_odometry (camera/rgb/image_color, camera/depth/image, camera/rgb/camera_info).
Publishes:
  odom       nav_msgs/Odometry, odom_frame -> child: continuous (never jumps at loop closures)
  pose       geometry_msgs/PoseStamped of the child in map_frame (corrected by the back-end)
  path       nav_msgs/Path of the optimized keyframe poses in map_frame
  map_cloud  sensor_msgs/PointCloud2, centres of the occupied voxels (transient local)
  grid       nav_msgs/OccupancyGrid, the 2D projection for ground robots (transient local)
  map_markers visualization_msgs/MarkerArray of the occupied voxels, with publish_markers:=true
  octomap_binary, octomap_full  octomap_msgs/Octomap (transient local) when octomap_msgs is
             installed, published while someone subscribes, at most every octomap_period
  /diagnostics  diagnostic_msgs/DiagnosticArray, one status per frame (tracking diagnostics)
  TF map -> odom (publish_map_tf) and odom -> child (publish_odom_tf) when tf2_ros is installed;
  with odom_from_tf:=true odom -> base comes from TF (wheel odometry) and only map -> odom is
  published, computed at each frame's stamp.
Services (std_srvs/Trigger): ~/save writes the map into map_dir; ~/reset starts from scratch.
Both run on a thread of their own: the executor goes on while a map is written.
With save_on_shutdown:=true the node saves the map on shutdown too, before and after the final
optimization a `kinect-slam run` ends with (see after_tracking).
~/get_octomap (octomap_msgs/GetOctomap): the binary octomap of the map as it is.

The tracking, back-end and map are the library's Slam: its Mapper keeps the octree in the node's
map frame (the first base pose, z-up when the camera starts level, see frames.py), that is
T_map_world = the base_to_camera mounting, and rebuilds it after loop closures. The map
parameters are the config keys `octree.*`, `grid.*` and `mapping.*` (e.g. mapping.depth_stride);
mapping.keep_images defaults to false here (see its description).

~/save writes what `kinect-slam run --out` writes (kinect_slam.pipeline.write_results), so the
CLI works on it (`kinect-slam localize MAP_DIR image.png`, `kinect-slam plan MAP_DIR ...`):
map/ (the saved Slam: keyframes, pose graph, descriptors), map.bt (OctoMap), map.pgm/map.yaml
(map_server) and map.png, cloud.ply (only with mapping.keep_images; mesh.ply also with
mapping.mesh), trajectory.tum and keyframes.tum (camera optical frame poses in the library's
world frame, the first camera, as the CLI reports them), config.yaml, metrics.json,
trajectory.png, and frames.yaml: map_frame and T_map_world, which relates the world frame to
map_frame (the frame of map.bt and the grid).
"""
from __future__ import annotations

import array
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
import yaml
from geometry_msgs.msg import Point, PoseStamped
from nav_msgs.msg import OccupancyGrid, Odometry, Path as PathMsg
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.task import Future
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import ColorRGBA, Header
from std_srvs.srv import Trigger
from visualization_msgs.msg import Marker, MarkerArray

from kinect_slam.config import Config
from kinect_slam.errors import ConfigError, DataError, KinectSlamError
from kinect_slam.frontend.odometry import TrackingResult
from kinect_slam.geometry import invert
from kinect_slam.mapping.grid import UNKNOWN, OccupancyGrid2D
from kinect_slam.pipeline import prepare_run_folder, write_results
from kinect_slam.slam import Slam
from kinect_slam.types import RgbdFrame
from kinect_slam_ros.frames import OdometryChain
from kinect_slam_ros.messages import (occupancy_grid_msg, odometry_msg, path_msg, point_cloud_msg,
                                      pose_stamped, transform_stamped)
from kinect_slam_ros.params import node_parameter, positive
from kinect_slam_ros.runner import run_node
from kinect_slam_ros.tf import TfBroadcaster
from kinect_slam_ros.tracker import RgbdTrackerNode, steady_clock

try:  # not on PyPI: a ROS install (or the ../shared/ros2 underlay) has it
    from octomap_msgs.msg import Octomap
    from octomap_msgs.srv import GetOctomap
except ImportError:
    Octomap = GetOctomap = None

NAME = 'rgbd_slam'
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)


class RgbdSlamNode(RgbdTrackerNode):
    """Full SLAM: tracking, back-end and the occupancy map (all kinect_slam.slam.Slam)."""

    CONFIG_DEFAULTS = {
        'mapping.keep_images': (False, 'rgbd_slam defaults it to false (the library to true): a '
                                'long-running robot should not keep every keyframe\'s colour '
                                'and depth image in memory; true also writes cloud.ply (and '
                                'mesh.ply with mapping.mesh) on ~/save'),
    }

    def __init__(self, node_name: str = NAME, **kwargs):
        super().__init__(node_name, **kwargs)
        self.odom_pub = self.create_publisher(Odometry, 'odom', 10)
        self.pose_pub = self.create_publisher(PoseStamped, 'pose', 10)
        self.path_pub = self.create_publisher(PathMsg, 'path', LATCHED)
        self.cloud_pub = self.create_publisher(PointCloud2, 'map_cloud', LATCHED)
        self.grid_pub = self.create_publisher(OccupancyGrid, 'grid', LATCHED)
        self.marker_pub = (self.create_publisher(MarkerArray, 'map_markers', LATCHED)
                           if self.publish_markers else None)
        self.tf = TfBroadcaster(self, self.publish_map_tf or self.publish_odom_tf)
        self.odom_tf_misses = 0  # frames without map -> odom: no wheel odometry in TF at them
        self.octomap_pubs = {}
        if self.publish_octomap and Octomap is None:
            self.get_logger().info('octomap_msgs is not installed: no octomap_binary / '
                                   'octomap_full topics, no ~/get_octomap')
        elif self.publish_octomap:
            self.octomap_pubs = {binary: self.create_publisher(Octomap, topic, LATCHED)
                                 for binary, topic in ((True, 'octomap_binary'),
                                                       (False, 'octomap_full'))}
            self.create_service(GetOctomap, '~/get_octomap', self._on_get_octomap)
        self._octomap_version = {True: None, False: None}
        self._octomap_published = {True: 0.0, False: 0.0}
        # the services await a background thread: their own group, so that the node's other
        # callbacks (images, timers) go on meanwhile; the guard wakes the executor when it ends
        self._background: list[threading.Thread] = []
        self._wake = self.create_guard_condition(lambda: None)
        services = MutuallyExclusiveCallbackGroup()
        self.create_service(Trigger, '~/save', self._on_save, callback_group=services)
        self.create_service(Trigger, '~/reset', self._on_reset, callback_group=services)
        self._start_map()
        self.map_publications = 0
        # the last keyframes' map also goes out when no frame follows them
        # on wall time: a replay's /clock stands still after its last frame
        self.create_timer(max(self.map_period, 0.2), self._on_map_timer, clock=steady_clock())

    def declare_node_parameters(self) -> None:
        p = node_parameter
        self.map_frame = p(self, 'map_frame', 'map', 'frame of the corrected pose and the map')
        self.map_dir = p(self, 'map_dir', 'kinect_slam_map', 'folder ~/save writes the map into')
        self.save_on_shutdown = p(
            self, 'save_on_shutdown', False, 'on shutdown (Ctrl-C, SIGTERM) write the map into '
            'map_dir, then run the final optimization `kinect-slam run` ends with (batch pose '
            'graph; bundle adjustment with loops) and write it again')
        self.map_period = positive('map_period', p(
            self, 'map_period', 1.0, 'least seconds between map publications'), allow_zero=True)
        self.publish_markers = p(self, 'publish_markers', False, 'publish map_markers too')
        self.publish_octomap = p(self, 'publish_octomap', True,
                                 'publish octomap_binary and octomap_full (octomap_msgs)')
        self.octomap_period = positive('octomap_period', p(
            self, 'octomap_period', 2.0, 'least seconds between octomap publications (each '
            'serializes the whole octree)'), allow_zero=True)
        self.publish_map_tf = p(self, 'publish_map_tf', True,
                                'broadcast map_frame -> odom_frame') and self.publish_tf
        self.odom_from_tf = p(self, 'odom_from_tf', False,
                              'odom_frame -> base_frame comes from TF (wheel odometry): publish '
                              'only map -> odom, computed at each frame\'s stamp')
        self.odom_tf_timeout = positive('odom_tf_timeout', p(
            self, 'odom_tf_timeout', 0.2, 'seconds a frame waits for odom -> base in TF '
            '(odom_from_tf)'), allow_zero=True)
        if self.save_on_shutdown:  # told now, not when the robot stops after its mission
            try:
                prepare_run_folder(self.map_dir, flag='parameter map_dir')
            except DataError as error:
                raise ConfigError(f'save_on_shutdown: {error}') from None
        if self.odom_from_tf:
            if not self.base_frame:
                raise ConfigError('parameter odom_from_tf needs a base_frame: TF\'s odometry '
                                  'moves the base')
            self.publish_odom_tf = False  # the wheel odometry owns odom -> base

    def configure(self, config: Config) -> None:
        if not config.mapping.enabled:
            self.get_logger().warning('mapping.enabled is false: no map_cloud, grid or map files')

    def make_slam(self, config: Config) -> Slam:
        """The library's Slam with its map in map_frame: T_map_world = T_base_cam."""
        try:
            return Slam(config, T_map_world=self.frames.T_base_cam)
        except ValueError as error:  # e.g. octree.resolution <= 0
            raise ConfigError(f'invalid map parameters: {error}') from None

    # ---- results (worker thread, tracker lock held) --------------------------------------

    def on_result(self, frame: RgbdFrame, result: TrackingResult, header: Header) -> None:
        slam = self.slam
        corrected = slam.current_pose()
        if result.keyframe_from_previous:  # the frame before became the keyframe
            self.chain.rebase(slam.odometry.keyframe.id)
            if self._last_stamp_msg is not None:  # its input stamp
                self._keyframe_stamps[slam.odometry.keyframe.id] = self._last_stamp_msg
        T_odom_cam = self.chain.update(result.keyframe_id, result.T_keyframe_cam, corrected,
                                       result.is_keyframe, slam.odometry.keyframe.id)
        frames, child = self.frames, self.child_frame(header)
        odom_header = Header(stamp=header.stamp, frame_id=self.odom_frame)
        map_header = Header(stamp=header.stamp, frame_id=self.map_frame)
        T_odom_child = frames.child_pose(T_odom_cam)
        # in odom: the keyframe's orientation along the chain, not the loop-corrected one
        covariance = frames.covariance(result.status, result.information, T_odom_cam,
                                       result.T_keyframe_cam)
        self.odom_pub.publish(odometry_msg(odom_header, child, T_odom_child, covariance))
        T_map_child = frames.child_pose(corrected)
        self.pose_pub.publish(pose_stamped(map_header, T_map_child))
        if self.odom_from_tf:
            T_map_odom = self._map_to_wheel_odom(T_map_child, child, header.stamp)
        else:
            T_map_odom = (frames.T_odom_world @ self.chain.T_world_odom()
                          @ invert(frames.T_odom_world))
        transforms = []
        if self.publish_map_tf and T_map_odom is not None:
            transforms.append(transform_stamped(map_header, self.odom_frame, T_map_odom))
        if self.publish_odom_tf:
            transforms.append(transform_stamped(odom_header, child, T_odom_child))
        self.tf.send(transforms)
        self._last_stamp_msg = header.stamp
        if result.is_keyframe or result.keyframe_from_previous:
            if result.is_keyframe:
                self._keyframe_stamps[slam.odometry.keyframe.id] = header.stamp
            keyframes = slam.keyframe_trajectory()
            stamps = [self._keyframe_stamps.get(key, stamp)  # the input stamps, exactly
                      for key, stamp in enumerate(keyframes.stamps)]
            self.path_pub.publish(path_msg(map_header, stamps,
                                           [frames.child_pose(T) for T in keyframes.poses]))
        if self._map_dirty and time.monotonic() - self._map_published >= self.map_period:
            self.publish_map(header.stamp)

    def _map_to_wheel_odom(self, T_map_base: np.ndarray, base: str, stamp) -> np.ndarray | None:
        """T_map_odom = T_map_base (SLAM) @ T_odom_base^-1 (TF at the frame's stamp), or None
        (counted, logged throttled) when TF has no odometry there."""
        T_odom_base, why = self.tf_listener.lookup(self.odom_frame, base, stamp,
                                                   self.odom_tf_timeout)
        if T_odom_base is None:
            self.odom_tf_misses += 1
            self.get_logger().warning(
                f'odom_from_tf: no {self.odom_frame} -> {base} in TF at the frame\'s stamp '
                f'({why}); no map -> {self.odom_frame} for it ({self.odom_tf_misses} so far)',
                throttle_duration_sec=5.0)
            return None
        return T_map_base @ invert(T_odom_base)

    @property
    def _map_dirty(self) -> bool:
        """The library's map changed since it was last published (a keyframe was inserted, or
        a rebuild after a loop closure was swapped in on its background thread)."""
        mapper = self.slam.mapper
        return mapper is not None and mapper.version != self._map_version

    def publish_map(self, stamp=None) -> None:
        """Publish map_cloud, grid (and map_markers) of the library's map; latched."""
        mapper = self.slam.mapper
        if mapper is None:
            return
        self._map_version = mapper.version
        # the latest input stamp (a bag's time, not the wall clock), else now
        stamp = stamp or self._last_stamp_msg or self.get_clock().now().to_msg()
        header = Header(stamp=stamp, frame_id=self.map_frame)
        centers, grid, no_grid = mapper.snapshot()   # both from the same octree
        self.cloud_pub.publish(point_cloud_msg(header, centers))
        if grid is not None:
            self.grid_pub.publish(occupancy_grid_msg(header, grid))
        elif len(centers):
            self.get_logger().warning(f'no occupancy grid: {no_grid}', throttle_duration_sec=30.0)
        if self.marker_pub is not None:
            self.marker_pub.publish(self._markers(header, centers,
                                                  mapper.config.octree.resolution))
        self._map_published = time.monotonic()
        self.map_publications += 1

    def _on_map_timer(self) -> None:
        self._publish_octomaps()
        if not self._map_dirty or not self._slam_lock.acquire(blocking=False):
            return  # the worker holds the tracker: it publishes the map itself
        try:
            if self._map_dirty:
                self.publish_map()
        finally:
            self._slam_lock.release()

    def octomap_msg(self, binary: bool = True, stamp=None) -> 'Octomap':
        """octomap_msgs/Octomap of the map as it is now (binary: free/occupied, as
        octomap_server's octomap_binary; else the full probabilities), in map_frame."""
        mapper = self.slam.mapper
        data, resolution = (mapper.stream(binary) if mapper is not None
                            else (b'', self.config.octree.resolution))
        stamp = stamp or self._last_stamp_msg or self.get_clock().now().to_msg()
        return Octomap(header=Header(stamp=stamp, frame_id=self.map_frame), binary=binary,
                       id='OcTree', resolution=float(resolution),
                       data=array.array('b', data))

    def _publish_octomaps(self, force: bool = False) -> None:
        """On the executor (map timer), not the tracking thread: serializing takes about as
        long as a few frames. Only while someone subscribes (late subscribers get the latched
        one), only when the map changed, at most every octomap_period; force: the map was just
        cleared."""
        mapper = self.slam.mapper
        version = mapper.version if mapper is not None else 0
        for binary, publisher in self.octomap_pubs.items():
            due = (time.monotonic() - self._octomap_published[binary] >= self.octomap_period
                   and publisher.get_subscription_count() > 0
                   and self._octomap_version[binary] != version)
            if force or due:
                publisher.publish(self.octomap_msg(binary))
                self._octomap_version[binary] = version
                self._octomap_published[binary] = time.monotonic()

    def _on_get_octomap(self, request, response):
        response.map = self.octomap_msg(binary=True)
        return response

    @staticmethod
    def _markers(header: Header, centers: np.ndarray, size: float) -> MarkerArray:
        """One CUBE_LIST of the occupied voxels, coloured by height."""
        marker = Marker(header=header, ns='occupied', id=0, type=Marker.CUBE_LIST,
                        action=Marker.ADD if len(centers) else Marker.DELETE)
        marker.pose.orientation.w = 1.0
        marker.scale.x = marker.scale.y = marker.scale.z = size
        if len(centers):
            z = centers[:, 2]
            shade = (z - z.min()) / max(float(np.ptp(z)), 1e-6)
            marker.points = [Point(x=float(x), y=float(y), z=float(h)) for x, y, h in centers]
            marker.colors = [ColorRGBA(r=float(s), g=float(1 - abs(2 * s - 1)), b=float(1 - s),
                                       a=1.0) for s in shade]
        return MarkerArray(markers=[marker])

    # ---- services (awaited on the executor, run on a thread of their own) ----------------

    async def _on_save(self, request, response):
        """success: the map is saved; the message also names any file that was not."""
        log = self.get_logger()
        level = log.error
        try:
            folder, problems = await self._in_background(lambda: self.save_map(self.map_dir))
            response.success = True
            response.message = f'map saved to {folder}{_not_written(problems)}'
            level = log.warning if problems else log.info
        except (KinectSlamError, OSError) as error:
            response.success, response.message = False, f'cannot save the map: {error}'
        except Exception as error:  # noqa: BLE001 - a failed save must not end the node
            response.success = False
            response.message = f'cannot save the map: {type(error).__name__}: {error}'
        level(response.message)
        return response

    def save_map(self, folder: str | Path) -> tuple[Path, list[str]]:
        """Write the map into `folder` (created) as `kinect-slam run --out` does, plus
        frames.yaml; see the module docstring. Tracking waits meanwhile (its queue drops the
        oldest pairs). Returns the folder and the files that could not be written (one line
        each: write_results; the others are written); DataError when nothing can be."""
        folder = Path(folder)
        with self._slam_lock:
            slam = self.slam
            if not slam.keyframes:
                raise DataError('no keyframe yet, nothing to save')
            prepare_run_folder(folder, flag='map_dir')  # one line if it cannot be written
            metrics = {'sequence': f'{self.get_fully_qualified_name()} '
                                   f'({self.topics["rgb_topic"]})',
                       'frames': slam.counters.frames, **slam.metrics(), 'node': self.stats()}
            problems = write_results(folder, slam, slam.config, metrics)
            frames = {'map_frame': self.map_frame, 'odom_frame': self.odom_frame,
                      'T_map_world': self.frames.T_base_cam.tolist(),
                      'note': 'map.bt and the grid are in map_frame; map/, trajectory.tum and '
                              'keyframes.tum in the library world frame (the first camera\'s '
                              'optical frame); T_map_world maps world into map_frame'}
            (folder / 'frames.yaml').write_text(yaml.safe_dump(frames, sort_keys=False))
        return folder, problems

    async def _on_reset(self, request, response):
        try:
            await self._in_background(self.reset)
            response.success = True
            response.message = 'SLAM reset: map cleared, next frame is origin'
        except Exception as error:  # noqa: BLE001 - a failed reset must not end the node
            response.success = False
            response.message = f'cannot reset: {type(error).__name__}: {error}'
        self.get_logger().info(response.message)
        return response

    def clear_outputs(self, stamp=None) -> None:
        """After a reset: the latched topics must not keep showing the old map and path."""
        self._start_map()
        header = Header(stamp=stamp or self.get_clock().now().to_msg(), frame_id=self.map_frame)
        self.path_pub.publish(PathMsg(header=header))
        unknown = OccupancyGrid2D(np.full((1, 1), UNKNOWN, np.int8),
                                  self.config.octree.resolution, (0.0, 0.0))
        self.grid_pub.publish(occupancy_grid_msg(header, unknown))
        self.publish_map(header.stamp)  # the empty cloud (and markers deleted)
        self._publish_octomaps(force=True)

    def _in_background(self, function: Callable[[], Any]) -> Future:
        """Run function on a new thread; the returned Future (awaitable in a callback) gets its
        result or exception."""
        future = Future()

        def target():
            try:
                future.set_result(function())
            except BaseException as error:  # noqa: BLE001 - handed to the awaiting callback
                future.set_exception(error)
            finally:
                self._wake.trigger()  # the executor resumes the awaiting callback now

        thread = threading.Thread(target=target, name=f'{self.get_name()}-service', daemon=True)
        self._background = [t for t in self._background if t.is_alive()] + [thread]
        thread.start()
        return future

    def _start_map(self) -> None:
        self.chain = OdometryChain()
        self._keyframe_stamps: dict[int, Any] = {}  # keyframe id -> its image's header stamp
        self._last_stamp_msg = None
        self._map_version = self.slam.mapper.version if self.slam.mapper is not None else 0
        self._map_published = 0.0

    def after_tracking(self) -> None:
        """save_on_shutdown: the map as it is, then the final optimization, then the map
        again. The first save is there because a shutdown may not wait for the second: `ros2
        launch` escalates to SIGTERM after its sigterm_timeout, and a SIGTERM or a later
        SIGINT during the clean-up ends the process at once (runner.py). Each file is replaced
        atomically (map/'s files are written aside and renamed together, and a pair from two
        saves is refused on load), and a folder whose save was cut off keeps its INCOMPLETE
        file. A file that cannot be written is logged and the rest are still written; only a
        save that can write nothing ends the sequence."""
        if not self.save_on_shutdown:
            return
        log = self.get_logger()
        if not self.slam.keyframes:
            log.info('save_on_shutdown: no keyframe yet, no map to save')
            return
        try:
            folder, problems = self.save_map(self.map_dir)
            (log.warning if problems else log.info)(
                f'map saved to {folder}{_not_written(problems)}; the final optimization runs '
                f'(seconds on a long run; the map is saved again after it)')
            start = time.monotonic()
            with self._slam_lock:
                self.slam.finish()
            folder, problems = self.save_map(self.map_dir)
            (log.warning if problems else log.info)(
                f'map saved to {folder} after the final optimization '
                f'({time.monotonic() - start:.1f} s){_not_written(problems)}')
        except (KinectSlamError, OSError) as error:
            log.error(f'save_on_shutdown: cannot save the map: {error}')
        except Exception as error:  # noqa: BLE001 - the node must still be destroyed
            log.error(f'save_on_shutdown: {type(error).__name__}: {error}')

    def destroy_node(self) -> None:
        for thread in getattr(self, '_background', []):  # a map being written is finished
            thread.join()
        super().destroy_node()  # after_tracking: save_on_shutdown


def _not_written(problems: list[str]) -> str:
    """What a save's message adds for the files write_results could not write ('' for none)."""
    return f' (not written: {"; ".join(problems)})' if problems else ''


def main(args: list[str] | None = None) -> None:
    sys.exit(run_node(NAME, RgbdSlamNode, args))


if __name__ == '__main__':
    main()

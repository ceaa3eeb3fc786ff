"""Keyframes into maps: the threaded keeper of the OctoMap occupancy octree (and the 2D grid
and dense outputs built from it, see export.py).

Everything here is in the z-up `map` frame (see MappingConfig): T_map_world turns the SLAM world
(the first camera's optical frame) into it. Each keyframe's sampled depth points are kept in its
camera frame, so after a loop closure the octree is rebuilt from the keyframes' optimized poses.
Neither waits for OctoMap: keyframes are inserted by a background worker in arrival order, and a
rebuild runs on its own thread and is swapped in when done, so tracking goes on meanwhile.
"""
from __future__ import annotations

import logging
import threading
import time
from collections import deque

import numpy as np

from kinect_slam.config import Config
from kinect_slam.errors import KinectSlamError
from kinect_slam.geometry import (depth_to_points, invert, rotation_angle, transform_points,
                                  translation_norm)
from kinect_slam.mapping.dense import camera_cloud
from kinect_slam.mapping.floor import estimate_floor, floor_map_frame, level_map_frame
from kinect_slam.mapping.grid import OccupancyGrid2D
from kinect_slam.mapping.octree import OctreeMap
from kinect_slam.stats import median
from kinect_slam.types import RgbdFrame

log = logging.getLogger(__name__)

class Mapper:
    """Maintains the octree from keyframes and writes map outputs.

    Thread use: add_keyframe and rebuild return at once; `octree`, metrics() and write() wait
    for the pending work first. snapshot() and grid() read the map as it is, under the map's
    lock, for readers that must not wait (a ROS node publishing while tracking goes on).
    """

    def __init__(self, config: Config, T_map_world: np.ndarray | None = None):
        """T_map_world: the map frame (default: level_map_frame(mapping.camera_height_m)); a
        robot passes its base-to-camera mounting so the map is the first base pose."""
        self.config = config
        self.frame_given = T_map_world is not None
        self.T_map_world = (level_map_frame(config.mapping.camera_height_m) if T_map_world is None
                            else np.asarray(T_map_world, dtype=np.float64))
        self.floor: dict | None = None  # the floor the map frame was levelled on, if any
        self._octree = OctreeMap(config.octree)
        self.points_cam: dict[int, np.ndarray] = {}  # keyframe id -> Nx3 float32, optical frame
        self.images: dict[int, tuple[np.ndarray, np.ndarray, object]] = {}
        # keyframe id -> its map-cloud part (dense.camera_cloud), computed by the worker after
        # the keyframe's insertion, so that a run's end only places the parts
        self.clouds_cam: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.insert_ms: list[float] = []
        self.rebuild_ms: list[float] = []
        self.insert_errors = 0
        # _lock guards the octree (and the rebuild bookkeeping); _queue_lock the insertion
        # queue. Whoever needs both takes _lock first.
        self._lock = threading.Lock()
        self._queue_lock = threading.Lock()
        self._count_lock = threading.Lock()  # insert_errors (taken last, held briefly)
        self._queue: deque = deque()  # keyframes not yet in the octree, in arrival order
        self._worker: threading.Thread | None = None
        self._generation = 0
        self._rebuilding: threading.Thread | None = None
        self._rebuild_ids: set[int] = set()  # keyframes the running rebuild's snapshot holds
        self._arrived: list = []
        self._rebuild_requested = False
        self._floor_pending: dict | None = None  # the floor of a rebuild in a new frame
        self._keyframes: dict = {}  # id -> keyframe, for rebuilds at their current poses
        # id -> the T_world_cam the keyframe has in the octree now, and the distance of its
        # farthest point that the octree keeps (to bound how far a pose change moves it)
        self._map_poses: dict[int, np.ndarray] = {}
        self._reach: dict[int, float] = {}
        self.rebuilds_skipped = 0
        self.version = 0  # bumped whenever the octree changes (insert or swapped-in rebuild)

    @property
    def octree(self) -> OctreeMap:
        """The occupancy octree with every keyframe added so far (waits for pending work)."""
        self.wait()
        return self._octree

    def restore(self, points_cam: dict[int, np.ndarray], keyframes) -> None:
        """The map of saved keyframes (their depth points in the camera frame), rebuilt at
        their poses; returns when it is in place."""
        self.points_cam.update(points_cam)
        self.rebuild(keyframes, wait=True)

    def add_keyframe(self, keyframe, frame: RgbdFrame) -> None:
        """Keep the keyframe's depth points and queue its insertion into the octree."""
        cfg = self.config.mapping
        points = depth_to_points(frame.depth_m, frame.intrinsics.K, cfg.depth_stride)
        self.points_cam[keyframe.id] = points.astype(np.float32)
        self._keyframes[keyframe.id] = keyframe
        if cfg.keep_images:
            self.images[keyframe.id] = (frame.rgb, frame.depth_m, frame.intrinsics)
        with self._queue_lock:
            self._queue.append(keyframe)
            if self._worker is None:
                self._start_worker()

    def _start_worker(self) -> None:
        """Start the insertion worker (caller holds _queue_lock)."""
        self._worker = threading.Thread(target=self._insert_queued, daemon=True,
                                        name='kinect_slam-octree-insert')
        self._worker.start()

    def _insert_queued(self) -> None:
        """Worker: insert queued keyframes in arrival order until the queue is empty, and
        compute the map-cloud part of each (clouds_cam)."""
        while True:
            with self._lock:
                with self._queue_lock:
                    if not self._queue:
                        self._worker = None
                        return
                    keyframe = self._queue.popleft()
                start = time.perf_counter()
                # in the frame of the octree it enters (T_map_world changes with the swap of
                # a rebuild in a new frame, under this lock)
                T_world_cam = keyframe.T_world_cam.copy()
                T_map_cam = self.T_map_world @ T_world_cam
                inserted = self._insert_counted(self._octree, keyframe.id,
                                                self.points_cam[keyframe.id], T_map_cam)
                if inserted:
                    self._map_poses[keyframe.id] = T_world_cam
                    self.version += 1
                    if self._rebuilding is not None and keyframe.id not in self._rebuild_ids:
                        self._arrived.append(keyframe)  # the map being rebuilt must get it too
            if inserted:
                self.insert_ms.append((time.perf_counter() - start) * 1e3)
            self._cloud_part(keyframe.id)

    def _cloud_part(self, key: int) -> tuple[np.ndarray, np.ndarray] | None:
        """The keyframe's map-cloud part (computed once), or None when its images are not kept
        or it cannot be computed (the map then has no points of it; said once a keyframe)."""
        part = self.clouds_cam.get(key)
        if part is None and key in self.images:
            cfg = self.config.mapping
            rgb, depth, intrinsics = self.images[key]
            try:
                part = self.clouds_cam[key] = camera_cloud(rgb, depth, intrinsics,
                                                           cfg.cloud_voxel_m,
                                                           cfg.cloud_max_depth_m)
            except (ValueError, MemoryError) as failure:
                log.warning('keyframe %d left out of the map cloud: %s', key, failure)
                self.images.pop(key, None)
        return part

    def rebuild(self, keyframes=(), wait: bool = False, frame: np.ndarray | None = None,
                floor: dict | None = None) -> None:
        """Re-insert every keyframe at its current pose into a new octree, then swap it in.

        `keyframes`: keyframes to include besides those added with add_keyframe (a loaded map's).
        The new tree is built on a background thread (the sorted insertion releases the GIL,
        so tracking goes on); keyframes added meanwhile enter both trees. A rebuild asked for
        while one runs starts when that one is swapped in, from the poses of then (requests in
        between merge into it), so a burst of loop closures cannot keep every rebuild from
        finishing. frame: build in this T_map_world instead, which (with `floor`)
        takes effect when the new octree is swapped in, so the map and its frame change
        together; such a rebuild abandons a running one. wait=True returns when the latest map
        is in place.
        """
        with self._lock:
            for keyframe in keyframes:
                self._keyframes.setdefault(keyframe.id, keyframe)
            if self._rebuilding is None or frame is not None:
                self._start_rebuild(frame, floor)
            else:
                self._rebuild_requested = True
        if wait:
            self.wait()

    def _start_rebuild(self, frame: np.ndarray | None = None, floor: dict | None = None) -> None:
        """Start a rebuild thread from every keyframe's current pose, in `frame` (default: the
        current T_map_world) (caller holds _lock)."""
        T_map_world = self.T_map_world if frame is None else np.asarray(frame, dtype=np.float64)
        self._floor_pending = floor
        snapshot = [(key, self.points_cam[key], keyframe.T_world_cam.copy())
                    for key, keyframe in list(self._keyframes.items()) if key in self.points_cam]
        self._generation += 1
        self._arrived = []
        self._rebuild_ids = {key for key, _, _ in snapshot}
        self._rebuild_requested = False
        thread = threading.Thread(target=self._rebuild,
                                  args=(snapshot, T_map_world, self._generation),
                                  name='kinect_slam-octree-rebuild', daemon=True)
        self._rebuilding = thread
        thread.start()  # under the lock: a wait() elsewhere never sees it unstarted

    def _insert_counted(self, octree: OctreeMap, key: int, points_cam, T_map_cam) -> bool:
        """Insert one keyframe; an error is logged and counted and the map goes on without it."""
        try:
            octree.insert_keyframe(points_cam, T_map_cam)
            return True
        except Exception:  # worker threads: report, keep the map, go on
            with self._count_lock:  # the worker and a rebuild thread may both count
                self.insert_errors += 1
            log.exception('keyframe %s not inserted into the octree', key)
            return False

    def _rebuild(self, snapshot, T_map_world: np.ndarray, generation: int) -> None:
        start = time.perf_counter()
        poses = {}
        try:
            octree = OctreeMap(self.config.octree)
            for key, points_cam, T_world_cam in snapshot:
                if generation != self._generation:
                    return  # superseded by a newer rebuild
                if self._insert_counted(octree, key, points_cam, T_map_world @ T_world_cam):
                    poses[key] = T_world_cam
        except Exception:  # a worker thread: report, keep the current map
            log.exception('octree rebuild failed; the map keeps its previous poses')
            with self._lock:
                with self._count_lock:
                    self.insert_errors += 1
                if generation == self._generation:
                    self._finish_rebuild()
            return
        with self._lock:
            if generation != self._generation:
                return
            for keyframe in self._arrived:
                T_world_cam = keyframe.T_world_cam.copy()
                if self._insert_counted(octree, keyframe.id, self.points_cam[keyframe.id],
                                        T_map_world @ T_world_cam):
                    poses[keyframe.id] = T_world_cam
            # Queued keyframes that the snapshot already holds must not enter the new map twice.
            with self._queue_lock:
                self._queue = deque(keyframe for keyframe in self._queue
                                    if keyframe.id not in self._rebuild_ids)
            self.rebuild_ms.append((time.perf_counter() - start) * 1e3)
            self._octree, self.T_map_world = octree, T_map_world
            self._map_poses = poses
            if self._floor_pending is not None:
                self.floor = self._floor_pending
            self.version += 1
            self._finish_rebuild()
        log.info('octree rebuilt from %d keyframes in %.0f ms', len(snapshot),
                 self.rebuild_ms[-1])

    def moved_m(self, keyframes) -> float:
        """How far the points of `keyframes` in the octree moved with their poses since they
        were inserted: the largest |t| + angle x reach of a keyframe's pose change, where reach
        is the distance of its farthest point the octree keeps (octree.max_range). Keyframes
        still queued are left out (they enter at their pose of then); infinite while a rebuild
        runs (its snapshot's poses will replace the octree's)."""
        with self._lock:
            if self._rebuilding is not None:
                return np.inf
            largest = 0.0
            for keyframe in keyframes:
                inserted = self._map_poses.get(keyframe.id)
                if inserted is None or np.array_equal(inserted, keyframe.T_world_cam):
                    continue
                delta = invert(inserted) @ keyframe.T_world_cam
                largest = max(largest, translation_norm(delta)
                              + rotation_angle(delta) * self._reach_of(keyframe.id))
            return largest

    def _reach_of(self, key: int) -> float:
        reach = self._reach.get(key)
        if reach is None:
            points = self.points_cam[key]
            reach = float(np.sqrt((points.astype(np.float64) ** 2).sum(axis=1).max())
                          if len(points) else 0.0)
            max_range = self.config.octree.max_range
            reach = self._reach[key] = min(reach, max_range) if max_range > 0 else reach
        return reach

    def follow(self, keyframes, wait: bool = False) -> bool:
        """Rebuild the octree at the keyframes' current poses unless none of their points moved
        more than mapping.rebuild_tolerance voxels since insertion (moved_m): a rebuild
        re-inserts every keyframe, its cost grows with the map, while a shift well inside a
        voxel changes no voxel's meaning. Returns whether it rebuilt."""
        tolerance = self.config.mapping.rebuild_tolerance * self.config.octree.resolution
        if wait:
            self.wait()
        if self.moved_m(keyframes) <= tolerance:
            self.rebuilds_skipped += 1
            return False
        self.rebuild(keyframes, wait=wait)
        return True

    def _finish_rebuild(self) -> None:
        """The running rebuild is over: start the one asked for meanwhile (caller holds _lock)."""
        self._rebuilding, self._arrived, self._rebuild_ids = None, [], set()
        self._floor_pending = None
        if self._rebuild_requested:
            self._start_rebuild()

    def wait(self) -> None:
        """Until no insertion or rebuild is pending (the octree then holds every keyframe at
        its latest pose)."""
        while True:
            rebuilding, worker = self._rebuilding, self._worker
            if rebuilding is None and worker is None:
                return
            for thread in (rebuilding, worker):
                if thread is not None:
                    thread.join()
            # a thread that ended without clearing its slot (an error): drop it
            with self._lock:
                if self._rebuilding is rebuilding and rebuilding is not None:
                    self._rebuilding, self._floor_pending = None, None
                with self._queue_lock:
                    if self._worker is worker and worker is not None:
                        self._worker = None
                        if self._queue:  # keyframes it left: a new worker inserts them
                            self._start_worker()

    def level_to_floor(self, keyframes, wait: bool = False,
                       lower_by_m: float | None = None) -> bool:
        """Put the map frame on the floor seen in the keyframes' depth (offline runs, where the
        first camera's tilt and height are unknown), and rebuild the octree in it (on the
        rebuild thread; wait=True returns when it is in place).

        The floor is sought within mapping.floor_max_tilt_deg of the current frame's up.
        lower_by_m: only move to a floor at least that far below the current one (a second
        look with more keyframes: the first "floor" may have been a table top), measured in
        the frame in place now. Returns False (frame unchanged) when no (such) floor is found.
        T_map_world and `floor` change when the rebuilt octree is swapped in, together with it;
        if that rebuild fails, they stay as they were (`levelling` is False again).
        """
        cfg = self.config.mapping
        keyframes = [k for k in keyframes
                     if k.id in self.points_cam and np.all(np.isfinite(k.T_world_cam))]
        if not keyframes:
            return False
        step = max(1, sum(len(self.points_cam[k.id]) for k in keyframes) // 30000)
        points = np.concatenate([transform_points(k.T_world_cam,
                                                  self.points_cam[k.id][::step].astype(np.float64))
                                 for k in keyframes])
        up = self.T_map_world[2, :3]                    # the map's z axis in world coordinates
        cameras = np.array([k.T_world_cam[:3, 3] for k in keyframes])
        floor = estimate_floor(points, up, cameras, cfg.floor_max_tilt_deg)
        if floor is None:
            log.debug('no floor in %d keyframes yet', len(keyframes))
            return False
        normal, offset, fraction = floor
        if lower_by_m is not None:
            # height of the new floor's point below the first camera, in the current map frame
            foot = -offset * normal
            if (self.T_map_world[:3, :3] @ foot + self.T_map_world[:3, 3])[2] > -lower_by_m:
                return False
        # the first camera's optical axis against the floor: 0 when it looks level
        pitch = float(np.degrees(np.arcsin(np.clip(-normal[2], -1.0, 1.0))))
        floor_info = {'camera_height_m': float(offset), 'camera_pitch_down_deg': pitch,
                      'inlier_fraction': fraction, 'keyframes': len(keyframes)}
        log.info('floor found (%d keyframes): first camera %.2f m above it, looking %.1f '
                 'degrees down; rebuilding the map in its frame', len(keyframes), offset, pitch)
        self.rebuild(keyframes, wait=wait, frame=floor_map_frame(normal, offset),
                     floor=floor_info)
        return True

    @property
    def levelling(self) -> bool:
        """A rebuild in a floor-levelled frame is under way (not swapped in yet)."""
        return self._floor_pending is not None

    def snapshot(self):
        """(occupied voxel centres Nx3, 2D grid or None, why there is no grid or None) of the
        map as it is now, both from the same octree (no waiting for pending work)."""
        with self._lock:
            centers = self._octree.occupied_centers()
            if not len(centers):
                return centers, None, 'the map has no occupied voxels yet'
            try:
                return centers, OccupancyGrid2D.from_octree(self._octree, self.config.grid), None
            except KinectSlamError as error:
                return centers, None, str(error)

    def stream(self, binary: bool = True) -> tuple[bytes, float]:
        """(the octree in OctoMap's stream format, its resolution) as it is now (no waiting);
        see OctreeMap.stream."""
        with self._lock:
            return self._octree.stream(binary), self._octree.resolution

    def grid(self):
        """The 2D occupancy grid of the map as it is now (no waiting for pending work)."""
        with self._lock:
            return OccupancyGrid2D.from_octree(self._octree, self.config.grid)

    def metrics(self) -> dict:
        self.wait()
        metrics = {'octree_insert_ms_median': median(self.insert_ms)
                   if self.insert_ms else None,
                   'octree_rebuilds': len(self.rebuild_ms),
                   'octree_rebuilds_skipped': self.rebuilds_skipped,
                   'octree_rebuild_ms_max': max(self.rebuild_ms) if self.rebuild_ms else None,
                   'octree_memory_bytes': self._octree.memory_bytes(),
                   'octree_nodes': self._octree.num_nodes()}
        if self.insert_errors:
            metrics['octree_insert_errors'] = self.insert_errors
        if self.floor is not None:
            metrics['floor'] = self.floor
        return metrics

    def cloud_parts(self, keyframes) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """(points_cam, colours, T_map_cam) of the keyframes whose images are kept, at their
        current poses: the parts of the map cloud (dense.cloud_from_parts) and of the mesh.
        Call it after the pending work (the `octree` property waits for it)."""
        parts = []
        for keyframe in keyframes:
            part = self._cloud_part(keyframe.id)
            if part is not None:
                parts.append((*part, self.T_map_world @ keyframe.T_world_cam))
        return parts

"""The facade: hand it frames, read back poses. No file I/O here (pipeline.py writes results,
io/map_store.py saved maps).

Odometry tracks every frame against a keyframe; each new keyframe enters the pose graph with an
odometry edge and is checked for loop closures; when tracking is lost the frame is matched
against the keyframe database to recover. Every frame's pose is stored relative to its keyframe,
so the trajectory follows the keyframes when the graph moves them.
"""
from __future__ import annotations

import logging
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from kinect_slam.backend.loop_closure import KeyframeVerifier, LoopCloser, Match
from kinect_slam.backend.window import KeyframeWindow
from kinect_slam.config import Config
from kinect_slam.errors import (ConfigError, DataError, FrameError, KinectSlamError, first_line,
                                worth_logging)
from kinect_slam.frontend.odometry import Keyframe, Odometry, PreparedFrame, TrackingResult
from kinect_slam.io import map_store
from kinect_slam.io.map_store import MapState
from kinect_slam.geometry import interpolate_pose, invert
from kinect_slam.native import display
from kinect_slam.stats import median
from kinect_slam.types import RgbdFrame, TrackingStatus, Trajectory

log = logging.getLogger(__name__)

# Keyframe counts at which an offline run looks for the floor to level its map frame on, until it
# is found (and once more at finish()).
LEVEL_AFTER_KEYFRAMES = (3, 6, 10, 15, 25, 40)
SKIP_REASONS_KEPT = 1000  # the counters keep the latest reasons of skipped frames
FRAMES_KEPT = 10000  # frames in trajectory() when odometry.keep_keyframes bounds the memory


def _deterministic_open3d() -> None:
    """One thread for open3d (process-wide): its TBB threads sum GICP's normal equations in an
    order that changes from run to run, so two runs of the same input differed by ~1e-16 m per
    frame and drifted apart; with one thread they are identical. Measured on fr3/teddy
    (odometry, 2 cores): 8.2 fps against 8.1 fps with open3d's default threads."""
    import open3d as o3d  # gicp.backend open3d (the native helper runs on one thread)
    o3d.utility.set_max_threads(1)


@dataclass
class SlamCounters:
    frames: int = 0
    lost: int = 0
    weak: int = 0
    recovered: int = 0
    lost_causes: Counter = field(default_factory=Counter)
    weak_causes: Counter = field(default_factory=Counter)
    skipped: int = 0
    loop_closures: int = 0
    loops_rejected: int = 0
    window_edges: int = 0
    window_edges_removed: int = 0
    optimization_ms: float = 0.0
    # the latest SKIP_REASONS_KEPT reasons (`skipped` counts them all)
    skip_reasons: deque = field(default_factory=lambda: deque(maxlen=SKIP_REASONS_KEPT))


class Slam:
    """RGB-D SLAM on a stream of frames.

    >>> slam = Slam(load_config(path))
    >>> for frame in open_sequence(folder):
    ...     result = slam.process(frame)   # result.T_world_cam, result.status
    >>> slam.finish()                      # final batch optimization
    >>> slam.trajectory()
    """

    def __init__(self, config: Config | None = None, T_map_world: np.ndarray | None = None):
        """T_map_world: frame of the occupancy map (see Mapper); world = first camera."""
        self.config = (config or Config()).validate()  # also keys assigned as attributes
        self.odometry = Odometry(self.config)
        if self.odometry.gicp is not None and self.odometry.gicp.backend == 'open3d':
            _deterministic_open3d()
        self.counters = SlamCounters()
        keep = self.config.odometry.keep_keyframes
        if keep and (self.config.loop_closure.enabled or self.config.mapping.enabled):
            raise ConfigError('odometry.keep_keyframes needs loop_closure.enabled and '
                              'mapping.enabled false: both use every keyframe')
        # (keyframe id, T_keyframe_cam) and stamp of each frame; with keep_keyframes, of the
        # latest FRAMES_KEPT only
        frames_kept = FRAMES_KEPT if keep else None
        self._stamps: deque[float] = deque(maxlen=frames_kept)
        # (stamp, T_world_cam) as process() returned them: what a live consumer received
        self._online: deque[tuple[float, np.ndarray]] = deque(maxlen=frames_kept)
        self._anchors: deque[tuple[int, np.ndarray]] = deque(maxlen=frames_kept)
        self._released_below, self._outside_window = 0, []
        self._lost_streak = 0
        self._appended = 0  # frames appended to _anchors so far (the deque may drop old ones)
        self._lost_run: list[int] = []  # _appended counts of the frames lost since tracking
        self._path_length: dict[int, float] = {}
        self.last_result: TrackingResult | None = None
        self._last_frame: RgbdFrame | None = None  # (odometry.keyframe_from_previous)
        self.graph = self.loop_closer = None
        self.bundle: dict | None = None  # what the final bundle adjustment did (finish)
        # finish() ran after the last frame processed (its batch optimization; self.bundle
        # says whether the bundle adjustment ran too)
        self.finished = False
        if self.config.loop_closure.enabled:
            from kinect_slam.backend.pose_graph import PoseGraph  # gtsam: only when needed
            cfg = self.config.loop_closure
            self.graph = PoseGraph(cfg.cauchy_scale, cfg.information_scale)
            self.loop_closer = LoopCloser(self.config, self.odometry)
        self.window = self.local_window = None
        if self.config.window.enabled:
            self.window = KeyframeWindow(self.config, self.odometry)
            if self.graph is None or not self.config.window.in_pose_graph:
                from kinect_slam.backend.pose_graph import LocalWindow  # gtsam
                cfg = self.config.loop_closure
                self.local_window = LocalWindow(self.config.window.size + 1, cfg.cauchy_scale,
                                                cfg.information_scale)
        self.mapper = None
        if self.config.mapping.enabled:
            from kinect_slam.mapping.mapper import Mapper  # pyoctomap: only when needed
            self.mapper = Mapper(self.config, T_map_world)
        self._verifier = None
        if self.config.relocalization.enabled:
            # GICP must confirm a relocalization (a wrong one is a jump), and refines it
            self._verifier = KeyframeVerifier(self.odometry,
                                              self.config.relocalization.min_inliers,
                                              self.config.relocalization.min_inlier_ratio,
                                              use_gicp=True, fuse_gicp=True)

    @property
    def keyframes(self):
        return self.odometry.keyframes

    def preparer(self) -> Callable[[RgbdFrame], PreparedFrame]:
        """A function for another thread: a frame checked (RgbdFrame.validate, FrameError when
        it is unusable) and its keypoints found, ahead of process() (Odometry.preparer;
        pipeline.run calls it on its second reader thread). process() then checks only what
        depends on the frames before (its stamp): the depth's minimum and maximum over the
        image were 0.3-0.4 ms of the tracking thread a frame."""
        prepare = self.odometry.preparer()

        def checked(frame: RgbdFrame) -> PreparedFrame:
            prepared = prepare(frame.validate())
            prepared.validated = frame
            return prepared
        return checked

    def process(self, frame: RgbdFrame, prepared: PreparedFrame | None = None
                ) -> TrackingResult | None:
        """Track one frame. An unusable frame (see RgbdFrame.validate, or a stamp not after
        the previous frame's) is skipped (warning, counted) and None returned. prepared: the
        frame's preparer() result, computed on another thread (else computed here)."""
        try:
            if not isinstance(frame, RgbdFrame):
                raise FrameError(f'expected an RgbdFrame, got {type(frame).__name__}')
            if prepared is None or prepared.validated is not frame:
                frame.validate()
            if self._stamps and frame.stamp <= self._stamps[-1]:
                raise FrameError(f'{frame.source or f"frame {frame.index}"}: timestamp '
                                 f'{frame.stamp:.6f} is not after the previous '
                                 f'{self._stamps[-1]:.6f}')
        except FrameError as error:
            self.skip(str(error))
            return None
        self.finished = False  # a frame after the final optimization: the map goes on
        result = self.odometry.track(frame, prepared)
        if result.keyframe_from_previous:
            # the frame before became the keyframe: it goes to the back-end now, as a keyframe
            # of its own would have (its result says so from now on), in this frame's time
            self.last_result.is_keyframe = True
            self._to_back_end(self.last_result, self._last_frame, result)
            self._anchors[-1] = (self.odometry.keyframe.id, np.eye(4))
        self._last_frame = frame
        if result.status == TrackingStatus.LOST:
            self._lost_streak += 1
            if self._lost_streak >= self.config.relocalization.after_lost_frames:
                start = time.perf_counter()
                self._relocalize(frame, result)
                result.stage_ms['relocalize'] = (time.perf_counter() - start) * 1e3
        else:
            self._lost_streak = 0
        self.counters.frames += 1
        if result.status == TrackingStatus.LOST:
            self.counters.lost += 1
            self.counters.lost_causes[result.cause] += 1
        elif result.status == TrackingStatus.WEAK:
            self.counters.weak += 1
            self.counters.weak_causes[result.cause] += 1
        self.counters.recovered += result.status == TrackingStatus.RECOVERED
        if result.is_keyframe:
            # the keyframe's back-end work (window, loop closure, map) is this frame's too
            self._to_back_end(result, frame, result)
            self._anchors.append((self.odometry.keyframe.id, np.eye(4)))
        else:
            recovered = result.status == TrackingStatus.RECOVERED
            self._anchors.append((self.odometry.keyframe.id if recovered else result.keyframe_id,
                                  result.T_keyframe_cam))
        self._stamps.append(result.stamp)
        self._appended += 1
        if result.status == TrackingStatus.LOST:
            self._lost_run.append(self._appended - 1)
        elif self._lost_run:
            self._bridge_lost_run()
        self._online.append((result.stamp, result.T_world_cam.copy()))
        self.last_result = result
        return result

    def _bridge_lost_run(self) -> None:
        """Tracking is back (this frame is tracked, weak or relocalized): the frames lost in
        between carried the motion prior, which drifts; they now get poses interpolated in time
        between the last frame before them and this one, anchored to this frame's keyframe, so
        later corrections of the map move them with it. Their status stays lost."""
        offset = self._appended - len(self._anchors)  # _appended count of _anchors[0]
        run, self._lost_run = self._lost_run, []
        before, current = run[0] - 1 - offset, len(self._anchors) - 1
        if before < 0:  # lost from the start, or the frame before is gone from the deque
            return
        pose = {index: self.keyframes[self._anchors[index][0]].T_world_cam
                @ self._anchors[index][1] for index in (before, current)}
        t_a, t_b = self._stamps[before], self._stamps[current]
        key = self._anchors[current][0]
        T_keyframe_world = invert(self.keyframes[key].T_world_cam)
        for count in run:
            index = count - offset
            if index <= before:
                continue
            alpha = (self._stamps[index] - t_a) / (t_b - t_a)
            T_world_cam = interpolate_pose(pose[before], pose[current], alpha)
            self._anchors[index] = (key, T_keyframe_world @ T_world_cam)

    def skip(self, reason: str) -> None:
        """Count a frame that never reached tracking (reader or validation failure); logged as
        errors.worth_logging says."""
        self.counters.skipped += 1
        self.counters.skip_reasons.append(reason)
        count = self.counters.skipped
        if worth_logging(count):
            log.warning('skipped%s: %s', f' ({count} so far)' if count > 3 else '', reason,
                        extra={'occurrences': count})

    # --- back-end ----------------------------------------------------------------------
    def _to_back_end(self, result: TrackingResult, frame: RgbdFrame,
                     timed: TrackingResult) -> None:
        """The new keyframe (odometry.keyframe, of `result` and `frame`) to the back-end; its
        time is `timed`'s 'backend' stage."""
        start = time.perf_counter()
        self._add_keyframe(result, frame)
        self._release_old_keyframes()
        timed.stage_ms['backend'] = (time.perf_counter() - start) * 1e3

    def _add_keyframe(self, result: TrackingResult, frame: RgbdFrame) -> None:
        keyframe = self.odometry.keyframe
        previous = self.keyframes[result.keyframe_id] if keyframe.id > 0 else None
        self._path_length[keyframe.id] = 0.0 if previous is None else (
            self._path_length[previous.id] + float(np.linalg.norm(result.T_keyframe_cam[:3, 3])))
        links = [] if self.window is None else self.window.links(
            keyframe, previous.id if previous is not None else None)
        if self.local_window is not None:
            self._update_window(result, keyframe, previous, links)
        if self.loop_closer is not None:
            if not self.config.window.in_pose_graph:
                links = []  # they refined the tracking edge (_update_window) instead
            loops = self._close_loops(result, keyframe, previous, links)
            if loops and self.mapper is not None and self.config.mapping.rebuild_on_loop:
                self.mapper.follow(self.keyframes)  # the map follows the corrected keyframes
        if self.mapper is not None:
            self.mapper.add_keyframe(keyframe, frame)
            # `levelling` first: a swap sets `floor` before it ends `levelling`
            if (self._levels_floor() and not self.mapper.levelling and self.mapper.floor is None
                    and len(self.keyframes) in LEVEL_AFTER_KEYFRAMES):
                self.mapper.level_to_floor(self.keyframes)

    def _release_old_keyframes(self) -> None:
        """With odometry.keep_keyframes = N, keyframes older than the last N keep their pose
        only (their features and cloud are what cost memory); the tracking reference is kept
        whole until it is not the reference any more."""
        keep = self.config.odometry.keep_keyframes
        if not keep:
            return
        while self._released_below < len(self.keyframes) - keep:
            self._outside_window.append(self.keyframes[self._released_below])
            self._released_below += 1
        held = []
        for keyframe in self._outside_window:
            if keyframe is self.odometry.reference:
                held.append(keyframe)
            else:
                keyframe.features = keyframe.cloud = None
        self._outside_window = held

    def _levels_floor(self) -> bool:
        """The map frame is put on the floor (offline: no camera mounting was given)."""
        mapper = self.mapper
        return (mapper is not None and self.config.mapping.level_floor
                and not mapper.frame_given)

    @staticmethod
    def _tracking_information(result: TrackingResult, keyframe) -> np.ndarray:
        information = result.information
        if not np.all(np.isfinite(information)):  # keep the graph connected, weakly
            log.warning('keyframe %d: non-finite odometry information, a weak one is used',
                        keyframe.id)
            information = np.eye(6)
        return information

    def _edges(self, result: TrackingResult, keyframe, previous, links: list[Match]) -> list:
        """The keyframe's tracking edge (from `previous`, its reference) and its window edges,
        as pose-graph edges."""
        from kinect_slam.backend.pose_graph import (ODOMETRY, WINDOW, Edge,
                                                    left_to_right_information)
        edges = []
        if previous is not None:
            edges.append(Edge(previous.id, keyframe.id, result.T_keyframe_cam,
                              left_to_right_information(
                                  result.T_keyframe_cam,
                                  self._tracking_information(result, keyframe)), ODOMETRY))
        return edges + [match_edge(link, WINDOW) for link in links]

    def _update_window(self, result: TrackingResult, keyframe, previous,
                       links: list[Match]) -> None:
        """The keyframe joins the sliding window with its tracking edge and its window edges.
        Odometry only, the window's keyframes move to the optimized poses; with the pose graph,
        the new keyframe's tracking edge becomes the window's estimate of it (result's
        T_keyframe_cam), which the pose graph takes as its odometry edge."""
        from kinect_slam.backend.pose_graph import WINDOW
        start = time.perf_counter()
        edges = [edge for edge in self._edges(result, keyframe, previous, links)
                 if edge.kind != WINDOW or np.all(np.isfinite(edge.information))]
        self.counters.window_edges += sum(edge.kind == WINDOW for edge in edges)
        current = {key: self.keyframes[key].T_world_cam for key in self.local_window.poses}
        poses = self.local_window.add(keyframe.id, keyframe.T_world_cam, edges, current)
        if self.graph is None:
            for key, T_world_keyframe in poses.items():
                self.keyframes[key].T_world_cam = T_world_keyframe
            self.odometry.keyframes_moved()
        elif previous is not None and previous.id in poses:
            # the pose graph places the keyframe: the window only refines the edge it gets
            result.T_keyframe_cam = invert(poses[previous.id]) @ poses[keyframe.id]
        self.counters.optimization_ms += (time.perf_counter() - start) * 1e3

    def _close_loops(self, result: TrackingResult, keyframe, previous,
                     links: list[Match]) -> list:
        from kinect_slam.backend.pose_graph import LOOP, WINDOW
        start = time.perf_counter()
        self.graph.add_keyframe(keyframe.id, keyframe.T_world_cam)
        for edge in self._edges(result, keyframe, previous, links):
            if edge.kind != WINDOW:  # the tracking edge: without it the keyframe is not held
                self.graph.add(edge)
                continue
            try:
                self.graph.add(edge)
                self.counters.window_edges += 1
            except ValueError as error:
                log.warning('window edge %d-%d dropped: %s', edge.i, edge.j, error)
        self.loop_closer.add_keyframe(keyframe)
        loops = self.loop_closer.detect(keyframe, self.graph.poses, self._path_length)
        loop_edges, kept = [], []
        for loop in loops:
            try:
                loop_edges.append(self.graph.add(match_edge(loop, LOOP)))
            except ValueError as error:
                log.warning('loop closure %d -> %d dropped: %s', loop.query, loop.match, error)
                continue
            kept.append(loop)
            log.info('loop closure: keyframe %d -> %d (%d inliers)', loop.query, loop.match,
                     loop.inliers)
        try:
            self.graph.update(extra_iterations=2 if kept else 0)
        except RuntimeError as error:  # GTSAM: e.g. an indeterminate linear system
            log.warning('pose-graph update at keyframe %d failed (%s); its %d loop edges are '
                        'dropped and the graph is rebuilt', keyframe.id,
                        first_line(error), len(loop_edges))
            for edge in loop_edges:
                edge.active = False
            kept = []
            try:
                self.graph.rebuild()
            except RuntimeError as again:
                raise KinectSlamError(f'the pose graph cannot be solved any more at keyframe '
                                      f'{keyframe.id} ({first_line(again)})'
                                      ) from None
        dropped = [loop for loop in loops if all(loop is not k for k in kept)]
        if dropped:  # the loop closer must not build on them
            self.loop_closer.accepted = [m for m in self.loop_closer.accepted
                                         if all(m is not d for d in dropped)]
        loops = kept
        self.counters.loop_closures += len(loops)
        self._sync_keyframes()
        self.counters.optimization_ms += (time.perf_counter() - start) * 1e3
        return loops

    def _sync_keyframes(self) -> None:
        for keyframe in self.keyframes:
            if keyframe.id in self.graph.poses:
                keyframe.T_world_cam = self.graph.poses[keyframe.id]
        self.odometry.keyframes_moved()

    def finish(self, bundle_adjust: bool = True) -> None:
        """Final batch optimization (loop edges that still disagree are removed) and, with
        loops, the bundle adjustment (bundle.enabled and bundle_adjust: seconds, which a
        stopped run is not kept waiting for); then the map frame is levelled on the floor if
        that has not happened while mapping."""
        moved = self.local_window is not None and self.counters.window_edges > 0
        if self.graph is not None and len(self.graph) >= 2:
            from kinect_slam.backend.pose_graph import LOOP  # gtsam
            start = time.perf_counter()
            cfg = self.config.loop_closure
            removed = self.graph.optimize_batch(cfg.max_loop_residual_m,
                                                cfg.max_loop_residual_deg)
            loops_removed = sum(edge.kind == LOOP for edge in removed)
            self.counters.loops_rejected += loops_removed
            self.counters.loop_closures -= loops_removed
            self.counters.window_edges_removed += len(removed) - loops_removed
            self._sync_keyframes()
            if bundle_adjust and self.config.bundle.enabled and any(
                    edge.kind == LOOP and edge.active for edge in self.graph.edges):
                self._bundle_adjust()
            self.counters.optimization_ms += (time.perf_counter() - start) * 1e3
            moved = bool(self.counters.loop_closures or self.counters.window_edges or removed)
        if self._levels_floor():
            # the last chance to find the floor, or a second look with every keyframe: the
            # "floor" found early may have been a table top
            self.mapper.wait()  # a levelling under way is in place (or failed) first
            lower_by_m = None if self.mapper.floor is None else 0.1
            if self.mapper.level_to_floor(self.keyframes, wait=True, lower_by_m=lower_by_m):
                self.finished = True
                return  # that rebuilt the map at the final poses
        if moved and self.mapper is not None:
            self.mapper.follow(self.keyframes, wait=True)
        self.finished = True

    def _bundle_adjust(self) -> None:
        """The keyframes adjusted with the points they share (backend/bundle.py), after the
        pose graph's solution; the graph (and iSAM2) then holds the adjusted poses. Only with
        loops: on a chain the GICP-fused edges are better than the sparse points."""
        from kinect_slam.backend.bundle import bundle_adjust  # gtsam
        cfg = self.config.bundle
        keyframes = {keyframe.id: keyframe for keyframe in self.keyframes
                     if keyframe.id in self.graph.poses}
        try:
            result = bundle_adjust(keyframes, self.graph.edges, self.odometry.matcher,
                                   cfg.max_distance_m, cfg.max_reprojection_px, cfg.huber,
                                   cfg.rounds, self.graph.information_scale,
                                   cfg.max_observations)
        except RuntimeError as error:  # GTSAM: e.g. an indeterminate linear system
            log.warning('bundle adjustment failed (%s): the pose graph\'s poses are kept',
                        first_line(error))
            return
        if result is None:
            return
        self.graph.poses.update(result.poses)
        self.graph.rebuild()
        self._sync_keyframes()
        keyframe_weights = sorted(result.keyframe_weights.items(), key=lambda item: item[1])
        self.bundle = {'points': result.points, 'observations': result.observations,
                       # more than `observations` when bundle.max_observations thinned them
                       'observations_found': result.found, 'rounds': result.rounds,
                       'weights': result.weights, 'ms': result.ms,
                       # how far each keyframe's bearings were trusted: the median, and the
                       # least trusted keyframes (blurred ones), by id
                       'keyframe_weight_median': median(
                           [weight for _, weight in keyframe_weights]),
                       'least_weighted_keyframes': {key: round(weight, 3) for key, weight
                                                    in keyframe_weights[:5]}}

    # --- relocalization ----------------------------------------------------------------
    def _relocalize(self, frame: RgbdFrame, result: TrackingResult) -> None:
        """Match the lost frame against the keyframe database; on success resume tracking."""
        if self._verifier is None or not self.keyframes:
            return
        features = self.odometry.last_features
        candidates = list(range(len(self.keyframes)))
        if self.loop_closer is not None and self.loop_closer.index is not None:
            ranked = [k for k, _ in self.loop_closer.index.query(features.descriptors, 5)]
            candidates = ranked + [k for k in candidates[-3:] if k not in ranked]
        else:
            candidates = [k for k in candidates[::-1][:8]
                          if self.keyframes[k].features is not None]
        best = self._verifier.best(features, self.odometry.last_cloud, frame.intrinsics.K,
                                   [self.keyframes[key] for key in candidates])
        if best is None:
            return
        keyframe = self.keyframes[best.match]
        result.T_world_cam = self.odometry.relocalize(keyframe, best.T_match_query, frame.stamp)
        result.T_keyframe_cam, result.keyframe_id = best.T_match_query, keyframe.id
        result.status, result.inliers = TrackingStatus.RECOVERED, best.inliers
        result.information = best.information
        log.info('frame %d relocalized against keyframe %d (%d inliers)', frame.index,
                 keyframe.id, best.inliers)
        self._lost_streak = 0

    # --- persistence -------------------------------------------------------------------
    def state(self) -> MapState:
        """Everything needed to continue mapping or to localize: keyframes (with features,
        clouds and map points), pose graph, loops, tracking state, frames and counters."""
        if self.config.odometry.keep_keyframes:
            raise ConfigError('a map cannot be saved with odometry.keep_keyframes set: older '
                              'keyframes keep their pose only')
        if self.mapper is not None:
            self.mapper.wait()  # T_map_world saved with the map it belongs to (after a levelling)
        arrays: dict[str, np.ndarray] = {}
        for keyframe in self.keyframes:
            arrays.update({f'k{keyframe.id}_{name}': array
                           for name, array in keyframe.to_arrays().items()})
            if self.mapper is not None and keyframe.id in self.mapper.points_cam:
                arrays[f'k{keyframe.id}_map_points'] = self.mapper.points_cam[keyframe.id]
        counters = self.counters
        document = {
            'config': self.config.to_dict(),
            'T_map_world': self.mapper.T_map_world.tolist() if self.mapper is not None else None,
            'descriptor': {'type': self.config.features.type,
                           'binary': self.odometry.extractor.binary},
            'keyframes': [keyframe.to_dict() for keyframe in self.keyframes],
            'odometry': self.odometry.state(),
            'frames': [[stamp, key, T.tolist()] for stamp, (key, T) in zip(self._stamps,
                                                                           self._anchors)],
            'path_length': {str(k): v for k, v in self._path_length.items()},
            'counters': {'frames': counters.frames, 'lost': counters.lost, 'weak': counters.weak,
                         'recovered': counters.recovered,
                         'lost_causes': dict(counters.lost_causes),
                         'weak_causes': dict(counters.weak_causes),
                         'loop_closures': counters.loop_closures, 'skipped': counters.skipped,
                         'skip_reasons': list(counters.skip_reasons)},
            'edges': self.graph.state() if self.graph is not None else [],
            'loop_closure': None,
        }
        vocabulary = None
        if self.loop_closer is not None:
            document['loop_closure'] = self.loop_closer.state()
            words = document['loop_closure'].pop('vocabulary')
            if words is not None:
                vocabulary = {'words': words['words'], 'binary': np.array(words['binary'])}
        return MapState(document, arrays, vocabulary)

    def restore(self, state: MapState) -> None:
        """Continue from state() (this Slam is new, built with the saved config or one with
        the same descriptors). Raises KeyError, IndexError, TypeError or ValueError when the
        state lacks a field or holds one of the wrong shape."""
        document, arrays = state.document, state.arrays
        binary = document['descriptor']['binary']
        keyframes = []
        for entry in document['keyframes']:
            prefix = f'k{entry["id"]}_'
            keyframes.append(Keyframe.from_saved(
                entry, {name[len(prefix):]: array for name, array in arrays.items()
                        if name.startswith(prefix)}, binary))
        self.odometry.restore(document['odometry'], keyframes)
        self._stamps.extend(f[0] for f in document['frames'])
        self._anchors.extend((f[1], np.asarray(f[2], dtype=np.float64))
                             for f in document['frames'])
        self._path_length = {int(k): v for k, v in document['path_length'].items()}
        counters = document['counters']
        self.counters.frames, self.counters.lost = counters['frames'], counters['lost']
        self.counters.weak = counters['weak']
        self.counters.lost_causes.update(counters['lost_causes'])
        self.counters.weak_causes.update(counters['weak_causes'])
        self.counters.recovered = counters['recovered']
        self.counters.loop_closures = counters['loop_closures']
        self.counters.skipped = counters['skipped']
        self.counters.skip_reasons.extend(counters['skip_reasons'])
        if self.graph is not None:
            self.graph.restore({k.id: k.T_world_cam for k in keyframes}, document['edges'])
        if self.mapper is not None:
            self.mapper.restore({k.id: arrays[f'k{k.id}_map_points'] for k in keyframes
                                 if f'k{k.id}_map_points' in arrays}, keyframes)
        if self.loop_closer is not None:
            saved = document['loop_closure'] or {'loops': [], 'pending_loops': [],
                                                 'vocabulary_trained_on': 0}
            words = state.vocabulary
            self.loop_closer.restore(dict(saved, vocabulary=None if words is None else
                                          {'words': words['words'],
                                           'binary': bool(words['binary'])}))

    def save(self, path) -> Path:
        """Write the map (keyframes, graph, descriptors, state) into the folder `path`.
        DataError when there is no keyframe yet (a map holds one at least) or the folder
        cannot be written."""
        if not self.keyframes:
            raise DataError(f'{display(path)}: no keyframe to save yet (a map holds at least '
                            f'one: process frames first)')
        return map_store.save_map(path, self.state())

    @classmethod
    def load(cls, path, config: Config | None = None,
             T_map_world: np.ndarray | None = None) -> 'Slam':
        """Restore a saved map (its folder, or the run folder holding map/) to continue mapping
        or to localize in it. DataError names the folder when the map cannot be read,
        ConfigError when `config` asks for other descriptors than the map holds."""
        state = map_store.load_map(path)
        folder = state.folder
        try:
            document = state.document
            saved = document['descriptor']['type']
            if config is not None and config.features.type != saved:
                raise ConfigError(f'features.type is {config.features.type!r} but the map at '
                                  f'{folder} holds {saved!r} descriptors')
            slam = cls(config or Config.from_dict(document['config'],
                                                  source=str(folder / map_store.DOCUMENT)),
                       T_map_world if T_map_world is not None else document['T_map_world'])
            slam.restore(state)
        except (KeyError, IndexError, TypeError, ValueError, EOFError) as error:
            # a map.json or keyframes.npz that lacks a field, or holds one of the wrong shape
            raise DataError(f'{folder}: incomplete or corrupt map ({type(error).__name__}: '
                            f'{error})') from None
        return slam

    # --- results -----------------------------------------------------------------------
    def current_pose(self) -> np.ndarray | None:
        """T_world_cam of the last processed frame, on its (optimized) keyframe."""
        if not self._anchors:
            return None
        key, T_keyframe_cam = self._anchors[-1]
        return self.keyframes[key].T_world_cam @ T_keyframe_cam

    def trajectory(self) -> Trajectory:
        """T_world_cam of every processed frame, re-anchored on the (optimized) keyframes
        (with odometry.keep_keyframes: of the latest FRAMES_KEPT frames)."""
        poses = [self.keyframes[k].T_world_cam @ T for k, T in self._anchors]
        return Trajectory(np.array(self._stamps), np.array(poses).reshape(-1, 4, 4))

    def online_trajectory(self) -> Trajectory:
        """T_world_cam of every frame processed in this session as process() returned it (what
        rgbd_odometry publishes): before the keyframe window and loop closures moved it."""
        return Trajectory(np.array([stamp for stamp, _ in self._online]),
                          np.array([T for _, T in self._online]).reshape(-1, 4, 4))

    def keyframe_trajectory(self) -> Trajectory:
        return Trajectory(np.array([k.stamp for k in self.keyframes]),
                          np.array([k.T_world_cam for k in self.keyframes]).reshape(-1, 4, 4))

    def metrics(self) -> dict:
        counters = self.counters
        metrics = {
            'lost_frames': counters.lost,
            'lost_causes': dict(counters.lost_causes),
            'weak_frames': counters.weak,
            'weak_causes': dict(counters.weak_causes),
            'recovered_frames': counters.recovered,
            'keyframes': len(self.keyframes),
            'loop_closures_accepted': counters.loop_closures,
            'loop_closures_rejected': counters.loops_rejected,
            'window_edges': counters.window_edges - counters.window_edges_removed,
            'optimization_ms': counters.optimization_ms,
            'finished': self.finished,
        }
        if self.odometry.gicp_lever:  # the depth geometry's offset GICP was fused with
            metrics['depth_offset_m'] = self.odometry.lever.offset_m.tolist()
        if self.loop_closer is not None:
            closer = self.loop_closer
            metrics['loop_closures_rejected'] += (closer.rejected_drift
                                                  + closer.rejected_inconsistent
                                                  + sum(closer.verifier.rejections.values()))
            metrics['loop_rejections'] = dict(closer.verifier.rejections,
                                              drift=closer.rejected_drift,
                                              inconsistent=closer.rejected_inconsistent,
                                              removed_after_optimization=counters.loops_rejected)
        if self.bundle is not None:
            metrics['bundle_adjustment'] = self.bundle
        if self.graph is not None and self.graph.update_ms:
            metrics['isam2_update_ms_median'] = median(self.graph.update_ms)
        if self.mapper is not None:
            metrics.update(self.mapper.metrics())
        return metrics


def match_edge(match: Match, kind: str):
    """The pose-graph edge of a registration between keyframes (window link or loop): it runs
    match -> query, T_match_query, its information turned from the match frame (left
    perturbation) to GTSAM's right perturbation."""
    from kinect_slam.backend.pose_graph import Edge, left_to_right_information
    return Edge(match.match, match.query, match.T_match_query,
                left_to_right_information(match.T_match_query, match.information), kind)

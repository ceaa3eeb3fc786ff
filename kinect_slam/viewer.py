"""A live 3D view of a run in rerun (rerun-sdk, the `viewer` extra): a pipeline.RunObserver.

What the recording holds, on the timelines `frame` (frame index) and `time` (seconds since the
first frame); world = the first camera's optical frame (x right, y down, z forward):
- world/camera: T_world_cam of each frame (Transform3D) and its pinhole (world/camera/image);
- world/camera/image: the colour image (JPEG), world/camera/image/features: the frame's
  keypoints with valid depth (what tracking matches), world/camera/image/depth: the depth
  image of keyframes (millimetres);
- world/trajectory: the trajectory so far (a line strip; the optimized one at the end);
- world/keyframes: keyframe positions, logged at every keyframe (and after the optimization);
- world/map: the occupancy map's occupied voxel centres (map frame, with T_world_map as its
  transform), every MAP_EVERY_KEYFRAMES keyframes and at the end;
- world/loop_closures: the kept loop-closure edges between keyframes, at the end.

`--viewer rerun` spawns the viewer when a display exists (DISPLAY or WAYLAND_DISPLAY) and
otherwise saves RUN_FOLDER/recording.rrd; `--viewer rerun:FILE.rrd` saves to FILE.rrd.
"""
from __future__ import annotations

import contextlib
import logging
import os
from pathlib import Path

import numpy as np

from kinect_slam.errors import ConfigError
from kinect_slam.files import temporary_name
from kinect_slam.geometry import invert
from kinect_slam.native import native_path

log = logging.getLogger(__name__)

APPLICATION_ID = 'kinect_slam'
RECORDING = 'recording.rrd'
MAP_EVERY_KEYFRAMES = 5
JPEG_QUALITY = 80


def viewer_sink(spec: str, out_dir: str | Path, environ=None) -> tuple[str, Path | None]:
    """('spawn', None) or ('file', path) for a --viewer value: rerun, rerun:FILE.rrd."""
    kind, _, target = spec.partition(':')
    if kind != 'rerun':
        raise ConfigError(f'--viewer {spec}: expected rerun or rerun:FILE.rrd')
    if target:
        return 'file', Path(target)
    environ = os.environ if environ is None else environ
    if environ.get('DISPLAY') or environ.get('WAYLAND_DISPLAY'):
        return 'spawn', None
    return 'file', Path(out_dir) / RECORDING


def open_viewer(spec: str, out_dir: str | Path) -> 'RerunViewer':
    """The RerunViewer of a --viewer value (see viewer_sink)."""
    try:
        import rerun  # noqa: F401 (optional, the viewer extra: fail before the run, not after)
    except ImportError:
        raise ConfigError('--viewer rerun needs the rerun-sdk package: '
                          'pip install "kinect_slam[viewer]"') from None
    kind, path = viewer_sink(spec, out_dir)
    if kind == 'file':
        log.warning('rerun recording: %s (open it with `rerun %s`)', path, path)
    return RerunViewer(path)


class RerunViewer:
    """Logs a run to rerun as it goes (see the module docstring); path None spawns the viewer,
    else the recording is saved there."""

    def __init__(self, path: str | Path | None = None):
        import rerun as rr
        self.rr = rr
        self.recording = rr.RecordingStream(APPLICATION_ID)
        self.path = None if path is None else Path(path)
        self._writing = None  # the recording goes under a temporary name until on_finish
        self._aliases = contextlib.ExitStack()  # rerun takes UTF-8 paths only (native_path)
        if path is None:
            self.recording.spawn()
        else:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._writing = temporary_name(self.path)
            self.recording.save(self._aliases.enter_context(native_path(self._writing)))
        self.recording.log('world', rr.ViewCoordinates.RDF, static=True)
        self._first_stamp: float | None = None
        self._intrinsics = None
        self._positions: list[np.ndarray] = []
        self._keyframes_logged = 0

    def on_frame(self, frame, result, slam) -> None:
        rr, recording = self.rr, self.recording
        if self._first_stamp is None:
            self._first_stamp = frame.stamp
        recording.set_time('frame', sequence=frame.index)
        recording.set_time('time', duration=frame.stamp - self._first_stamp)
        if result is None:  # skipped: nothing was tracked
            recording.log('world/camera/log', rr.TextLog(f'frame {frame.index} skipped',
                                                         level='WARN'))
            return
        T_world_cam = result.T_world_cam
        recording.log('world/camera', rr.Transform3D(translation=T_world_cam[:3, 3],
                                                     mat3x3=T_world_cam[:3, :3]))
        intrinsics = frame.intrinsics
        if intrinsics != self._intrinsics:
            recording.log('world/camera/image', rr.Pinhole(
                image_from_camera=intrinsics.K, resolution=[intrinsics.width, intrinsics.height]))
            self._intrinsics = intrinsics
        recording.log('world/camera/image', rr.Image(frame.rgb).compress(JPEG_QUALITY))
        features = slam.odometry.last_features
        if features is not None:
            recording.log('world/camera/image/features',
                          rr.Points2D(intrinsics.raw_pixels(features.uv), radii=2.0,
                                      colors=[0, 220, 0]))
        self._positions.append(T_world_cam[:3, 3].copy())
        recording.log('world/trajectory', rr.LineStrips3D([np.array(self._positions)],
                                                          colors=[40, 120, 255]))
        if result.is_keyframe or result.keyframe_from_previous:
            millimetres = np.clip(np.round(frame.depth_m * 1000.0), 0, 65535).astype(np.uint16)
            recording.log('world/camera/image/depth', rr.DepthImage(millimetres, meter=1000.0))
            self._log_keyframes(slam)
            if len(slam.keyframes) % MAP_EVERY_KEYFRAMES == 0:
                self._log_map(slam)

    def on_finish(self, result) -> None:
        """The optimized trajectory, keyframes, map and loop closures; then the recording is
        flushed, closed (a spawned viewer stays open) and renamed to its path, so the file is
        a whole recording or the previous one (result None: the run failed before its first
        frame, the recording is dropped)."""
        rr, recording = self.rr, self.recording
        trajectory = result.slam.trajectory() if result is not None else []
        if len(trajectory):
            slam = result.slam
            recording.log('world/trajectory', rr.LineStrips3D([trajectory.positions],
                                                              colors=[40, 120, 255]))
            self._log_keyframes(slam)
            self._log_map(slam)
            self._log_loops(slam)
        recording.flush()
        recording.disconnect()
        self._aliases.close()
        if self._writing is not None:
            if result is None:
                self._writing.unlink(missing_ok=True)
            else:
                os.replace(self._writing, self.path)
            self._writing = None

    def _log_keyframes(self, slam) -> None:
        positions = np.array([k.T_world_cam[:3, 3] for k in slam.keyframes]).reshape(-1, 3)
        self.recording.log('world/keyframes', self.rr.Points3D(positions, radii=0.02,
                                                               colors=[255, 150, 0]))

    def _log_map(self, slam) -> None:
        if slam.mapper is None:
            return
        centres, _, _ = slam.mapper.snapshot()  # no waiting for the mapping threads
        if not len(centres):
            return
        T_world_map = invert(slam.mapper.T_map_world)
        self.recording.log('world/map', self.rr.Transform3D(translation=T_world_map[:3, 3],
                                                            mat3x3=T_world_map[:3, :3]))
        heights = centres[:, 2]
        span = max(float(np.ptp(heights)), 1e-6)
        shade = ((heights - heights.min()) / span * 200 + 55).astype(np.uint8)
        colours = np.stack([shade, 255 - shade, np.full_like(shade, 180)], axis=1)
        self.recording.log('world/map', self.rr.Points3D(
            centres, radii=slam.config.octree.resolution / 2, colors=colours))

    def _log_loops(self, slam) -> None:
        if slam.graph is None:
            return
        from kinect_slam.backend.pose_graph import LOOP
        poses = {k.id: k.T_world_cam[:3, 3] for k in slam.keyframes}
        strips = [np.array([poses[e.i], poses[e.j]]) for e in slam.graph.edges
                  if e.kind == LOOP and e.active and e.i in poses and e.j in poses]
        if strips:
            self.recording.log('world/loop_closures', self.rr.LineStrips3D(
                strips, colors=[220, 0, 220]))

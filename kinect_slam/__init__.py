"""kinect_slam: RGB-D SLAM for Kinect-class cameras.

    from kinect_slam import load_config, open_sequence, Slam
    slam = Slam(load_config('my.yaml'))          # or Slam() for the defaults
    for frame in open_sequence('rgbd_dataset_freiburg3_teddy'):
        result = slam.process(frame)              # result.T_world_cam, result.status
    slam.finish()
    slam.trajectory(); slam.save('map')

Names are imported on first use, so `import kinect_slam` stays cheap.
"""
from __future__ import annotations

import importlib

_EXPORTS = {
    'Config': 'kinect_slam.config', 'load_config': 'kinect_slam.config',
    'save_config': 'kinect_slam.config',
    'Slam': 'kinect_slam.slam',
    'open_sequence': 'kinect_slam.datasets', 'Sequence': 'kinect_slam.datasets',
    'RgbdFrame': 'kinect_slam.types', 'Intrinsics': 'kinect_slam.types',
    'Trajectory': 'kinect_slam.types', 'TrackingStatus': 'kinect_slam.types',
    'run': 'kinect_slam.pipeline',
    'evaluate': 'kinect_slam.evaluation', 'ate': 'kinect_slam.evaluation',
    'rpe': 'kinect_slam.evaluation',
    'read_tum_trajectory': 'kinect_slam.io.trajectory',
    'write_tum_trajectory': 'kinect_slam.io.trajectory',
    'Localizer': 'kinect_slam.localization', 'localize_image': 'kinect_slam.localization',
    'KinectSlamError': 'kinect_slam.errors', 'ConfigError': 'kinect_slam.errors',
    'DataError': 'kinect_slam.errors', 'FrameError': 'kinect_slam.errors',
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f'module kinect_slam has no attribute {name!r}')

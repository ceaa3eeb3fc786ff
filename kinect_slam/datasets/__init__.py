"""Data sources: TUM folders, ROS 1 / ROS 2 bags and synthetic sequences, behind one interface."""
from __future__ import annotations

from pathlib import Path

from kinect_slam.datasets.base import Sequence
from kinect_slam.errors import DataError
from kinect_slam.types import Intrinsics

BAG_SUFFIXES = ('.bag', '.mcap', '.db3')


def names_synthetic(source: str | Path) -> bool:
    """Whether `source` asks for a generated sequence: `synthetic` or `synthetic:KIND`, unless a
    file or folder of that very name exists."""
    text = str(source)
    return (text == 'synthetic' or text.startswith('synthetic:')) and not Path(text).exists()


SYNTHETIC_KINDS = ('sweep', 'loop', 'repeated', 'shake')
# how a source names them ('synthetic' is the sweep), for messages
SYNTHETIC_SOURCES = ', '.join(['synthetic']
                              + [f'synthetic:{kind}' for kind in SYNTHETIC_KINDS[1:]])


def synthetic_sequence(kind: str = 'sweep', frames: int | None = None, seed: int = 0,
                       width: int = 640, height: int = 480) -> Sequence:
    """The generated sequence `synthetic:KIND` names; frames None takes the kind's default
    length (loop 300, shake 150, the others 120), width x height in pixels.

    sweep: the slow pan; loop: around the room and back to the start; repeated: the sweep with
    one texture patch on every wall; shake: turning on the spot as fr1/rpy does (47 deg/s
    median), seen through a Kinect's rolling shutter (types.KINECT_READOUT_S, carried by the
    intrinsics, so tracking deskews it)."""
    from kinect_slam.datasets.synthetic import SyntheticSequence
    from kinect_slam.types import KINECT_READOUT_S
    if kind not in SYNTHETIC_KINDS:
        raise DataError(f'synthetic:{kind}: unknown synthetic sequence ({SYNTHETIC_SOURCES})')
    # the loop needs ~300 frames for handheld speeds (about 2 cm and 2 deg per frame)
    default_frames = {'loop': 300, 'shake': 150}.get(kind, 120)
    return SyntheticSequence(num_frames=default_frames if frames is None else frames, seed=seed,
                             trajectory=kind if kind in ('loop', 'shake') else 'sweep',
                             scene='repeated' if kind == 'repeated' else 'room',
                             width=width, height=height,
                             readout_s=KINECT_READOUT_S if kind == 'shake' else 0.0)


def open_sequence(path: str | Path, *, max_diff: float = 0.02, depth_scale: float | None = None,
                  intrinsics: Intrinsics | None = None, rgb_topic: str | None = None,
                  depth_topic: str | None = None, info_topic: str | None = None,
                  camera_info_distortion: bool = False, bag_cache_mb: float | None = None
                  ) -> Sequence:
    """Open a TUM folder, a bag (ROS 1 .bag, ROS 2 folder, .db3 or .mcap) or `synthetic[:kind]`.

    camera_info_distortion: a bag's CameraInfo distortion applies (its images are raw).
    bag_cache_mb: decompressed ROS 1 chunks kept from the opening pass for playback (default
    bag.CHUNK_CACHE_MB).

    `synthetic` and `synthetic:KIND` (loop, repeated, shake: synthetic_sequence) generate a
    sequence on the fly (a file or folder of that very name is opened instead).
    """
    text = str(path)
    if names_synthetic(text):
        return synthetic_sequence(text.partition(':')[2] or 'sweep')
    path = Path(path)
    if not path.exists():
        raise DataError(f'{path}: no such file or folder')
    is_ros2_bag = path.is_dir() and (path / 'metadata.yaml').is_file()
    if path.suffix in BAG_SUFFIXES or is_ros2_bag:
        from kinect_slam.datasets.bag import BagSequence
        return BagSequence(path, rgb_topic=rgb_topic, depth_topic=depth_topic,
                           info_topic=info_topic, max_diff=max_diff, depth_scale=depth_scale,
                           intrinsics=intrinsics, camera_info_distortion=camera_info_distortion,
                           chunk_cache_mb=bag_cache_mb)
    if path.is_dir():
        from kinect_slam.datasets.tum import TumSequence
        return TumSequence(path, max_diff=max_diff, depth_scale=depth_scale, intrinsics=intrinsics)
    raise DataError(f'{path}: not a TUM folder or a bag (.bag, .mcap, .db3 or a ROS 2 bag folder)')


__all__ = ['SYNTHETIC_KINDS', 'SYNTHETIC_SOURCES', 'Sequence', 'names_synthetic', 'open_sequence',
           'synthetic_sequence']


def open_configured(path: str | Path, data, **kwargs) -> Sequence:
    """open_sequence() with the reading options of a config's `data` section (DataConfig:
    association window, depth scale, CameraInfo distortion, bag chunk cache); kwargs are the
    other options (intrinsics, topics)."""
    return open_sequence(path, max_diff=data.association_max_diff,
                         depth_scale=data.depth_scale,
                         camera_info_distortion=data.camera_info_distortion,
                         bag_cache_mb=data.bag_cache_mb, **kwargs)

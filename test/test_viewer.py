"""The live view: `--viewer rerun:FILE.rrd` writes a rerun recording, read back here with
rerun's own RRD reader and checked against the run's outputs."""
from collections import defaultdict

import cv2
import numpy as np
import pytest

from conftest import SMALL_INTRINSICS
from kinect_slam.cli import main
from kinect_slam.errors import ConfigError
from kinect_slam.io.trajectory import read_tum_trajectory
from kinect_slam.viewer import RECORDING, viewer_sink


def _read_recording(path) -> dict[str, dict[int | None, dict]]:
    """{entity path: {frame index (None: static): {component: value}}} of an .rrd file."""
    from rerun.chunk import RrdReader
    entities: dict[str, dict] = defaultdict(lambda: defaultdict(dict))
    for chunk in RrdReader(path).store().stream():
        columns = chunk.to_record_batch().to_pydict()
        frames = columns.get('frame', [None] * chunk.num_rows)
        for row, frame in enumerate(frames):
            for name, values in columns.items():
                if ':' in name and values[row] is not None:
                    entities[chunk.entity_path][frame][name] = values[row]
    return entities


def test_a_run_is_recorded_for_rerun(tmp_path, small_synthetic_folder):
    pytest.importorskip('rerun')
    out, recording = tmp_path / 'run', tmp_path / 'live.rrd'
    assert main(['run', str(small_synthetic_folder), '--out', str(out), '--intrinsics',
                 SMALL_INTRINSICS, '--no-loop-closure', '--viewer', f'rerun:{recording}',
                 '-q']) == 0
    entities = _read_recording(recording)
    trajectory = read_tum_trajectory(out / 'trajectory.tum')
    keyframes = read_tum_trajectory(out / 'keyframes.tum')
    frames = list(range(20))
    # one camera pose per frame: the trajectory (no loop closure, so poses are not moved later)
    camera = entities['/world/camera']
    assert sorted(camera) == frames
    np.testing.assert_allclose([camera[i]['Transform3D:translation'][0] for i in frames],
                               trajectory.positions, atol=1e-6)
    # the colour image of every frame (JPEG, 320x240) and its tracked features
    images = entities['/world/camera/image']
    assert all('EncodedImage:blob' in images[i] for i in frames)
    decoded = cv2.imdecode(np.frombuffer(bytes(images[7]['EncodedImage:blob'][0]), np.uint8),
                           cv2.IMREAD_COLOR)
    assert decoded.shape == (240, 320, 3)
    pinhole = next(v for v in images.values() if 'Pinhole:image_from_camera' in v)
    assert pinhole['Pinhole:resolution'][0] == [320, 240]
    features = entities['/world/camera/image/features']
    assert sorted(features) == frames and all(len(features[i]['Points2D:positions']) > 50
                                              for i in frames)
    # depth at each keyframe, keyframes as points: at the end as many as keyframes.tum holds
    assert len(entities['/world/camera/image/depth']) == len(keyframes)
    last = entities['/world/keyframes'][max(entities['/world/keyframes'])]
    np.testing.assert_allclose(last['Points3D:positions'], keyframes.positions, atol=1e-6)
    # the trajectory line grows with the frames and ends as trajectory.tum
    strips = entities['/world/trajectory']
    assert [len(strips[i]['LineStrips3D:strips'][0]) for i in frames] == [i + 1 for i in frames]
    np.testing.assert_allclose(strips[19]['LineStrips3D:strips'][0], trajectory.positions,
                               atol=1e-5)
    # the map: occupied voxel centres in the map frame, placed by T_world_map
    world_map = entities['/world/map'][max(entities['/world/map'])]
    assert len(world_map['Points3D:positions']) > 100
    assert 'Transform3D:translation' in world_map


def test_the_viewer_is_spawned_only_where_a_display_exists(tmp_path):
    assert viewer_sink('rerun', tmp_path, environ={}) == ('file', tmp_path / RECORDING)
    assert viewer_sink('rerun', tmp_path, environ={'DISPLAY': ':0'}) == ('spawn', None)
    assert viewer_sink('rerun', tmp_path, environ={'WAYLAND_DISPLAY': 'wayland-0'}) == (
        'spawn', None)
    assert viewer_sink('rerun:x/live.rrd', tmp_path, environ={'DISPLAY': ':0'}) == (
        'file', tmp_path.__class__('x/live.rrd'))
    with pytest.raises(ConfigError, match='--viewer open3d: expected rerun or rerun:FILE.rrd'):
        viewer_sink('open3d', tmp_path)


def test_a_recording_in_a_folder_whose_name_is_not_utf8(tmp_path, small_synthetic_folder):
    """rerun takes UTF-8 paths only: the recording goes through an alias (native_path) and
    ends, whole, under the folder's own name."""
    pytest.importorskip('rerun')
    import os
    out = tmp_path / os.fsdecode(b'run_\xff')
    assert main(['run', str(small_synthetic_folder), '--out', str(out), '--intrinsics',
                 SMALL_INTRINSICS, '--no-loop-closure', '--viewer', f'rerun:{out / "live.rrd"}',
                 '-q']) == 0
    with open(out / 'live.rrd', 'rb') as source, open(tmp_path / 'copy.rrd', 'wb') as copy:
        copy.write(source.read())  # rerun's reader takes UTF-8 paths only as well
    assert sorted(_read_recording(tmp_path / 'copy.rrd')['/world/camera']) == list(range(20))
    assert not [name for name in os.listdir(out) if '.partial' in name]

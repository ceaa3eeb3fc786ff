"""Property-based tests (hypothesis): every reader and parser answers any input with a result or
a KinectSlamError, never another exception and never a hang.

Inputs: TUM text files (trajectories and rgb.txt / depth.txt lists), bag messages to frames
(the converters, and real ROS 2 bags written with rosbags), saved maps (map.json and
keyframes.npz mutated field by field), config YAML and `--set` values, ROS parameters (a real
rclpy node). A test that hangs (a C library that never returns) ends the session through
faulthandler's watchdog after HANG_S, which fails the suite loudly.

Example counts keep the module at about 30-40 s on two shared cores (measured 2026-12-17).
"""
from __future__ import annotations

import faulthandler
import io
import json
import os
import shutil
from types import SimpleNamespace

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from kinect_slam.config import Config, load_config
from kinect_slam.errors import ConfigError, KinectSlamError
from kinect_slam.io.messages import camera_info_to_intrinsics, image_to_depth, image_to_rgb
from kinect_slam.io.trajectory import read_tum_trajectory
from kinect_slam.types import Intrinsics, RgbdFrame

HANG_S = 120  # one example never takes this long; a hang ends the run with a traceback
# KINECT_SLAM_FUZZ_SCALE=20 runs 20 times the examples with fresh random inputs (a deep search);
# the suite's own runs are derandomized, so they are repeatable
SCALE = float(os.environ.get('KINECT_SLAM_FUZZ_SCALE', '1'))
SETTINGS = dict(deadline=None, derandomize=SCALE == 1, database=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow,
                                       HealthCheck.data_too_large])


def examples(count: int) -> int:
    return max(1, int(count * SCALE))


@pytest.fixture(autouse=True)
def no_hang():
    faulthandler.dump_traceback_later(HANG_S, exit=True)
    yield
    faulthandler.cancel_dump_traceback_later()


numbers = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**30, 10**30),
                    st.sampled_from([0, 1, -1, 0.5, 1e308, -1e-308, 5e-324]))
scalars = st.one_of(st.none(), st.booleans(), numbers, st.text(max_size=12))
json_values = st.recursive(scalars, lambda inner: st.one_of(
    st.lists(inner, max_size=5), st.dictionaries(st.text(max_size=8), inner, max_size=4)),
    max_leaves=12)


# ------------------------------------------------------------------------- TUM text files

def _token(value) -> str:
    return value if isinstance(value, str) else repr(value)


tum_rows = st.lists(st.one_of(numbers.map(_token),
                              st.sampled_from(['nan', 'inf', '1e999', 'x', '#', ''])),
                    max_size=10).flatmap(
    lambda tokens: st.sampled_from([' ', ',', '\t', ', ']).map(lambda sep: sep.join(tokens)))
tum_texts = st.lists(st.one_of(tum_rows, st.text(max_size=30),
                               st.sampled_from(['# comment', '', '1 0 0 0 0 0 0 1',
                                                '2,0,0,0,0,0,0,1', '3\t0 0 0 0 0 0 0'])),
                     max_size=12).map('\n'.join)


@settings(max_examples=examples(300), **SETTINGS)
@given(tum_texts)
def test_tum_trajectory_text(text):
    try:
        trajectory = read_tum_trajectory(io.StringIO(text))
    except KinectSlamError:
        return
    assert np.all(np.isfinite(trajectory.poses)) and np.all(np.diff(trajectory.stamps) > 0)


@settings(max_examples=examples(60), **SETTINGS)
@given(st.binary(max_size=300), st.binary(max_size=300), st.booleans())
def test_tum_folder_lists(tmp_path, rgb_list, depth_list, with_image):
    """rgb.txt and depth.txt of any bytes: a sequence (whose frames are skipped or read) or a
    DataError naming the file."""
    from kinect_slam.datasets.tum import TumSequence
    folder = tmp_path / 'tum'
    shutil.rmtree(folder, ignore_errors=True)
    (folder / 'rgb').mkdir(parents=True)
    (folder / 'rgb.txt').write_bytes(rgb_list)
    (folder / 'depth.txt').write_bytes(depth_list)
    if with_image:
        (folder / 'rgb.txt').write_bytes(b'1.0 rgb/a.png\n' + rgb_list)
        (folder / 'depth.txt').write_bytes(b'1.0 rgb/a.png\n' + depth_list)
        (folder / 'rgb' / 'a.png').write_bytes(rgb_list[:50])
    try:
        sequence = TumSequence(folder)
        frames = list(sequence)
    except KinectSlamError:
        return
    assert len(frames) + len(sequence.skipped) >= len(sequence)


# ------------------------------------------------------------------- bag messages to frames

ENCODINGS = ['rgb8', 'bgr8', 'mono8', 'rgba8', 'bgra8', '16UC1', '32FC1', '16uc1', 'RGB8',
             'yuv422', '', '8UC3']


@st.composite
def image_messages(draw):
    height = draw(st.integers(-2, 6))
    width = draw(st.integers(-2, 6))
    encoding = draw(st.one_of(st.sampled_from(ENCODINGS), st.text(max_size=6)))
    step = draw(st.one_of(st.integers(-4, 40), st.just(max(width, 0) * 4)))
    size = draw(st.one_of(st.integers(0, 300), st.just(max(height, 0) * max(step, 0))))
    data = draw(st.binary(min_size=size, max_size=size))
    return SimpleNamespace(height=height, width=width, encoding=encoding, step=step,
                           is_bigendian=draw(st.booleans()), data=data)


@settings(max_examples=examples(400), **SETTINGS)
@given(image_messages(), image_messages(), st.floats(allow_nan=True), numbers)
def test_image_messages_to_frames(colour, depth, scale, stamp):
    """Any Image fields: arrays or a FrameError; a frame built from them validates or raises
    FrameError."""
    try:
        rgb = image_to_rgb(colour, '/rgb')
    except KinectSlamError:
        rgb = None
    try:
        depth_m = image_to_depth(depth, '/depth', scale)
    except KinectSlamError:
        depth_m = None
    if rgb is not None:
        assert rgb.dtype == np.uint8 and rgb.shape[2] == 3
    if depth_m is not None:
        assert depth_m.dtype == np.float32 and np.all(np.isfinite(depth_m))
    try:
        RgbdFrame(stamp, rgb, depth_m, Intrinsics(5.0, 5.0, 1.0, 1.0)).validate()
    except KinectSlamError:
        pass


@settings(max_examples=examples(200), **SETTINGS)
@given(st.lists(numbers, max_size=10), st.integers(-5, 2000), st.integers(-5, 2000),
       st.booleans())
def test_camera_info_messages(K, width, height, ros1):
    message = SimpleNamespace(width=width, height=height, **({'K': K} if ros1 else {'k': K}))
    try:
        intrinsics = camera_info_to_intrinsics(message, '/info')
    except KinectSlamError:
        return
    assert intrinsics.fx > 0 and 0 < intrinsics.cx < intrinsics.width


@settings(max_examples=examples(25), **SETTINGS)
@given(st.lists(st.tuples(st.sampled_from(['rgb8', 'bgr8', '16UC1', '32FC1', 'mono16']),
                          st.integers(1, 8), st.integers(1, 8), st.integers(0, 2),
                          st.binary(max_size=64), st.integers(0, 3)),
                min_size=1, max_size=6))
def test_ros2_bags_of_any_images(tmp_path, images):
    """Real ROS 2 bags (rosbags) holding Image messages with any layout and content: a
    sequence whose frames are tracked-ready or skipped, or a DataError naming the bag."""
    from test_bag import Messages, write_bag

    from kinect_slam.datasets.bag import BagSequence
    messages = Messages(ros1=False)
    records = []
    for k, (encoding, height, width, pad, data, topic) in enumerate(images):
        step = width * 4 + pad
        data = (data * (height * step // max(len(data), 1) + 1))[:height * step] if data else \
            bytes(height * step)
        msg = messages.types['sensor_msgs/msg/Image'](
            messages.header(10**18 + k * 33_000_000, 'optical'), height, width, encoding, 0,
            step, np.frombuffer(data, dtype=np.uint8))
        records.append((f'/camera/t{topic}', 'sensor_msgs/msg/Image', 10**18 + k, msg))
    records.append(('/camera/info', 'sensor_msgs/msg/CameraInfo', 10**18,
                    messages.camera_info(10**18, Intrinsics(4.0, 4.0, 2.0, 2.0, 4, 4))))
    folder = tmp_path / 'bags'
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir()
    bag = write_bag(folder / 'fuzz', 'ros2-sqlite3', messages, records)
    try:
        sequence = BagSequence(bag)
        frames = [frame.validate() for frame in sequence]
    except KinectSlamError:
        return
    assert len(frames) + len(sequence.skipped) >= 1


# ---------------------------------------------------------------------------- saved maps

@pytest.fixture(scope='module')
def saved_map(tmp_path_factory):
    """A map of a few synthetic frames (loop closure and mapping on: every part present)."""
    from kinect_slam.datasets.synthetic import SyntheticSequence
    from kinect_slam.slam import Slam
    sequence = SyntheticSequence(num_frames=12, width=320, height=240)
    config = Config()
    config.set('loop_closure.vocabulary_min_keyframes', 2)
    slam = Slam(config)
    for frame in sequence:
        slam.process(frame)
    slam.finish()
    folder = slam.save(tmp_path_factory.mktemp('fuzz') / 'map')
    assert len(slam.keyframes) >= 2
    return folder


def _paths(value, prefix=()):
    """Every (path, value) inside a JSON document."""
    yield prefix, value
    if isinstance(value, dict):
        for key, item in value.items():
            yield from _paths(item, prefix + (key,))
    elif isinstance(value, list):
        for index, item in enumerate(value):
            yield from _paths(item, prefix + (index,))


def _replace(document, path, value):
    if not path:
        return value
    target = document
    for key in path[:-1]:
        target = target[key]
    target[path[-1]] = value
    return document


@settings(max_examples=examples(80), **SETTINGS)
@given(st.data())
def test_map_documents(tmp_path, saved_map, data):
    """map.json with one to three fields replaced by any JSON value (NaN, lists, wrong
    shapes, other types): Slam.load gives a Slam or a KinectSlamError."""
    from kinect_slam.slam import Slam
    document = json.loads((saved_map / 'map.json').read_text())
    token = document['token']
    for _ in range(data.draw(st.integers(1, 3))):
        paths = [path for path, _ in _paths(document) if path[:1] not in (('token',),
                                                                          ('format',),
                                                                          ('version',))]
        path = data.draw(st.sampled_from(paths))
        document = _replace(document, path, data.draw(json_values))
    if isinstance(document, dict):
        document.update(format='kinect_slam.map', version=3, token=token)
    folder = tmp_path / 'map'
    shutil.rmtree(folder, ignore_errors=True)
    shutil.copytree(saved_map, folder)
    (folder / 'map.json').write_text(json.dumps(document))
    try:
        Slam.load(folder)
    except KinectSlamError:
        pass


array_values = st.one_of(
    st.builds(lambda shape, fill: np.full(shape, fill),
              st.lists(st.integers(0, 4), max_size=3).map(tuple),
              st.one_of(st.floats(allow_nan=True), st.integers(0, 255))),
    st.builds(lambda shape: np.zeros(shape, np.uint8), st.lists(st.integers(0, 40),
                                                                max_size=2).map(tuple)),
    st.just(np.array('text')), st.just(np.array([None, 1], dtype=object)))


@settings(max_examples=examples(40), **SETTINGS)
@given(st.data())
def test_map_arrays(tmp_path, saved_map, data):
    """keyframes.npz with arrays replaced, removed or of another shape and type."""
    from kinect_slam.slam import Slam
    with np.load(saved_map / 'keyframes.npz') as stored:
        arrays = {name: stored[name] for name in stored.files}
    names = sorted(name for name in arrays if name != 'save_token')
    for name in data.draw(st.lists(st.sampled_from(names), min_size=1, max_size=3)):
        if data.draw(st.booleans()):
            arrays.pop(name, None)
        else:
            arrays[name] = data.draw(array_values)
    folder = tmp_path / 'map'
    shutil.rmtree(folder, ignore_errors=True)
    shutil.copytree(saved_map, folder)
    np.savez(folder / 'keyframes.npz', **arrays)
    try:
        Slam.load(folder)
    except KinectSlamError:
        pass


# ------------------------------------------------------------------- configuration values

SECTIONS = sorted(Config().to_dict())
KEYS = sorted(Config().flat())
key_names = st.one_of(st.sampled_from(KEYS), st.text(max_size=20),
                      st.sampled_from(SECTIONS).map(lambda s: s + '.nope'))
yaml_documents = st.one_of(
    st.dictionaries(st.one_of(st.sampled_from(SECTIONS), st.text(max_size=8)),
                    st.one_of(st.dictionaries(st.one_of(
                        st.sampled_from([k.partition('.')[2] for k in KEYS]),
                        st.text(max_size=8)), scalars, max_size=5), scalars), max_size=4),
    json_values)


@settings(max_examples=examples(250), **SETTINGS)
@given(yaml_documents)
def test_config_documents(tmp_path, document):
    """A YAML file of any structure and values: a valid Config (Slam accepts it, or names the
    combination it refuses) or a ConfigError."""
    path = tmp_path / 'config.yaml'
    try:
        text = yaml.safe_dump(document)
    except (yaml.YAMLError, ValueError):  # not representable: not an input a user can write
        assume(False)
    path.write_text(text)
    try:
        config = load_config(path)
    except ConfigError:
        return
    config.validate()
    _slam_accepts(config)


@settings(max_examples=examples(150), **SETTINGS)
@given(st.text(max_size=200))
def test_config_text(tmp_path, text):
    """Any text as a YAML config file: a Config or one ConfigError line."""
    path = tmp_path / 'config.yaml'
    path.write_text(text, encoding='utf-8', errors='surrogatepass')
    try:
        load_config(path)
    except ConfigError as error:
        assert '\n' not in str(error)


@settings(max_examples=examples(300), **SETTINGS)
@given(st.lists(st.one_of(
    st.tuples(key_names, st.one_of(scalars.map(_token), st.text(max_size=12))).map(
        lambda pair: f'{pair[0]}={pair[1]}'), st.text(max_size=20)), max_size=4))
def test_set_overrides(overrides):
    try:
        config = Config().apply_overrides(overrides)
    except ConfigError as error:
        assert '\n' not in str(error)
        return
    config.validate()


def _slam_accepts(config: Config) -> None:
    from kinect_slam.slam import Slam
    try:
        Slam(config)
    except ConfigError as error:  # a combination Slam refuses (odometry.keep_keyframes)
        assert 'keep_keyframes' in str(error)


# ------------------------------------------------------------------------ ROS parameters

ros_values = st.one_of(st.booleans(), st.integers(-2**63, 2**63 - 1),
                       st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=10),
                       st.lists(st.integers(-5, 5), min_size=1, max_size=3),
                       st.lists(st.floats(allow_nan=True), min_size=1, max_size=3),
                       st.lists(st.text(max_size=4), min_size=1, max_size=3))


@pytest.fixture(scope='module')
def ros_context():
    import ros_env
    ros_env.require_rclpy()
    import rclpy
    context = rclpy.context.Context()
    rclpy.init(context=context)
    yield context
    rclpy.shutdown(context=context)


@settings(max_examples=examples(40), **SETTINGS)
@given(st.dictionaries(key_names.filter(lambda name: name.replace('.', '').replace('_', '')
                                        .isalnum() and not name[0].isdigit()),
                       ros_values, min_size=1, max_size=4))
def test_ros_parameters(ros_context, overrides):
    """A real rclpy node given any parameter overrides: declare_config and
    reject_unknown_overrides give a Config or a ConfigError."""
    import rclpy
    from rclpy.parameter import Parameter

    from kinect_slam_ros.params import declare_config, reject_unknown_overrides
    parameters = [Parameter(name, value=value) for name, value in overrides.items()]
    node = rclpy.create_node('fuzz_parameters', context=ros_context,
                             parameter_overrides=parameters)
    try:
        config = declare_config(node)
        reject_unknown_overrides(node)
    except ConfigError as error:
        assert '\n' not in str(error)
        return
    finally:
        node.destroy_node()
    config.validate()
    for name, value in overrides.items():
        if name in KEYS:  # an accepted value is the one in force
            accepted = config.flat()[name]
            assert accepted == value or (isinstance(value, int) and accepted == float(value))

"""The nodes in one process over real DDS (rclpy + Fast DDS from the PyPI wheels, no mocks).

player -> rgbd_odometry / rgbd_slam -> listeners; bad messages; a flood; parameters.
"""
import dataclasses
import logging
import threading
import time

import numpy as np
import pytest

import ros_env
from conftest import SMALL_INTRINSICS
from ros_env import (FrameList, assert_same_trajectory, camera_poses_from_odometry,
                     odometry_config, rss_bytes, running, spin_until, wait_for_match)

ros_env.require_rclpy()

import rclpy  # noqa: E402
from nav_msgs.msg import OccupancyGrid, Odometry, Path  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import CameraInfo, Image, PointCloud2  # noqa: E402
from std_msgs.msg import Header  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402

from kinect_slam.errors import ConfigError  # noqa: E402
from kinect_slam_ros import messages  # noqa: E402
from kinect_slam_ros import tracker  # noqa: E402
from kinect_slam_ros.rgbd_odometry import RgbdOdometryNode  # noqa: E402
from kinect_slam_ros.rgbd_player import RgbdPlayerNode  # noqa: E402
from kinect_slam_ros.rgbd_slam import LATCHED, RgbdSlamNode  # noqa: E402


@pytest.fixture(scope='module')
def executor():
    with ros_env.own_context() as executor:
        yield executor


def params(**values):
    return [Parameter(name.replace('__', '.'), value=value) for name, value in values.items()]


def make(cls, executor, **kwargs):
    return cls(context=executor.ros_context, **kwargs)


def listener(executor, msg_type, topic, qos=10):
    node = rclpy.create_node(f'listener_{abs(hash((topic, time.monotonic())))}',
                             context=executor.ros_context)
    received = []
    node.create_subscription(msg_type, topic, received.append, qos)
    return node, received


def play(executor, player, timeout=120.0):
    assert spin_until(executor, player.done.done, timeout), 'player did not finish'
    assert player.lockstep_timeouts == 0


@pytest.fixture(scope='module')
def offline_synthetic(small_synthetic_folder):
    """The offline pipeline on the 20-frame synthetic TUM folder, odometry only: the poses as
    Slam.process returned them (what rgbd_odometry publishes; the window moves them later)."""
    from kinect_slam.datasets import open_sequence
    from kinect_slam.pipeline import run
    result = run(open_sequence(small_synthetic_folder), odometry_config(), evaluate=False)
    return result.slam.online_trajectory()


def test_lockstep_synthetic_equals_offline(executor, small_synthetic_folder, offline_synthetic):
    """player (lockstep) -> rgbd_odometry (default sensor-data QoS) -> listener."""
    odometry = make(RgbdOdometryNode, executor)
    ears, received = listener(executor, Odometry, 'odom')
    path_ears, paths = listener(executor, Path, 'path')
    player = make(RgbdPlayerNode, executor, parameter_overrides=params(
        source=str(small_synthetic_folder), lockstep=True, rate=0.0))
    with running(executor, odometry, ears, path_ears, player):
        play(executor, player)
        assert spin_until(executor, lambda: len(received) >= len(offline_synthetic), 10)
        assert odometry.stats()['skipped'] == {} and odometry.stats()['dropped'] == 0
        # the path goes out every path_period (0.5 s) when it grew
        assert spin_until(executor, lambda: paths and len(paths[-1].poses) == len(received), 3)
    assert received[0].header.frame_id == 'odom'
    assert received[0].child_frame_id == 'base_link'
    covariance = np.array(received[-1].pose.covariance).reshape(6, 6)
    assert np.all(np.linalg.eigvalsh(covariance) > 0) and np.all(np.diag(covariance) < 1e-2)
    stamps, poses = camera_poses_from_odometry(received)
    assert_same_trajectory(stamps, poses, offline_synthetic)
    assert paths[-1].header.frame_id == 'odom'


def test_bag_lockstep_equals_offline(executor, teddy_bag):
    """The 40-frame TUM bag: frames read once, replayed by the player and by the pipeline."""
    from kinect_slam.datasets import open_sequence
    from kinect_slam.pipeline import run
    bag = open_sequence(teddy_bag)
    frames = FrameList(list(bag), bag.intrinsics, bag.name)
    expected = run(frames, odometry_config(), evaluate=False).slam.online_trajectory()
    odometry = make(RgbdOdometryNode, executor)
    ears, received = listener(executor, Odometry, 'odom')
    player = make(RgbdPlayerNode, executor, sequence=frames,
                  parameter_overrides=params(lockstep=True, rate=0.0))
    with running(executor, odometry, ears, player):
        play(executor, player)
        assert spin_until(executor, lambda: len(received) >= len(frames), 10)
    assert len(expected) == len(frames) == 40
    stamps, poses = camera_poses_from_odometry(received)
    assert_same_trajectory(stamps, poses, expected)
    assert np.linalg.norm(expected.poses[-1][:3, 3]) > 0.1  # the camera did move


def _slam_on_the_small_sequence(executor, folder, **slam_parameters):
    """rgbd_slam (reliable, with slam_parameters), an odometry listener and a lockstep player
    of the 20-frame synthetic folder: (slam, listener node, its messages, player)."""
    slam = make(RgbdSlamNode, executor, parameter_overrides=params(
        reliable=True, **slam_parameters))
    ears, poses = listener(executor, Odometry, 'odom')
    player = make(RgbdPlayerNode, executor, parameter_overrides=params(
        source=str(folder), intrinsics=SMALL_INTRINSICS, lockstep=True, rate=0.0))
    return slam, ears, poses, player


def test_slam_latched_map_late_subscriber_and_save(executor, small_synthetic_folder, tmp_path,
                                                   capsys):
    """rgbd_slam publishes the library's map (in map_frame) latched; ~/save writes a map that
    `kinect-slam localize` localizes a frame of the sequence in; ~/reset clears it."""
    slam, ears, poses, player = _slam_on_the_small_sequence(
        executor, small_synthetic_folder, map_dir=str(tmp_path / 'map'), publish_markers=True)
    with running(executor, slam, ears, player):
        play(executor, player)
        assert spin_until(executor, lambda: len(poses) >= 20, 10)
        assert spin_until(executor, lambda: not slam._map_dirty, 5)
        # the map is the library's, in the node's map frame (T_map_world = base_to_camera),
        # and keeps no keyframe images by default
        mapper = slam.slam.mapper
        np.testing.assert_allclose(mapper.T_map_world, slam.frames.T_base_cam)
        assert slam.get_parameter('mapping.keep_images').value is False and not mapper.images
        # subscribers created after the map went out still get it (transient local)
        late = rclpy.create_node('late_map_listener', context=executor.ros_context)
        clouds, grids, paths = [], [], []
        late.create_subscription(PointCloud2, 'map_cloud', clouds.append, LATCHED)
        late.create_subscription(OccupancyGrid, 'grid', grids.append, LATCHED)
        late.create_subscription(Path, 'path', paths.append, LATCHED)
        with running(executor, late):
            assert spin_until(executor, lambda: clouds and grids and paths, 10)
            np.testing.assert_array_equal(messages.point_cloud_xyz(clouds[-1]),
                                          mapper.octree.occupied_centers().astype(np.float32))
            client = late.create_client(Trigger, 'rgbd_slam/save')
            assert client.wait_for_service(timeout_sec=5)
            future = client.call_async(Trigger.Request())
            assert spin_until(executor, future.done, 30)
            assert future.result().success, future.result().message
            saved_cloud, saved_grid, saved_path = clouds[-1], grids[-1], paths[-1]
            reset = late.create_client(Trigger, 'rgbd_slam/reset')
            assert reset.wait_for_service(timeout_sec=5)
            future = reset.call_async(Trigger.Request())
            assert spin_until(executor, future.done, 30) and future.result().success
            # the map is cleared: latched cloud, grid and path no longer show the old one
            assert spin_until(executor, lambda: clouds[-1].width == 0 and grids[-1] is not
                              saved_grid and paths[-1] is not saved_path, 5)
            assert list(grids[-1].data) == [-1] and not paths[-1].poses
            assert len(slam.slam.keyframes) == 0
    cloud = messages.point_cloud_xyz(saved_cloud)
    assert saved_cloud.header.frame_id == 'map' and len(cloud) > 100
    assert np.all(np.isfinite(cloud))
    assert saved_grid.info.width > 0 and (np.array(saved_grid.data) == 100).any()
    assert len(saved_path.poses) >= 2

    from kinect_slam.io.trajectory import read_tum_trajectory
    from kinect_slam.mapping.octree import OctreeMap
    folder = tmp_path / 'map'
    for name in ('map/map.json', 'map.bt', 'map.yaml', 'map.pgm', 'trajectory.tum',
                 'keyframes.tum', 'config.yaml', 'metrics.json', 'frames.yaml'):
        assert (folder / name).is_file(), name
    assert not (folder / 'cloud.ply').exists()  # no keyframe images kept
    saved = OctreeMap.load(folder / 'map.bt')
    assert len(saved.occupied_centers()) == len(cloud)
    assert len(read_tum_trajectory(folder / 'trajectory.tum')) == 20
    _assert_localizes_a_published_frame(folder, small_synthetic_folder, capsys)


def test_slam_saves_its_map_on_shutdown_after_the_final_optimization(
        executor, small_synthetic_folder, tmp_path, capfd):
    """save_on_shutdown: destroying the node (what Ctrl-C and SIGTERM lead to, runner.py)
    writes the map into map_dir as it is, then runs the final optimization of `kinect-slam
    run` and writes it again; the files hold the optimized map, on the ground truth."""
    import json

    from kinect_slam.datasets import open_sequence
    from kinect_slam.evaluation import ate
    from kinect_slam.io.trajectory import read_tum_trajectory
    from kinect_slam.mapping.octree import OctreeMap
    folder = tmp_path / 'map'
    slam, ears, poses, player = _slam_on_the_small_sequence(
        executor, small_synthetic_folder, map_dir=str(folder), save_on_shutdown=True)
    with running(executor, slam, ears, player):
        play(executor, player)
        assert spin_until(executor, lambda: len(poses) >= 20, 10)
        # map_dir made (and checked) at start-up, nothing saved before shutdown
        assert folder.is_dir() and not any(folder.iterdir()) and not slam.slam.finished
    log = capfd.readouterr().err
    first, second = log.find(f'map saved to {folder}; the final optimization runs'), \
        log.find(f'map saved to {folder} after the final optimization')
    assert 0 <= first < second, log[-3000:]
    assert slam.slam.finished
    metrics = json.loads((folder / 'metrics.json').read_text())
    assert metrics['finished'] is True and metrics['frames'] == 20
    assert metrics['node']['processed'] == 20
    assert not (folder / 'INCOMPLETE').exists()
    # the second save: the keyframes as the final optimization left them
    saved = read_tum_trajectory(folder / 'keyframes.tum')
    final = slam.slam.keyframe_trajectory()
    assert len(saved) == len(final) >= 2
    np.testing.assert_allclose(saved.poses, final.poses, atol=1e-6)
    groundtruth = open_sequence(small_synthetic_folder).groundtruth
    assert ate(groundtruth, read_tum_trajectory(folder / 'trajectory.tum')).rmse < 0.02
    assert len(OctreeMap.load(folder / 'map.bt').occupied_centers()) > 100


def test_slam_save_on_shutdown_into_a_file_is_refused_at_start_up_and_at_shutdown(
        executor, small_synthetic_folder, tmp_path, capfd):
    """map_dir names a regular file: the node does not start (one line, as for any invalid
    parameter); a map_dir that becomes a file while the node runs fails the save with one
    error line naming it, nothing is raised out of destroy_node, the file is left as it was."""
    blocker = tmp_path / 'not_a_folder'
    blocker.write_text('a file where the map folder would go\n')
    with pytest.raises(ConfigError, match=f'save_on_shutdown: parameter map_dir {blocker}: '
                                          f'exists and is not a folder'):
        make(RgbdSlamNode, executor, parameter_overrides=params(
            map_dir=str(blocker), save_on_shutdown=True))
    folder = tmp_path / 'map'
    slam, ears, poses, player = _slam_on_the_small_sequence(
        executor, small_synthetic_folder, map_dir=str(folder), save_on_shutdown=True)
    assert folder.is_dir()  # made at start-up, where it was checked
    with running(executor, slam, ears, player):
        play(executor, player)
        assert spin_until(executor, lambda: len(poses) >= 20, 10)
        folder.rmdir()
        folder.write_text('a file where the map folder would go\n')
    errors = [line for line in capfd.readouterr().err.splitlines()
              if 'save_on_shutdown' in line]
    assert len(errors) == 1, errors
    assert errors[0].endswith(f'save_on_shutdown: cannot save the map: map_dir {folder}: exists '
                              f'and is not a folder'), errors
    assert folder.read_text() == 'a file where the map folder would go\n'


def test_slam_save_on_shutdown_without_a_keyframe_says_so(executor, tmp_path, capfd):
    folder = tmp_path / 'map'
    slam = make(RgbdSlamNode, executor, parameter_overrides=params(
        map_dir=str(folder), save_on_shutdown=True))
    with running(executor, slam):
        pass
    assert 'save_on_shutdown: no keyframe yet, no map to save' in capfd.readouterr().err
    assert not any(folder.iterdir())


def _assert_localizes_a_published_frame(folder, sequence_folder, capsys, tolerance_m=0.05):
    """`kinect-slam localize MAP image.png --json` on a (non-keyframe) frame of the sequence:
    localized, at its ground-truth pose in the world frame (the first camera)."""
    import json

    import cv2

    from kinect_slam.cli import main as cli_main
    from kinect_slam.datasets import open_sequence
    from kinect_slam.geometry import invert, pose_from_tum, rotation_angle
    from kinect_slam.io.trajectory import read_tum_trajectory
    from kinect_slam.types import Intrinsics
    sequence = open_sequence(sequence_folder, intrinsics=Intrinsics.parse(SMALL_INTRINSICS))
    frames, groundtruth = list(sequence), sequence.groundtruth
    keyframe_stamps = read_tum_trajectory(folder / 'keyframes.tum').stamps
    index = next(k for k in range(len(frames) // 2, len(frames))
                 if np.min(np.abs(keyframe_stamps - frames[k].stamp)) > 1e-6)

    def gt_pose(stamp):
        return groundtruth.poses[int(np.argmin(np.abs(groundtruth.stamps - stamp)))]

    expected = invert(gt_pose(frames[0].stamp)) @ gt_pose(frames[index].stamp)
    image = folder.parent / 'query.png'
    assert cv2.imwrite(str(image), cv2.cvtColor(frames[index].rgb, cv2.COLOR_RGB2BGR))
    capsys.readouterr()
    status = cli_main(['localize', str(folder), str(image), '--json'])
    answer = json.loads(capsys.readouterr().out)
    assert status == 0 and answer['localized'], answer
    delta = invert(expected) @ pose_from_tum(answer['pose_tum'])
    assert np.linalg.norm(delta[:3, 3]) < tolerance_m, (index, delta[:3, 3])
    assert np.degrees(rotation_angle(delta[:3, :3])) < 2.0, index


def test_flood_is_bounded_drops_counted_odometry_keeps_coming(executor):
    """~100 Hz of 320x240 pairs at a node that tracks far slower: the queue stays at
    queue_size, drops are counted, odometry keeps coming, memory stays bounded."""
    from kinect_slam.datasets.synthetic import SyntheticSequence
    sequence = SyntheticSequence(num_frames=6, width=320, height=240)
    frames = list(sequence)
    topics = dict(rgb_topic='flood/rgb', depth_topic='flood/depth', info_topic='flood/info')
    odometry = make(RgbdOdometryNode, executor, parameter_overrides=params(**topics))
    ears, received = listener(executor, Odometry, 'odom')
    source = rclpy.create_node('flood_source', context=executor.ros_context)
    publishers = {name: source.create_publisher(Image if name != 'info_topic' else CameraInfo,
                                                topic, 5) for name, topic in topics.items()}
    stop = threading.Event()
    sent = []

    def flood():
        period, k = 0.01, 0
        start = time.monotonic()
        while not stop.is_set():
            frame = frames[k % len(frames)]
            header = Header(stamp=messages.sec_to_stamp(1000.0 + k * period), frame_id='cam')
            publishers['info_topic'].publish(messages.camera_info_msg(header, frame.intrinsics))
            publishers['depth_topic'].publish(messages.depth_image_msg(header, frame.depth_m))
            publishers['rgb_topic'].publish(messages.rgb_image_msg(header, frame.rgb))
            sent.append(time.monotonic())
            k += 1
            stop.wait(max(0.0, start + k * period - time.monotonic()))

    with running(executor, odometry, ears, source):
        wait_for_match(executor, publishers.values())
        thread = threading.Thread(target=flood, daemon=True)
        memory_before = None
        thread.start()
        try:
            spin_until(executor, lambda: len(received) >= 3, 20)  # warmed up (lazy imports)
            memory_before = rss_bytes()
            halfway = len(received)
            spin_until(executor, lambda: False, 3.0)
            memory_after = rss_bytes()
            in_last_seconds = len(received) - halfway
        finally:
            stop.set()
            thread.join(5)
        stats = odometry.stats()
    rate = len(sent) / (sent[-1] - sent[0])
    assert rate > 50, f'flood ran at only {rate:.0f} Hz'
    assert in_last_seconds >= 3, 'odometry stopped during the flood'
    assert stats['dropped'] > 0, stats
    assert stats['queue_high_water'] <= 2
    assert stats['dropped'] + stats['processed'] <= stats['received']
    assert memory_after - memory_before < 150e6, (memory_before, memory_after)


def test_player_start_stop_rate_and_loop(executor, good_frames):
    from kinect_slam.io.messages import stamp_to_sec
    frames = FrameList(good_frames, good_frames[0].intrinsics)
    six = FrameList([dataclasses.replace(good_frames[k % 3], stamp=1000.0 + k / 30.0,
                                         depth_stamp=None) for k in range(6)],
                    good_frames[0].intrinsics)
    ears, images = listener(executor, Image, 'camera/rgb/image_color')
    started = time.monotonic()
    player = make(RgbdPlayerNode, executor, sequence=six, parameter_overrides=params(
        start=0.03, stop=0.12, rate=0.1))
    with running(executor, ears, player):
        play(executor, player)
        played_for = time.monotonic() - started
        assert spin_until(executor, lambda: len(images) >= 3, 5)
    stamps = [stamp_to_sec(m.header.stamp) for m in images]
    np.testing.assert_allclose(stamps, [1000.0 + k / 30.0 for k in (1, 2, 3)], atol=1e-6)
    # (arrival times are not a clock: a just-matched reader may get its first sample late)
    assert played_for > (2 / 30.0) / 0.1  # two frame intervals at a tenth of real time
    ears, images = listener(executor, Image, 'camera/rgb/image_color')
    player = make(RgbdPlayerNode, executor, sequence=frames, parameter_overrides=params(
        loop=True, rate=0.0))
    with running(executor, ears, player):
        assert spin_until(executor, lambda: len(images) >= 8, 20)
        assert not player.done.done()
    stamps = np.array([stamp_to_sec(m.header.stamp) for m in images])
    assert np.all(np.diff(stamps) > 0)  # stamps keep increasing across loops
    # a start past the end with loop:=true: nothing to play, the player ends (no busy loop)
    player = make(RgbdPlayerNode, executor, sequence=frames, parameter_overrides=params(
        loop=True, rate=0.0, start=60.0, wait_for_subscribers=0.0))
    with running(executor, player):
        assert spin_until(executor, player.done.done, 10)
    assert player.published == 0


# ---- bad messages --------------------------------------------------------------------------

@pytest.fixture(scope='module')
def good_frames():
    from kinect_slam.datasets.synthetic import SyntheticSequence
    return list(SyntheticSequence(num_frames=3, width=320, height=240))


def _image(header, encoding, width, height, data, step=None):
    return Image(header=header, height=height, width=width, encoding=encoding, is_bigendian=0,
                 step=step if step is not None else len(data) // max(height, 1), data=bytes(data))


def _bad_unknown_encoding(header, frame):
    rgb = messages.rgb_image_msg(header, frame.rgb)
    rgb.encoding = 'yuv422'
    return rgb, messages.depth_image_msg(header, frame.depth_m), True


def _bad_data_size(header, frame):
    rgb = messages.rgb_image_msg(header, frame.rgb)
    rgb.data = bytes(rgb.data)[:-100]
    return rgb, messages.depth_image_msg(header, frame.depth_m), True


def _bad_depth_size(header, frame):
    return (messages.rgb_image_msg(header, frame.rgb),
            messages.depth_image_msg(header, frame.depth_m[::2, ::2]), True)


def _bad_nan_depth(header, frame):
    return (messages.rgb_image_msg(header, frame.rgb),
            messages.depth_image_msg(header, np.full_like(frame.depth_m, np.nan)), True)


def _bad_zero_depth_16u(header, frame):
    return (messages.rgb_image_msg(header, frame.rgb),
            messages.depth_image_msg(header, np.zeros_like(frame.depth_m), '16UC1'), True)


def _bad_no_camera_info(header, frame):
    return (messages.rgb_image_msg(header, frame.rgb),
            messages.depth_image_msg(header, frame.depth_m), False)


BAD_MESSAGES = {
    'unknown encoding': (_bad_unknown_encoding, tracker.UNKNOWN_ENCODING),
    'data size': (_bad_data_size, tracker.SIZE_MISMATCH),
    'depth size': (_bad_depth_size, tracker.SIZE_MISMATCH),
    'NaN depth': (_bad_nan_depth, tracker.NO_VALID_DEPTH),
    'zero depth': (_bad_zero_depth_16u, tracker.NO_VALID_DEPTH),
    'missing CameraInfo': (_bad_no_camera_info, tracker.MISSING_CAMERA_INFO),
}


@pytest.mark.parametrize('case', list(BAD_MESSAGES))
def test_bad_message_is_logged_once_skipped_and_counted(executor, good_frames, case, capfd):
    """Two bad pairs: skipped and counted under their cause, logged once; then good pairs are
    tracked (partly-NaN depth among them): the node is alive."""
    build, cause = BAD_MESSAGES[case]
    prefix = case.replace(' ', '_')
    topics = dict(rgb_topic=f'{prefix}/rgb', depth_topic=f'{prefix}/depth',
                  info_topic=f'{prefix}/info')
    odometry = make(RgbdOdometryNode, executor, parameter_overrides=params(
        reliable=True, camera_info_wait=0.5, **topics))
    ears, received = listener(executor, Odometry, 'odom')
    source = rclpy.create_node(f'bad_source_{prefix}', context=executor.ros_context)
    pubs = {name: source.create_publisher(Image if name != 'info_topic' else CameraInfo,
                                          topic, 10) for name, topic in topics.items()}
    def send(k, rgb, depth, with_info):
        if with_info:
            pubs['info_topic'].publish(messages.camera_info_msg(
                rgb.header, good_frames[0].intrinsics))
        pubs['depth_topic'].publish(depth)
        pubs['rgb_topic'].publish(rgb)

    with running(executor, odometry, ears, source):
        wait_for_match(executor, pubs.values())
        for k in range(2):
            header = Header(stamp=messages.sec_to_stamp(100.0 + k), frame_id='cam')
            send(k, *build(header, good_frames[k]))
            assert spin_until(executor, lambda: odometry.skips.counts.get(cause, 0) > k, 10), \
                odometry.stats()
        for k, frame in enumerate(good_frames):
            header = Header(stamp=messages.sec_to_stamp(200.0 + k / 30), frame_id='cam')
            depth = frame.depth_m.copy()
            depth[:20] = np.nan  # partly invalid depth is fine
            send(k, messages.rgb_image_msg(header, frame.rgb),
                 messages.depth_image_msg(header, depth), True)
            assert spin_until(executor, lambda: len(received) > k, 20), odometry.stats()
        stats = odometry.stats()
    assert stats['skipped'] == {cause: 2}
    assert stats['tracked'] == len(good_frames)
    logged = [line for line in capfd.readouterr().err.splitlines()
              if 'skipped a frame' in line]
    assert len(logged) == 1 and f'({cause})' in logged[0], logged
    assert all(np.isfinite(m.pose.pose.position.x) for m in received)


def test_compressed_input_follows_the_remapped_base_topic(executor):
    """A ROS user's walk-through: with compressed input the README's remaps (`-r
    camera/rgb/image_color:=/foo/rgb`) were not applied: the node subscribed to
    /camera/rgb/image_color/compressed. The subtopic is the remapped base's, as
    image_transport makes it; the start-up line names the remapped topics."""
    remaps = ['--ros-args', '-r', 'camera/rgb/image_color:=/foo/rgb', '-r',
              'camera/depth/image:=/foo/depth', '-r', 'camera/rgb/camera_info:=/foo/info']
    for transports, colour, depth in (
            (dict(image_transport='compressed', depth_transport='compressedDepth'),
             '/foo/rgb/compressed', '/foo/depth/compressedDepth'),
            ({}, '/foo/rgb', '/foo/depth')):
        node = make(RgbdOdometryNode, executor, cli_args=remaps,
                    parameter_overrides=params(**transports))
        try:
            # what the subscriptions are on (rcl's names, remaps applied)
            assert node.subscribed == {'rgb_topic': colour, 'depth_topic': depth,
                                       'info_topic': '/foo/info'}
        finally:
            node.destroy_node()


def test_without_camera_info_the_pairs_wait_once_and_the_input_is_named(executor, good_frames,
                                                                       capfd):
    """Each pair waited camera_info_wait for the first CameraInfo (so the input was dropped,
    and the log blamed tracking's speed); a topic that never delivers said nothing after one
    skip. Now the first pair waits, later ones only what is left of that wait, and until a
    pair forms the watchdog says what arrived on which topic."""
    topics = dict(rgb_topic='noinfo/rgb', depth_topic='noinfo/depth', info_topic='noinfo/info')
    odometry = make(RgbdOdometryNode, executor, parameter_overrides=params(
        reliable=True, camera_info_wait=2.0, queue_size=8, mount_from_tf=False, **topics))
    source = rclpy.create_node('noinfo_source', context=executor.ros_context)
    pubs = {name: source.create_publisher(Image, topic, 10)
            for name, topic in topics.items() if name != 'info_topic'}
    with running(executor, odometry, source):
        wait_for_match(executor, pubs.values())
        header = Header(stamp=messages.sec_to_stamp(50.0), frame_id='cam')
        pubs['depth_topic'].publish(messages.depth_image_msg(header, good_frames[0].depth_m))
        assert spin_until(executor, lambda: odometry._received['depth'] == 1, 10)
        odometry._check_input()  # what its timer says every NO_INPUT_WARN_S
        start = time.monotonic()
        for k, frame in enumerate(good_frames[:4]):
            header = Header(stamp=messages.sec_to_stamp(100.0 + k / 30), frame_id='cam')
            pubs['depth_topic'].publish(messages.depth_image_msg(header, frame.depth_m))
            pubs['rgb_topic'].publish(messages.rgb_image_msg(header, frame.rgb))
        # the sync gives a pair once the next message shows it is the best match: 3 pairs
        assert spin_until(executor, lambda: odometry.stats()['processed'] == 3, 20), \
            odometry.stats()
        waited = time.monotonic() - start
        stats = odometry.stats()
    assert stats['dropped'] == 0 and stats['skipped'] == {tracker.MISSING_CAMERA_INFO: 3}
    assert waited < 2.0 * 3 - 1.0, (stats, waited)  # one wait, not three
    err = capfd.readouterr().err
    assert ('no colour / depth pair yet; messages so far: /noinfo/rgb 0, /noinfo/depth 1, '
            '/noinfo/info 0') in err, err
    assert 'no CameraInfo received on /noinfo/info yet' in err


def test_time_jump_back_starts_a_new_trajectory(executor, good_frames):
    """The frames again with earlier stamps (a bag played a second time): after
    TIME_JUMP_FRAMES such pairs (the first ones are skipped as out of order, as one stale pair
    from another publisher would be) the odometry starts over from the origin, instead of
    skipping every frame until time passes the old stamps."""
    topics = dict(rgb_topic='jump/rgb', depth_topic='jump/depth', info_topic='jump/info')
    odometry = make(RgbdOdometryNode, executor, parameter_overrides=params(
        reliable=True, **topics))
    assert odometry.slam.config.odometry.keep_keyframes == 30  # bounded memory by default
    ears, received = listener(executor, Odometry, 'odom')
    source = rclpy.create_node('jump_source', context=executor.ros_context)
    pubs = {name: source.create_publisher(Image if name != 'info_topic' else CameraInfo,
                                          topic, 10) for name, topic in topics.items()}
    jumps = tracker.TIME_JUMP_FRAMES
    with running(executor, odometry, ears, source):
        wait_for_match(executor, pubs.values())
        for start, count in ((500.0, len(good_frames)), (100.0, jumps + 1)):
            for k in range(count):
                frame = good_frames[k % len(good_frames)]
                header = Header(stamp=messages.sec_to_stamp(start + k / 30), frame_id='cam')
                pubs['info_topic'].publish(messages.camera_info_msg(header, frame.intrinsics))
                pubs['depth_topic'].publish(messages.depth_image_msg(header, frame.depth_m))
                pubs['rgb_topic'].publish(messages.rgb_image_msg(header, frame.rgb))
                assert spin_until(executor, lambda: odometry.queue.stats.processed >= k + 1
                                  + (len(good_frames) if start < 500 else 0), 20)
        assert spin_until(executor, lambda: len(received) == len(good_frames) + 2, 5)
        stats = odometry.stats()
    assert stats['skipped'] == {tracker.STAMP_ORDER: jumps - 1}
    assert stats['tracked'] == 2  # the new trajectory: from the jump's third pair on
    stamps, poses = camera_poses_from_odometry(received[len(good_frames):])
    assert stamps[0] == pytest.approx(100.0 + (jumps - 1) / 30)
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-9)  # the new origin


@pytest.mark.parametrize('use', [False, True])
def test_camera_info_distortion_only_when_asked_for(executor, good_frames, use):
    """A CameraInfo with d (a raw camera): the keypoints are undistorted with it only with
    data.camera_info_distortion (ROS's rectified images keep the raw camera's d)."""
    import dataclasses
    lens = (0.1, -0.2, 0.0, 0.001, 0.05)
    name = f'lens{int(use)}'
    topics = dict(rgb_topic=f'{name}/rgb', depth_topic=f'{name}/depth',
                  info_topic=f'{name}/info')
    odometry = make(RgbdOdometryNode, executor, parameter_overrides=params(
        reliable=True, data__camera_info_distortion=use, **topics))
    source = rclpy.create_node(f'{name}_source', context=executor.ros_context)
    pubs = {key: source.create_publisher(Image if key != 'info_topic' else CameraInfo,
                                         topic, 10) for key, topic in topics.items()}
    with running(executor, odometry, source):
        wait_for_match(executor, pubs.values())
        for k, frame in enumerate(good_frames[:2]):
            header = Header(stamp=messages.sec_to_stamp(700.0 + k / 30), frame_id='cam')
            raw = dataclasses.replace(frame.intrinsics, distortion=lens)
            pubs['info_topic'].publish(messages.camera_info_msg(header, raw))
            pubs['depth_topic'].publish(messages.depth_image_msg(header, frame.depth_m))
            pubs['rgb_topic'].publish(messages.rgb_image_msg(header, frame.rgb))
            assert spin_until(executor, lambda: odometry.queue.stats.processed >= k + 1, 20)
    assert odometry.slam.keyframes[0].intrinsics.distortion == (lens if use else ())


def test_path_stamps_are_the_input_stamps_to_the_nanosecond(executor, good_frames):
    """1700000000.123456789 s does not survive a round trip through float seconds; the path
    keeps the image's stamp as it came."""
    from builtin_interfaces.msg import Time

    from kinect_slam.io.messages import stamp_to_sec
    topics = dict(rgb_topic='ns/rgb', depth_topic='ns/depth', info_topic='ns/info')
    odometry = make(RgbdOdometryNode, executor, parameter_overrides=params(
        reliable=True, path_period=0.0, **topics))
    path_ears, paths = listener(executor, Path, 'path')
    source = rclpy.create_node('ns_source', context=executor.ros_context)
    pubs = {name: source.create_publisher(Image if name != 'info_topic' else CameraInfo,
                                          topic, 10) for name, topic in topics.items()}
    sent = [Time(sec=1700000000, nanosec=123456789 + k * 33333333)
            for k in range(len(good_frames))]
    with running(executor, odometry, path_ears, source):
        wait_for_match(executor, pubs.values())
        for k, (stamp, frame) in enumerate(zip(sent, good_frames)):
            header = Header(stamp=stamp, frame_id='cam')
            pubs['info_topic'].publish(messages.camera_info_msg(header, frame.intrinsics))
            pubs['depth_topic'].publish(messages.depth_image_msg(header, frame.depth_m))
            pubs['rgb_topic'].publish(messages.rgb_image_msg(header, frame.rgb))
            assert spin_until(executor, lambda: paths and len(paths[-1].poses) > k, 20), \
                odometry.stats()
    assert messages.sec_to_stamp(stamp_to_sec(sent[0])) != sent[0]  # float seconds lose it
    assert [p.header.stamp for p in paths[-1].poses] == sent


# ---- parameters ----------------------------------------------------------------------------

def test_every_config_key_is_a_parameter(executor, tmp_path):
    from kinect_slam.config import Config
    config_file = tmp_path / 'config.yaml'
    config_file.write_text('features:\n  max_features: 321\n'
                           'odometry:\n  keyframe_rotation_deg: 7\n')
    node = make(RgbdOdometryNode, executor, parameter_overrides=params(
        config_file=str(config_file), odometry__keyframe_rotation_deg=5))
    try:
        for name in Config().flat():
            assert node.has_parameter(name), name
        assert node.get_parameter('features.max_features').value == 321  # from the file
        assert node.config.features.max_features == 321
        assert node.config.odometry.keyframe_rotation_deg == 5.0  # the override wins
        assert node.config.loop_closure.enabled is False  # odometry only
        result = node.set_parameters([Parameter('features.max_features', value=5)])[0]
        assert not result.successful and 'start-up' in result.reason
        # the node's own parameters too: refused, not accepted and ignored
        for name, value in (('queue_size', 5), ('rgb_topic', 'other/rgb')):
            result = node.set_parameters([Parameter(name, value=value)])[0]
            assert not result.successful, name
        assert logging.getLogger('kinect_slam').propagate is False  # routed to the ROS logger
    finally:
        node.destroy_node()
    assert logging.getLogger('kinect_slam').propagate is True  # restored for everyone else


def test_slam_map_parameters_are_the_config_keys(executor, tmp_path):
    """rgbd_slam's map parameters are the library's octree.* / grid.* / mapping.* keys, with
    mapping.keep_images false unless the config file or a parameter asks for it."""
    node = make(RgbdSlamNode, executor, parameter_overrides=params(mapping__depth_stride=2))
    try:
        assert not node.has_parameter('map_depth_stride')
        assert node.slam.mapper.config.mapping.depth_stride == 2
        assert node.config.mapping.keep_images is False
        described = node.describe_parameter('mapping.keep_images').description
        assert 'long-running robot' in described
    finally:
        node.destroy_node()
    config_file = tmp_path / 'config.yaml'
    config_file.write_text('mapping:\n  keep_images: true\n')
    for overrides in (dict(config_file=str(config_file)), dict(mapping__keep_images=True)):
        node = make(RgbdSlamNode, executor, parameter_overrides=params(**overrides))
        try:
            assert node.config.mapping.keep_images is True, overrides
            assert node.get_parameter('mapping.keep_images').value is True
        finally:
            node.destroy_node()
    with pytest.raises(ConfigError, match=r'octree.resolution must be >= 0.01, got 0.0'):
        make(RgbdSlamNode, executor, parameter_overrides=params(octree__resolution=0.0))


def test_null_of_a_parameter_dump_is_an_unset_key(executor):
    """`ros2 param dump` writes unset keys as `null`, which rcl's parser reads back as the text
    'null': such a key is unset again (the next dump the same), not a bad number."""
    node = make(RgbdOdometryNode, executor, parameter_overrides=params(
        data__depth_scale='null', data__max_frames='null'))
    try:
        assert node.config.data.depth_scale is None and node.config.data.max_frames is None
        assert node.get_parameter('data.depth_scale').type_ == Parameter.Type.NOT_SET
    finally:
        node.destroy_node()
    with pytest.raises(ConfigError, match="gicp.max_iterations must be an integer, got 'null'"):
        make(RgbdOdometryNode, executor, parameter_overrides=params(gicp__max_iterations='null'))


@pytest.mark.parametrize('overrides, message', [
    (dict(gicp__max_iterations='many'), 'gicp.max_iterations must be an integer'),
    (dict(gicp__max_iteration=3), "unknown parameter 'gicp.max_iteration'"),
    (dict(bogus__key=1), "unknown parameter 'bogus.key': no config section 'bogus'"),
    (dict(gicp__max_correspondence_m=float('nan')),
     'gicp.max_correspondence_m must be a finite number > 0, got nan'),
    (dict(octree__clamp_min=0.99), 'octree.clamp_min .0.99. must be below octree.clamp_max'),
    (dict(path_period=float('inf')), 'parameter path_period must be a finite number'),
    (dict(features__type='brisk'), 'features.type must be one of'),
    (dict(queue_size=0), 'queue_size must be at least 1'),
    (dict(base_to_camera=[0.0, 1.0]), 'base_to_camera must be 7 numbers'),
    (dict(config_file='/nonexistent/kinect.yaml'), 'cannot read config'),
])
def test_invalid_parameter_stops_start_up(executor, overrides, message):
    with pytest.raises(ConfigError, match=message.replace('(', r'\(')):
        make(RgbdOdometryNode, executor, parameter_overrides=params(**overrides))


def test_the_player_offers_the_synthetic_kinds_of_the_command_line(executor):
    """synthetic:shake as `kinect-slam run` makes it: the turn on the spot, with its readout."""
    from kinect_slam.datasets import synthetic_sequence
    player = make(RgbdPlayerNode, executor, parameter_overrides=params(
        source='synthetic:shake', synthetic__frames=3, synthetic__width=160,
        synthetic__height=120))
    try:  # (its thread plays to whichever consumer appears: not to a later test's)
        made = synthetic_sequence('shake', 3, 0, 160, 120)
        np.testing.assert_array_equal(player.sequence.groundtruth.poses, made.groundtruth.poses)
        assert player.sequence.intrinsics.readout_s == made.intrinsics.readout_s > 0
    finally:
        player.destroy_node()


def test_invalid_player_source(executor, tmp_path):
    from kinect_slam.errors import DataError
    with pytest.raises(DataError, match='no such file'):
        make(RgbdPlayerNode, executor, parameter_overrides=params(source=str(tmp_path / 'x')))
    with pytest.raises(ConfigError, match='unknown synthetic .*synthetic:shake'):
        make(RgbdPlayerNode, executor, parameter_overrides=params(source='synthetic:spiral'))
    with pytest.raises(ConfigError, match='parameter intrinsics: expected fx,fy,cx,cy'):
        make(RgbdPlayerNode, executor, parameter_overrides=params(source=str(tmp_path),
                                                                 intrinsics='262.5,262.5'))


# ---- compressed input, /clock, diagnostics -------------------------------------------------

def _odometry_of(executor, frames, node_params, player_params):
    odometry = make(RgbdOdometryNode, executor, parameter_overrides=params(**node_params))
    ears, received = listener(executor, Odometry, 'odom')
    player = make(RgbdPlayerNode, executor, sequence=frames, parameter_overrides=params(
        lockstep=True, rate=0.0, **player_params))
    with running(executor, odometry, ears, player):
        play(executor, player)
        assert spin_until(executor, lambda: len(received) >= len(frames), 10)
        assert odometry.stats()['skipped'] == {}, odometry.stats()
    return received


def test_compressed_and_compressed_depth_input_equals_raw(executor, small_synthetic_folder):
    """image_transport's `compressed` (PNG, lossless) colour and `compressedDepth` (16UC1 PNG
    after its 12-byte header) give the very poses of raw 16UC1 images of the same frames."""
    from kinect_slam.datasets import open_sequence
    sequence = open_sequence(small_synthetic_folder)
    frames = FrameList(list(sequence)[:8], sequence.intrinsics)
    raw = _odometry_of(executor, frames, {}, dict(depth_encoding='16UC1'))
    compressed = _odometry_of(
        executor, frames, dict(image_transport='compressed', depth_transport='compressedDepth'),
        dict(depth_encoding='16UC1', image_transport='compressed', compressed_format='png'))
    assert len(raw) == len(compressed) == len(frames)
    for a, b in zip(raw, compressed):
        assert a.header.stamp == b.header.stamp
        np.testing.assert_allclose(messages.pose_matrix(a.pose.pose),
                                   messages.pose_matrix(b.pose.pose), atol=1e-9)


def test_compressed_depth_codecs_round_trip(good_frames):
    """compressedDepth as compressed_depth_image_transport writes it: 16UC1 is exact to the
    millimetre; 32FC1's inverse-depth quantization errs by less than one step; JPEG colour is
    close, PNG exact; a message without its PNG is one clear FrameError."""
    from kinect_slam.errors import FrameError
    from kinect_slam.io.messages import compressed_depth_to_metres, compressed_to_rgb
    from kinect_slam.io import png_native
    frame = good_frames[0]
    header = Header(frame_id='cam')
    message = messages.compressed_depth_msg(header, frame.depth_m)
    depth = compressed_depth_to_metres(message, 'd')
    np.testing.assert_array_equal(depth, np.round(frame.depth_m * 1000) / np.float32(1000))
    if png_native.helper() is not None:  # what was decoded above, by the native helper
        assert png_native.decoded(np.frombuffer(bytes(message.data), np.uint8)[12:], 1) \
            is not None
    depth = compressed_depth_to_metres(
        messages.compressed_depth_msg(header, frame.depth_m, '32FC1'), 'd')
    valid = frame.depth_m > 0
    assert np.array_equal(depth > 0, valid)
    a = messages.DEPTH_QUANTIZATION * (messages.DEPTH_QUANTIZATION + 1)
    step = frame.depth_m[valid] ** 2 / a  # d(depth)/d(inverse) at one quantization step
    assert np.all(np.abs(depth[valid] - frame.depth_m[valid]) <= step * 1.01)
    message = messages.compressed_rgb_msg(header, frame.rgb, 'png')
    np.testing.assert_array_equal(compressed_to_rgb(message, 'c'), frame.rgb)
    if png_native.helper() is not None:
        assert png_native.decoded(np.frombuffer(bytes(message.data), np.uint8), 3) is not None
    jpeg = compressed_to_rgb(messages.compressed_rgb_msg(header, frame.rgb), 'c')
    assert np.abs(jpeg.astype(int) - frame.rgb).mean() < 8
    broken = messages.compressed_depth_msg(header, frame.depth_m)
    broken.data = bytes(broken.data)[:12]
    with pytest.raises(FrameError, match='d: compressedDepth message of 12 bytes'):
        compressed_depth_to_metres(broken, 'd')


def test_hostile_compressed_payloads_are_frame_errors_naming_the_topic(good_frames):
    """A BMP claiming 70000x70000 made OpenCV throw cv2.error (an internal error of the node,
    not a bad frame); a PNG header claiming 16384x16384 in a few kB is refused before a decoder
    allocates it."""
    import struct
    import zlib

    from kinect_slam.errors import FrameError
    from kinect_slam.io.messages import compressed_depth_to_metres, compressed_to_rgb
    header = Header(frame_id='cam')
    frame = good_frames[0]
    bmp = (struct.pack('<2sIHHI', b'BM', 54, 0, 0, 54)
           + struct.pack('<IiiHHIIiiII', 40, 70000, 70000, 1, 24, 0, 0, 0, 0, 0, 0))
    message = messages.compressed_rgb_msg(header, frame.rgb, 'png')
    message.data = bmp
    with pytest.raises(FrameError, match=r'^c: cannot decode the compressed image'):
        compressed_to_rgb(message, 'c')
    png = bytes(messages.compressed_rgb_msg(header, frame.rgb, 'png').data)
    ihdr = (16384).to_bytes(4, 'big') * 2 + png[24:29]
    bomb = png[:8] + png[8:12] + b'IHDR' + ihdr + zlib.crc32(b'IHDR' + ihdr).to_bytes(4, 'big') \
        + png[33:]
    message.data = bomb
    with pytest.raises(FrameError, match=r'^c: PNG header says 16384x16384, more than its'):
        compressed_to_rgb(message, 'c')
    depth = messages.compressed_depth_msg(header, frame.depth_m)
    depth.data = bytes(depth.data)[:12] + bomb
    with pytest.raises(FrameError, match=r'^d: PNG header says 16384x16384'):
        compressed_depth_to_metres(depth, 'd')


def test_player_publishes_clock_at_the_frame_stamps(executor, good_frames):
    from rosgraph_msgs.msg import Clock

    from kinect_slam.io.messages import stamp_to_sec
    frames = FrameList(good_frames, good_frames[0].intrinsics)
    ears, clocks = listener(executor, Clock, '/clock')
    _, images = listener(executor, Image, 'camera/rgb/image_color')
    player = make(RgbdPlayerNode, executor, sequence=frames, parameter_overrides=params(
        publish_clock=True, rate=0.0))
    with running(executor, ears, player):
        play(executor, player)
        assert spin_until(executor, lambda: len(clocks) >= len(frames), 5)
    np.testing.assert_allclose([stamp_to_sec(c.clock) for c in clocks],
                               [f.stamp for f in frames], atol=1e-9)


def test_tracking_diagnostics_one_status_per_frame(executor, good_frames):
    """/diagnostics: one DiagnosticStatus per frame, stamped like the frame's odometry, with
    every key of the library's TrackingResult.diagnostics(); a skipped frame is a WARN."""
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus

    from kinect_slam.slam import Slam
    topics = dict(rgb_topic='diag/rgb', depth_topic='diag/depth', info_topic='diag/info')
    odometry = make(RgbdOdometryNode, executor, parameter_overrides=params(
        reliable=True, **topics))
    ears, received = listener(executor, Odometry, 'odom')
    diag_ears, arrays = listener(executor, DiagnosticArray, '/diagnostics', 100)
    source = rclpy.create_node('diag_source', context=executor.ros_context)
    pubs = {name: source.create_publisher(Image if name != 'info_topic' else CameraInfo,
                                          topic, 10) for name, topic in topics.items()}
    with running(executor, odometry, ears, diag_ears, source):
        wait_for_match(executor, pubs.values())
        for k, frame in enumerate(good_frames + good_frames[:1]):
            header = Header(stamp=messages.sec_to_stamp(300.0 + k / 30), frame_id='cam')
            depth = frame.depth_m if k < len(good_frames) else np.zeros_like(frame.depth_m)
            pubs['info_topic'].publish(messages.camera_info_msg(header, frame.intrinsics))
            pubs['depth_topic'].publish(messages.depth_image_msg(header, depth))
            pubs['rgb_topic'].publish(messages.rgb_image_msg(header, frame.rgb))
            assert spin_until(executor, lambda: len(arrays) > k, 20), odometry.stats()
    statuses = [array.status[0] for array in arrays]
    assert all(len(array.status) == 1 for array in arrays)
    assert [a.header.stamp for a in arrays[:len(received)]] == [m.header.stamp for m in received]
    offline = Slam(odometry_config())
    # the same frames offline: the same keys per frame (stage keys such as backend_ms, a
    # keyframe's back-end, only where the stage ran), then the depth offset measured so far
    expected, offsets = [], []
    for frame in good_frames:
        expected.append(list(offline.process(frame).diagnostics()) + ['depth_offset_m'])
        offsets.append([float(value) for value in offline.odometry.lever.offset_m])
    for status, keys, offset in zip(statuses[:len(good_frames)], expected, offsets):
        values = {v.key: v.value for v in status.values}
        assert list(values) == keys, values
        assert [float(v) for v in values['depth_offset_m'].split()] == pytest.approx(
            offset, abs=6e-5)
        assert status.name == '/rgbd_odometry: tracking' and status.hardware_id == 'cam'
    assert 'backend_ms' in expected[0] and 'matching_ms' in expected[1]
    first, second = ({v.key: v.value for v in s.values} for s in statuses[:2])
    assert first['status'] == 'first' and statuses[0].level == DiagnosticStatus.OK
    assert second['status'] == 'tracked' and int(second['inliers']) > 15
    assert float(second['inlier_ratio']) == pytest.approx(
        int(second['inliers']) / int(second['matches']), rel=1e-4)
    skipped = statuses[-1]
    assert skipped.level == DiagnosticStatus.WARN
    assert skipped.message == f'skipped: {tracker.NO_VALID_DEPTH}'


def test_a_first_pair_that_waited_for_tf_does_not_start_a_live_stream(executor):
    """A camera streams on while the first pair waits for the mounting in TF (mount_wait): that
    pair, a second behind the pairs queued meanwhile, is skipped as stale and a newer one is the
    first frame. Before, it was the first keyframe and a live node lost every later frame
    (bench_node_latency: 114 of 115 lost)."""
    ros_env.require_ros_tools(tools=(), modules=('tf2_ros',))  # no TF, no wait for a mounting
    from kinect_slam.datasets.synthetic import SyntheticSequence
    frames = list(SyntheticSequence(num_frames=45, width=320, height=240))
    topics = dict(rgb_topic='stale/rgb', depth_topic='stale/depth', info_topic='stale/info')
    odometry = make(RgbdOdometryNode, executor, parameter_overrides=params(
        mount_wait=1.0, **topics))
    ears, received = listener(executor, Odometry, 'odom', 100)
    source = rclpy.create_node('stale_source', context=executor.ros_context)
    pubs = {name: source.create_publisher(Image if name != 'info_topic' else CameraInfo,
                                          topic, 10) for name, topic in topics.items()}
    with running(executor, odometry, ears, source):
        wait_for_match(executor, pubs.values())
        odometry._mount_deadline = time.monotonic() + 1.0  # the wait starts with the stream
        start = time.monotonic()
        for k, frame in enumerate(frames):  # 30 Hz in real time
            spin_until(executor, lambda: time.monotonic() >= start + k / 30, 1.0)
            header = Header(stamp=messages.sec_to_stamp(700.0 + k / 30), frame_id='cam')
            pubs['info_topic'].publish(messages.camera_info_msg(header, frame.intrinsics))
            pubs['depth_topic'].publish(messages.depth_image_msg(header, frame.depth_m))
            pubs['rgb_topic'].publish(messages.rgb_image_msg(header, frame.rgb))
        assert spin_until(executor, lambda: odometry.queue.idle() and len(received) > 3, 20)
        stats = odometry.stats()
    assert stats['skipped'] == {tracker.STALE: 1}, stats
    from kinect_slam.io.messages import stamp_to_sec
    first = stamp_to_sec(received[0].header.stamp)
    assert first >= 700.0 + 0.9, first  # a pair sent after the wait, not the one that waited

"""The package as ROS 2 users run it, with the real tools: colcon build / test of a workspace
copy, `ros2 run` / `ros2 launch` of each node, `ros2 param` / `topic echo` / `service call`
against running nodes, TF through a tf2_ros Buffer, octomap_msgs decoded with pyoctomap.

Needs a sourced ROS 2 environment (/opt/ros/jazzy, or the underlay ./run.sh test builds from
../shared/ros2 and sources); skipped without one. Every process runs in this test run's own DDS
domain (ros_env).
"""
import json
import shutil
import subprocess
import xml.etree.ElementTree as ElementTree
from pathlib import Path

import numpy as np
import pytest
import yaml

import ros_env
from ros_env import REPO, RosProcess, assert_same_trajectory, camera_poses_from_odometry, ros2

ros_env.require_rclpy()
ros_env.require_ros_tools()

import rclpy  # noqa: E402
from geometry_msgs.msg import PoseStamped  # noqa: E402
from nav_msgs.msg import Odometry  # noqa: E402
from octomap_msgs.msg import Octomap  # noqa: E402
from octomap_msgs.srv import GetOctomap  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402

from kinect_slam_ros.messages import pose_matrix  # noqa: E402
from kinect_slam_ros.rgbd_slam import LATCHED  # noqa: E402

PACKAGE = 'kinect_slam'
NODES = ('rgbd_odometry', 'rgbd_slam', 'rgbd_player')


def _workspace_files() -> list[str]:
    """What a clone of this repository holds: tracked and new (not ignored) files."""
    done = subprocess.run(['git', 'ls-files', '-co', '--exclude-standard'], cwd=REPO,
                          capture_output=True, text=True)
    if done.returncode != 0:
        pytest.skip('not a git checkout: cannot tell the package files from build output')
    return [name for name in done.stdout.splitlines() if (REPO / name).is_file()]


def _sourced(setup: Path) -> dict:
    """The environment after `. setup` on top of this one (what a user's shell has)."""
    done = subprocess.run(['bash', '-c', f'. "{setup}" && env -0'], capture_output=True,
                          check=True)
    return dict(item.split('=', 1) for item in done.stdout.decode().split('\0') if '=' in item)


@pytest.fixture(scope='module')
def workspace(tmp_path_factory):
    """(workspace, environment with its install sourced): `colcon build` of a copy of this
    repository in ws/src/kinect_slam, as a user who cloned it would run it."""
    ws = tmp_path_factory.mktemp('ws')
    source = ws / 'src' / PACKAGE
    for name in _workspace_files():
        (source / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(REPO / name, source / name)
    done = subprocess.run(['colcon', 'build'], cwd=ws, capture_output=True, text=True,
                          timeout=600)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    env = _sourced(ws / 'install' / 'setup.bash')
    env['PYTHONUNBUFFERED'] = '1'
    return ws, env


def _colcon_test(ws, env, *pytest_args, fail_on_test_failure=False):
    command = ['colcon', 'test', '--packages-select', PACKAGE, '--pytest-args', *pytest_args]
    if fail_on_test_failure:
        command.insert(2, '--return-code-on-test-failure')
    return subprocess.run(command, cwd=ws, env=env, capture_output=True, text=True,
                          timeout=900)


@pytest.mark.slow  # 40 s on two cores at load 10: the build, then part of this suite in colcon
def test_colcon_build_and_test_of_a_workspace_copy(workspace):
    """colcon test runs the package's tests against what colcon built (the native helper
    included), `colcon test-result` is clean; a failing test makes both report failure."""
    ws, env = workspace
    done = _colcon_test(ws, env, 'test/test_octree_native.py', 'test/test_config.py',
                        '-m', 'not slow')
    assert done.returncode == 0, done.stdout[-3000:]
    assert 'with test failures' not in done.stdout, done.stdout[-3000:]
    result = subprocess.run(['colcon', 'test-result', '--verbose'], cwd=ws, env=env,
                            capture_output=True, text=True)
    assert result.returncode == 0, result.stdout
    assert ', 0 errors, 0 failures' in result.stdout, result.stdout
    cases = {case.get('name'): case for case in
             ElementTree.parse(ws / 'build' / PACKAGE / 'pytest.xml').iter('testcase')}
    helper = cases['test_the_helper_is_built_and_passes_its_checks']
    assert not list(helper), 'the helper test failed or was skipped under colcon test'
    assert len(cases) > 20

    failing = ws / 'src' / PACKAGE / 'test' / 'test_deliberately_failing.py'
    failing.write_text('def test_fails():\n    assert 1 == 2\n')
    try:
        done = _colcon_test(ws, env, 'test/test_deliberately_failing.py',
                            fail_on_test_failure=True)
        result = subprocess.run(['colcon', 'test-result'], cwd=ws, env=env,
                                capture_output=True, text=True)
    finally:
        failing.unlink()
    assert done.returncode != 0 and '1 package had test failures' in done.stdout, done.stdout
    assert result.returncode != 0 and '1 failure' in result.stdout, result.stdout


def test_installed_files_and_kinect_slam_on_path(workspace):
    ws, env = workspace
    prefix = ws / 'install' / PACKAGE
    assert ros2('pkg', 'prefix', PACKAGE, env=env).stdout.strip() == str(prefix)
    executables = ros2('pkg', 'executables', PACKAGE, env=env).stdout.split()
    assert set(NODES) | {'kinect-slam'} <= set(executables), executables
    share = prefix / 'share' / PACKAGE
    for name in ('launch/rgbd_odometry.launch.py', 'launch/rgbd_slam.launch.py',
                 'launch/tum_replay.launch.py', 'config/kinect_slam.yaml',
                 'rviz/kinect_slam.rviz', 'LICENSE', 'package.xml'):
        assert (share / name).is_file(), name
    # the README's `~/save` then `kinect-slam localize` step: the CLI is on PATH
    assert shutil.which('kinect-slam', path=env['PATH']) == str(prefix / 'bin' / 'kinect-slam')
    done = subprocess.run(['kinect-slam', '--help'], env=env, capture_output=True, text=True)
    assert done.returncode == 0 and 'localize' in done.stdout, done.stderr
    for launch_file, wanted in (
            ('rgbd_odometry.launch.py', {'rgb_topic', 'depth_topic', 'info_topic',
                                         'params_file', 'namespace', 'use_sim_time'}),
            ('rgbd_slam.launch.py', {'rgb_topic', 'depth_topic', 'info_topic', 'params_file',
                                     'namespace', 'use_sim_time', 'rviz'}),
            ('tum_replay.launch.py', {'source', 'lockstep', 'rate', 'params_file', 'rviz'})):
        shown = ros2('launch', PACKAGE, launch_file, '--show-args', env=env).stdout
        declared = {line.strip().strip("'").rstrip(':').strip("'") for line in shown.splitlines()
                    if line.startswith("    '")}
        assert wanted <= declared, (launch_file, declared)


def _listed(env, command, wanted, timeout: float = 60.0) -> str:
    """The output of `ros2 COMMAND --no-daemon` once it holds every line of `wanted` (discovery
    takes its time on a busy machine: in one CI run `topic info -v /path` printed nothing for
    30 s after `topic list` had shown the topic)."""
    output = error = ''

    def complete() -> bool:
        nonlocal output, error
        done = ros2(*command, '--no-daemon', '--spin-time', '2', env=env, check=False)
        output, error = done.stdout, done.stderr[-2000:]
        return all(line in output.splitlines() for line in wanted)
    assert ros_env.wait_until(complete, timeout), (command, wanted, output, error)
    return output


def _node_up(name: str, env, process: RosProcess, timeout: float = 60.0) -> None:
    def listed() -> bool:
        done = ros2('node', 'list', '--no-daemon', '--spin-time', '2', env=env, check=False)
        return name in done.stdout.split()
    assert ros_env.wait_until(lambda: listed() or not process.running(), timeout), \
        process.text()[-3000:]
    assert process.running(), process.text()[-3000:]


@pytest.mark.slow  # 75 s on two cores at load 10 (each `ros2` command starts a Python)
def test_ros2_run_of_each_node_and_the_cli_against_them(workspace, tmp_path):
    """`ros2 run` of the three nodes; `ros2 param get/set`, `ros2 service call`,
    `ros2 topic list` against the running ones; Ctrl-C (SIGINT to the process group) stops
    them cleanly."""
    ws, env = workspace
    with RosProcess(['ros2', 'run', PACKAGE, 'rgbd_odometry'], tmp_path / 'odometry.log',
                    env) as odometry:
        _node_up('/rgbd_odometry', env, odometry)
        assert ros2('param', 'get', '/rgbd_odometry', 'features.type', env=env).stdout \
            .strip() == 'String value is: orb'
        refused = ros2('param', 'set', '/rgbd_odometry', 'features.type', 'sift', env=env,
                       check=False)
        assert 'Setting parameter failed: features.type is read at start-up' in refused.stderr, \
            refused.stderr
        reply = ros2('service', 'call', '/rgbd_odometry/reset', 'std_srvs/srv/Trigger',
                     env=env).stdout
        assert 'success=True' in reply, reply
        assert odometry.stop() == 0, odometry.text()
    assert 'stopped: 0 frames tracked' in odometry.text()
    with RosProcess(['ros2', 'run', PACKAGE, 'rgbd_slam'], tmp_path / 'slam.log',
                    env) as slam:
        _node_up('/rgbd_slam', env, slam)
        _listed(env, ('service', 'list', '-t'), ('/rgbd_slam/save [std_srvs/srv/Trigger]',
                                                 '/rgbd_slam/reset [std_srvs/srv/Trigger]',
                                                 '/rgbd_slam/get_octomap '
                                                 '[octomap_msgs/srv/GetOctomap]'))
        _assert_rviz_displays_match_the_topics(env)
        assert slam.stop() == 0, slam.text()
    player = subprocess.run(
        ['ros2', 'run', PACKAGE, 'rgbd_player', '--ros-args', '-p', 'source:=synthetic',
         '-p', 'synthetic.frames:=4', '-p', 'synthetic.width:=160', '-p',
         'synthetic.height:=120', '-p', 'rate:=0.0', '-p', 'wait_for_subscribers:=0.0'],
        env=env, capture_output=True, text=True, timeout=120)
    assert player.returncode == 0 and 'played 4 frames' in player.stderr, player.stderr


RVIZ_TYPES = {'rviz_default_plugins/Map': 'nav_msgs/msg/OccupancyGrid',
              'rviz_default_plugins/PointCloud2': 'sensor_msgs/msg/PointCloud2',
              'octomap_rviz_plugins/OccupancyGrid': 'octomap_msgs/msg/Octomap',
              'rviz_default_plugins/Path': 'nav_msgs/msg/Path',
              'rviz_default_plugins/Pose': 'geometry_msgs/msg/PoseStamped',
              'rviz_default_plugins/Odometry': 'nav_msgs/msg/Odometry'}


def _assert_rviz_displays_match_the_topics(env) -> None:
    """RViz is not available here: the configuration's structure is checked instead. Every
    topic display names a topic the running rgbd_slam publishes, of the display's type, with
    its durability; the map, path, pose, cloud, grid, octomap and TF displays are there."""
    config = yaml.safe_load((REPO / 'rviz' / 'kinect_slam.rviz').read_text())
    manager = config['Visualization Manager']
    assert manager['Global Options']['Fixed Frame'] == 'map'
    displays = manager['Displays']
    classes = {display['Class'] for display in displays}
    assert {'rviz_default_plugins/Grid', 'rviz_default_plugins/TF'} | set(RVIZ_TYPES) <= classes
    shown = [display for display in displays if 'Topic' in display]
    _listed(env, ('topic', 'list', '-t'), [f'{display["Topic"]["Value"]} '
                                           f'[{RVIZ_TYPES[display["Class"]]}]'
                                           for display in shown])
    for display in shown:
        topic = display['Topic']['Value']
        info = _listed(env, ('topic', 'info', '-v', topic), ['Publisher count: 1'])
        durability = 'TRANSIENT_LOCAL' if 'TRANSIENT_LOCAL' in info else 'VOLATILE'
        assert display['Topic']['Durability Policy'].upper().replace(' ', '_') == durability, \
            (topic, info)


@pytest.mark.slow  # 45 s on two cores at load 10
def test_ros2_launch_with_namespace_params_file_and_topics(workspace, tmp_path):
    """rgbd_odometry.launch.py and rgbd_slam.launch.py: the namespace, a params file in the
    `node: ros__parameters:` form (matched in any namespace) and the camera topic arguments."""
    ws, env = workspace
    params = tmp_path / 'params.yaml'
    params.write_text('/**/rgbd_odometry:\n  ros__parameters:\n    features:\n'
                      '      max_features: 777\n'
                      '/**/rgbd_slam:\n  ros__parameters:\n    octree:\n      resolution: 0.1\n')
    for node, launch_file in (('rgbd_odometry', 'rgbd_odometry.launch.py'),
                              ('rgbd_slam', 'rgbd_slam.launch.py')):
        name = f'/robot1/{node}'
        with RosProcess(['ros2', 'launch', PACKAGE, launch_file, 'namespace:=robot1',
                         f'params_file:={params}', 'rgb_topic:=cam/colour',
                         'depth_topic:=cam/depth'], tmp_path / f'{node}.log', env) as launch:
            _node_up(name, env, launch)
            key, value = (('features.max_features', 'Integer value is: 777')
                          if node == 'rgbd_odometry' else
                          ('octree.resolution', 'Double value is: 0.1'))
            assert ros2('param', 'get', name, key, env=env).stdout.strip() == value
            _listed(env, ('node', 'info', name), ('    /robot1/cam/colour: sensor_msgs/msg/Image',
                                                  '    /robot1/cam/depth: sensor_msgs/msg/Image'))
            assert launch.stop() == 0, launch.text()[-3000:]
        assert 'stopped: 0 frames tracked' in launch.text(), launch.text()[-3000:]


def _flat(values: dict, prefix: str = '') -> dict:
    flat = {}
    for key, value in values.items():
        if isinstance(value, dict):
            flat.update(_flat(value, f'{prefix}{key}.'))
        else:
            flat[f'{prefix}{key}'] = value
    return flat


def _decoded_octomap(msg, folder: Path) -> np.ndarray:
    """Occupied voxel centres of an octomap_msgs/Octomap (binary), decoded by OctoMap itself:
    the message's data is OcTree::writeBinaryData's stream, a .bt file's body. A .bt header
    also holds the node count, which OctoMap checks: the root plus one per non-zero 2-bit
    child code (each node's record is 8 such codes: unknown, occupied, free, inner)."""
    from kinect_slam.mapping.octree import OctreeMap
    assert msg.binary and msg.id == 'OcTree'
    if not len(msg.data):
        return np.zeros((0, 3))  # the map before its first keyframe
    data = np.asarray(msg.data, dtype=np.int8).view(np.uint8)
    nodes = 1 + np.count_nonzero(np.stack([(data >> (2 * k)) & 3 for k in range(4)]))
    path = folder / 'message.bt'
    path.write_bytes(f'# Octomap OcTree binary file\nid {msg.id}\nsize {nodes}\n'
                     f'res {msg.resolution}\ndata\n'.encode() + data.tobytes())
    return OctreeMap.load(path).occupied_centers()


def _as_set(centers: np.ndarray) -> set:
    return set(map(tuple, np.round(np.asarray(centers, dtype=float), 4)))


@pytest.mark.slow  # 140 s on two cores at load 10 (the bz2 bag is read twice: CLI and player)
def test_tum_replay_launch_equals_the_cli_tf_octomap_params(workspace, teddy_bag, tmp_path):
    """`ros2 launch kinect_slam tum_replay.launch.py source:=<teddy bag> lockstep:=true`:
    its odometry equals `kinect-slam run` on the bag within 1 mm; a tf2 Buffer's map ->
    base_link equals the pose topic at every frame; `ros2 topic echo` shows the diagnostics;
    the latched octomap_binary and ~/get_octomap decode to map.bt's occupied voxels after
    ~/save; `ros2 param dump` round-trips through --params-file and matches the package's
    config/kinect_slam.yaml."""
    from tf2_ros import Buffer, TransformListener

    from kinect_slam.io.messages import stamp_to_sec
    from kinect_slam.io.trajectory import read_tum_trajectory
    from kinect_slam.mapping.octree import OctreeMap
    ws, env = workspace
    cli = subprocess.run(['kinect-slam', 'run', str(teddy_bag), '--out', str(tmp_path / 'cli')],
                         env=env, capture_output=True, text=True, timeout=600)
    assert cli.returncode == 0, cli.stderr[-3000:]
    expected = read_tum_trajectory(tmp_path / 'cli' / 'trajectory.tum')

    context = rclpy.context.Context()
    rclpy.init(context=context)
    listener = rclpy.create_node('replay_listener', context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(listener)
    odometry, poses, octomaps = [], [], []
    listener.create_subscription(Odometry, 'odom', odometry.append, 100)
    listener.create_subscription(PoseStamped, 'pose', poses.append, 100)
    listener.create_subscription(Octomap, 'octomap_binary', octomaps.append, LATCHED)
    tf_buffer = Buffer()
    TransformListener(tf_buffer, listener)
    echo = RosProcess(['ros2', 'topic', 'echo', '--once', '/diagnostics',
                       'diagnostic_msgs/msg/DiagnosticArray'], tmp_path / 'echo.log', env)
    launch = RosProcess(['ros2', 'launch', PACKAGE, 'tum_replay.launch.py',
                         f'source:={teddy_bag}', 'lockstep:=true', 'exit_when_done:=false',
                         'save_on_shutdown:=true',
                         'delay:=3.0'],  # this listener discovers rgbd_slam's topics meanwhile
                        tmp_path / 'launch.log', env)
    map_dir = tmp_path / 'kinect_slam_map'  # the params file's relative map_dir, in the cwd
    try:
        assert ros_env.spin_until(executor, lambda: 'played 40 frames' in launch.text()
                                  or not launch.running(), 300), launch.text()[-3000:]
        assert ros_env.spin_until(executor, lambda: len(odometry) >= len(expected)
                                  and len(poses) >= len(expected), 20), (
            f'{len(odometry)} odometry and {len(poses)} poses of {len(expected)} frames '
            f'received\n' + launch.text()[-3000:])
        assert 'lockstep timeouts' not in launch.text()
        dump = ros2('param', 'dump', '/rgbd_slam', env=env).stdout
        saved = ros2('service', 'call', '/rgbd_slam/save', 'std_srvs/srv/Trigger', env=env,
                     timeout=120).stdout
        assert 'success=True' in saved, saved
        client = listener.create_client(GetOctomap, 'rgbd_slam/get_octomap')
        assert client.wait_for_service(timeout_sec=10)
        future = client.call_async(GetOctomap.Request())
        assert ros_env.spin_until(executor, future.done, 30)
        served = future.result().map
        # the latched topic follows within octomap_period once the map changed
        assert (map_dir / 'map.bt').is_file(), launch.text()[-3000:]
        saved_voxels = _as_set(OctreeMap.load(map_dir / 'map.bt').occupied_centers())
        assert ros_env.spin_until(executor, lambda: octomaps and _as_set(
            _decoded_octomap(octomaps[-1], tmp_path)) == saved_voxels, 15), len(octomaps)
        transforms = [tf_buffer.lookup_transform('map', 'base_link', pose.header.stamp)
                      for pose in poses]
        assert echo.wait(30) == 0, echo.text()
        assert json.loads((map_dir / 'metrics.json').read_text())['finished'] is False
        # Ctrl-C: save_on_shutdown (two saves and the final optimization)
        assert launch.stop(timeout=90) == 0, launch.text()[-3000:]
    finally:
        for process in (echo, launch):
            if process.running():
                process.stop()
        executor.shutdown()
        listener.destroy_node()
        rclpy.shutdown(context=context)

    stamps, cameras = camera_poses_from_odometry(odometry)
    assert_same_trajectory(stamps, cameras, expected)
    assert np.linalg.norm(expected.poses[-1][:3, 3]) > 0.1  # the camera did move
    for pose, transform in zip(poses, transforms):
        t, q = transform.transform.translation, transform.transform.rotation
        assert transform.header.stamp == pose.header.stamp
        np.testing.assert_allclose([t.x, t.y, t.z, q.x, q.y, q.z, q.w],
                                   [pose.pose.position.x, pose.pose.position.y,
                                    pose.pose.position.z, pose.pose.orientation.x,
                                    pose.pose.orientation.y, pose.pose.orientation.z,
                                    pose.pose.orientation.w], atol=1e-9)
    assert len({stamp_to_sec(pose.header.stamp) for pose in poses}) == len(expected)
    assert np.linalg.norm(pose_matrix(poses[-1].pose)[:3, 3]) > 0.1

    diagnostics = yaml.safe_load(echo.text().split('---')[0])
    status = diagnostics['status'][0]
    values = {item['key']: item['value'] for item in status['values']}
    assert status['name'] == '/rgbd_slam: tracking' and values['status'] == 'first'
    assert {'matches', 'inliers', 'inlier_ratio', 'gicp_fitness'} <= set(values)

    assert len(served.data) > 1000
    assert _as_set(_decoded_octomap(served, tmp_path)) == saved_voxels
    assert len(saved_voxels) > 100

    # on shutdown the node saved the map after the final optimization, as the CLI ends: the
    # same keyframes, where they are after it
    assert 'after the final optimization' in launch.text(), launch.text()[-3000:]
    assert json.loads((map_dir / 'metrics.json').read_text())['finished'] is True
    final = read_tum_trajectory(map_dir / 'keyframes.tum')
    cli_keyframes = read_tum_trajectory(tmp_path / 'cli' / 'keyframes.tum')
    np.testing.assert_allclose(final.stamps, cli_keyframes.stamps)
    np.testing.assert_allclose(final.positions, cli_keyframes.positions, atol=0.005)

    _assert_params_round_trip(dump, env, tmp_path)


def _assert_params_round_trip(dump: str, env, tmp_path: Path) -> None:
    """The dump holds config/kinect_slam.yaml's values (tum_replay sets reliable,
    use_sim_time, save_on_shutdown and mount_from_tf itself); a node started with the dump as
    --params-file dumps the same."""
    dumped = yaml.safe_load(dump)['/rgbd_slam']['ros__parameters']
    package = yaml.safe_load((REPO / 'config' / 'kinect_slam.yaml').read_text())
    for key, value in _flat(package['/**/rgbd_slam']['ros__parameters']).items():
        if key not in ('reliable', 'use_sim_time', 'save_on_shutdown', 'mount_from_tf'):
            assert _flat(dumped)[key] == value, key
    assert _flat(dumped)['data.depth_scale'] is None  # dumped as null, read back as unset
    path = tmp_path / 'dump.yaml'
    path.write_text(dump)
    with RosProcess(['ros2', 'run', PACKAGE, 'rgbd_slam', '--ros-args', '--params-file',
                     str(path)], tmp_path / 'again.log', env) as again:
        _node_up('/rgbd_slam', env, again)
        second = ros2('param', 'dump', '/rgbd_slam', env=env).stdout
        assert again.stop() == 0, again.text()[-3000:]
    assert yaml.safe_load(second) == yaml.safe_load(dump)


@pytest.fixture(scope='module', autouse=True)
def _no_daemon_left(workspace):
    """`ros2 param` and `ros2 service` start a ros2 daemon for this domain: stop it after."""
    yield
    ros2('daemon', 'stop', env=workspace[1], check=False)


# ---- TF as robots need it (in one process: nodes, a static mount, a wheel odometry) --------

@pytest.fixture(scope='module')
def executor():
    with ros_env.own_context() as executor:
        yield executor


def _play(executor, player, received, count: int, *nodes) -> None:
    """Spin the player (lockstep) and the nodes until `count` messages arrived."""
    with ros_env.running(executor, *nodes, player):
        assert ros_env.spin_until(executor, player.done.done, 120)
        assert ros_env.spin_until(executor, lambda: len(received) >= count, 10)
        ros_env.spin_until(executor, lambda: False, 0.3)  # the last /tf messages

@pytest.fixture(scope='module')
def synthetic_frames(small_synthetic_folder):
    """The 20-frame synthetic sequence and what rgbd_odometry's library makes of it offline."""
    from kinect_slam.datasets import open_sequence
    from kinect_slam.pipeline import run
    from conftest import SMALL_INTRINSICS
    from kinect_slam.types import Intrinsics
    sequence = open_sequence(small_synthetic_folder, intrinsics=Intrinsics.parse(SMALL_INTRINSICS))
    frames = ros_env.FrameList(list(sequence), sequence.intrinsics)
    return frames, run(frames, ros_env.odometry_config(), evaluate=False).slam.online_trajectory()


# a camera 0.4 m up and 0.1 m ahead on the base, pitched 15 degrees down: x y z qx qy qz qw
MOUNT = (0.1, -0.05, 0.4, -0.560985526796931, 0.560985526796931, -0.4304593345768794,
         0.4304593345768794)


def _static_mount(node, child: str):
    from geometry_msgs.msg import TransformStamped
    from tf2_ros import StaticTransformBroadcaster
    broadcaster = StaticTransformBroadcaster(node)
    transform = TransformStamped(child_frame_id=child)
    transform.header.frame_id = 'base_link'
    transform.header.stamp = node.get_clock().now().to_msg()
    t, r = transform.transform.translation, transform.transform.rotation
    t.x, t.y, t.z, r.x, r.y, r.z, r.w = MOUNT
    broadcaster.sendTransform(transform)
    return broadcaster


def test_camera_mounting_from_tf_rather_than_the_parameter(executor, synthetic_frames):
    """A static base_link -> camera transform (what robot_state_publisher or
    static_transform_publisher give) is the mounting; the base_to_camera parameter is not."""
    from kinect_slam.io.messages import stamp_to_sec
    from kinect_slam_ros.frames import FrameTree, pose_from_xyz_quat
    from kinect_slam_ros.rgbd_odometry import RgbdOdometryNode
    from kinect_slam_ros.rgbd_player import RgbdPlayerNode
    from rclpy.parameter import Parameter
    frames, expected = synthetic_frames
    source = rclpy.create_node('mount_publisher', context=executor.ros_context)
    mount = _static_mount(source, 'openni_rgb_optical_frame')
    odometry = RgbdOdometryNode(context=executor.ros_context)
    received = []
    source.create_subscription(Odometry, 'odom', received.append, 100)
    player = RgbdPlayerNode(context=executor.ros_context, sequence=frames, parameter_overrides=[
        Parameter('lockstep', value=True), Parameter('rate', value=0.0)])
    _play(executor, player, received, len(expected), source, odometry)
    del mount
    assert odometry.mount_source == 'tf'
    tree = FrameTree(pose_from_xyz_quat(MOUNT), child_is_base=True)
    stamps = np.array([stamp_to_sec(m.header.stamp) for m in received])
    cameras = np.array([tree.camera_pose(pose_matrix(m.pose.pose)) for m in received])
    assert_same_trajectory(stamps, cameras, expected)
    # read with the parameter's (default) mounting the same messages are another trajectory
    _, default = camera_poses_from_odometry(received)
    assert np.abs(default[-1][:3, 3] - expected.poses[-1][:3, 3]).max() > 0.01


def test_wheel_odometry_owns_odom_to_base_slam_publishes_map_to_odom(executor,
                                                                       synthetic_frames):
    """odom_from_tf: a wheel odometry broadcasts odom -> base_link (here: the true motion seen
    from another odom origin D); rgbd_slam publishes only map -> odom = T_map_base T_odom_base^-1
    at each frame's stamp (so D^-1), and a tf2 Buffer's map -> base_link equals its pose. The
    true motion is what rgbd_slam's library makes of the frames offline (full SLAM, whose
    tracking differs from rgbd_odometry's by GICP's lever: 1.1 mm on these frames)."""
    from sensor_msgs.msg import CameraInfo, Image
    from std_msgs.msg import Header
    from tf2_msgs.msg import TFMessage
    from tf2_ros import Buffer, TransformBroadcaster, TransformListener

    from kinect_slam.geometry import exp_so3, invert, make_pose, quat_to_rotation
    from kinect_slam_ros import messages
    from kinect_slam_ros.frames import OPTICAL_MOUNT, FrameTree, pose_from_xyz_quat
    from kinect_slam_ros.rgbd_slam import RgbdSlamNode
    from rclpy.parameter import Parameter
    from kinect_slam.config import Config
    from kinect_slam.pipeline import run
    frames, _ = synthetic_frames
    expected = run(frames, Config(), evaluate=False).slam.online_trajectory()
    tree = FrameTree(pose_from_xyz_quat(OPTICAL_MOUNT), child_is_base=True)
    D = make_pose(exp_so3([0.0, 0.0, 0.7]), [2.0, -1.0, 0.0])  # wheel odom origin in map
    slam = RgbdSlamNode(context=executor.ros_context, parameter_overrides=[
        Parameter('odom_from_tf', value=True), Parameter('reliable', value=True),
        Parameter('mount_wait', value=0.0)])
    wheel = rclpy.create_node('wheel_odometry', context=executor.ros_context)
    broadcaster = TransformBroadcaster(wheel)
    buffer = Buffer()
    TransformListener(buffer, wheel)
    tf_messages, poses = [], []
    wheel.create_subscription(TFMessage, '/tf', tf_messages.append, 1000)
    wheel.create_subscription(PoseStamped, 'pose', poses.append, 100)
    pubs = {name: wheel.create_publisher(kind, topic, 10) for name, kind, topic in (
        ('info', CameraInfo, 'camera/rgb/camera_info'), ('depth', Image, 'camera/depth/image'),
        ('rgb', Image, 'camera/rgb/image_color'))}
    with ros_env.running(executor, slam, wheel):
        ros_env.wait_for_match(executor, pubs.values())
        for k, (frame, T_world_cam) in enumerate(zip(frames, expected.poses)):
            header = Header(stamp=messages.sec_to_stamp(frame.stamp), frame_id='camera')
            T_odom_base = D @ tree.child_pose(T_world_cam)
            broadcaster.sendTransform(messages.transform_stamped(
                Header(stamp=header.stamp, frame_id='odom'), 'base_link', T_odom_base))
            pubs['info'].publish(messages.camera_info_msg(header, frame.intrinsics))
            pubs['depth'].publish(messages.depth_image_msg(header, frame.depth_m))
            pubs['rgb'].publish(messages.rgb_image_msg(header, frame.rgb))
            assert ros_env.spin_until(executor, lambda: len(poses) > k, 20), slam.stats()
        ros_env.spin_until(executor, lambda: False, 0.5)  # the last /tf messages
        lookups = [buffer.lookup_transform('map', 'base_link', pose.header.stamp)
                   for pose in poses]
    assert slam.odom_tf_misses == 0
    edges = [(t.header.frame_id, t.child_frame_id, t) for message in tf_messages
             for t in message.transforms]
    map_odom = [t for parent, child, t in edges if (parent, child) == ('map', 'odom')]
    odom_base = [t for parent, child, t in edges if (parent, child) == ('odom', 'base_link')]
    assert len(map_odom) == len(frames) and len(odom_base) == len(frames)  # ours, not the node's
    for transform in map_odom:
        t, q = transform.transform.translation, transform.transform.rotation
        T_map_odom = make_pose(quat_to_rotation([q.x, q.y, q.z, q.w]), [t.x, t.y, t.z])
        np.testing.assert_allclose(T_map_odom, invert(D), atol=1e-3)
    for pose, lookup in zip(poses, lookups):
        t = lookup.transform.translation
        np.testing.assert_allclose([t.x, t.y, t.z], [pose.pose.position.x, pose.pose.position.y,
                                                     pose.pose.position.z], atol=1e-6)


def test_tf_switches(executor, synthetic_frames):
    """publish_map_tf:=false and publish_odom_tf:=false: rgbd_slam broadcasts nothing, while
    odometry and pose still go out; publish_odom_tf alone leaves map -> odom."""
    from tf2_msgs.msg import TFMessage

    from kinect_slam_ros.rgbd_player import RgbdPlayerNode
    from kinect_slam_ros.rgbd_slam import RgbdSlamNode
    from rclpy.parameter import Parameter
    frames, _ = synthetic_frames
    few = ros_env.FrameList(frames.frames[:4], frames.intrinsics)
    for switches, wanted in (({'publish_map_tf': False, 'publish_odom_tf': False}, set()),
                             ({'publish_odom_tf': False}, {('map', 'odom')})):
        slam = RgbdSlamNode(context=executor.ros_context, parameter_overrides=[
            Parameter(name, value=value) for name, value in switches.items()]
            + [Parameter('mount_wait', value=0.0)])
        ears = rclpy.create_node('tf_ears', context=executor.ros_context)
        tf_messages, received = [], []
        ears.create_subscription(TFMessage, '/tf', tf_messages.append, 100)
        ears.create_subscription(Odometry, 'odom', received.append, 100)
        player = RgbdPlayerNode(context=executor.ros_context, sequence=few, parameter_overrides=[
            Parameter('lockstep', value=True), Parameter('rate', value=0.0)])
        _play(executor, player, received, len(few), slam, ears)
        edges = {(t.header.frame_id, t.child_frame_id) for message in tf_messages
                 for t in message.transforms}
        assert edges == wanted, switches

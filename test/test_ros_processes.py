"""The nodes as separate processes, installed the way colcon's ament_python build installs them
and found the way `ros2 run` finds them (ament index -> <prefix>/lib/kinect_slam/<executable>).
"""
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import ros_env
from ros_env import REPO, assert_same_trajectory, camera_poses_from_odometry, spin_until

ros_env.require_rclpy()
pytest.importorskip('ament_index_python', reason='ament_index_python not installed')

import rclpy  # noqa: E402
from nav_msgs.msg import Odometry  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402

PACKAGE = 'kinect_slam'


@pytest.fixture(scope='module')
def colcon_prefix(tmp_path_factory):
    """`colcon build` of an ament_python package runs this setup.py command line."""
    work = tmp_path_factory.mktemp('colcon')
    prefix, egg_base = work / 'install', work / 'egg'
    egg_base.mkdir()
    command = [sys.executable, 'setup.py', '-q', 'egg_info', '--egg-base', str(egg_base),
               'build', '--build-base', str(work / 'build'),
               'install', '--prefix', str(prefix), '--single-version-externally-managed',
               '--record', str(work / 'install.log')]
    done = subprocess.run(command, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    return prefix


@pytest.fixture(scope='module')
def ros2_run(colcon_prefix):
    """(executable path resolver, environment) as `ros2 run` would see them after sourcing the
    workspace: AMENT_PREFIX_PATH and PYTHONPATH point into the prefix."""
    from ament_index_python.packages import get_package_prefix, get_package_share_directory
    site = colcon_prefix / 'lib' / f'python{sys.version_info.major}.{sys.version_info.minor}' \
        / 'site-packages'
    env = dict(os.environ, AMENT_PREFIX_PATH=str(colcon_prefix), PYTHONPATH=str(site),
               PYTHONUNBUFFERED='1')
    saved = os.environ.get('AMENT_PREFIX_PATH')
    os.environ['AMENT_PREFIX_PATH'] = str(colcon_prefix)
    try:
        prefix = get_package_prefix(PACKAGE)
        share = get_package_share_directory(PACKAGE)
    finally:
        if saved is None:
            os.environ.pop('AMENT_PREFIX_PATH')
        else:
            os.environ['AMENT_PREFIX_PATH'] = saved
    assert os.path.samefile(prefix, colcon_prefix)
    assert os.path.isfile(os.path.join(share, 'package.xml'))

    def executable(name: str) -> str:
        path = os.path.join(prefix, 'lib', PACKAGE, name)
        assert os.access(path, os.X_OK), f'{path} is not an executable'
        return path

    return executable, env


def test_the_colcon_install_ships_the_native_octree_helper(ros2_run, colcon_prefix):
    """The build step compiles kinect_slam/mapping/_octree_native.cpp into the installed package,
    and the installed library loads and passes its checks there."""
    _, env = ros2_run
    code = ('from kinect_slam.mapping import octree_native; '
            'print(octree_native.library_path()); assert octree_native.helper() is not None')
    done = subprocess.run([sys.executable, '-c', code], env=env, cwd=colcon_prefix,
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert Path(done.stdout.strip()).is_relative_to(colcon_prefix)


def test_console_scripts_end_to_end(ros2_run, small_synthetic_folder, tmp_path):
    """rgbd_player (lockstep) and rgbd_odometry as two processes; this process listens."""
    from kinect_slam.datasets import open_sequence
    from kinect_slam.pipeline import run
    executable, env = ros2_run
    node_log, player_log = tmp_path / 'node.log', tmp_path / 'player.log'
    with open(node_log, 'w') as node_out:
        # reliable: between processes best-effort images may be lost, and lockstep then waits
        node = subprocess.Popen([executable('rgbd_odometry'), '--ros-args', '-p',
                                 'reliable:=true'],
                                env=env, stdout=node_out, stderr=subprocess.STDOUT)
    context = rclpy.context.Context()
    rclpy.init(context=context)
    try:
        listener = rclpy.create_node('process_listener', context=context)
        received = []
        subscription = listener.create_subscription(Odometry, 'odom', received.append, 10)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(listener)
        # the node process is up and matched with this listener before frames flow
        assert spin_until(executor, lambda: subscription.get_publisher_count() > 0
                          or node.poll() is not None, 60), 'rgbd_odometry never came up'
        assert node.poll() is None, node_log.read_text()
        with open(player_log, 'w') as player_out:
            player = subprocess.Popen(
                [executable('rgbd_player'), '--ros-args', '-p',
                 f'source:={small_synthetic_folder}', '-p', 'lockstep:=true', '-p', 'rate:=0.0',
                 '-p', 'wait_for_subscribers:=60.0'],
                env=env, stdout=player_out, stderr=subprocess.STDOUT)
        try:
            expected = run(open_sequence(small_synthetic_folder), ros_env.odometry_config(),
                           evaluate=False).slam.online_trajectory()
            assert spin_until(executor, lambda: player.poll() is not None, 90), \
                player_log.read_text()
            assert spin_until(executor, lambda: len(received) >= len(expected), 10)
        finally:
            for process in (player, node):
                if process.poll() is None:
                    process.send_signal(signal.SIGINT)
            node_rc, player_rc = node.wait(15), player.wait(15)
        executor.shutdown()
        listener.destroy_node()
    finally:
        rclpy.shutdown(context=context)
    assert player_rc == 0, player_log.read_text()
    assert node_rc == 0, node_log.read_text()  # Ctrl-C: a clean stop
    assert f'played {len(expected)} frames' in player_log.read_text()
    assert f'stopped: {len(expected)} frames tracked, 0 dropped' in node_log.read_text()
    stamps, poses = camera_poses_from_odometry(received)
    assert_same_trajectory(stamps, poses, expected)


def _one_line_error(command, env):
    start = time.monotonic()
    done = subprocess.run(command, env=env, capture_output=True, text=True, timeout=60)
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    return done.returncode, lines, time.monotonic() - start


def test_invalid_parameter_is_one_line_and_exit_1(ros2_run):
    executable, env = ros2_run
    rc, lines, _ = _one_line_error(
        [executable('rgbd_slam'), '--ros-args', '-p', 'gicp.max_iterations:=many'], env)
    assert rc == 1
    assert lines == ["rgbd_slam: error: gicp.max_iterations must be an integer, got 'many'"]
    rc, lines, _ = _one_line_error(
        [executable('rgbd_odometry'), '--ros-args', '-p', 'rgb_topic:=bad topic'], env)
    errors = [line for line in lines if not line.startswith('[INFO]')]  # start-up log lines
    assert rc == 1 and len(errors) == 1, lines
    assert errors[0].startswith("rgbd_odometry: error: parameter rgb_topic: 'bad topic': "), \
        errors
    # the player's was rclpy's three lines (the name, a caret under it), not naming the parameter
    rc, lines, _ = _one_line_error([executable('rgbd_player'), '--ros-args', '-p',
                                    'source:=synthetic', '-p', 'rgb_topic:=bad topic'], env)
    errors = [line for line in lines if not line.startswith('[INFO]')]
    assert rc == 1 and len(errors) == 1, lines
    assert errors[0].startswith("rgbd_player: error: parameter rgb_topic: 'bad topic': Invalid "
                                "topic name"), errors


@pytest.mark.parametrize('node', ['rgbd_slam', 'rgbd_player'])
def test_ctrl_c_during_start_up_ends_the_node_quietly(ros2_run, node):
    """A ROS user's walk-through: Ctrl-C to `ros2 launch` in a node's first two seconds (its
    imports) printed a 25-line KeyboardInterrupt traceback and `exit code -2`."""
    executable, env = ros2_run
    process = subprocess.Popen([executable(node)], env=env, stdout=subprocess.DEVNULL,
                               stderr=subprocess.PIPE, text=True, start_new_session=True)
    time.sleep(0.6)  # the interpreter is up, the imports (about 2 s here) are not done
    os.killpg(process.pid, signal.SIGINT)  # as a terminal's Ctrl-C: the process group
    _, err = process.communicate(timeout=60)
    assert process.returncode == 0 and 'Traceback' not in err, (process.returncode, err)


RUN_NODE_INTERRUPTED = """
import os, signal, sys, time
from kinect_slam_ros.runner import run_node

def factory():  # a Ctrl-C while the node is built, in a native module's initialisation
    if sys.argv[1] == 'interrupted':
        try:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(5)  # run_node's handler raises KeyboardInterrupt here
        except KeyboardInterrupt:
            pass
    raise ImportError('initialization failed')  # what pybind11 makes of it

print('exit', run_node('node', factory))
"""


def test_a_ctrl_c_that_a_native_import_turned_into_import_error_stops_the_node(tmp_path):
    """Under load, the Ctrl-C test above found GTSAM's `ImportError: initialization failed`
    from Slam() inside run_node (pybind11 reports a KeyboardInterrupt in a module's
    initialisation so): taken for the Ctrl-C it was; an ImportError without one is raised."""
    env = dict(os.environ, PYTHONPATH=str(REPO))
    for case, code, out in (('interrupted', 0, 'exit 0'), ('broken', 1, '')):
        done = subprocess.run([sys.executable, '-c', RUN_NODE_INTERRUPTED, case], env=env,
                              capture_output=True, text=True, timeout=60)
        assert (done.returncode, done.stdout.strip()) == (code, out), done.stderr
        assert ('ImportError: initialization failed' in done.stderr) is (case == 'broken')


def test_python_dash_m_without_ros2_run(tmp_path):
    """`python -m kinect_slam_ros.<node>` from a plain checkout (pip installs: no lib/ on PATH)."""
    env = dict(os.environ, PYTHONPATH=str(REPO))
    rc, lines, _ = _one_line_error(
        [sys.executable, '-m', 'kinect_slam_ros.rgbd_player', '--ros-args', '-p',
         f'source:={tmp_path / "missing"}'], env)
    assert rc == 1 and len(lines) == 1 and lines[0].startswith('rgbd_player: error: ')
    assert 'no such file' in lines[0]
    rc, lines, _ = _one_line_error([sys.executable, '-m', 'kinect_slam_ros'], env)
    assert rc == 2 and 'rgbd_odometry' in lines[0]


def test_best_effort_vga_images_cross_processes(ros2_run, tmp_path):
    """rgbd_player -> rgbd_odometry, 640x480 colour + float depth (2.1 MB a frame) with the
    node's default best-effort QoS, at 8 frames/s (the node has time for each): through the
    nodes' shared-memory profile (transport.py) every frame arrives and is tracked. (With
    FASTDDS_BUILTIN_TRANSPORTS=DEFAULT, Fast DDS's own defaults, 11 of the 24 arrived here:
    UDP fragments lost.)"""
    executable, env = ros2_run
    frames = 24
    node_log, player_log = tmp_path / 'node.log', tmp_path / 'player.log'
    with open(node_log, 'w') as node_out:
        node = subprocess.Popen([executable('rgbd_odometry')], env=env, stdout=node_out,
                                stderr=subprocess.STDOUT)
    try:
        with open(player_log, 'w') as player_out:
            player = subprocess.run(
                [executable('rgbd_player'), '--ros-args', '-p', 'source:=synthetic',
                 '-p', f'synthetic.frames:={frames}', '-p', 'rate:=0.27',
                 '-p', 'wait_for_subscribers:=60.0', '-p', 'delay:=1.0'],
                env=env, stdout=player_out, stderr=subprocess.STDOUT, timeout=120)
        assert player.returncode == 0, player_log.read_text()
        time.sleep(2.0)  # the last frame's tracking
    finally:
        node.send_signal(signal.SIGINT)
        node_rc = node.wait(15)
    assert node_rc == 0, node_log.read_text()
    assert f'played {frames} frames' in player_log.read_text()
    assert f'stopped: {frames} frames tracked, 0 dropped' in node_log.read_text(), \
        node_log.read_text()[-2000:]


def test_sigterm_saves_the_map_with_save_on_shutdown(ros2_run, small_synthetic_folder, tmp_path):
    """What `docker stop` or systemd does to a robot's node: SIGTERM to rgbd_slam with
    save_on_shutdown after a lockstep replay. It exits 0 with the map saved twice, the second
    time after the final optimization."""
    import json
    executable, env = ros2_run
    map_dir, node_log, player_log = tmp_path / 'map', tmp_path / 'node.log', tmp_path / 'p.log'
    with open(node_log, 'w') as node_out:
        node = subprocess.Popen([executable('rgbd_slam'), '--ros-args', '-p', 'reliable:=true',
                                 '-p', 'save_on_shutdown:=true', '-p', f'map_dir:={map_dir}'],
                                env=env, stdout=node_out, stderr=subprocess.STDOUT)
    try:
        with open(player_log, 'w') as player_out:
            player = subprocess.run(
                [executable('rgbd_player'), '--ros-args', '-p',
                 f'source:={small_synthetic_folder}', '-p', 'lockstep:=true', '-p', 'rate:=0.0',
                 '-p', 'wait_for_subscribers:=60.0'],
                env=env, stdout=player_out, stderr=subprocess.STDOUT, timeout=120)
        assert player.returncode == 0, player_log.read_text()
    finally:
        node.send_signal(signal.SIGTERM)
        node_rc = node.wait(60)
    log = node_log.read_text()
    assert node_rc == 0, log[-3000:]
    assert 'played 20 frames' in player_log.read_text()
    assert 'stopped: 20 frames tracked' in log, log[-3000:]
    assert 0 <= log.find(f'map saved to {map_dir}; the final optimization runs') \
        < log.find(f'map saved to {map_dir} after the final optimization'), log[-3000:]
    metrics = json.loads((map_dir / 'metrics.json').read_text())
    assert metrics['finished'] is True and metrics['frames'] == 20
    assert not (map_dir / 'INCOMPLETE').exists()
    assert (map_dir / 'map' / 'map.json').is_file() and (map_dir / 'map.bt').is_file()

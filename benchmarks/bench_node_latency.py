"""rgbd_odometry as a camera feeds it: TUM fr3/teddy (147 frames) published at 30 Hz in real time
from this process into the node running in another one; prints drops, latency and rates.

    .venv/bin/python benchmarks/bench_node_latency.py [--frames N] [--rate HZ] [--reliable]
        [--warm-up S] [--param NAME:=VALUE ...]

The frames are decoded beforehand and published with sensor-data QoS (best effort, as camera
drivers do), stamped with the wall clock when they are sent, so the latency is the time from an
image's stamp to the arrival of its odometry here (both on this machine's clock: DDS delivery
both ways plus the node's queueing and tracking). The node's processing time per frame is the
sum of the stage times its /diagnostics report. Drops: pairs the node's bounded queue dropped
(its own count), and frames sent that never got odometry (queue drops plus DDS losses). The
tracking status of each processed frame (tracked, weak, lost...) comes from /diagnostics too: a
lost frame is answered with the motion prior's pose and costs less than a tracked one. With
--warm-up S the stream pauses S seconds after its first frame, so that the node's first frame
(its set-up, about a second) is not what the queue drops frames for.
"""
from __future__ import annotations

import argparse
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
TEDDY = REPO.parent / 'shared' / 'data' / 'rgbd_dataset_freiburg3_teddy_0-149'


def busy_processes(limit: int = 5) -> list[str]:
    """The processes using the most CPU right now (the machine is shared)."""
    done = subprocess.run(['ps', '-eo', 'pcpu,comm', '--sort=-pcpu'], capture_output=True,
                          text=True)
    return [line.strip() for line in done.stdout.splitlines()[1:limit + 1]]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--frames', type=int, default=147)
    parser.add_argument('--rate', type=float, default=30.0, help='frames per second sent')
    parser.add_argument('--reliable', action='store_true', help='reliable image QoS')
    parser.add_argument('--warm-up', type=float, default=0.0, metavar='S',
                        help='pause S seconds after the first frame (its set-up in the node)')
    parser.add_argument('--camera-transport', choices=('kinect_slam', 'default'),
                        default='kinect_slam',
                        help='DDS transport of this process, the camera: the nodes\' own '
                             '(kinect_slam_ros.transport) or Fast DDS\'s defaults, as a '
                             'camera driver that is not configured for large data has it')
    parser.add_argument('--param', action='append', default=[], metavar='NAME:=VALUE',
                        help='a parameter of the node (repeatable), e.g. window.enabled:=false')
    args = parser.parse_args()
    os.environ.setdefault('ROS_DOMAIN_ID', str(1 + os.getpid() % 100))
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'

    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from nav_msgs.msg import Odometry
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
    from sensor_msgs.msg import CameraInfo, Image
    from std_msgs.msg import Header

    from kinect_slam.datasets import open_sequence
    from kinect_slam.io.messages import stamp_to_sec
    from kinect_slam_ros import messages

    if not (TEDDY / 'rgb.txt').is_file():
        print(f'no data at {TEDDY}', file=sys.stderr)
        return 1
    frames = list(open_sequence(TEDDY))[:args.frames]
    load_before = os.getloadavg()
    busy_before = busy_processes()

    from kinect_slam_ros.transport import use_large_data_profile
    if args.camera_transport == 'kinect_slam':
        use_large_data_profile()  # the node does the same for itself
    print(f'camera transport: {args.camera_transport}, '
          f'FASTRTPS_DEFAULT_PROFILES_FILE={os.environ.get("FASTRTPS_DEFAULT_PROFILES_FILE")}')
    log = Path(tempfile.mkdtemp()) / 'rgbd_odometry.log'
    node_args = ['-p', f'reliable:={"true" if args.reliable else "false"}']
    for param in args.param:
        node_args += ['-p', param]
    if args.param:
        print(f'node parameters: {" ".join(args.param)}')
    with open(log, 'w') as out:
        node = subprocess.Popen([sys.executable, '-m', 'kinect_slam_ros.rgbd_odometry',
                                 '--ros-args', *node_args], stdout=out, stderr=subprocess.STDOUT,
                                env=dict(os.environ, PYTHONUNBUFFERED='1'))
    rclpy.init()
    source = rclpy.create_node('bench_camera')
    qos = (QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE) if args.reliable
           else qos_profile_sensor_data)
    pubs = {'info': source.create_publisher(CameraInfo, 'camera/rgb/camera_info', qos),
            'depth': source.create_publisher(Image, 'camera/depth/image', qos),
            'rgb': source.create_publisher(Image, 'camera/rgb/image_color', qos)}
    arrivals: dict[float, float] = {}  # stamp -> wall time the odometry arrived
    processing_ms: list[float] = []

    def on_odometry(msg):
        arrivals[stamp_to_sec(msg.header.stamp)] = time.time()

    statuses: Counter = Counter()  # tracking status of each frame the node processed

    def on_diagnostics(msg):
        for status in msg.status:
            if status.name.endswith('rgbd_odometry: tracking'):
                stages = [float(v.value) for v in status.values if v.key.endswith('_ms')]
                if stages:
                    processing_ms.append(sum(stages))
                statuses.update(v.value for v in status.values if v.key == 'status')

    source.create_subscription(Odometry, 'odom', on_odometry, 100)
    source.create_subscription(DiagnosticArray, '/diagnostics', on_diagnostics, 100)
    executor = SingleThreadedExecutor()
    executor.add_node(source)
    spinning = threading.Event()

    def spin():
        while not spinning.is_set():
            executor.spin_once(timeout_sec=0.05)

    spinner = threading.Thread(target=spin, daemon=True)
    spinner.start()
    deadline = time.monotonic() + 60
    while (any(p.get_subscription_count() == 0 for p in pubs.values())
           and time.monotonic() < deadline):
        time.sleep(0.05)
    time.sleep(1.0)  # the node's first imports (open3d) before the clock starts
    sent: list[float] = []
    start = time.monotonic()
    for k, frame in enumerate(frames):
        if k == 1 and args.warm_up > 0:  # the node's first frame (its set-up) out of the timing
            time.sleep(args.warm_up)
            start = time.monotonic() - 1 / args.rate
        delay = start + k / args.rate - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        now = time.time()
        header = Header(stamp=messages.sec_to_stamp(now), frame_id='openni_rgb_optical_frame')
        pubs['info'].publish(messages.camera_info_msg(header, frame.intrinsics))
        pubs['depth'].publish(messages.depth_image_msg(header, frame.depth_m))
        pubs['rgb'].publish(messages.rgb_image_msg(header, frame.rgb))
        sent.append(stamp_to_sec(header.stamp))
    send_s = time.monotonic() - start
    time.sleep(3.0)  # the last frames' odometry
    spinning.set()
    spinner.join(5)
    node.send_signal(signal.SIGINT)
    node.wait(30)
    executor.shutdown()
    source.destroy_node()
    rclpy.shutdown()
    load_after = os.getloadavg()

    summary = re.search(r'stopped: (\d+) frames tracked, (\d+) dropped', log.read_text())
    tracked, dropped = (int(summary.group(1)), int(summary.group(2))) if summary else (-1, -1)
    # with --warm-up the first frame (the node's set-up, then the pause) is reported apart
    timed = sent[1:] if args.warm_up > 0 else sent
    latencies = np.array([(arrivals[s] - s) * 1e3 for s in timed if s in arrivals])
    answered = sorted(arrivals)
    times = [arrivals[s] for s in timed if s in arrivals]
    span = max(times) - min(times) if len(times) > 1 else 0.0
    print(f'machine: {os.cpu_count()} cores, {time.strftime("%Y-%m-%d %H:%M")}, load average '
          f'{load_before[0]:.2f} before, {load_after[0]:.2f} after')
    print('busiest processes before: ' + '; '.join(busy_before))
    print(f'sent {len(sent)} frames at {len(sent) / send_s:.1f} Hz '
          f'({"reliable" if args.reliable else "sensor-data"} QoS)')
    print(f'node: {tracked} processed, {dropped} dropped by its queue; '
          f'{len(sent) - len(answered)} frames without odometry')
    # processed is not tracked: a lost frame is answered with the motion prior's pose
    print('tracking status of the processed frames: '
          + (', '.join(f'{name} {count}' for name, count in statuses.most_common()) or 'none'))
    if args.warm_up > 0 and sent and sent[0] in arrivals:
        print(f'first frame (the node\'s set-up): {(arrivals[sent[0]] - sent[0]) * 1e3:.0f} ms')
    if len(latencies):
        print(f'latency stamp -> odometry{" after the first frame" if args.warm_up > 0 else ""}: '
              f'median {np.median(latencies):.1f} ms, 95th percentile '
              f'{np.percentile(latencies, 95):.1f} ms, max {latencies.max():.1f} ms')
    if span:
        print(f'odometry output rate: {(len(times) - 1) / span:.1f} Hz')
    if processing_ms:
        median = float(np.median(processing_ms))
        print(f'processing per frame (sum of stages): median {median:.1f} ms, 95th percentile '
              f'{np.percentile(processing_ms, 95):.1f} ms -> {1e3 / median:.1f} frames/s')
    return 0


if __name__ == '__main__':
    sys.exit(main())

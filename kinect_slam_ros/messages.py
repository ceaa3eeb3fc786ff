"""Building ROS 2 messages from library values (the reverse direction is kinect_slam.io.messages).

Stamps: builtin_interfaces/Time (sec, nanosec). Poses: 4x4 float64 -> geometry_msgs/Pose with
quaternion (x, y, z, w). Images: rgb8 colour, 32FC1 metres or 16UC1 millimetres depth.
"""
from __future__ import annotations

import array

import cv2
import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Point, Pose, PoseStamped, Quaternion, Transform, TransformStamped
from geometry_msgs.msg import Vector3
from nav_msgs.msg import MapMetaData, OccupancyGrid, Odometry, Path
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2, PointField
from std_msgs.msg import Header

from kinect_slam.geometry import make_pose, quat_to_rotation, rotation_to_quat
from kinect_slam.io.messages import COMPRESSED_DEPTH_HEADER
from kinect_slam.types import Intrinsics
from kinect_slam_ros.frames import UNKNOWN_VARIANCE

DEPTH_ENCODINGS = ('32FC1', '16UC1')
COMPRESSED_FORMATS = ('jpeg', 'png')
# compressed_depth_image_transport's defaults for 32FC1: inverse depth quantized from 0 (at
# depth_quantization 100) to 65535, nothing beyond depth_max 10 m
DEPTH_QUANTIZATION, DEPTH_MAX_M = 100.0, 10.0


def sec_to_stamp(seconds: float) -> Time:
    """Time of float seconds, rounded to the nanosecond."""
    nanoseconds = int(round(seconds * 1e9))
    return Time(sec=nanoseconds // 1_000_000_000, nanosec=nanoseconds % 1_000_000_000)


def stamp_key(stamp) -> tuple[int, int]:
    """(sec, nanosec): exact identity of a stamp, e.g. to match a reply to its request."""
    return int(stamp.sec), int(stamp.nanosec)


def pose_msg(T: np.ndarray) -> Pose:
    qx, qy, qz, qw = rotation_to_quat(T[:3, :3])
    x, y, z = (float(v) for v in T[:3, 3])
    return Pose(position=Point(x=x, y=y, z=z),
                orientation=Quaternion(x=float(qx), y=float(qy), z=float(qz), w=float(qw)))


def pose_matrix(pose: Pose) -> np.ndarray:
    """4x4 of a geometry_msgs/Pose."""
    q = pose.orientation
    p = pose.position
    return make_pose(quat_to_rotation([q.x, q.y, q.z, q.w]), [p.x, p.y, p.z])


def pose_stamped(header: Header, T: np.ndarray) -> PoseStamped:
    return PoseStamped(header=header, pose=pose_msg(T))


def transform_stamped(header: Header, child_frame: str, T: np.ndarray) -> TransformStamped:
    pose = pose_msg(T)
    p = pose.position
    return TransformStamped(header=header, child_frame_id=child_frame,
                            transform=Transform(translation=Vector3(x=p.x, y=p.y, z=p.z),
                                                rotation=pose.orientation))


def odometry_msg(header: Header, child_frame: str, T_odom_child: np.ndarray,
                 covariance: np.ndarray) -> Odometry:
    """nav_msgs/Odometry; twist is not estimated (zero, with UNKNOWN variance on the diagonal)."""
    msg = Odometry(header=header, child_frame_id=child_frame)
    msg.pose.pose = pose_msg(T_odom_child)
    msg.pose.covariance = [float(v) for v in np.asarray(covariance, dtype=float).reshape(36)]
    msg.twist.covariance = [float(v) for v in np.diag([UNKNOWN_VARIANCE] * 6).reshape(36)]
    return msg


def path_msg(header: Header, stamps, poses) -> Path:
    """nav_msgs/Path of (stamp, 4x4) pairs in header.frame_id; a stamp is a Time (kept as it
    is: the input message's) or float seconds."""
    return Path(header=header, poses=[
        PoseStamped(header=Header(stamp=s if isinstance(s, Time) else sec_to_stamp(s),
                                  frame_id=header.frame_id),
                    pose=pose_msg(T)) for s, T in zip(stamps, poses)])


def rgb_image_msg(header: Header, rgb: np.ndarray) -> Image:
    """rgb8 Image of an HxWx3 uint8 RGB array."""
    rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
    height, width = rgb.shape[:2]
    return Image(header=header, height=height, width=width, encoding='rgb8', is_bigendian=0,
                 step=width * 3, data=rgb.tobytes())


def depth_image_msg(header: Header, depth_m: np.ndarray, encoding: str = '32FC1') -> Image:
    """Depth Image of HxW float32 metres (0 = invalid): 32FC1 metres or 16UC1 millimetres."""
    height, width = depth_m.shape
    if encoding == '32FC1':
        data = np.ascontiguousarray(depth_m, dtype='<f4')
        step = width * 4
    elif encoding == '16UC1':
        data = np.clip(np.round(depth_m * 1000.0), 0, 65535).astype('<u2')
        step = width * 2
    else:
        raise ValueError(f'depth encoding must be one of {", ".join(DEPTH_ENCODINGS)}, '
                         f'got {encoding!r}')
    return Image(header=header, height=height, width=width, encoding=encoding, is_bigendian=0,
                 step=step, data=data.tobytes())


def _encode(extension: str, image: np.ndarray) -> bytes:
    ok, buffer = cv2.imencode(extension, image)
    if not ok:
        raise ValueError(f'OpenCV cannot encode a {image.dtype} {image.shape} image as '
                         f'{extension}')
    return buffer.tobytes()


def compressed_rgb_msg(header: Header, rgb: np.ndarray, fmt: str = 'jpeg') -> CompressedImage:
    """image_transport `compressed` message of an HxWx3 uint8 RGB array (JPEG or lossless PNG);
    `format` as its publisher writes it."""
    if fmt not in COMPRESSED_FORMATS:
        raise ValueError(f'compressed format must be one of {", ".join(COMPRESSED_FORMATS)}, '
                         f'got {fmt!r}')
    bgr = cv2.cvtColor(np.ascontiguousarray(rgb, dtype=np.uint8), cv2.COLOR_RGB2BGR)
    return CompressedImage(header=header, format=f'rgb8; {fmt} compressed bgr8',
                           data=_encode('.jpg' if fmt == 'jpeg' else '.png', bgr))


def compressed_depth_msg(header: Header, depth_m: np.ndarray,
                         encoding: str = '16UC1') -> CompressedImage:
    """image_transport `compressedDepth` message (12-byte header + PNG) of HxW float32 metres
    (0 = invalid): 16UC1 millimetres, or 32FC1 as quantized inverse depth, as
    compressed_depth_image_transport writes them."""
    depth = np.asarray(depth_m, dtype=np.float32)
    if encoding == '16UC1':
        pixels = np.clip(np.round(depth * 1000.0), 0, 65535).astype(np.uint16)
        quant_a = quant_b = 0.0
    elif encoding == '32FC1':
        quant_a = DEPTH_QUANTIZATION * (DEPTH_QUANTIZATION + 1.0)
        quant_b = 1.0 - quant_a / DEPTH_MAX_M
        valid = (depth > 0) & (depth < DEPTH_MAX_M)
        inverse = np.zeros(depth.shape, np.float32)
        inverse[valid] = np.float32(quant_a) / depth[valid] + np.float32(quant_b)
        pixels = np.clip(inverse, 0, 65535).astype(np.uint16)  # truncated, as in C++
    else:
        raise ValueError(f'depth encoding must be one of {", ".join(DEPTH_ENCODINGS)}, '
                         f'got {encoding!r}')
    data = COMPRESSED_DEPTH_HEADER.pack(0, quant_a, quant_b) + _encode('.png', pixels)
    return CompressedImage(header=header, format=f'{encoding}; compressedDepth png', data=data)


def camera_info_msg(header: Header, intrinsics: Intrinsics) -> CameraInfo:
    """CameraInfo of the intrinsics (plumb_bob: their distortion, zero when they have none)."""
    fx, fy, cx, cy = intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy
    d = [float(v) for v in intrinsics.distortion] + [0.0] * (5 - len(intrinsics.distortion))
    return CameraInfo(header=header, width=intrinsics.width, height=intrinsics.height,
                      distortion_model='plumb_bob', d=d,
                      k=[fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0],
                      r=[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                      p=[fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0])


_XYZ_FIELDS = [PointField(name=name, offset=4 * i, datatype=PointField.FLOAT32, count=1)
               for i, name in enumerate('xyz')]


def point_cloud_msg(header: Header, points: np.ndarray) -> PointCloud2:
    """Unordered PointCloud2 (x, y, z float32) of Nx3 points in header.frame_id."""
    points = np.ascontiguousarray(np.asarray(points, dtype='<f4').reshape(-1, 3))
    return PointCloud2(header=header, height=1, width=len(points), fields=list(_XYZ_FIELDS),
                       is_bigendian=False, point_step=12, row_step=12 * len(points),
                       data=points.tobytes(), is_dense=True)


def point_cloud_xyz(msg: PointCloud2) -> np.ndarray:
    """Nx3 float32 of a PointCloud2 with float32 x, y, z fields (as point_cloud_msg writes)."""
    offsets = {f.name: f.offset for f in msg.fields}
    raw = np.frombuffer(bytes(msg.data), dtype=np.uint8).reshape(-1, msg.point_step)
    return np.stack([raw[:, offsets[a]:offsets[a] + 4].copy().view('<f4')[:, 0] for a in 'xyz'],
                    axis=1)


def occupancy_grid_msg(header: Header, grid, stamp: Time | None = None) -> OccupancyGrid:
    """nav_msgs/OccupancyGrid of a kinect_slam.mapping.grid.OccupancyGrid2D (same row layout)."""
    rows, cols = grid.cells.shape
    info = MapMetaData(map_load_time=stamp or header.stamp, resolution=float(grid.resolution),
                       width=cols, height=rows)
    info.origin.position.x, info.origin.position.y = (float(v) for v in grid.origin)
    info.origin.orientation.w = 1.0
    msg = OccupancyGrid(header=header, info=info)
    # int8[] fields take an array('b'); bytes would be read as unsigned
    msg.data = array.array('b', np.ascontiguousarray(grid.cells, dtype=np.int8).tobytes())
    return msg

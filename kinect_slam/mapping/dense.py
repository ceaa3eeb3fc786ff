"""Dense outputs: coloured map cloud, Poisson surface mesh, PLY files and map accuracy.

Frames and units: world frame, metres. Keyframes are given at their (optimized) poses
T_world_cam, which map the camera's optical frame (z forward, x right, y down) into the world.

The map cloud of a run (cloud_arrays, write_cloud_ply) is computed and written with numpy, so a
run imports open3d only for what needs it: the optional mesh (build_mesh), reading other
geometry (read_geometry), evaluate_cloud, and the open3d PointCloud of build_cloud.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING, Iterable

import numpy as np

from kinect_slam.errors import DataError
from kinect_slam.files import atomic_output, write_bytes_atomic
from kinect_slam.geometry import backproject
from kinect_slam.mapping import cloud_native
from kinect_slam.native import captured_stderr, display, native_path, noise_text
from kinect_slam.types import Intrinsics

if TYPE_CHECKING:  # open3d is imported by the functions that use it
    import open3d as o3d


def _frame_parts(item):
    """(rgb, depth_m, intrinsics, T_world_cam) of a keyframe item.

    Items are (rgb, depth_m, intrinsics, T_world_cam) or (RgbdFrame, T_world_cam); intrinsics is
    an Intrinsics or a 3x3 K.
    """
    if len(item) == 2:
        frame, T_world_cam = item
        rgb, depth_m, intrinsics = frame.rgb, frame.depth_m, frame.intrinsics
    else:
        rgb, depth_m, intrinsics, T_world_cam = item
    if not isinstance(intrinsics, Intrinsics):
        K = np.asarray(intrinsics, float)
        height, width = depth_m.shape
        intrinsics = Intrinsics(K[0, 0], K[1, 1], K[0, 2], K[1, 2], width, height)
    return rgb, depth_m, intrinsics, np.asarray(T_world_cam, dtype=float)


def cloud_arrays(keyframes: Iterable, voxel: float = 0.01, max_depth: float = 4.0,
                 stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Coloured world-frame point cloud of keyframes, voxel-downsampled: Nx3 points (m) and
    Nx3 colours in [0, 1].

    keyframes: items (rgb HxWx3 uint8 RGB, depth_m HxW float32 metres with 0 = invalid,
    intrinsics, T_world_cam 4x4), or (RgbdFrame, T_world_cam). Pixels deeper than max_depth
    (metres) are dropped. Each voxel (edge `voxel` m; <= 0: no downsampling) keeps the mean
    position and colour of its points (voxel_down_sample): each keyframe's in its own camera
    frame first (camera_cloud), so that memory stays at the size of the map, not of all frames,
    then the union in the world frame (cloud_from_parts).
    """
    parts = []
    for item in keyframes:
        rgb, depth_m, intrinsics, T_world_cam = _frame_parts(item)
        parts.append((*camera_cloud(rgb, depth_m, intrinsics, voxel, max_depth, stride),
                      T_world_cam))
    return cloud_from_parts(parts, voxel)


def camera_cloud(rgb: np.ndarray, depth_m: np.ndarray, intrinsics, voxel: float = 0.01,
                 max_depth: float = 4.0, stride: int = 1, native: bool = True
                 ) -> tuple[np.ndarray, np.ndarray]:
    """One keyframe's coloured cloud in its optical frame, voxel-downsampled there (voxel <= 0:
    not): Nx3 float32 points (m) and Nx3 float32 colours in [0, 1]. What the mapper computes for
    each keyframe as it arrives, so that a run's end only places them (cloud_from_parts).
    Computed by the native helper (cloud_native) when it is built, to the bit numpy's below
    (native=False)."""
    rgb, depth_m, intrinsics, _ = _frame_parts((rgb, depth_m, intrinsics, np.eye(4)))
    # the helper reads float32 depth (frames hold it so) and 8-bit colour, as given
    helper = (cloud_native.helper() if native and depth_m.dtype == np.float32
              and rgb.dtype == np.uint8 else None)
    if helper is not None:
        found = helper.camera_cloud(rgb, depth_m, intrinsics, voxel, max_depth, stride)
        if found is not None:
            return found
    depth = depth_m[::stride, ::stride]
    v, u = np.nonzero((depth > 0) & (depth < max_depth) & np.isfinite(depth))
    points = backproject(u * stride, v * stride, depth[v, u], intrinsics.K)
    # depth is in K's pinhole image, the colour image keeps the lens's distortion
    raw = np.rint(intrinsics.raw_pixels(np.stack([u * stride, v * stride], axis=-1)))
    column = np.clip(raw[:, 0].astype(int), 0, rgb.shape[1] - 1)
    row = np.clip(raw[:, 1].astype(int), 0, rgb.shape[0] - 1)
    colours = rgb[row, column] / 255.0
    if voxel > 0:
        points, colours = voxel_down_sample(points, colours, voxel, native=False)
    return points.astype(np.float32), colours.astype(np.float32)


def cloud_from_parts(parts: Iterable, voxel: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """The world cloud of (points_cam, colours, T_world_cam) parts (camera_cloud's, each with
    its keyframe's pose): each moved to its pose, the union voxel-downsampled (voxel <= 0:
    not). Nx3 float64 points and colours."""
    parts = list(parts)
    # one array each, the parts moved into it in place: a list of moved parts and their
    # concatenation took twice the memory, fresh pages the kernel zeroes (fr1/rpy's 44
    # keyframes, 1.3 M points: 0.19-0.51 -> 0.14-0.40 s in a fresh process, 2026-12-25)
    total = sum(len(points_cam) for points_cam, _, _ in parts)
    points, colours = np.empty((total, 3)), np.empty((total, 3))
    start = 0
    for points_cam, colour, T_world_cam in parts:
        T_world_cam = np.asarray(T_world_cam, dtype=np.float64)
        end = start + len(points_cam)
        np.matmul(np.asarray(points_cam, np.float64), T_world_cam[:3, :3].T,
                  out=points[start:end])
        points[start:end] += T_world_cam[:3, 3]
        colours[start:end] = colour
        start = end
    if voxel > 0 and len(points):
        points, colours = voxel_down_sample(points, colours, voxel)
    return points, colours


def voxel_down_sample(points: np.ndarray, colours: np.ndarray | None, voxel: float,
                      native: bool = True):
    """(points, colours) averaged per voxel of edge `voxel` m, as open3d's
    PointCloud.voxel_down_sample computes them (the grid starts half a voxel below the points'
    minimum); the voxels come in the order of their (x, y, z) index, open3d's in a hash order.
    colours may be None (and is then returned as None). Computed by the native helper when it
    is built (native=False: numpy, below), to the bit the same."""
    if not len(points):
        return points, colours
    # the helper computes in float64, which float64 input is (float32 would round otherwise)
    helper = (cloud_native.helper() if native and points.dtype == np.float64
              and (colours is None or colours.dtype == np.float64) else None)
    if helper is not None:
        found = helper.voxel_mean(points, colours, voxel)
        if found is not None:
            return found
    # per column: numpy's min(axis=0) of an Nx3 array is 20 times slower
    origin = np.array([points[:, k].min() for k in range(3)]) - voxel * 0.5
    index = np.floor((points - origin) / voxel).astype(np.int64)
    size = np.array([index[:, k].max() for k in range(3)]) + 1
    if np.prod(size.astype(float)) < 2.0 ** 62:  # one int64 key per voxel, sorted fast
        key = (index[:, 0] * size[1] + index[:, 1]) * size[2] + index[:, 2]
        _, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    else:  # a span of millions of voxels per axis: the keys would overflow
        _, inverse, counts = np.unique(index, axis=0, return_inverse=True, return_counts=True)
        inverse = inverse.reshape(-1)

    def mean(values):
        return np.stack([np.bincount(inverse, values[:, k], len(counts))
                         for k in range(values.shape[1])], axis=1) / counts[:, None]
    return mean(points), (mean(colours) if colours is not None else None)


def open3d_cloud(points: np.ndarray, colours: np.ndarray | None = None):
    """An open3d PointCloud of Nx3 points (and colours in [0, 1])."""
    import open3d as o3d  # only where an open3d geometry is asked for
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, float)))
    if colours is not None:
        cloud.colors = o3d.utility.Vector3dVector(np.asarray(colours, float))
    return cloud


def build_cloud(keyframes: Iterable, voxel: float = 0.01, max_depth: float = 4.0,
                stride: int = 1) -> o3d.geometry.PointCloud:
    """cloud_arrays() as an open3d PointCloud."""
    return open3d_cloud(*cloud_arrays(keyframes, voxel, max_depth, stride))


PLY_CLOUD = [('x', '<f8'), ('y', '<f8'), ('z', '<f8'), ('red', 'u1'), ('green', 'u1'),
             ('blue', 'u1')]


def write_cloud_ply(path: str | Path, points: np.ndarray, colours: np.ndarray) -> Path:
    """Nx3 points and colours in [0, 1] as a binary little-endian PLY (double x, y, z and uchar
    red, green, blue per vertex, the layout open3d writes), atomically."""
    data = np.empty(len(points), dtype=PLY_CLOUD)
    for k, name in enumerate('xyz'):
        data[name] = points[:, k]
    for k, name in enumerate(('red', 'green', 'blue')):
        data[name] = np.clip(np.floor(colours[:, k] * 255.0 + 0.5), 0, 255)  # open3d rounds
    header = ('ply\nformat binary_little_endian 1.0\ncomment written by kinect_slam\n'
              f'element vertex {len(data)}\n'
              + ''.join(f'property {"double" if kind == "<f8" else "uchar"} {name}\n'
                        for name, kind in PLY_CLOUD) + 'end_header\n')
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return write_bytes_atomic(path, header.encode('ascii') + data.tobytes())


PLY_TYPES = {'char': 'i1', 'uchar': 'u1', 'int8': 'i1', 'uint8': 'u1', 'short': 'i2',
             'ushort': 'u2', 'int16': 'i2', 'uint16': 'u2', 'int': 'i4', 'uint': 'u4',
             'int32': 'i4', 'uint32': 'u4', 'float': 'f4', 'float32': 'f4', 'double': 'f8',
             'float64': 'f8'}


def read_cloud_ply(path: str | Path) -> tuple[np.ndarray, np.ndarray | None]:
    """Nx3 points and Nx3 colours in [0, 1] (None without red/green/blue) of a point-cloud PLY.

    Binary little-endian files whose vertices come first (what write_cloud_ply and open3d write)
    are read with numpy; any other PLY by open3d. DataError naming the file when it cannot be
    read."""
    try:
        with open(path, 'rb') as handle:
            header = handle.read(4096)
            end = header.find(b'end_header\n')
            lines = header[:end].decode('ascii').split('\n') if end >= 0 else []
            fields, count = [], None
            simple = bool(lines) and lines[0].strip() == 'ply' and \
                'format binary_little_endian 1.0' in (line.strip() for line in lines)
            for line in lines[1:]:
                words = line.split()
                if words[:1] == ['element']:
                    if count is not None:
                        break  # a second element after the vertices: not needed
                    simple = simple and words[1] == 'vertex'
                    count = int(words[2])
                elif words[:1] == ['property']:
                    simple = simple and words[1] in PLY_TYPES
                    if simple:
                        fields.append((words[2], '<' + PLY_TYPES[words[1]]))
            names = [name for name, _ in fields]
            if simple and count is not None and {'x', 'y', 'z'} <= set(names):
                start = end + len('end_header\n')
                dtype = np.dtype(fields)
                available = (os.fstat(handle.fileno()).st_size - start) // dtype.itemsize
                if count > available:  # before reading: a damaged count could be any size
                    raise DataError(f'{display(path)}: {available} of {count} points (cut off)')
                handle.seek(start)
                data = np.fromfile(handle, dtype=dtype, count=count)
                if len(data) != count:
                    raise DataError(f'{display(path)}: {len(data)} of {count} points (cut off)')
                points = np.stack([data['x'], data['y'], data['z']], 1).astype(np.float64)
                colours = None
                if {'red', 'green', 'blue'} <= set(names):
                    colours = np.stack([data['red'], data['green'], data['blue']], 1) / 255.0
                return points, colours
            size = os.fstat(handle.fileno()).st_size
            if count is not None and count > size:  # not even a byte a point: a damaged count
                raise DataError(f'{display(path)}: its header claims {count} points in '  # that
                                f'{size} bytes')  # open3d would allocate first (1e11: bad_alloc)
    except (OSError, UnicodeDecodeError, ValueError, IndexError) as failure:
        raise DataError(f'{display(path)}: unreadable PLY ({failure})') from None
    import open3d as o3d  # another writer's layout
    cloud = o3d.io.read_point_cloud(str(path))
    return np.asarray(cloud.points), np.asarray(cloud.colors) if cloud.has_colors() else None


def orient_normals_to_cameras(cloud: o3d.geometry.PointCloud,
                              camera_positions: np.ndarray) -> None:
    """Flip each normal of `cloud` (in place) to face the nearest of Nx3 world camera positions.

    For one camera this is open3d's orient_normals_towards_camera_location; with many, the
    nearest camera is the one most likely to have seen the point.
    """
    import open3d as o3d
    points = np.asarray(cloud.points)
    normals = np.asarray(cloud.normals)
    cameras = np.asarray(camera_positions, dtype=float).reshape(-1, 3)
    from scipy.spatial import cKDTree  # here only: the report process reads clouds with dense
    _, nearest = cKDTree(cameras).query(points)
    flip = np.einsum('ij,ij->i', normals, cameras[nearest] - points) < 0
    normals[flip] *= -1
    cloud.normals = o3d.utility.Vector3dVector(normals)


def build_mesh(cloud: o3d.geometry.PointCloud, camera_positions: np.ndarray, depth: int = 9,
               density_quantile: float = 0.05, normal_radius: float = 0.05,
               normal_max_nn: int = 30) -> o3d.geometry.TriangleMesh:
    """Poisson surface mesh of a world-frame cloud.

    Normals come from a KD-tree neighbourhood (radius normal_radius m, at most normal_max_nn
    points) and are turned towards the nearest camera (Nx3 world positions). Poisson
    reconstruction at octree `depth`; vertices whose Poisson density is below the
    `density_quantile` quantile (the surface Poisson invents far from any point) are removed, and
    the mesh is cropped to the cloud's bounding box. The cloud's normals are set in place.
    """
    import open3d as o3d
    if len(cloud.points) < 10:
        raise DataError(f'mesh: need a cloud of at least 10 points, got {len(cloud.points)}')
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=normal_radius,
                                                                max_nn=normal_max_nn))
    orient_normals_to_cameras(cloud, camera_positions)
    # one thread: PoissonRecon's threads crash at random on a saturated machine (a segfault in
    # this suite; Open3D issues 6828, 7229)
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        mesh, densities = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
            cloud, depth=depth, n_threads=1)
    densities = np.asarray(densities)
    if density_quantile > 0 and len(densities):
        mesh.remove_vertices_by_mask(densities < np.quantile(densities, density_quantile))
    mesh = mesh.crop(cloud.get_axis_aligned_bounding_box())
    mesh.remove_unreferenced_vertices()
    mesh.compute_vertex_normals()
    return mesh


def write_ply(path: str | Path, geometry) -> Path:
    """Write an open3d PointCloud or TriangleMesh as a binary PLY."""
    import open3d as o3d
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_output(path, native=True) as temporary:
        with captured_stderr() as said:
            if isinstance(geometry, o3d.geometry.TriangleMesh):
                ok = o3d.io.write_triangle_mesh(temporary, geometry, write_ascii=False)
            else:
                ok = o3d.io.write_point_cloud(temporary, geometry, write_ascii=False)
        if not ok:
            raise DataError(f'{display(path)}: cannot write PLY{noise_text(said)}')
        # open3d does not notice a write cut short (a full disk): read it back
        try:
            complete = _counts(read_geometry(temporary)) == _counts(geometry)
        except DataError:
            complete = False
        if not complete:
            raise DataError(f'{display(path)}: written incompletely (is the disk full?)')
    return path


def _counts(geometry) -> tuple[int, int]:
    """(points or vertices, triangles) of an open3d geometry."""
    import open3d as o3d
    if isinstance(geometry, o3d.geometry.TriangleMesh):
        return len(geometry.vertices), len(geometry.triangles)
    return len(geometry.points), 0


def read_geometry(path: str | Path):
    """A TriangleMesh if the file has faces, else a PointCloud (PLY, PCD, OBJ, ... via open3d)."""
    import open3d as o3d
    path = Path(path)
    if not path.is_file():
        raise DataError(f'{display(path)}: no such file')
    # open3d's own messages are switched off; its PLY reader (RPly) prints on its own
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error), \
            captured_stderr() as said, native_path(path) as readable:
        mesh = o3d.io.read_triangle_mesh(readable)
        cloud = None if len(mesh.triangles) else o3d.io.read_point_cloud(readable)
    # a damaged PLY still yields its declared number of (garbage) points: RPly's complaint is
    # the only sign
    if any(line.startswith('RPly') for line in said):
        raise DataError(f'{display(path)}: damaged file{noise_text(said)}')
    if cloud is None:
        return mesh
    if not len(cloud.points):
        raise DataError(f'{display(path)}: no points or faces found{noise_text(said)}')
    return cloud


def _as_points(geometry, spacing: float, max_points: int) -> np.ndarray:
    """Nx3 points of a cloud, or of a mesh sampled uniformly about every `spacing` metres."""
    import open3d as o3d
    if isinstance(geometry, (str, Path)):
        geometry = read_geometry(geometry)
    if isinstance(geometry, np.ndarray):
        return np.asarray(geometry, dtype=float).reshape(-1, 3)
    if isinstance(geometry, o3d.geometry.TriangleMesh):
        count = int(np.clip(geometry.get_surface_area() / spacing ** 2, 10_000, max_points))
        geometry = geometry.sample_points_uniformly(number_of_points=count)
    return np.asarray(geometry.points, dtype=float)


def evaluate_cloud(reconstruction, reference, align: bool = False, icp_max_distance: float = 0.1,
                   mesh_spacing: float = 0.002, max_mesh_points: int = 3_000_000) -> dict:
    """Cloud-to-cloud distance of a reconstruction to a reference (CloudCompare's C2C), metres.

    reconstruction, reference: a path, an open3d PointCloud or TriangleMesh, or Nx3 points, in
    one frame. Meshes are sampled uniformly (about one point per mesh_spacing^2 of area, capped),
    which adds roughly mesh_spacing / 2 to distances measured against a sampled reference. For
    each reconstruction point: distance to the nearest reference point. With align=True,
    point-to-point ICP (correspondences within icp_max_distance m) first moves the reconstruction
    onto the reference.

    Returns {'points', 'rmse', 'mean', 'median', 'p90', 'p95', 'max', 'aligned',
    'T_reference_reconstruction' (4x4 nested list; identity without align), 'icp_fitness',
    'icp_rmse'} (distances in metres).
    """
    import open3d as o3d
    source = _as_points(reconstruction, mesh_spacing, max_mesh_points)
    target = _as_points(reference, mesh_spacing, max_mesh_points)
    if not len(source) or not len(target):
        raise DataError(f'evaluate: empty {"reconstruction" if not len(source) else "reference"}')
    source_cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(source))
    target_cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(target))
    T = np.eye(4)
    fitness = icp_rmse = None
    if align:
        result = o3d.pipelines.registration.registration_icp(
            source_cloud, target_cloud, icp_max_distance, np.eye(4),
            o3d.pipelines.registration.TransformationEstimationPointToPoint(),
            o3d.pipelines.registration.ICPConvergenceCriteria(relative_fitness=1e-9,
                                                              relative_rmse=1e-9,
                                                              max_iteration=200))
        T = np.asarray(result.transformation)
        fitness, icp_rmse = float(result.fitness), float(result.inlier_rmse)
        source_cloud.transform(T)
    distances = np.asarray(source_cloud.compute_point_cloud_distance(target_cloud))
    p50, p90, p95 = np.percentile(distances, [50, 90, 95])
    return {'points': int(len(distances)), 'rmse': float(np.sqrt(np.mean(distances ** 2))),
            'mean': float(distances.mean()), 'median': float(p50), 'p90': float(p90),
            'p95': float(p95), 'max': float(distances.max()), 'aligned': bool(align),
            'T_reference_reconstruction': T.tolist(), 'icp_fitness': fitness,
            'icp_rmse': icp_rmse}

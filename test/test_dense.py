"""Dense map cloud, Poisson mesh, PLY files and cloud-to-cloud evaluation."""
import numpy as np
import open3d as o3d
import pytest

from kinect_slam.datasets.synthetic import SyntheticSequence
from kinect_slam.errors import DataError
from kinect_slam.geometry import exp_so3, make_pose
from kinect_slam.mapping.dense import (build_cloud, build_mesh, evaluate_cloud,
                                       orient_normals_to_cameras, read_geometry, write_ply)


@pytest.fixture(scope='module')
def noisy_sequence() -> SyntheticSequence:
    return SyntheticSequence(num_frames=60, noise=True, width=320, height=240)


def keyframes(sequence, step=20):
    return [(sequence.render(i), sequence.groundtruth.poses[i])
            for i in range(0, len(sequence), step)]


@pytest.mark.parametrize('noise', [False, True])
def test_cloud_from_exact_poses_lies_on_the_true_surfaces(noise, noisy_sequence):
    """Kinect depth model (noise=True: axial noise 0.0012 + 0.0019 (z - 0.4)^2 m, disparity
    quantization, edge loss) at depths up to 3 m, exact poses, 1 cm voxels: RMSE <= 1.5 cm."""
    sequence = noisy_sequence if noise else SyntheticSequence(num_frames=60, noise=False,
                                                              width=320, height=240)
    cloud = build_cloud(keyframes(sequence), voxel=0.01, max_depth=3.0)
    points = np.asarray(cloud.points)
    assert len(points) > 50_000 and cloud.has_colors()
    rmse = np.sqrt(np.mean(sequence.scene.distance_to_surface(points) ** 2))
    assert rmse <= (0.015 if noise else 0.001), rmse


def test_cloud_colours_match_the_scene():
    sequence = SyntheticSequence(num_frames=2, noise=False, width=160, height=120)
    frame, T_world_cam = sequence.render(0), sequence.groundtruth.poses[0]
    cloud = build_cloud([(frame.rgb, frame.depth_m, frame.intrinsics, T_world_cam)], voxel=0)
    points, colours = np.asarray(cloud.points), np.asarray(cloud.colors)
    expected = sequence.scene.colour_at(points[::50]) / 255.0
    assert np.median(np.abs(colours[::50] - expected)) < 0.05


def test_cloud_colours_of_a_camera_with_lens_distortion():
    """The colour image keeps the lens's distortion, the depth is in K's pinhole image: a
    point's colour is read where the lens put it (TUM fr1's coefficients: 3-5 px halfway to
    the corners, 15-20 px in them, at 640x480)."""
    import dataclasses
    sequence = SyntheticSequence(num_frames=2, noise=False,
                                 lens_distortion=(0.2624, -0.9531, -0.0054, 0.0026, 1.1633))
    frame, T_world_cam = sequence.render(0), sequence.groundtruth.poses[0]

    def error(intrinsics):
        cloud = build_cloud([(frame.rgb, frame.depth_m, intrinsics, T_world_cam)], voxel=0)
        points, colours = np.asarray(cloud.points), np.asarray(cloud.colors)
        return np.mean(np.abs(colours[::20] - sequence.scene.colour_at(points[::20]) / 255.0))

    # measured 2026-12-18: mean colour error 0.010 with the lens, 0.055 without
    with_lens = error(frame.intrinsics)
    without = error(dataclasses.replace(frame.intrinsics, distortion=()))
    assert with_lens < 0.3 * without


def test_mesh_is_written_and_read_back(noisy_sequence, tmp_path):
    frames = keyframes(noisy_sequence, step=30)
    cloud = build_cloud(frames, voxel=0.03, max_depth=3.0)
    cameras = np.array([T[:3, 3] for _, T in frames])
    mesh = build_mesh(cloud, cameras, depth=7, density_quantile=0.05, normal_radius=0.1)
    assert len(mesh.triangles) > 1000
    # normals face the cameras
    normals, points = np.asarray(cloud.normals), np.asarray(cloud.points)
    nearest = cameras[np.argmin(np.linalg.norm(points[:, None] - cameras[None], axis=2), axis=1)]
    assert np.all(np.einsum('ij,ij->i', normals, nearest - points) >= 0)
    vertex_error = noisy_sequence.scene.distance_to_surface(np.asarray(mesh.vertices))
    assert np.median(vertex_error) < 0.02
    path = write_ply(tmp_path / 'mesh.ply', mesh)
    loaded = o3d.io.read_triangle_mesh(str(path))
    assert len(loaded.triangles) == len(mesh.triangles)
    assert isinstance(read_geometry(path), o3d.geometry.TriangleMesh)
    cloud_path = write_ply(tmp_path / 'cloud.ply', cloud)
    loaded_cloud = read_geometry(cloud_path)
    assert isinstance(loaded_cloud, o3d.geometry.PointCloud)
    assert len(loaded_cloud.points) == len(cloud.points) and loaded_cloud.has_colors()
    # the mesh, sampled, lies on the cloud it came from
    report = evaluate_cloud(path, cloud_path, mesh_spacing=0.01)
    assert report['median'] < 0.02


def test_orient_normals_towards_the_nearest_camera():
    points = np.array([[0.0, 0.0, 0.0], [5.0, 0.0, 0.0]])
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    cloud.normals = o3d.utility.Vector3dVector(np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]]))
    orient_normals_to_cameras(cloud, np.array([[0.0, 0.0, -1.0], [5.0, 0.0, 1.0]]))
    assert np.allclose(np.asarray(cloud.normals), [[0, 0, -1], [0, 0, 1]])


def plane(spacing, size=1.0, z=0.0):
    u = np.arange(0, size + 1e-9, spacing)
    x, y = np.meshgrid(u, u)
    return np.stack([x.ravel(), y.ravel(), np.full(x.size, z)], axis=1)


def test_evaluate_plane_offset_by_one_centimetre(tmp_path):
    reference = plane(0.002)
    reconstruction = plane(0.02, size=0.8, z=0.01) + [0.1, 0.1, 0.0]
    report = evaluate_cloud(reconstruction, reference)
    # nearest reference point: 1 cm below, up to 1.4 mm sideways on the 2 mm grid
    assert report['rmse'] == pytest.approx(0.01, abs=1e-4)
    for key in ('mean', 'median', 'p90', 'p95', 'max'):
        assert 0.01 - 1e-9 <= report[key] <= np.hypot(0.01, 0.002 / np.sqrt(2)) + 1e-9
    assert report['points'] == len(reconstruction) and report['aligned'] is False
    # against a mesh of the plane (sampled uniformly first): the same within the sample spacing
    mesh = o3d.geometry.TriangleMesh.create_box(1.0, 1.0, 1e-4)
    mesh.translate([0.0, 0.0, -1e-4])
    write_ply(tmp_path / 'plane.ply', mesh)
    from_mesh = evaluate_cloud(reconstruction, tmp_path / 'plane.ply')
    assert from_mesh['rmse'] == pytest.approx(0.01, abs=1e-3)


def corner_scene(n, seed):
    """n random points on each of three orthogonal unit squares (a room corner), so ICP is well
    constrained, and no lattice offsets fit as well as the true one."""
    rng = np.random.default_rng(seed)
    a = np.column_stack([rng.random((n, 2)), np.zeros(n)])
    return np.concatenate([a, a[:, [2, 0, 1]], a[:, [1, 2, 0]]])


def test_align_recovers_a_small_rigid_offset():
    reference = corner_scene(30_000, seed=0)
    T_offset = make_pose(exp_so3(np.radians([1.0, -1.5, 2.0])), [0.03, -0.02, 0.015])
    reconstruction = corner_scene(2_000, seed=1) @ T_offset[:3, :3].T + T_offset[:3, 3]
    unaligned = evaluate_cloud(reconstruction, reference)
    aligned = evaluate_cloud(reconstruction, reference, align=True)
    T = np.array(aligned['T_reference_reconstruction'])
    error = T @ T_offset
    assert np.linalg.norm(error[:3, 3]) < 2e-3
    assert np.degrees(np.arccos(np.clip((np.trace(error[:3, :3]) - 1) / 2, -1, 1))) < 0.2
    assert aligned['rmse'] < 0.005 < unaligned['rmse']
    assert aligned['aligned'] is True and aligned['icp_fitness'] > 0.9


def test_evaluate_errors(tmp_path):
    with pytest.raises(DataError, match='missing.ply'):
        evaluate_cloud(tmp_path / 'missing.ply', plane(0.1))
    with pytest.raises(DataError, match='empty reconstruction'):
        evaluate_cloud(np.zeros((0, 3)), plane(0.1))


def test_the_map_cloud_is_open3d_s_voxel_average_and_reads_back(noisy_sequence, tmp_path):
    """cloud_arrays (numpy) against open3d's voxel_down_sample of the same points, and
    write_cloud_ply against open3d's reader."""
    from kinect_slam.mapping.dense import (cloud_arrays, open3d_cloud, voxel_down_sample,
                                           write_cloud_ply)
    items = keyframes(noisy_sequence)[:3]
    raw_points, raw_colours = cloud_arrays(items, voxel=0, max_depth=3.0)
    for voxel in (0.01, 0.05):
        reference = open3d_cloud(raw_points, raw_colours).voxel_down_sample(voxel)
        points, colours = voxel_down_sample(raw_points, raw_colours, voxel)
        expected = np.hstack([np.asarray(reference.points), np.asarray(reference.colors)])
        got = np.hstack([points, colours])
        assert got.shape == expected.shape
        order = np.lexsort(got[:, :3].T), np.lexsort(expected[:, :3].T)
        assert np.allclose(got[order[0]], expected[order[1]], rtol=0, atol=1e-9)
    points, colours = cloud_arrays(items, voxel=0.01, max_depth=3.0)
    path = write_cloud_ply(tmp_path / 'cloud.ply', points, colours)
    loaded = read_geometry(path)
    assert np.array_equal(np.asarray(loaded.points), points)
    assert np.abs(np.asarray(loaded.colors) - colours).max() <= 0.5 / 255 + 1e-12


def test_clouds_are_read_as_open3d_reads_them(tmp_path):
    from kinect_slam.mapping.dense import read_cloud_ply
    rng = np.random.default_rng(0)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(rng.normal(size=(500, 3))))
    cloud.colors = o3d.utility.Vector3dVector(rng.uniform(size=(500, 3)))
    write_ply(tmp_path / 'binary.ply', cloud)
    o3d.io.write_point_cloud(str(tmp_path / 'ascii.ply'), cloud, write_ascii=True)
    for name in ('binary.ply', 'ascii.ply'):  # numpy, then open3d for another layout
        points, colours = read_cloud_ply(tmp_path / name)
        expected = o3d.io.read_point_cloud(str(tmp_path / name))
        assert np.array_equal(points, np.asarray(expected.points)), name
        assert np.allclose(colours, np.asarray(expected.colors), atol=1e-12), name
    data = (tmp_path / 'binary.ply').read_bytes()
    (tmp_path / 'cut.ply').write_bytes(data[:len(data) // 2])
    with pytest.raises(DataError, match='cut.ply: 2.. of 500 points'):
        read_cloud_ply(tmp_path / 'cut.ply')
    # a damaged count is refused before anything is allocated for it
    (tmp_path / 'count.ply').write_bytes(data.replace(b'vertex 500', b'vertex 100000000000'))
    with pytest.raises(DataError, match='500 of 100000000000 points'):
        read_cloud_ply(tmp_path / 'count.ply')


def test_the_cloud_helper_computes_numpy_s_clouds_to_the_bit():
    """The native camera cloud and voxel means equal numpy's bit for bit: real teddy frames
    (a synthetic one without ../shared/data) and a synthetic camera with lens distortion
    (colours looked up through the raw image), strides, voxel sizes, a depth limit that is
    not a float32 number, holes, NaN and infinite depth, float64 depth (left to numpy); and
    the union of several keyframes' parts."""
    import dataclasses

    from kinect_slam.datasets import open_sequence
    from kinect_slam.mapping import cloud_native
    from kinect_slam.mapping.dense import camera_cloud, voxel_down_sample
    assert cloud_native.library_path() is not None, 'run ./run.sh setup (needs g++)'
    assert cloud_native.helper() is not None
    from conftest import TEDDY  # real frames where ../shared/data is there
    frames = ([frame for _, frame in zip(range(3), open_sequence(TEDDY))]
              if (TEDDY / 'rgb.txt').is_file() else
              [SyntheticSequence(num_frames=2, noise=True).render(0)])
    distorted = SyntheticSequence(num_frames=2, noise=True, width=320, height=240,
                                  lens_distortion=(0.2624, -0.9531, -0.0054, 0.0026, 1.1633))
    frames.append(distorted.render(1))
    odd = dataclasses.replace(frames[0])
    depth = frames[0].depth_m.copy()
    depth[:40, :50] = np.nan
    depth[40:60, :50] = np.inf
    odd.depth_m = depth
    frames.append(odd)
    parts = []
    for frame in frames:
        for voxel, max_depth, stride in ((0.01, 3.0, 1), (0.02, 4.1, 2), (0.0, 3.0, 1),
                                         (0.005, 2.3, 3)):
            args = (frame.rgb, frame.depth_m, frame.intrinsics, voxel, max_depth, stride)
            native, numpy = camera_cloud(*args), camera_cloud(*args, native=False)
            assert len(native[0]) > 1000
            for a, b in zip(native, numpy):
                assert a.dtype == b.dtype == np.float32
                np.testing.assert_array_equal(a, b)
        parts.append(native)
    # float64 depth is numpy's (the helper reads float32: its points would round differently)
    args = (frames[0].rgb, frames[0].depth_m.astype(np.float64) * 1.0001, frames[0].intrinsics,
            0.01, 3.1)
    for a, b in zip(camera_cloud(*args), camera_cloud(*args, native=False)):
        np.testing.assert_array_equal(a, b)
    points = np.concatenate([p for p, _ in parts]).astype(np.float64) + [0.1, -0.2, 0.3]
    colours = np.concatenate([c for _, c in parts]).astype(np.float64)
    for voxel, with_colours in ((0.01, True), (0.03, False)):
        given = colours if with_colours else None
        native = voxel_down_sample(points, given, voxel)
        numpy = voxel_down_sample(points, given, voxel, native=False)
        np.testing.assert_array_equal(native[0], numpy[0])
        if with_colours:
            np.testing.assert_array_equal(native[1], numpy[1])
        else:
            assert native[1] is None and numpy[1] is None
    # a span beyond one int64 key (numpy then sorts index rows, the helper index triples)
    wide = np.concatenate([points[::50], [[1e7, -1e7, 1e7], [-1e7, 1e7, 3e6]]])
    native, numpy = voxel_down_sample(wide, None, 1e-3), voxel_down_sample(wide, None, 1e-3,
                                                                           native=False)
    assert len(native[0]) > 100
    np.testing.assert_array_equal(native[0], numpy[0])


def test_without_the_cloud_helper_numpy_computes_the_cloud(monkeypatch, caplog):
    """A helper built from another interface version is refused with one warning; numpy
    computes the same cloud."""
    import logging

    from kinect_slam.mapping import cloud_native
    from kinect_slam.mapping.dense import camera_cloud
    from kinect_slam.native import loaded_once
    frame = SyntheticSequence(num_frames=2, noise=True, width=160, height=120).render(0)
    args = (frame.rgb, frame.depth_m, frame.intrinsics, 0.01, 3.0)
    expected = camera_cloud(*args)
    monkeypatch.setattr(cloud_native, 'helper', loaded_once(
        cloud_native._load, 'map cloud: native helper unavailable (%s)'))
    monkeypatch.setattr(cloud_native, 'ABI', cloud_native.ABI + 1)
    with caplog.at_level(logging.WARNING, logger='kinect_slam.mapping.cloud_native'):
        results = [camera_cloud(*args) for _ in range(2)]
    warnings = [r.getMessage() for r in caplog.records if 'native helper' in r.getMessage()]
    assert len(warnings) == 1 and 'another version of its source' in warnings[0]
    for found in results:
        for a, b in zip(found, expected):
            np.testing.assert_array_equal(a, b)

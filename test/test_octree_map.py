"""OctreeMap (OctoMap via pyoctomap): ray casting, accuracy on a synthetic room, files, rebuild."""
import numpy as np
import pytest

from kinect_slam.datasets.synthetic import SyntheticSequence
from kinect_slam.errors import DataError
from kinect_slam.geometry import depth_to_points, invert, make_pose, transform_points
from kinect_slam.mapping.octree import OctreeConfig, OctreeMap

RES = 0.05
WALL_X = 2.02  # m, off the voxel faces (multiples of RES), so the wall's voxel is unambiguous
ORIGIN = np.array([0.0, 0.0, 0.5])


def wall_scan(origin=ORIGIN, wall_x=WALL_X, half_fov_deg=(25, 20), n=(120, 90)) -> np.ndarray:
    """Nx3 world points where rays from `origin` (a fan of yaw x pitch angles) meet the plane
    x = wall_x: a noise-free depth scan of a wall."""
    yaw = np.radians(np.linspace(-half_fov_deg[0], half_fov_deg[0], n[0]))
    pitch = np.radians(np.linspace(-half_fov_deg[1], half_fov_deg[1], n[1]))
    yaw, pitch = np.meshgrid(yaw, pitch)
    directions = np.stack([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw),
                           np.sin(pitch)], axis=-1).reshape(-1, 3)
    return origin + directions * ((wall_x - origin[0]) / directions[:, :1])


@pytest.fixture(scope='module')
def wall_map() -> OctreeMap:
    octree_map = OctreeMap(OctreeConfig(resolution=RES))
    octree_map.insert(wall_scan(), ORIGIN)
    return octree_map


def test_wall_is_occupied_rays_are_free_and_behind_is_unknown(wall_map):
    on_wall = np.array([WALL_X, 0.1, 0.6])
    assert wall_map.is_occupied(on_wall) is True
    assert wall_map.occupancy(on_wall) == pytest.approx(0.7, abs=1e-6)  # one hit: prob_hit
    for x in (0.3, 1.0, 1.9):  # along the rays, in front of the wall
        assert wall_map.is_occupied([x, 0.0, 0.5]) is False
        assert wall_map.occupancy([x, 0.0, 0.5]) == pytest.approx(0.4, abs=1e-6)  # one miss
    assert wall_map.is_occupied([2.3, 0.0, 0.5]) is None  # behind the wall
    assert wall_map.occupancy([2.3, 0.0, 0.5]) is None
    assert wall_map.is_occupied([1.0, 0.0, 3.0]) is None  # outside the field of view
    occupied = wall_map.occupied_centers()
    assert np.all(np.floor(occupied[:, 0] / RES) == np.floor(WALL_X / RES))  # one voxel thick
    free = wall_map.free_centers()
    assert len(free) > 10 * len(occupied)
    assert free[:, 0].max() <= occupied[:, 0].min() + 1e-6  # nothing free behind the wall
    # centres sit on the voxel grid: coordinates are (index + 0.5) * resolution
    for centers in (occupied, free):
        offsets = centers / RES - 0.5
        assert np.allclose(offsets, np.round(offsets), atol=1e-6)
        assert len(np.unique(np.floor(centers / RES), axis=0)) == len(centers)
    assert np.array_equal(wall_map.labels(np.array([[WALL_X, 0.1, 0.6], [1.0, 0, 0.5],
                                                    [2.3, 0, 0.5]])), [1, 0, -1])


def test_bounds_memory_and_nodes(wall_map):
    low, high = wall_map.bounds()
    assert low[0] == pytest.approx(0.0, abs=1e-6) and high[0] == pytest.approx(2.05, abs=1e-6)
    assert np.all(low <= ORIGIN + 1e-6) and np.all(high > ORIGIN)
    assert wall_map.num_nodes() > wall_map.num_leaves() > 0
    assert wall_map.memory_bytes() > 1000
    assert OctreeMap().bounds() is None


def test_rays_beyond_max_range_only_mark_free_space():
    octree_map = OctreeMap(OctreeConfig(resolution=RES, max_range=1.5))
    octree_map.insert(wall_scan(), ORIGIN)
    assert len(octree_map.occupied_centers()) == 0
    assert octree_map.is_occupied([1.2, 0.0, 0.5]) is False
    assert octree_map.is_occupied([1.7, 0.0, 0.5]) is None


def test_prefilter_keeps_the_occupied_voxels_of_the_raw_cloud():
    points = wall_scan(n=(400, 300))
    raw = OctreeMap(OctreeConfig(prefilter=False))
    raw.insert(points, ORIGIN)
    filtered = OctreeMap()
    rays = filtered.insert(points, ORIGIN)
    assert rays < len(points) / 10
    assert np.array_equal(np.sort(filtered.occupied_centers(), axis=0),
                          np.sort(raw.occupied_centers(), axis=0))


def test_precision_and_recall_on_the_synthetic_room():
    """Noise-free frames with exact poses: occupied voxels against the true surfaces at 5 cm.

    Precision: occupied voxels that the true surface passes through (centre within half a voxel
    diagonal of it). Recall: voxels holding an observed surface point (within max_range) that
    are occupied. Keys use float32 like OctoMap, since the room's walls lie on voxel faces.
    """
    config = OctreeConfig(resolution=RES)
    sequence = SyntheticSequence(num_frames=90, noise=False, width=320, height=240)
    octree_map = OctreeMap(config)
    observed = set()
    for i in range(0, 90, 15):
        frame, T_world_cam = sequence.render(i), sequence.groundtruth.poses[i]
        points_cam = depth_to_points(frame.depth_m, frame.intrinsics.K)
        points_world = transform_points(T_world_cam, points_cam)
        octree_map.insert(points_world, T_world_cam[:3, 3])
        seen = points_world[np.linalg.norm(points_cam, axis=1) <= config.max_range]
        keys = np.floor(seen.astype(np.float32) / np.float32(RES)).astype(int)
        observed |= set(map(tuple, keys))
    occupied = octree_map.occupied_centers()
    precision = np.mean(sequence.scene.distance_to_surface(occupied) <= RES * np.sqrt(3) / 2)
    occupied_keys = set(map(tuple, np.floor(occupied / RES).astype(int)))
    recall = len(observed & occupied_keys) / len(observed)
    assert precision >= 0.9 and recall >= 0.9, (precision, recall)


def test_bt_round_trip_keeps_occupied_and_free_sets(wall_map, tmp_path):
    before = wall_map.occupancy([WALL_X, 0.1, 0.6])
    path = wall_map.save(tmp_path / 'map.bt')
    assert wall_map.occupancy([WALL_X, 0.1, 0.6]) == before  # saving does not change the map
    loaded = OctreeMap.load(path)
    assert loaded.resolution == pytest.approx(RES)
    for a, b in ((loaded.occupied_centers(), wall_map.occupied_centers()),
                 (loaded.free_centers(), wall_map.free_centers())):
        assert np.array_equal(np.sort(a, axis=0), np.sort(b, axis=0))
    # .bt stores one bit per voxel: loaded voxels hold the clamping probabilities
    assert loaded.occupancy([WALL_X, 0.1, 0.6]) == pytest.approx(0.97, abs=2e-3)
    assert loaded.occupancy([1.0, 0.0, 0.5]) == pytest.approx(0.12, abs=2e-3)
    assert loaded.is_occupied([2.3, 0.0, 0.5]) is None


def test_ot_round_trip_keeps_probabilities(wall_map, tmp_path):
    loaded = OctreeMap.load(wall_map.save(tmp_path / 'map.ot'))
    centres, _, log_odds = wall_map.leaves()
    centres_loaded, _, log_odds_loaded = loaded.leaves()
    assert np.array_equal(centres, centres_loaded)
    assert np.allclose(log_odds, log_odds_loaded)


def test_load_errors_name_the_file(tmp_path):
    with pytest.raises(DataError, match='missing.bt'):
        OctreeMap.load(tmp_path / 'missing.bt')
    (tmp_path / 'junk.bt').write_bytes(b'not an octree')
    with pytest.raises(DataError, match='junk.bt'):
        OctreeMap.load(tmp_path / 'junk.bt')


def test_rebuild_follows_moved_keyframes():
    """Two keyframes, both seeing the wall; a 'loop closure' moves the second by 0.5 m in y."""
    T_world_a = make_pose(np.eye(3), ORIGIN)
    T_world_b = make_pose(np.eye(3), ORIGIN + [0.0, 1.0, 0.0])
    keyframes = [(transform_points(invert(T), wall_scan(origin=T[:3, 3])), T)
                 for T in (T_world_a, T_world_b)]
    octree_map = OctreeMap()
    for points_cam, T_world_cam in keyframes:
        octree_map.insert_keyframe(points_cam, T_world_cam)
    before = octree_map.occupied_centers()
    shift = make_pose(np.eye(3), [-0.5, 0.0, 0.0])
    moved = [keyframes[0], (keyframes[1][0], shift @ keyframes[1][1])]
    seconds = octree_map.rebuild(moved)
    assert 0 < seconds < 5
    after = octree_map.occupied_centers()
    wall_x = np.floor(after[:, 0] / RES)
    # the second keyframe's wall now lies 0.5 m nearer; the first keyframe's is unchanged
    assert set(np.unique(wall_x)) == {np.floor(WALL_X / RES), np.floor((WALL_X - 0.5) / RES)}
    assert not np.array_equal(np.sort(before, axis=0), np.sort(after, axis=0))
    assert octree_map.is_occupied([WALL_X - 0.5, 1.0, 0.5]) is True
    assert octree_map.is_occupied([WALL_X, 1.3, 0.5]) is None  # only keyframe b saw it there

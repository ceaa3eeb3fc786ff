"""Mapping from a SLAM run on the synthetic room against its true geometry (issue: map accuracy).

The SLAM world is the first camera; T_map_world = the first ground-truth pose puts the maps in
the scene's frame (z up, floor at 0), so they can be compared with the analytic geometry.
"""
import threading
import time

import numpy as np
import pytest
from scipy.spatial import cKDTree

from kinect_slam.config import Config
from kinect_slam.datasets.synthetic import SyntheticSequence, render_view
from kinect_slam.geometry import depth_to_points, transform_points
from kinect_slam.mapping import dense
from kinect_slam.mapping.export import write_map_outputs
from kinect_slam.mapping.grid import OccupancyGrid2D
from kinect_slam.mapping.octree import OctreeMap
from kinect_slam.mapping.planning import astar_2d
from kinect_slam.slam import Slam


@pytest.fixture(scope='module')
def mapped():
    sequence = SyntheticSequence(num_frames=120, width=320, height=240)
    config = Config()
    config.set('mapping.mesh', False)
    slam = Slam(config, T_map_world=sequence.groundtruth.poses[0])
    for frame in sequence:
        slam.process(frame)
    slam.finish()
    return sequence, slam


def test_occupied_voxel_precision_and_recall(mapped):
    """Precision: occupied centres within half a voxel diagonal of the true surface. Recall: true
    surface points seen by the keyframes (where the sensor returned depth, within range) within
    half a voxel diagonal of an occupied centre."""
    sequence, slam = mapped
    octree, truth = slam.mapper.octree, sequence.groundtruth.poses
    tolerance = octree.resolution * np.sqrt(3) / 2
    occupied = octree.occupied_centers()
    precision = np.mean(sequence.scene.distance_to_surface(occupied) <= tolerance)
    seen = []
    for keyframe in slam.keyframes:
        T_world_cam = truth[keyframe.frame_index]
        _, true_depth = render_view(sequence.scene, T_world_cam, sequence.intrinsics)
        measured = slam.mapper.images[keyframe.id][1]
        points = depth_to_points(np.where(measured > 0, true_depth, 0), sequence.intrinsics.K, 4)
        points = points[np.linalg.norm(points, axis=1) <= slam.config.octree.max_range]
        seen.append(transform_points(T_world_cam, points))
    distance, _ = cKDTree(occupied).query(np.concatenate(seen))
    recall = np.mean(distance <= tolerance)
    print(f'precision {precision:.3f} recall {recall:.3f}')
    assert precision >= 0.9 and recall >= 0.9, (precision, recall)


def test_map_cloud_accuracy(mapped, tmp_path):
    sequence, slam = mapped
    written = write_map_outputs(tmp_path, slam.mapper, slam.keyframes)
    cloud = dense.read_geometry(written['cloud'])
    distance = sequence.scene.distance_to_surface(np.asarray(cloud.points))
    print(f'cloud RMSE {np.sqrt(np.mean(distance ** 2)):.4f} m')
    assert np.sqrt(np.mean(distance ** 2)) <= 0.015
    assert OctreeMap.load(written['octree']).num_leaves() > 0
    # the parts the mapper computed as the keyframes arrived make the cloud of their images
    mapper, cfg = slam.mapper, slam.config.mapping
    assert sorted(mapper.clouds_cam) == sorted(k.id for k in slam.keyframes)
    items = [(*mapper.images[k.id], mapper.T_map_world @ k.T_world_cam) for k in slam.keyframes]
    expected, _ = dense.cloud_arrays(items, voxel=cfg.cloud_voxel_m,
                                     max_depth=cfg.cloud_max_depth_m)
    assert np.array_equal(dense.read_cloud_ply(written['cloud'])[0], expected)


def true_obstacle_distance(scene, xy, low, high):
    """2D distance (m) from points to the walls and to boxes reaching into the band [low, high]."""
    (x0, y0, _), (x1, y1, _) = scene.bounds
    distance = np.minimum.reduce([xy[:, 0] - x0, x1 - xy[:, 0], xy[:, 1] - y0, y1 - xy[:, 1]])
    for box in scene.boxes:
        if box.center[2] + box.half[2] < low or box.center[2] - box.half[2] > high:
            continue
        c, s = np.cos(box.yaw), np.sin(box.yaw)
        d = xy - box.center[:2]
        local = np.abs(np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], 1))
        q = local - box.half[:2]
        outside = np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0)
        distance = np.minimum(distance, outside)
    return distance


def test_planned_path_is_safe_and_near_optimal(mapped):
    sequence, slam = mapped
    config = slam.config.grid
    grid = slam.mapper.grid()
    # start and goal: the traversable cells of the map nearest to two points across the room
    free = grid.cell_to_world(np.argwhere(grid.traversable()))
    start, goal = (free[np.argmin(np.linalg.norm(free - target, axis=1))]
                   for target in ([-2.7, -1.2], [-0.15, -0.6]))
    assert np.linalg.norm(goal - start) > 2.0
    plan = astar_2d(grid, start, goal)
    # collision-free against the true geometry inflated by the robot radius
    samples = np.concatenate([np.linspace(a, b, 20) for a, b in zip(plan.path_world[:-1],
                                                                     plan.path_world[1:])])
    clearance = true_obstacle_distance(sequence.scene, samples, config.floor_clearance,
                                       config.robot_height)
    assert clearance.min() >= config.robot_radius
    # the optimal path on the same grid made from the true geometry
    rows, cols = grid.cells.shape
    centres = grid.cell_to_world(np.argwhere(np.ones((rows, cols), bool)))
    true_distance = true_obstacle_distance(sequence.scene, centres, config.floor_clearance,
                                           config.robot_height)
    occupied = (true_distance <= grid.resolution / np.sqrt(2)).reshape(rows, cols)
    true_grid = OccupancyGrid2D(np.where(occupied, 100, 0).astype(np.int8), grid.resolution,
                                grid.origin, config.robot_radius)
    optimal = astar_2d(true_grid, start, goal)
    print(f'path {plan.length_m:.3f} m, optimal {optimal.length_m:.3f} m, '
          f'clearance {clearance.min():.3f} m')
    assert plan.length_m <= 1.05 * optimal.length_m, (plan.length_m, optimal.length_m)


def _moved(keyframes):
    from kinect_slam.geometry import exp_so3, make_pose
    for keyframe in keyframes:  # a loop closure moves the keyframes
        keyframe.T_world_cam = make_pose(exp_so3([0, 0, 0.05]), [0.1, 0, 0]) @ keyframe.T_world_cam


def test_rebuild_in_background_equals_a_fresh_map():
    """A rebuild after poses moved, with a keyframe arriving meanwhile, gives the same octree as
    inserting every keyframe at its final pose into a new map."""
    from types import SimpleNamespace

    from kinect_slam.mapping.mapper import Mapper
    sequence = SyntheticSequence(num_frames=40, width=160, height=120)
    frames = [sequence.render(i) for i in range(0, 40, 8)]
    keyframes = [SimpleNamespace(id=i, T_world_cam=sequence.groundtruth.poses[f.index])
                 for i, f in enumerate(frames)]
    mapper = Mapper(Config())
    for keyframe, frame in zip(keyframes[:4], frames[:4]):
        mapper.add_keyframe(keyframe, frame)
    _moved(keyframes[:4])
    mapper.rebuild(keyframes[:4])
    mapper.add_keyframe(keyframes[4], frames[4])  # tracking goes on during the rebuild
    mapper.wait()
    fresh = Mapper(Config())
    for keyframe, frame in zip(keyframes, frames):
        fresh.add_keyframe(keyframe, frame)
    key = lambda centres: set(map(tuple, np.round(centres / 0.05).astype(int)))  # noqa: E731
    assert key(mapper.octree.occupied_centers()) == key(fresh.octree.occupied_centers())
    assert key(mapper.octree.free_centers()) == key(fresh.octree.free_centers())
    assert len(mapper.rebuild_ms) == 1


def test_the_map_follows_keyframes_that_moved_beyond_its_tolerance():
    """follow() rebuilds when a keyframe's points moved more than mapping.rebuild_tolerance
    voxels since insertion (the map then equals a fresh one at the new poses) and not when
    they moved less (the map keeps the poses it was built with, so that small changes do not
    add up unseen): a keyframe's points move by up to |t| + angle x their farthest depth."""
    from types import SimpleNamespace

    from kinect_slam.geometry import exp_so3, make_pose
    from kinect_slam.mapping.mapper import Mapper
    sequence = SyntheticSequence(num_frames=40, width=160, height=120)
    frames = [sequence.render(i) for i in range(0, 40, 10)]
    keyframes = [SimpleNamespace(id=i, T_world_cam=sequence.groundtruth.poses[f.index].copy())
                 for i, f in enumerate(frames)]
    mapper = Mapper(Config())  # 5 cm voxels, tolerance 0.25 of a voxel: 12.5 mm
    for keyframe, frame in zip(keyframes, frames):
        mapper.add_keyframe(keyframe, frame)
    mapper.wait()
    before = mapper.octree.occupied_centers()
    assert mapper.moved_m(keyframes) == 0.0 and not mapper.follow(keyframes, wait=True)
    reach = np.linalg.norm(mapper.points_cam[2], axis=1).max()
    angle = 0.004 / reach  # 4 mm at the farthest point
    keyframes[2].T_world_cam = keyframes[2].T_world_cam @ make_pose(exp_so3([0, angle, 0]),
                                                                    [0.004, 0, 0])
    assert 0.007 < mapper.moved_m(keyframes) < 0.009
    assert not mapper.follow(keyframes, wait=True)
    np.testing.assert_array_equal(mapper.octree.occupied_centers(), before)
    # a further 1 cm: about 15 mm from the pose in the map (10 mm from the last check)
    keyframes[2].T_world_cam = keyframes[2].T_world_cam @ make_pose(np.eye(3), [0, 0.01, 0])
    assert mapper.moved_m(keyframes) > 0.0125
    assert mapper.follow(keyframes, wait=True)
    assert mapper.moved_m(keyframes) == 0.0 and mapper.metrics()['octree_rebuilds_skipped'] == 2
    fresh = Mapper(Config())
    for keyframe, frame in zip(keyframes, frames):
        fresh.add_keyframe(keyframe, frame)
    key = lambda centres: set(map(tuple, np.round(centres / 0.05).astype(int)))  # noqa: E731
    assert key(mapper.octree.occupied_centers()) == key(fresh.octree.occupied_centers())
    assert key(mapper.octree.occupied_centers()) != key(before)


@pytest.mark.parametrize('attempt, held', [(0, True), (1, False), (2, False)])
def test_queued_inserts_and_a_rebuild_give_each_keyframe_once(attempt, held):
    """Keyframes still queued for the insertion worker when a rebuild starts, and one arriving
    during it, end up exactly once at their final poses. held: the worker is kept from
    inserting until the rebuild has been swapped in; otherwise the threads race freely."""
    from types import SimpleNamespace

    from kinect_slam.mapping.mapper import Mapper
    sequence = SyntheticSequence(num_frames=40, width=160, height=120)
    frames = [sequence.render(i) for i in range(attempt, 40, 8)]
    keyframes = [SimpleNamespace(id=i, T_world_cam=sequence.groundtruth.poses[f.index])
                 for i, f in enumerate(frames)]
    mapper = Mapper(Config())
    if held:
        mapper._worker = threading.current_thread()  # a busy worker: nothing gets inserted
    for keyframe, frame in zip(keyframes[:4], frames[:4]):
        mapper.add_keyframe(keyframe, frame)
    _moved(keyframes[:4])
    mapper.rebuild(keyframes[:4])
    if held:
        assert len(mapper._queue) == 4
        rebuilding = mapper._rebuilding
        rebuilding.join()
        assert not mapper._queue  # the new map holds them: dropped from the queue
        mapper._worker = None
    mapper.add_keyframe(keyframes[4], frames[4])
    mapper.wait()
    assert not mapper._queue and mapper.insert_errors == 0
    fresh = Mapper(Config())
    for keyframe, frame in zip(keyframes, frames):
        fresh.add_keyframe(keyframe, frame)
    key = lambda centres: set(map(tuple, np.round(centres / 0.05).astype(int)))  # noqa: E731
    assert key(mapper.octree.occupied_centers()) == key(fresh.octree.occupied_centers())
    # one insertion per keyframe: the log-odds equal the fresh map's, not just the labels
    np.testing.assert_allclose(np.sort(mapper.octree.leaves()[2]),
                               np.sort(fresh.octree.leaves()[2]))


def test_insertion_worker_reports_a_bad_keyframe_and_goes_on():
    from types import SimpleNamespace

    from kinect_slam.mapping.mapper import Mapper
    sequence = SyntheticSequence(num_frames=10, width=160, height=120)
    frames = [sequence.render(i) for i in (0, 5)]
    bad = np.full((4, 4), np.nan)
    mapper = Mapper(Config())
    mapper.add_keyframe(SimpleNamespace(id=0, T_world_cam=bad), frames[0])
    mapper.add_keyframe(SimpleNamespace(id=1, T_world_cam=sequence.groundtruth.poses[5]),
                        frames[1])
    octree = mapper.octree
    assert mapper.insert_errors == 1 and len(octree.occupied_centers()) > 0
    assert mapper.metrics()['octree_insert_errors'] == 1


def _keyframes_and_frames(count: int):
    """Keyframes (poses in the first camera's frame, as SLAM's world) and their frames."""
    from types import SimpleNamespace

    from kinect_slam.geometry import invert
    sequence = SyntheticSequence(num_frames=8 * count, width=160, height=120)
    frames = [sequence.render(i) for i in range(0, 8 * count, 8)]
    T_first = invert(sequence.groundtruth.poses[0])
    keyframes = [SimpleNamespace(id=i, T_world_cam=T_first @ sequence.groundtruth.poses[f.index])
                 for i, f in enumerate(frames)]
    return keyframes, frames


def _hold_rebuilds(mapper) -> threading.Event:
    """Keep the mapper's rebuild threads from inserting until the returned event is set."""
    gate = threading.Event()
    insert = mapper._insert_counted

    def held_while_rebuilding(*args):
        if threading.current_thread().name == 'kinect_slam-octree-rebuild':
            assert gate.wait(10)
        return insert(*args)

    mapper._insert_counted = held_while_rebuilding
    return gate


def test_loop_closures_faster_than_a_rebuild_do_not_starve_it():
    """Rebuilds asked for while one runs do not cancel it: it is swapped in, and one more
    follows from the poses of then, which equals a fresh map at the final poses."""
    from kinect_slam.mapping.mapper import Mapper
    keyframes, frames = _keyframes_and_frames(4)
    mapper = Mapper(Config())
    for keyframe, frame in zip(keyframes, frames):
        mapper.add_keyframe(keyframe, frame)
    mapper.wait()
    gate = _hold_rebuilds(mapper)
    _moved(keyframes)
    mapper.rebuild()
    for _ in range(3):  # three more loop closures while the first rebuild runs
        _moved(keyframes)
        mapper.rebuild()
    assert mapper.rebuild_ms == [] and mapper._rebuild_requested
    gate.set()
    mapper.wait()
    assert len(mapper.rebuild_ms) == 2 and mapper.version == len(keyframes) + 2
    np.testing.assert_allclose(np.sort(mapper.octree.leaves()[2]),
                               np.sort(_fresh_map(None, keyframes, frames).leaves()[2]))


def test_a_bad_keyframe_does_not_stop_rebuilds_or_levelling():
    from kinect_slam.mapping.mapper import Mapper
    keyframes, frames = _keyframes_and_frames(4)
    keyframes[1].T_world_cam = np.full((4, 4), np.nan)
    mapper = Mapper(Config())
    for keyframe, frame in zip(keyframes, frames):
        mapper.add_keyframe(keyframe, frame)
    mapper.wait()
    assert mapper.insert_errors == 1
    mapper.rebuild(wait=True)
    assert len(mapper.rebuild_ms) == 1 and mapper.insert_errors == 2
    assert mapper.level_to_floor(keyframes, wait=True)
    assert len(mapper.rebuild_ms) == 2 and mapper.floor['keyframes'] == 3


def _assert_same_map(octree, reference):
    """The same leaves: centres and log-odds, in any order."""
    def table(map_):
        centres, _, log_odds = map_.leaves()
        rows = np.column_stack([np.round(centres, 6), log_odds])
        return rows[np.lexsort(rows.T[::-1])]
    a, b = table(octree), table(reference)
    assert a.shape == b.shape, (a.shape, b.shape)
    np.testing.assert_allclose(a, b, atol=1e-5)


def _fresh_map(T_map_world, keyframes, frames):
    from kinect_slam.mapping.mapper import Mapper
    fresh = Mapper(Config(), T_map_world)
    for keyframe, frame in zip(keyframes, frames):
        fresh.add_keyframe(keyframe, frame)
    return fresh.octree


@pytest.mark.parametrize('queued_across_swap', [False, True])
def test_levelling_changes_the_frame_and_the_map_together(queued_across_swap):
    """While the octree is rebuilt in the floor's frame, the old map and its frame stay in
    place: a keyframe arriving meanwhile enters the old map in the old frame (or stays queued
    across the swap) and ends in the new map in the new frame; map and frame change together."""
    from kinect_slam.mapping.mapper import Mapper
    keyframes, frames = _keyframes_and_frames(5)
    mapper = Mapper(Config())
    for keyframe, frame in zip(keyframes[:4], frames[:4]):
        mapper.add_keyframe(keyframe, frame)
    mapper.wait()
    old_frame = mapper.T_map_world.copy()
    gate = _hold_rebuilds(mapper)
    assert mapper.level_to_floor(keyframes[:4])
    assert mapper.levelling and mapper.floor is None
    np.testing.assert_array_equal(mapper.T_map_world, old_frame)
    if queued_across_swap:  # a busy worker: keyframe 4 waits in the queue until after the swap
        finished = threading.Thread(target=lambda: None)
        finished.start()
        finished.join()
        mapper._worker = finished
    mapper.add_keyframe(keyframes[4], frames[4])
    if not queued_across_swap:
        assert spin_wait(lambda: not mapper._queue and mapper._worker is None)
        with mapper._lock:  # the old map, in the old frame, with keyframe 4
            _assert_same_map(mapper._octree, _fresh_map(old_frame, keyframes, frames))
    gate.set()
    mapper._rebuilding.join()
    assert len(mapper._queue) == int(queued_across_swap)
    mapper.wait()
    assert not mapper.levelling and mapper.floor['keyframes'] == 4
    assert not np.allclose(mapper.T_map_world, old_frame)
    _assert_same_map(mapper.octree, _fresh_map(mapper.T_map_world, keyframes, frames))


def test_a_failed_levelling_leaves_the_frame_as_it_was(monkeypatch):
    import kinect_slam.mapping.mapper as mapping
    from kinect_slam.mapping.mapper import Mapper
    keyframes, frames = _keyframes_and_frames(5)
    mapper = Mapper(Config())
    for keyframe, frame in zip(keyframes, frames):
        mapper.add_keyframe(keyframe, frame)
    mapper.wait()
    old_frame = mapper.T_map_world.copy()
    build = mapping.OctreeMap

    def no_memory_on_the_rebuild_thread(*args, **kwargs):
        if threading.current_thread().name == 'kinect_slam-octree-rebuild':
            raise MemoryError('injected')
        return build(*args, **kwargs)

    monkeypatch.setattr(mapping, 'OctreeMap', no_memory_on_the_rebuild_thread)
    assert mapper.level_to_floor(keyframes, wait=True)
    assert mapper.floor is None and not mapper.levelling and mapper.insert_errors == 1
    np.testing.assert_array_equal(mapper.T_map_world, old_frame)
    _assert_same_map(mapper.octree, _fresh_map(old_frame, keyframes, frames))


def spin_wait(condition, timeout=10.0):
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


# --- the map frame on the floor -------------------------------------------------------------

def _plane_points(rng, n, centre, u, v, extent):
    a, b = rng.uniform(-extent, extent, (2, n))
    return np.asarray(centre) + a[:, None] * np.asarray(u) + b[:, None] * np.asarray(v)


def test_the_floor_search_finds_the_nearest_points_a_k_d_tree_finds():
    """floor._nearest (OpenCV's float32 brute force, ordered in float64; no scipy.spatial
    import in a run) against cKDTree: the same neighbours in the same order, on a thin
    floor-like slab and with k beyond the points."""
    from kinect_slam.mapping.floor import _nearest
    rng = np.random.default_rng(4)
    for count, k in ((10000, 48), (2000, 48), (30, 48)):
        points = rng.normal(size=(count, 3)) * [2.0, 0.01, 3.0]
        queries = points[rng.integers(0, count, 300)]
        expected = cKDTree(points).query(queries, k=min(k, count))[1]
        assert np.array_equal(_nearest(points, queries, k), expected), count


def test_floor_is_the_lowest_level_plane_not_the_largest():
    """A table top holding four times the floor's points, and walls, around a floor at z = 0;
    the up guess is 15 degrees off (a camera looking down)."""
    from kinect_slam.geometry import exp_so3
    from kinect_slam.mapping.floor import estimate_floor
    rng = np.random.default_rng(0)
    floor = _plane_points(rng, 1000, [0, 0, 0], [1, 0, 0], [0, 1, 0], 2.0)
    table = _plane_points(rng, 4000, [0.5, 0, 0.72], [1, 0, 0], [0, 1, 0], 0.6)
    walls = np.concatenate([_plane_points(rng, 2500, [2.5, 0, 1.2], [0, 1, 0], [0, 0, 1], 1.2),
                            _plane_points(rng, 2500, [0, 2.5, 1.2], [1, 0, 0], [0, 0, 1], 1.2)])
    points = np.concatenate([floor, table, walls]) + rng.normal(0, 0.005, (10000, 3))
    up = exp_so3([np.radians(15), 0, 0]) @ [0, 0, 1]
    normal, offset, fraction = estimate_floor(points, up, cameras=[[0, 0, 1.5]])
    assert np.degrees(np.arccos(normal[2])) < 0.5 and abs(offset) < 0.01
    assert fraction == pytest.approx(0.1, abs=0.01)
    assert estimate_floor(walls, up) is None                # no level surface at all
    assert estimate_floor(points, up, cameras=[[0, 0, 0.1]]) is None   # camera not above it


def test_offline_map_frame_is_levelled_on_the_floor():
    """The synthetic sweep's first camera looks 9 degrees down from 1.33 m: after a few
    keyframes the map frame's z is the scene's up and its z = 0 the scene's floor."""
    from kinect_slam.geometry import invert
    sequence = SyntheticSequence(num_frames=40, width=320, height=240)
    config = Config()
    config.loop_closure.enabled = False
    slam = Slam(config)
    for index in range(len(sequence)):
        slam.process(sequence.render(index))
    slam.finish()
    mapper = slam.mapper
    assert mapper.floor is not None and not mapper.frame_given
    T_map_scene = mapper.T_map_world @ invert(sequence.groundtruth.poses[0])
    assert np.degrees(np.arccos(np.clip(T_map_scene[2, 2], -1, 1))) < 1.0
    assert abs(T_map_scene[2, 3]) < 0.03      # the scene's floor (z = 0) is the map's
    true_height = sequence.groundtruth.poses[0][2, 3]
    assert mapper.floor['camera_height_m'] == pytest.approx(true_height, abs=0.03)
    assert slam.metrics()['floor'] == mapper.floor
    # the octree was rebuilt in the levelled frame: its fullest layer of occupied voxels is the
    # floor, on one side or the other of z = 0
    layers, counts = np.unique(np.round(mapper.octree.occupied_centers()[:, 2], 3),
                               return_counts=True)
    assert abs(layers[np.argmax(counts)]) < 0.03


def test_given_map_frame_is_kept():
    sequence = SyntheticSequence(num_frames=25, width=160, height=120)
    config = Config()
    config.loop_closure.enabled = False
    T_map_world = sequence.groundtruth.poses[0]
    slam = Slam(config, T_map_world=T_map_world)
    for index in range(len(sequence)):
        slam.process(sequence.render(index))
    slam.finish()
    np.testing.assert_array_equal(slam.mapper.T_map_world, T_map_world)
    assert slam.mapper.floor is None


def test_teddy_map_frame_up_agrees_with_the_motion_capture(teddy_folder):
    """Handheld, looking ~20 degrees down at a floor: the floor's normal is the motion-capture
    frame's up (z) within a few degrees."""
    from kinect_slam.datasets import open_sequence
    from kinect_slam.io.trajectory import read_tum_trajectory
    config = Config()
    config.loop_closure.enabled = False
    config.mapping.keep_images = False
    slam = Slam(config)
    for index, frame in enumerate(open_sequence(teddy_folder)):
        if index == 40:
            break
        slam.process(frame)
    slam.finish()
    assert slam.mapper.floor is not None
    groundtruth = read_tum_trajectory(teddy_folder / 'groundtruth.txt')
    first = int(np.argmin(np.abs(groundtruth.stamps - slam.trajectory().stamps[0])))
    up_world = groundtruth.poses[first][:3, :3].T @ [0.0, 0.0, 1.0]   # in the first camera
    map_up_world = slam.mapper.T_map_world[2, :3]
    assert np.degrees(np.arccos(np.clip(map_up_world @ up_world, -1, 1))) < 4.0


def test_a_table_taken_for_the_floor_early_is_corrected_at_the_end():
    """The first keyframes see a table top 0.8 m below the camera (and walls), later ones the
    floor 1.5 m below: the second look, with every keyframe, moves the map frame down to it."""
    from types import SimpleNamespace

    from kinect_slam.mapping.mapper import Mapper
    rng = np.random.default_rng(4)
    # optical frame of the (level) first camera: x right, y down, z forward
    table = _plane_points(rng, 3000, [0, 0.8, 1.5], [1, 0, 0], [0, 0, 1], 0.5)
    floor = _plane_points(rng, 3000, [0, 1.5, 2.5], [1, 0, 0], [0, 0, 1], 1.5)
    wall = _plane_points(rng, 3000, [0, -0.35, 3.5], [1, 0, 0], [0, 1, 0], 1.0)  # above it
    floor = floor[np.abs(floor[:, 0]) > 0.6]          # the floor is not seen under the table
    mapper = Mapper(Config())
    keyframes = [SimpleNamespace(id=i, T_world_cam=np.eye(4)) for i in range(6)]
    for keyframe in keyframes:
        seen = [table, wall] + ([floor] if keyframe.id >= 3 else [])
        mapper.points_cam[keyframe.id] = np.concatenate(seen).astype(np.float32)
    assert mapper.level_to_floor(keyframes[:3], wait=True)
    assert mapper.floor['camera_height_m'] == pytest.approx(0.8, abs=0.01)
    assert not mapper.level_to_floor(keyframes[:3], wait=True, lower_by_m=0.1)
    assert mapper.level_to_floor(keyframes, wait=True, lower_by_m=0.1)
    assert mapper.floor['camera_height_m'] == pytest.approx(1.5, abs=0.01)
    assert not mapper.level_to_floor(keyframes, wait=True, lower_by_m=0.1)   # nothing lower
    np.testing.assert_allclose(mapper.T_map_world[:3, :3] @ [0, -1, 0], [0, 0, 1], atol=1e-3)


def test_snapshot_gives_the_cloud_and_grid_of_one_octree():
    from types import SimpleNamespace

    from kinect_slam.mapping.mapper import Mapper
    sequence = SyntheticSequence(num_frames=20, width=160, height=120)
    mapper = Mapper(Config(), T_map_world=sequence.groundtruth.poses[0])
    centers, grid, why = mapper.snapshot()
    assert len(centers) == 0 and grid is None and 'no occupied' in why
    for index in (0, 10):
        keyframe = SimpleNamespace(id=index, T_world_cam=sequence.groundtruth.poses[index])
        mapper.add_keyframe(keyframe, sequence.render(index))
    mapper.wait()
    centers, grid, why = mapper.snapshot()
    assert why is None
    np.testing.assert_array_equal(centers, mapper.octree.occupied_centers())
    np.testing.assert_array_equal(grid.cells, mapper.grid().cells)
    np.testing.assert_array_equal(grid.origin, mapper.grid().origin)

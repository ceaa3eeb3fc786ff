"""The native octree helper against pyoctomap: the sorted insertion against OctoMap's own
insertPointCloud, the leaf listing against pyoctomap's leaf iterator.

The insertions must leave the same tree: `OcTree.write()` serializes every node (structure,
pruning and log-odds of inner nodes and leaves), so equal bytes mean equal trees.
"""
import dataclasses
import logging
import threading

import cv2
import numpy as np
import pytest

from kinect_slam.datasets.synthetic import SyntheticSequence
from kinect_slam.geometry import depth_to_points, interpolate_pose, transform_points
from kinect_slam.io.trajectory import read_tum_trajectory
from kinect_slam.mapping import octree_native
from kinect_slam.mapping.octree import OctreeConfig, OctreeMap
from kinect_slam.types import TUM_INTRINSICS


def tree_bytes(octree_map: OctreeMap) -> bytes:
    return octree_map._tree.write()


def insert_both(config: OctreeConfig, clouds) -> tuple[OctreeMap, OctreeMap, list, list]:
    """The clouds (world points, origin) into a sorted and an OctoMap-inserted map."""
    fast = OctreeMap(config)
    reference = OctreeMap(dataclasses.replace(config, sorted_insert=False))
    fast_rays, reference_rays = [], []
    for i, (points, origin) in enumerate(clouds):
        fast_rays.append(fast.insert(points, origin))
        assert fast.last_insert is not None  # by the helper, the first into the empty tree too
        reference_rays.append(reference.insert(points, origin))
        assert reference.last_insert is None
        if i == 0:  # the path to the origin's voxel made first: the same tree
            assert tree_bytes(fast) == tree_bytes(reference)
    return fast, reference, fast_rays, reference_rays


def test_an_empty_tree_the_helper_declines_stays_empty():
    """Into an empty tree: no finite point, or a point beyond the helper's 1e6 m, leaves the
    tree as it was (the path the helper makes first is removed); OctoMap inserts what it can.
    A cloud that updates no voxel (every ray within the origin's voxel; points beyond the
    tree's keys) leaves it empty, as insertPointCloud does."""
    import pyoctomap
    helper = octree_native.helper()
    for points in (np.full((3, 3), np.nan), np.array([[1e7, 0.0, 0.0], [0.5, 0.2, 1.0]])):
        tree = pyoctomap.OcTree(0.05)
        assert helper.insert(tree, points, np.zeros(3), 5.0) is None
        assert tree.size() == 0 and not tree.getRoot()._get_ptr_addr()
    origin = np.array([0.01, 0.01, 0.01])
    for points, max_range in ((np.array([[0.5, 0.2, 1.0], [-1.0, 0.3, 2.0]]), 0.02),
                              (np.array([[2000.0, 0.0, 0.0]]), -1.0)):
        tree, reference = pyoctomap.OcTree(0.05), pyoctomap.OcTree(0.05)
        assert helper.insert(tree, points, origin, max_range) is not None
        reference.insertPointCloud(points, origin, max_range=max_range)
        assert tree.size() == reference.size() == 0 and tree.write() == reference.write()
    fast, reference = OctreeMap(OctreeConfig()), OctreeMap(OctreeConfig(sorted_insert=False))
    for octree_map in (fast, reference):
        octree_map.insert(np.array([[1e7, 0.0, 0.0], [0.5, 0.2, 1.0]]), np.zeros(3))
    assert fast.last_insert is None and tree_bytes(fast) == tree_bytes(reference)


@pytest.fixture(scope='module')
def synthetic_clouds():
    """World clouds of a noisy synthetic sweep (320x240, every 12th of 96 frames)."""
    sequence = SyntheticSequence(num_frames=96, noise=True, width=320, height=240)
    clouds = []
    for i in range(0, 96, 12):
        frame, T = sequence.render(i), sequence.groundtruth.poses[i]
        clouds.append((transform_points(T, depth_to_points(frame.depth_m, frame.intrinsics.K)),
                       T[:3, 3]))
    return clouds


def test_the_helper_is_built_and_passes_its_checks():
    assert octree_native.library_path() is not None, 'run ./run.sh setup (needs g++)'
    assert octree_native.helper() is not None


@pytest.mark.parametrize('config', [
    OctreeConfig(),
    OctreeConfig(resolution=0.1, max_range=0.0, prefilter=False),  # unlimited range, raw rays
    OctreeConfig(resolution=0.04, max_range=2.5, prob_hit=0.9, prob_miss=0.3, clamp_min=0.2,
                 clamp_max=0.9),
], ids=['defaults', 'unlimited-raw', 'other-probabilities'])
def test_same_tree_as_octomap_on_a_synthetic_sweep(synthetic_clouds, config):
    fast, reference, fast_rays, reference_rays = insert_both(config, synthetic_clouds)
    assert fast_rays == reference_rays  # the C++ prefilter keeps the points numpy's keeps
    assert tree_bytes(fast) == tree_bytes(reference)
    stats = fast.last_insert
    assert stats.updated <= stats.free_voxels + stats.occupied_voxels
    assert fast.num_nodes() == reference.num_nodes() > 1000


def test_same_tree_as_octomap_on_teddy(teddy_folder):
    groundtruth = read_tum_trajectory(teddy_folder / 'groundtruth.txt')
    rows = [line.split() for line in (teddy_folder / 'depth.txt').read_text().splitlines()
            if line.strip() and not line.startswith('#')]
    K = TUM_INTRINSICS['freiburg3'].K
    clouds = []
    for stamp_text, name in rows[5:150:20]:
        stamp = float(stamp_text)
        after = int(np.searchsorted(groundtruth.stamps, stamp))
        t0, t1 = groundtruth.stamps[after - 1], groundtruth.stamps[after]
        T = interpolate_pose(groundtruth.poses[after - 1], groundtruth.poses[after],
                             (stamp - t0) / (t1 - t0))
        depth = cv2.imread(str(teddy_folder / name), cv2.IMREAD_UNCHANGED) / 5000.0
        clouds.append((transform_points(T, depth_to_points(depth, K, stride=2)), T[:3, 3]))
    fast, reference, fast_rays, reference_rays = insert_both(OctreeConfig(), clouds)
    assert fast_rays == reference_rays
    assert tree_bytes(fast) == tree_bytes(reference)
    assert fast.last_insert.updated < fast.last_insert.free_voxels  # clamped voxels skipped


def test_leaves_are_those_of_pyoctomaps_iterator(synthetic_clouds):
    octree_map = OctreeMap(OctreeConfig(resolution=0.04))
    for points, origin in synthetic_clouds:
        octree_map.insert(points, origin)
    native = octree_native.helper().leaves(octree_map._tree)
    iterated = octree_native.iterated_leaves(octree_map._tree)
    assert len(native[0]) == octree_map.num_leaves() > 10000
    assert octree_native.same_leaves(native, iterated)
    sizes = native[1]
    assert sizes.min() == pytest.approx(0.04) and sizes.max() > 0.04  # voxels and pruned leaves
    assert octree_native.same_leaves(octree_native.helper().leaves(OctreeMap()._tree),
                                      octree_native.iterated_leaves(OctreeMap()._tree))


def test_non_finite_points_are_dropped(synthetic_clouds):
    (points0, origin0), (points1, origin1) = synthetic_clouds[:2]
    damaged = points1.copy()
    damaged[::7, 0] = np.nan
    damaged[::11, 2] = np.inf
    fast = OctreeMap()
    fast.insert(points0, origin0)
    fast.insert(damaged, origin1)
    reference = OctreeMap(OctreeConfig(sorted_insert=False))
    reference.insert(points0, origin0)
    reference.insert(damaged[np.all(np.isfinite(damaged), axis=1)], origin1)
    assert fast.last_insert is not None
    assert tree_bytes(fast) == tree_bytes(reference)


def test_a_node_whose_children_were_all_deleted_is_a_leaf():
    """deleteNodeChild leaves the children array, empty: OctoMap then treats the node as a leaf
    (nodeHasChildren), and so must the helper (here the root, clamped occupied)."""
    import pyoctomap
    trees = []
    for _ in range(2):
        tree = pyoctomap.OcTree(0.1)
        for _ in range(10):
            tree.insertPointCloud(np.array([[2.0, 2.0, 2.0]]), np.array([2.01, 2.01, 2.01]))
        root = tree.getRoot()
        for i in range(8):
            if tree.getNodeChild(root, i)._get_ptr_addr():
                tree.deleteNodeChild(root, i)
        assert not tree.nodeHasChildren(root)
        trees.append(tree)
    points, origin = np.array([[2.02, 2.02, 2.02], [0.5, 0.2, 0.1]]), np.array([2.01, 2.01, 2.0])
    assert octree_native.helper().insert(trees[0], points, origin, -1.0) is not None
    trees[1].insertPointCloud(points, origin)
    assert trees[0].write() == trees[1].write()


def test_a_tree_with_a_bounding_box_limit_is_left_to_octomap(synthetic_clouds):
    """OctoMap's insertPointCloud clips rays to the tree's bounding box; the helper does not."""
    octree_map = OctreeMap()
    octree_map.insert(*synthetic_clouds[0])
    tree = octree_map._tree
    tree.setBBXMin(np.array([-1.0, -1.0, -1.0]))
    tree.setBBXMax(np.array([1.0, 1.0, 1.0]))
    tree.useBBXLimit(True)
    assert octree_native.helper().insert(tree, *synthetic_clouds[1], 4.0) is None
    tree.useBBXLimit(False)
    assert octree_native.helper().insert(tree, *synthetic_clouds[1], 4.0) is not None


def test_a_cloud_over_a_huge_box_is_left_to_octomap():
    """Unlimited range at 1 cm over a 10 m cube: more voxels than the helper's bitmap takes."""
    config = OctreeConfig(resolution=0.01, max_range=0.0)
    rng = np.random.default_rng(3)
    near = rng.uniform(-0.5, 0.5, (200, 3)) + [0, 0, 2]
    far = rng.uniform(-5, 5, (20, 3)) + [0, 0, 6]
    clouds = [(near, np.zeros(3)), (np.concatenate([near, far]), np.array([0.1, 0, 0]))]
    fast = OctreeMap(config)
    reference = OctreeMap(dataclasses.replace(config, sorted_insert=False))
    for i, (points, origin) in enumerate(clouds):
        fast.insert(points, origin)
        reference.insert(points, origin)
        assert (fast.last_insert is None) == (i == 1)  # the near cloud fits the bitmap
    assert tree_bytes(fast) == tree_bytes(reference)


@pytest.mark.parametrize('suffix, max_range', [('.ot', 4.0), ('.bt', 4.0), ('.bt', 1.0)])
def test_inserting_into_a_loaded_map(synthetic_clouds, tmp_path, suffix, max_range):
    """Inserting goes on from a loaded map in both ways alike. A .bt file of free space only
    (max_range 1 m: every ray is cut) loads with a stale root (occupied, above free leaves);
    loading brings the inner nodes up to date, as insertion expects. Seen again, the first
    cloud changes nothing (its voxels are clamped), so a stale root would stay."""
    config = OctreeConfig(max_range=max_range)
    first = OctreeMap(config)
    for points, origin in synthetic_clouds[:3]:
        first.insert(points, origin)
    path = first.save(tmp_path / f'map{suffix}')
    fast = OctreeMap.load(path, config)
    reference = OctreeMap.load(path, dataclasses.replace(config, sorted_insert=False))
    for points, origin in synthetic_clouds[:1] + synthetic_clouds[3:5]:
        fast.insert(points, origin)
        reference.insert(points, origin)
        assert fast.last_insert is not None
        assert tree_bytes(fast) == tree_bytes(reference)


def test_the_insertion_lets_other_threads_run(synthetic_clouds):
    """The helper releases the GIL: a Python thread keeps counting while a cloud goes in."""
    octree_map = OctreeMap(OctreeConfig(prefilter=False))  # raw rays: a long insertion
    octree_map.insert(*synthetic_clouds[0])
    counted, stop = [0], threading.Event()

    def count():
        while not stop.is_set():
            counted[0] += 1

    thread = threading.Thread(target=count)
    thread.start()
    try:
        points, origin = synthetic_clouds[1]
        helper = octree_native.helper()
        before = counted[0]
        stats = helper.insert(octree_map._tree, points, origin, 4.0)
        during = counted[0] - before
    finally:
        stop.set()
        thread.join()
    assert stats is not None and sum(stats.seconds.values()) > 0.005
    assert during > 1000


@pytest.mark.parametrize('mismatch', ['symbol', 'build'])
def test_without_the_helper_the_map_uses_octomap(monkeypatch, caplog, synthetic_clouds,
                                                 mismatch):
    """A helper that does not fit this pyoctomap (a symbol it cannot find) or this Python side
    (a build of another interface version) is refused with one warning, and OctreeMap inserts
    with OctoMap."""
    from kinect_slam.native import loaded_once
    monkeypatch.setattr(octree_native, 'helper', loaded_once(  # not loaded yet
        octree_native._load, 'octree: native helper unavailable (%s)'))
    if mismatch == 'symbol':
        monkeypatch.setitem(octree_native.SYMBOLS, 'expand_node', '_ZN7octomap_no_such_function')
        expected = 'no_such_function'
    else:
        monkeypatch.setattr(octree_native, 'ABI', octree_native.ABI + 1)
        expected = 'another version of its source'
    with caplog.at_level(logging.WARNING, logger='kinect_slam.mapping.octree_native'):
        assert octree_native.helper() is None
        assert octree_native.helper() is None
    warnings = [r.getMessage() for r in caplog.records if 'native helper' in r.getMessage()]
    assert len(warnings) == 1 and expected in warnings[0]
    octree_map = OctreeMap()
    for points, origin in synthetic_clouds[:2]:
        octree_map.insert(points, origin)
        assert octree_map.last_insert is None
    assert len(octree_map.occupied_centers()) > 100

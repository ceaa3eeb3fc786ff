"""The native octree helper `_octree_native.cpp`, through ctypes: fast insertion and leaf listing
for pyoctomap OcTrees.

Insertion: OctoMap's `insertPointCloud` updates the voxels its rays cross in the random order of
a hash set and keeps every inner node on every path up to date after each voxel. The helper
makes the same change to the same pyoctomap tree with OctoMap's own `updateNode`,
`updateNodeLogOdds`, `expandNode` and `pruneNode`: voxels sorted along the tree's depth-first
(Morton) order, the no-op updates of clamped voxels left out, and each inner node above a change
brought up to date once. The tree it leaves is the one `insertPointCloud` leaves, bit for bit;
on the teddy keyframes it takes less than a quarter of the time (benchmarks/bench_octree.py).

Leaves: the tree's leaves (key, depth, log-odds) in one walk over its nodes, instead of
pyoctomap's leaf iterator and a search per leaf from Python (OctreeMap.leaves).

Both calls release the GIL. The helper needs a C++ compiler at install time (setup.py builds it
as an optional extension) and the OctoMap of pyoctomap's wheel, whose functions it calls by their
C++ symbol names. Before first use, `helper()` checks that it finds them, that OctoMap's node
layout is the one the helper reads, and that it makes the tree insertPointCloud makes on test
scans. When any of this fails it says why once and returns None, and OctreeMap uses pyoctomap's
own insertPointCloud and leaf iterator.
"""
from __future__ import annotations

import ctypes
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyoctomap

from kinect_slam.native import HelperUnavailable, helper_path, load_helper, loaded_once

LIBRARY = '_octree_native'
# OctoMap 1.9-1.10, Itanium C++ ABI
_IMPL = 'OcTreeBaseImplINS_10OcTreeNodeENS_23AbstractOccupancyOcTreeEE'
SYMBOLS = {
    'update_node':
        '_ZN7octomap19OccupancyOcTreeBaseINS_10OcTreeNodeEE10updateNodeERKNS_9OcTreeKeyEfb',
    'update_node_log_odds':
        '_ZNK7octomap19OccupancyOcTreeBaseINS_10OcTreeNodeEE17updateNodeLogOddsEPS1_RKf',
    'expand_node':
        f'_ZN7octomap14{_IMPL}10expandNodeEPS1_',
    'prune_node':
        f'_ZN7octomap14{_IMPL}9pruneNodeEPS1_',
    'max_child_log_odds': '_ZNK7octomap10OcTreeNode18getMaxChildLogOddsEv',
}
ABI = 3  # ks_octree_abi() of a build whose interface matches this module
DONE, DECLINED, NO_MEMORY, NO_MEMORY_MIDWAY, ERROR, ERROR_MIDWAY = range(6)
TREE_DEPTH, TREE_MAX_VAL = 16, 32768  # OcTree's depth and the key of coordinate 0
PHASES = ('rays', 'sort', 'tree')


class _Request(ctypes.Structure):
    _fields_ = [('tree', ctypes.c_void_p), ('root', ctypes.c_void_p),
                ('update_node', ctypes.c_void_p), ('update_node_log_odds', ctypes.c_void_p),
                ('expand_node', ctypes.c_void_p), ('prune_node', ctypes.c_void_p),
                ('max_child_log_odds', ctypes.c_void_p),
                ('points', ctypes.c_void_p), ('count', ctypes.c_int64),
                ('prefilter', ctypes.c_int32),
                ('origin', ctypes.c_double * 3), ('max_range', ctypes.c_double),
                ('resolution', ctypes.c_double),
                ('hit_log_odds', ctypes.c_float), ('miss_log_odds', ctypes.c_float),
                ('clamp_min_log_odds', ctypes.c_float), ('clamp_max_log_odds', ctypes.c_float)]


class _Stats(ctypes.Structure):
    _fields_ = [('rays', ctypes.c_int64), ('free_voxels', ctypes.c_int64),
                ('occupied_voxels', ctypes.c_int64), ('updated', ctypes.c_int64),
                ('seconds', ctypes.c_double * 3)]


@dataclass
class InsertStats:
    """What one sorted insertion did: rays cast (points after the prefilter), voxels crossed
    (free) and hit (occupied), voxels changed (the others were clamped already), seconds per
    phase (see PHASES)."""

    rays: int
    free_voxels: int
    occupied_voxels: int
    updated: int
    seconds: dict[str, float]


class NativeHelper:
    """The loaded helper, bound to the OctoMap functions of pyoctomap's OcTree module."""

    def __init__(self, library: ctypes.CDLL, functions: dict[str, int]):
        self._insert = library.ks_octree_insert
        self._insert.restype = ctypes.c_int
        self._insert.argtypes = [ctypes.POINTER(_Request), ctypes.POINTER(_Stats)]
        self._leaves = library.ks_octree_leaves
        self._leaves.restype = ctypes.c_int64
        self._leaves.argtypes = [ctypes.c_void_p, ctypes.c_int64] + [ctypes.c_void_p] * 3
        self._functions = functions

    def leaves(self, tree) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every leaf of a pyoctomap OcTree: centres (N, 3) and edge sizes (N,) in metres, as
        OctoMap's leaf iterator gives them (float32 centres), and log-odds (N,)."""
        root = tree.getRoot()._get_ptr_addr()
        # room for every node (OcTree.size() is kept as a count; getNumLeafNodes would walk the
        # tree once more): leaves are a part of the nodes
        capacity = int(tree.size()) if root else 0
        keys = np.empty((capacity, 3), np.uint16)
        depths = np.empty(capacity, np.uint8)
        log_odds = np.empty(capacity, np.float32)
        count = int(self._leaves(root or None, capacity, keys.ctypes.data, depths.ctypes.data,
                                 log_odds.ctypes.data))
        if count > capacity:
            raise RuntimeError(f'octree: {count} leaves in a tree of {capacity} nodes')
        keys, depths, log_odds = keys[:count], depths[:count], log_odds[:count]
        # OcTreeBaseImpl::keyToCoord(key, depth) and getNodeSize(depth)
        cells = np.ldexp(1.0, TREE_DEPTH - depths.astype(np.int64))
        sizes = tree.getResolution() * cells
        centers = ((np.floor((keys.astype(np.float64) - TREE_MAX_VAL) / cells[:, None]) + 0.5)
                   * sizes[:, None]).astype(np.float32)
        centers[depths == 0] = 0.0  # the root stands for the whole tree, centred on 0
        return centers.astype(np.float64), sizes, log_odds.astype(np.float64)

    def insert(self, tree, points: np.ndarray, origin: np.ndarray, max_range: float,
               prefilter: bool = False) -> InsertStats | None:
        """Insert Nx3 world points seen from `origin` into a pyoctomap OcTree, as
        `tree.insertPointCloud(points, origin, max_range)` would (max_range < 0: unlimited).

        The tree's inner nodes must be up to date, as any insertion without lazy_eval leaves
        them (OctreeMap.load refreshes a loaded tree's). Non-finite points are dropped.
        prefilter: keep one endpoint per voxel first, as OctreeMap._one_endpoint_per_voxel does.
        None when the helper leaves this cloud to OctoMap (a tree with a bounding box limit,
        points or rays spanning more than 2^28 voxels, coordinates beyond 1e6 m); the tree is
        then unchanged. MemoryError when memory ran out, RuntimeError on another error (both
        after the tree is made consistent again if it was touched).

        An empty tree has no root for the helper to start from: the path to the origin's voxel
        is made first (updateNode with a log-odds change of 0), the voxel every ray starts in,
        which a cloud that updates any voxel updates once, as insertPointCloud updates a voxel
        it creates (the same tree, test_octree_native); when no voxel is updated the path is
        removed again. OctoMap's own insertion of a first cloud took 40-50 ms
        with the GIL held, at each rebuild of a run's map (2026-12-25).
        """
        points = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
        if tree.bbxSet():
            return None
        root = tree.getRoot()._get_ptr_addr()
        was_empty = not root
        if was_empty:
            origin = np.asarray(origin, dtype=np.float64).reshape(3)
            if not (np.all(np.isfinite(origin)) and np.isfinite(points).all(axis=1).any()):
                return None  # no ray: OctoMap's insertion leaves it empty
            tree.updateNode(origin, 0.0, False)
            root = tree.getRoot()._get_ptr_addr()
            if not root:  # the origin is outside the tree's keys
                return None
        request = _Request(
            tree=tree._get_ptr_addr(), root=root, points=points.ctypes.data, count=len(points),
            prefilter=bool(prefilter),
            origin=(ctypes.c_double * 3)(*np.asarray(origin, dtype=np.float64).reshape(3)),
            max_range=float(max_range), resolution=float(tree.getResolution()),
            hit_log_odds=tree.getProbHitLog(), miss_log_odds=tree.getProbMissLog(),
            clamp_min_log_odds=tree.getClampingThresMinLog(),
            clamp_max_log_odds=tree.getClampingThresMaxLog(), **self._functions)
        stats = _Stats()
        status = self._insert(ctypes.byref(request), ctypes.byref(stats))
        if was_empty and not (status == DONE and stats.free_voxels + stats.occupied_voxels):
            # no voxel updated (rays within the origin's voxel, beyond the keys), declined or
            # failed before touching it: the tree as it was, no node left of the path above
            tree.clear()
        if status == DECLINED:
            return None
        if status in (NO_MEMORY_MIDWAY, ERROR_MIDWAY):
            tree.updateInnerOccupancy()  # the voxels updated so far stay; inner nodes made valid
        if status in (NO_MEMORY, NO_MEMORY_MIDWAY):
            raise MemoryError('octree: out of memory inserting the cloud'
                              + (' (partly inserted)' if status == NO_MEMORY_MIDWAY else ''))
        if status != DONE:
            raise RuntimeError(f'octree: sorted insertion failed (status {status})')
        return InsertStats(int(stats.rays), int(stats.free_voxels), int(stats.occupied_voxels),
                           int(stats.updated), dict(zip(PHASES, stats.seconds)))


def library_path() -> Path | None:
    """The built helper next to this module, or None."""
    return helper_path(Path(__file__).parent, LIBRARY)


def _load() -> NativeHelper:
    library = load_helper(Path(__file__).parent, LIBRARY, 'ks_octree_abi', ABI)
    module = sys.modules[type(pyoctomap.OcTree(0.1)).__module__]
    try:
        octomap = ctypes.CDLL(module.__file__, mode=os.RTLD_NOLOAD)
        functions = {name: ctypes.cast(getattr(octomap, symbol), ctypes.c_void_p).value
                     for name, symbol in SYMBOLS.items()}
    except (OSError, AttributeError) as error:
        raise HelperUnavailable(f'OctoMap functions not found in {module.__file__}: {error}')
    native = NativeHelper(library, functions)
    _check(native, pyoctomap)
    return native


helper = loaded_once(_load, "octree: native helper unavailable (%s); using pyoctomap's "
                     'insertPointCloud and leaf iterator')


def _check(native: NativeHelper, pyoctomap) -> None:
    """Node layout as the helper reads it, the same tree as insertPointCloud on test scans, the
    same leaves as pyoctomap's iterator."""
    resolution, max_range = 0.1, 2.0
    scans = _test_scans()
    reference, sorted_tree = pyoctomap.OcTree(resolution), pyoctomap.OcTree(resolution)
    for number, (points, origin) in enumerate(scans):  # the first into the empty tree
        reference.insertPointCloud(points, origin, max_range=max_range)
        if number == 0:
            _check_layout(reference)
        if native.insert(sorted_tree, points, origin, max_range) is None:
            raise HelperUnavailable('the helper declined a test scan')
    if reference.write() != sorted_tree.write():
        raise HelperUnavailable('its tree differs from insertPointCloud on a test scan')
    if not same_leaves(native.leaves(reference), iterated_leaves(reference)):
        raise HelperUnavailable("its leaves differ from pyoctomap's leaf iterator on a test scan")


def iterated_leaves(tree) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """NativeHelper.leaves through pyoctomap's leaf iterator (slower; the fallback)."""
    centers, sizes, log_odds = [], [], []
    for leaf in tree.begin_leafs():
        center = leaf.getCoordinate()
        centers.append(center)
        sizes.append(leaf.getSize())
        log_odds.append(tree.search(center).getLogOdds())
    return (np.asarray(centers, dtype=float).reshape(-1, 3), np.asarray(sizes, dtype=float),
            np.asarray(log_odds, dtype=float))


def same_leaves(a, b) -> bool:
    """The same leaves, in whatever order."""
    def rows(leaves):
        centers, sizes, log_odds = leaves
        table = np.column_stack([centers, sizes, log_odds])
        return table[np.lexsort(table.T[::-1])]
    return a[0].shape == b[0].shape and np.array_equal(rows(a), rows(b))


def _check_layout(tree) -> None:
    """A node holds its children array, then its float log-odds (OcTreeDataNode<float>)."""
    pending, seen = [tree.getRoot()], 0
    while pending and seen < 200:
        node = pending.pop()
        seen += 1
        address = node._get_ptr_addr()
        children = ctypes.c_void_p.from_address(address).value
        log_odds = ctypes.c_float.from_address(address + 8).value
        if log_odds != np.float32(node.getLogOdds()) or bool(children) != tree.nodeHasChildren(
                node):
            raise HelperUnavailable('OctoMap node layout is not the one the helper reads')
        if children:
            for i in range(8):
                child = tree.getNodeChild(node, i)
                if ctypes.c_void_p.from_address(children + 8 * i).value != (
                        child._get_ptr_addr() or None):
                    raise HelperUnavailable('OctoMap node layout is not the one the helper reads')
                if child._get_ptr_addr():
                    pending.append(child)


def _test_scans() -> list[tuple[np.ndarray, np.ndarray]]:
    """Seven scans of a 3 m room from three origins in turn: walls on voxel faces and off them,
    a floor, points beyond max_range; the repeated views clamp and prune free space."""
    rng = np.random.default_rng(7)
    u, v = rng.uniform(-1.5, 1.5, (2, 400))
    walls = np.concatenate([
        np.stack([np.full_like(u, 1.5), u, v * 0.5 + 0.5], 1),         # x = 1.5: a voxel face
        np.stack([u, np.full_like(u, -1.37), v * 0.5 + 0.5], 1),
        np.stack([u, v, np.zeros_like(u)], 1),                          # floor, z = 0
        np.stack([np.full_like(u, -4.0), u * 2, v + 1.0], 1)])          # beyond max_range
    origins = [np.array([0.1, 0.2, 1.0]), np.array([0.3, -0.2, 1.1]), np.array([-0.4, 0.5, 0.9])]
    return [(np.ascontiguousarray(walls + rng.normal(0, 0.005, walls.shape)), origins[i % 3])
            for i in range(7)]

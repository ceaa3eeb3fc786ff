"""Occupancy octree of the map: the real OctoMap, through pyoctomap (only this module and its
helper octree_native import it).

Frames and units: every point, sensor origin, query and returned coordinate is in the world
frame, in metres. Voxels are axis-aligned cubes of edge `resolution`; OctoMap's grid puts voxel
faces at integer multiples of the resolution, so voxel (i, j, k) spans
[i, i+1) x [j, j+1) x [k, k+1) times the resolution and its centre is (index + 0.5) * resolution.

Each voxel holds the log-odds of being occupied. A depth cloud is inserted with the sensor origin:
OctoMap casts a ray from the origin to every endpoint, lowers the log-odds of the voxels the ray
crosses (`prob_miss`) and raises that of the endpoint's voxel (`prob_hit`), clamped to
[clamp_min, clamp_max]. A voxel is occupied when its probability is at least 0.5, free when below,
unknown when no ray has touched it. Leaves whose eight children agree are pruned into coarser
leaves, so one leaf may stand for 2^n x 2^n x 2^n voxels.

Insertion goes through the native helper (octree_native: the same tree as OctoMap's
insertPointCloud, about 4x faster) when it is built and `sorted_insert` is on, else through
insertPointCloud.
"""
from __future__ import annotations

import dataclasses
import functools
import logging
import os
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import numpy as np
import pyoctomap

from kinect_slam.config import OctreeConfig
from kinect_slam.errors import DataError
from kinect_slam.files import atomic_output
from kinect_slam.geometry import transform_points
from kinect_slam.mapping import octree_native
from kinect_slam.native import captured_stderr, display, native_path, noise_text
from kinect_slam.stats import distinct

log = logging.getLogger(__name__)

UNKNOWN, FREE, OCCUPIED = -1, 0, 1


def _locked(method):
    """Run the method holding the map's lock (the sorted insertion releases the GIL)."""
    @functools.wraps(method)
    def locked(self, *args, **kwargs):
        with self._lock:
            return method(self, *args, **kwargs)
    return locked


@dataclass
class VoxelGrid:
    """Dense copy of (part of) the octree at the finest resolution.

    state[i, j, k] (int8: -1 unknown, 0 free, 1 occupied) is the voxel whose minimum corner is
    origin + (i, j, k) * resolution (world frame, metres).
    """

    state: np.ndarray
    origin: np.ndarray
    resolution: float

    def index(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) integer voxel indices of Nx3 world points (may fall outside `state`)."""
        return np.floor((np.asarray(points, float) - self.origin) / self.resolution).astype(int)

    def centers(self, index: np.ndarray) -> np.ndarray:
        """(N, 3) world centres of (N, 3) voxel indices."""
        return self.origin + (np.asarray(index, float) + 0.5) * self.resolution

    def contains(self, index: np.ndarray) -> np.ndarray:
        """Boolean (N,) whether each (N, 3) index lies inside the grid."""
        index = np.atleast_2d(index)
        return np.all((index >= 0) & (index < self.state.shape), axis=1)


class OctreeMap:
    """OctoMap occupancy octree fed with keyframe depth clouds (world frame, metres).

    Thread-safe: inserts and queries take the map's lock, so a query waits for an insert in
    progress. Queries see every insert at once (inner nodes are kept up to date after each
    insert).
    """

    def __init__(self, config: OctreeConfig | None = None):
        self.config = config or OctreeConfig()
        if self.config.resolution <= 0:
            raise ValueError(f'octree resolution must be positive, got {self.config.resolution}')
        self._tree = self._new_tree(self.config.resolution)
        self._leaf_cache: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._lock = threading.RLock()
        # what the last insert() did, when the sorted insertion made it (else None)
        self.last_insert: octree_native.InsertStats | None = None

    def _new_tree(self, resolution: float):
        tree = pyoctomap.OcTree(float(resolution))
        self._apply_probabilities(tree)
        return tree

    def _apply_probabilities(self, tree) -> None:
        cfg = self.config
        tree.setProbHit(cfg.prob_hit)
        tree.setProbMiss(cfg.prob_miss)
        tree.setClampingThresMin(cfg.clamp_min)
        tree.setClampingThresMax(cfg.clamp_max)

    @property
    @_locked
    def resolution(self) -> float:
        """Edge of the finest voxel, metres."""
        return float(self._tree.getResolution())

    # ---- building -------------------------------------------------------------------------

    @_locked
    def insert(self, points_world: np.ndarray, origin_world: np.ndarray) -> int:
        """Insert one depth cloud: Nx3 world points measured from the sensor at `origin_world`.

        Rays longer than `max_range` are cut there and only mark free space. Non-finite points
        are dropped. Returns the number of rays cast (after the per-voxel prefilter).
        """
        rays, self.last_insert = self._insert(self._tree, points_world, origin_world)
        self._leaf_cache = None
        return rays

    def insert_keyframe(self, points_cam: np.ndarray, T_world_cam: np.ndarray) -> int:
        """Insert Nx3 points given in the camera frame, seen from the camera at T_world_cam."""
        T = np.asarray(T_world_cam, dtype=float)
        return self.insert(transform_points(T, np.asarray(points_cam, dtype=float)), T[:3, 3])

    def rebuild(self, keyframes: Iterable[tuple[np.ndarray, np.ndarray]]) -> float:
        """Rebuild the map from (points_cam Nx3, T_world_cam 4x4) pairs, e.g. after a loop closure.

        The new tree is built aside and swapped in at the end (an error midway leaves the old
        map as it was). Returns the time taken, seconds (wall clock).
        """
        start = time.perf_counter()
        tree = self._new_tree(self.config.resolution)
        count = 0
        for points_cam, T_world_cam in keyframes:
            T = np.asarray(T_world_cam, dtype=float)
            self._insert(tree, transform_points(T, np.asarray(points_cam, dtype=float)), T[:3, 3])
            count += 1
        with self._lock:
            self._tree = tree
            self._leaf_cache = None
        seconds = time.perf_counter() - start
        log.info('octree rebuilt from %d keyframes in %.2f s', count, seconds)
        return seconds

    @_locked
    def clear(self) -> None:
        """Forget everything (every voxel becomes unknown)."""
        self._tree.clear()
        self._leaf_cache = None

    def _insert(self, tree, points_world: np.ndarray, origin_world: np.ndarray
                ) -> tuple[int, octree_native.InsertStats | None]:
        """(rays cast, the sorted insertion's stats or None when OctoMap inserted)."""
        points = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
        origin = np.asarray(origin_world, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(origin)):
            raise ValueError(f'sensor origin must be finite, got {origin}')
        max_range = self.config.max_range if self.config.max_range > 0 else -1.0
        helper = octree_native.helper() if self.config.sorted_insert else None
        stats = None if helper is None else helper.insert(tree, points, origin, max_range,
                                                          prefilter=self.config.prefilter)
        if stats is not None:
            return stats.rays, stats
        # not built, or declined (a bounding box limit, a cloud over a huge box, coordinates
        # beyond 1e6 m, into an empty tree no finite point or an origin outside its keys):
        # OctoMap's insertion
        points = points[np.all(np.isfinite(points), axis=1)]
        if not len(points):
            return 0, None
        if self.config.prefilter:
            points = self._one_endpoint_per_voxel(points, origin)
        tree.insertPointCloud(np.ascontiguousarray(points), origin, max_range=max_range)
        return len(points), None

    def _one_endpoint_per_voxel(self, points: np.ndarray, origin: np.ndarray) -> np.ndarray:
        """Keep the first point in each voxel.

        Points beyond max_range give OctoMap free-space rays only; they are moved onto a sphere
        just outside max_range first, so that rays in nearly the same direction merge too.
        """
        resolution = self.config.resolution
        max_range = self.config.max_range
        if max_range > 0:
            offsets = points - origin
            ranges = np.linalg.norm(offsets, axis=1)
            far = ranges > max_range
            if np.any(far):
                points = points.copy()
                scale = (max_range + resolution) / ranges[far]
                points[far] = origin + offsets[far] * scale[:, None]
        # OctoMap's key of a point: floor(float32(coordinate) / resolution). Use the same rounding,
        # so that points on a voxel face (e.g. a wall at x = 3.0) are grouped as OctoMap will.
        keys = np.floor(points.astype(np.float32).astype(np.float64) * (1.0 / resolution))
        keys = keys.astype(np.int64)
        keys -= keys.min(axis=0)
        span = keys.max(axis=0) + 1
        codes = (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]
        _, first = np.unique(codes, return_index=True)
        return points[np.sort(first)]

    # ---- point queries ----------------------------------------------------------------------

    @_locked
    def occupancy(self, point: np.ndarray) -> float | None:
        """Occupancy probability of the voxel holding a world point; None when unknown."""
        node = self._tree.search(np.asarray(point, dtype=np.float64).reshape(3))
        return None if node is None else float(node.getOccupancy())

    @_locked
    def is_occupied(self, point: np.ndarray) -> bool | None:
        """True if the voxel holding a world point is occupied, False if free, None if unknown."""
        node = self._tree.search(np.asarray(point, dtype=np.float64).reshape(3))
        if node is None:
            return None
        return bool(node.getLogOdds() >= self._tree.getOccupancyThresLog())

    @_locked
    def labels(self, points: np.ndarray) -> np.ndarray:
        """(N,) int8 states of Nx3 world points: -1 unknown, 0 free, 1 occupied."""
        threshold = self._tree.getOccupancyThresLog()
        out = np.full(len(points), UNKNOWN, dtype=np.int8)
        for i, point in enumerate(np.asarray(points, dtype=np.float64).reshape(-1, 3)):
            node = self._tree.search(point)
            if node is not None:
                out[i] = OCCUPIED if node.getLogOdds() >= threshold else FREE
        return out

    # ---- whole-map queries ------------------------------------------------------------------

    @_locked
    def leaves(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every leaf: centres (N, 3) world metres, edge sizes (N,) metres, log-odds (N,).

        A pruned leaf is larger than the resolution and stands for all the voxels inside it.
        """
        if self._leaf_cache is None:
            helper = octree_native.helper()
            self._leaf_cache = (octree_native.iterated_leaves(self._tree) if helper is None
                                else helper.leaves(self._tree))
        return self._leaf_cache

    @_locked
    def _leaf_blocks(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every leaf as a cube of voxels: its lowest voxel index (N, 3), its edge in voxels
        (N,), whether it is occupied (N,)."""
        centers, sizes, log_odds = self.leaves()
        resolution = self.resolution
        cells = np.maximum(np.rint(sizes / resolution).astype(int), 1)
        corners = np.empty((len(cells), 3), dtype=int)
        for n in distinct(cells):
            pick = cells == n
            corners[pick] = np.rint((centers[pick] - 0.5 * n * resolution) / resolution)
        return corners, cells, log_odds >= self._tree.getOccupancyThresLog()

    @_locked
    def _leaf_voxels(self) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) voxel indices of every known voxel (leaves expanded) and their (N,) states."""
        corners, cells, occupied = self._leaf_blocks()
        states = np.where(occupied, OCCUPIED, FREE)
        indices, labels = [], []
        for n in distinct(cells):
            pick = cells == n
            offsets = np.stack(np.meshgrid(*[np.arange(n)] * 3, indexing='ij'), -1).reshape(-1, 3)
            indices.append((corners[pick][:, None, :] + offsets[None]).reshape(-1, 3))
            labels.append(np.repeat(states[pick], len(offsets)))
        if not indices:
            return np.zeros((0, 3), int), np.zeros(0, np.int8)
        return np.concatenate(indices), np.concatenate(labels).astype(np.int8)

    def _centers_with_state(self, state: int) -> np.ndarray:
        indices, labels = self._leaf_voxels()
        return (indices[labels == state] + 0.5) * self.resolution

    def occupied_centers(self) -> np.ndarray:
        """Nx3 world centres of the occupied voxels at the finest resolution."""
        return self._centers_with_state(OCCUPIED)

    def free_centers(self) -> np.ndarray:
        """Nx3 world centres of the free voxels at the finest resolution."""
        return self._centers_with_state(FREE)

    @_locked
    def bounds(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(min xyz, max xyz) world corners of the known (free or occupied) space, or None."""
        if self._tree.size() == 0:
            return None
        centers, sizes, _ = self.leaves()
        half = sizes[:, None] / 2
        return (centers - half).min(axis=0), (centers + half).max(axis=0)

    @_locked
    def voxel_grid(self, bounds: tuple[np.ndarray, np.ndarray] | None = None) -> VoxelGrid:
        """Dense VoxelGrid of the known space, or of the voxels overlapping world `bounds`."""
        resolution = self.resolution
        indices, labels = self._leaf_voxels()
        if bounds is None:
            if not len(indices):
                raise DataError('octree map: the map is empty, nothing to grid')
            low, high = indices.min(axis=0), indices.max(axis=0) + 1
        else:
            low = np.floor(np.asarray(bounds[0], float) / resolution).astype(int)
            high = np.ceil(np.asarray(bounds[1], float) / resolution).astype(int)
        state = np.full(tuple(np.maximum(high - low, 1)), UNKNOWN, dtype=np.int8)
        local = indices - low
        inside = np.all((local >= 0) & (local < state.shape), axis=1)
        state[tuple(local[inside].T)] = labels[inside]
        return VoxelGrid(state, low * resolution, resolution)

    @_locked
    def band_columns(self, floor: float, ceiling: float) -> tuple[np.ndarray, np.ndarray]:
        """The voxel columns of voxel_grid() (the known space's (x, y), the same origin), each
        the state of its voxels that overlap the band floor < z < ceiling: OCCUPIED if one is,
        else FREE if one is, else UNKNOWN. Returns (states (nx, ny) int8, voxel_grid()'s world
        origin (3,)); DataError on an empty map.

        The leaves are projected one by one (a pruned leaf over its n x n columns) without the
        dense grid: teddy's final map 0.04 s (0.11-0.17 s at a run's end, beside the report)
        -> 0.024 s (2026-12-25)."""
        corners, cells, occupied = self._leaf_blocks()
        if not len(cells):
            raise DataError('octree map: the map is empty, nothing to grid')
        resolution = self.resolution
        low, high = corners.min(axis=0), (corners + cells[:, None]).max(axis=0)
        # the band's voxel layers, with voxel_grid's bottoms; a leaf counts if one of its
        # layers [z, z + n) is in the band
        bottoms = low[2] * resolution + np.arange(high[2] - low[2]) * resolution
        layers = np.r_[0, np.cumsum((bottoms + resolution > floor) & (bottoms < ceiling))]
        z = corners[:, 2] - low[2]
        in_band = layers[z + cells] > layers[z]
        states = np.full((high[0] - low[0], high[1] - low[1]), UNKNOWN, dtype=np.int8)
        for state in (FREE, OCCUPIED):  # occupied last: it wins over free
            pick = in_band & (occupied == (state == OCCUPIED))
            for n in distinct(cells[pick]):
                these = pick & (cells == n)
                x, y = (corners[these, :2] - low[:2]).T
                if n == 1:
                    states[x, y] = state
                else:
                    steps = np.arange(n)
                    states[(x[:, None, None] + steps[None, :, None]),
                           (y[:, None, None] + steps[None, None, :])] = state
        return states, low * resolution

    @_locked
    def memory_bytes(self) -> int:
        """Memory of the tree's nodes, bytes (OctoMap's own estimate)."""
        return int(self._tree.memoryUsage())

    @_locked
    def num_nodes(self) -> int:
        """Nodes in the tree, inner nodes included."""
        return int(self._tree.size())

    @_locked
    def num_leaves(self) -> int:
        return int(self._tree.getNumLeafNodes())

    # ---- files ------------------------------------------------------------------------------

    @_locked
    def save(self, path: str | Path) -> Path:
        """Write the map. `.bt` (default): OctoMap binary, opens in octovis and octomap_server.

        `.bt` keeps only free/occupied (loaded back, voxels hold clamp_min / clamp_max); this map
        is not changed by writing it. `.ot` keeps the full probabilities.
        """
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        binary = path.suffix != '.ot'
        with atomic_output(path, native=True) as temporary:
            with captured_stderr() as said:
                # OctoMap does not notice a write cut short (a full disk): read it back
                ok = self._write(temporary, binary) and _read_tree(temporary, binary) is not None
            if not ok or said:
                raise DataError(f'{display(path)}: cannot write the octree map (is the disk '
                                f'full?){noise_text(said)}')
        return path

    def _write(self, path: str, binary: bool) -> bool:
        """OctoMap's writer: `.ot` (full probabilities) or binary `.bt` (of a copy, see _copy);
        whether it succeeded."""
        if not binary:
            return self._tree.write(path)
        copy = self._copy()
        return copy is not None and copy.writeBinary(path)

    def _copy(self):
        """A pyoctomap copy of the tree (through a scratch .ot file), or None.
        OctoMap's writeBinary turns the tree it writes into its maximum-likelihood version:
        it is given a copy, so this map keeps its probabilities."""
        handle, scratch = tempfile.mkstemp(suffix='.ot')
        os.close(handle)
        try:
            return pyoctomap.OcTree(0.1).read(scratch) if self._tree.write(scratch) else None
        finally:
            os.unlink(scratch)

    @_locked
    def stream(self, binary: bool = True) -> bytes:
        """The tree in OctoMap's stream format without the file header: what octomap_msgs puts
        in an Octomap message's `data`. binary: OcTree::writeBinaryData (free / occupied only,
        the `.bt` body, octomap_binary); else OcTree::writeData (full probabilities, the `.ot`
        body, octomap_full)."""
        data = (self._copy() or pyoctomap.OcTree(self.resolution)).writeBinary() if binary \
            else self._tree.write()
        if not data:
            raise DataError('cannot serialize the octree map')
        # the header ends with its `data` line; the body is the data stream itself
        return data[data.index(b'\ndata\n') + len(b'\ndata\n'):]

    @classmethod
    def load(cls, path: str | Path, config: OctreeConfig | None = None) -> 'OctreeMap':
        """Read a `.bt` or `.ot` OctoMap file (its resolution overrides config.resolution)."""
        path = Path(path)
        if not path.is_file():
            raise DataError(f'{display(path)}: no such octree map file')
        with captured_stderr() as said, native_path(path) as readable:
            tree = _read_tree(readable, binary=path.suffix != '.ot')
        if tree is None or tree.getTreeType() != 'OcTree':
            raise DataError(f'{display(path)}: not an OctoMap OcTree file{noise_text(said)}')
        config = config or OctreeConfig()
        if abs(config.resolution - tree.getResolution()) > 1e-9:
            config = dataclasses.replace(config, resolution=float(tree.getResolution()))
        octree_map = cls(config)
        octree_map._apply_probabilities(tree)
        # A file may hold stale inner nodes (a .bt's are clamped, whatever their children hold);
        # insertion expects them up to date, as it leaves them.
        tree.updateInnerOccupancy()
        octree_map._tree = tree
        return octree_map


def _read_tree(path: str, binary: bool):
    """The pyoctomap tree of a `.bt` (binary) or `.ot` file, or None when OctoMap cannot read
    it."""
    if not binary:
        return pyoctomap.OcTree(0.1).read(path)
    tree = pyoctomap.OcTree(0.1)
    return tree if tree.readBinary(path) else None

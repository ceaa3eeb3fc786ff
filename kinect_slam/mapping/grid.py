"""The 2D occupancy grid a ground robot plans on, projected from the octree, and inflation.

Frames and units: map frame (z up), metres. The height band is a range of map z, and the grid is
the map's xy plane seen from above.

Grid layout: `cells[row, col]` covers x in [origin_x + col * res, origin_x + (col + 1) * res) and
y in [origin_y + row * res, ...), so row 0 is the minimum y: the order of nav_msgs/OccupancyGrid
`data`. Values are OccupancyGrid's: 0 free, 100 occupied, -1 unknown (kinect_slam.io.map_server
writes and reads the grid as ROS map_server files).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from kinect_slam.config import GridConfig
from kinect_slam.errors import PlanningError
from kinect_slam.io import map_server
from kinect_slam.io.map_server import FREE, OCCUPIED, UNKNOWN

__all__ = ['FREE', 'OCCUPIED', 'UNKNOWN', 'OccupancyGrid2D', 'footprint_kernel', 'inflate']


@dataclass
class OccupancyGrid2D:
    """2D occupancy grid (see the module docstring for the layout and values).

    cells: (rows, cols) int8. resolution: cell edge, metres. origin: world (x, y) of the minimum
    corner of cell (0, 0). robot_radius: metres, the inflation used for planning.
    """

    cells: np.ndarray
    resolution: float
    origin: np.ndarray
    robot_radius: float = 0.0
    _inflated: tuple[float, np.ndarray] | None = field(default=None, init=False, repr=False,
                                                       compare=False)

    def __post_init__(self):
        self.cells = np.asarray(self.cells, dtype=np.int8)
        self.origin = np.asarray(self.origin, dtype=float).reshape(2)

    @classmethod
    def from_octree(cls, octree_map, config: GridConfig | None = None) -> 'OccupancyGrid2D':
        """Project the voxels overlapping the band [floor_clearance, robot_height] of world z.

        A column is occupied if any of its band voxels is occupied, free if none is occupied and
        at least one is known free, unknown otherwise (octomap_server's rule). Cells are the
        octree's voxel columns. So the inside of a box whose top the sensor never saw but whose
        band above it was seen free projects as free, fenced in by the box's occupied sides.
        """
        config = config or GridConfig()
        if config.robot_height <= config.floor_clearance:
            raise PlanningError(f'grid: robot_height ({config.robot_height} m) must be above '
                                f'floor_clearance ({config.floor_clearance} m)')
        states, origin = octree_map.band_columns(config.floor_clearance, config.robot_height)
        cells = np.full(states.shape, UNKNOWN, dtype=np.int8)
        cells[states == 0] = FREE  # the octree's FREE and OCCUPIED voxel states
        cells[states == 1] = OCCUPIED
        # voxel arrays are indexed (x, y); grid rows are y
        return cls(cells.T.copy(), octree_map.resolution, origin[:2], config.robot_radius)

    @property
    def shape(self) -> tuple[int, int]:
        return self.cells.shape

    def extent(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) world metres covered by the grid."""
        rows, cols = self.cells.shape
        x0, y0 = self.origin
        return x0, x0 + cols * self.resolution, y0, y0 + rows * self.resolution

    def world_to_cell(self, xy: np.ndarray) -> np.ndarray:
        """(N, 2) integer (row, col) of the cells holding (N, 2) world points (may lie outside)."""
        xy = np.atleast_2d(np.asarray(xy, dtype=float))[:, :2]
        col_row = np.floor((xy - self.origin) / self.resolution).astype(int)
        return col_row[:, ::-1]

    def cell_to_world(self, cells: np.ndarray) -> np.ndarray:
        """(N, 2) world (x, y) centres of (N, 2) integer (row, col) cells."""
        cells = np.atleast_2d(np.asarray(cells))
        return self.origin + (cells[:, ::-1] + 0.5) * self.resolution

    def contains(self, cells: np.ndarray) -> np.ndarray:
        """(N,) bool whether each (row, col) lies in the grid."""
        cells = np.atleast_2d(cells)
        return np.all((cells >= 0) & (cells < self.cells.shape), axis=1)

    def inflated(self) -> np.ndarray:
        """(rows, cols) bool: cells where a disc of robot_radius round the cell centre touches an
        occupied cell (the whole square, not just its centre). Occupied cells are included.

        The test is exact for the squares, so a robot centred on an unblocked cell centre keeps
        robot_radius from every surface inside an occupied cell.
        """
        if self._inflated is None or self._inflated[0] != self.robot_radius:
            mask = inflate(self.cells == OCCUPIED, self.robot_radius, self.resolution)
            self._inflated = (self.robot_radius, mask)
        return self._inflated[1]

    def traversable(self, allow_unknown: bool = False) -> np.ndarray:
        """(rows, cols) bool: cells the robot's centre may occupy (free, or unknown if allowed,
        and not within robot_radius of an obstacle)."""
        known_ok = self.cells == FREE
        if allow_unknown:
            known_ok |= self.cells == UNKNOWN
        return known_ok & ~self.inflated()

    # ---- map_server files --------------------------------------------------------------------

    def to_image(self) -> np.ndarray:
        """(rows, cols) uint8 map_server trinary image, row 0 at the top (maximum y)."""
        return map_server.to_image(self.cells)

    def save_map_server(self, directory: str | Path, name: str = 'map') -> dict[str, Path]:
        """Write `<name>.pgm` (P5), `<name>.yaml` (ROS map_server, trinary) and `<name>.png`.

        The files hold the grid as observed, not inflated (navigation stacks inflate themselves).
        Returns {'pgm': path, 'yaml': path, 'png': path}.
        """
        return map_server.write_map_server(directory, name, self.cells, self.resolution,
                                           self.origin)

    @classmethod
    def load_map_server(cls, yaml_path: str | Path,
                        robot_radius: float = 0.0) -> 'OccupancyGrid2D':
        """Read a map_server `map.yaml` and its image, with map_server's thresholds."""
        cells, resolution, origin = map_server.read_map_server(yaml_path)
        return cls(cells, resolution, origin, robot_radius)


def footprint_kernel(radius: float, resolution: float, ndim: int = 2) -> np.ndarray:
    """Boolean kernel of the cell offsets whose cell (square or cube) a disc or ball of `radius`
    metres round the centre cell's centre touches."""
    reach = int(math.ceil(radius / resolution + 0.5))
    offsets = np.indices((2 * reach + 1,) * ndim) - reach
    gap = np.maximum(np.abs(offsets) - 0.5, 0.0) * resolution
    kernel = np.sqrt((gap ** 2).sum(axis=0)) <= radius + 1e-9
    trim = reach - int(np.max(np.abs(offsets[:, kernel])))  # drop empty outer rings
    return kernel[(slice(trim, kernel.shape[0] - trim),) * ndim] if trim else kernel


def inflate(occupied: np.ndarray, radius: float, resolution: float) -> np.ndarray:
    """Boolean 2D or 3D mask of the cells within `radius` metres of an occupied cell (by the
    cell's square or cube: see footprint_kernel)."""
    occupied = np.asarray(occupied, dtype=bool)
    if radius <= 0 or not occupied.any():
        return occupied.copy()
    kernel = footprint_kernel(radius, resolution, occupied.ndim).astype(np.uint8)
    source = occupied.astype(np.uint8)
    if occupied.ndim == 2:
        return cv2.dilate(source, kernel) > 0
    # 3D: a union of 2D dilations, one per z offset of the ball (OpenCV dilates 2D only)
    reach = kernel.shape[2] // 2
    slices = np.ascontiguousarray(np.moveaxis(source, 2, 0))  # (z, x, y)
    out = np.zeros_like(slices)
    for dz in range(-reach, reach + 1):
        layer = kernel[:, :, dz + reach]
        if not layer.any():
            continue
        for z in range(max(0, -dz), min(len(slices), len(slices) - dz)):
            if slices[z + dz].any():
                out[z] |= cv2.dilate(slices[z + dz], layer)
    return np.moveaxis(out, 0, 2) > 0

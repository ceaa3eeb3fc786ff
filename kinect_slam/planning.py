"""Navigation on the map: a 2D occupancy grid projected from the octree, ROS map_server files,
and shortest paths by A* (2D on the inflated grid, 3D in the voxel grid for flying robots).

Frames and units: world frame, metres. The world is taken to be z-up here: the height band is a
range of world z, and the 2D grid is the world xy plane seen from above. A SLAM world that is
the first camera's optical frame (y down) must be levelled first.

Grid layout: `cells[row, col]` covers x in [origin_x + col * res, origin_x + (col + 1) * res) and
y in [origin_y + row * res, ...), so row 0 is the minimum y: the order of nav_msgs/OccupancyGrid
`data`. Values are OccupancyGrid's: 0 free, 100 occupied, -1 unknown. The PGM file of map_server
has row 0 at the top (maximum y), so it is the grid flipped upside down.
"""
from __future__ import annotations

import heapq
import itertools
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from kinect_slam.config import GridConfig
from kinect_slam.errors import DataError, PlanningError

FREE, OCCUPIED, UNKNOWN = 0, 100, -1
PGM_FREE, PGM_OCCUPIED, PGM_UNKNOWN = 254, 0, 205  # map_server's trinary pixel values
OCCUPIED_THRESH, FREE_THRESH = 0.65, 0.196  # map_server's defaults


@dataclass
class PlanResult:
    """A planned path: Nx2 (2D) or Nx3 (3D) world points, metres, from start to goal.

    The points are the centres of the cells the path visits (first: the start's cell, last: the
    goal's). length_m is the length of the polyline; `cells` the (N, 2) or (N, 3) cell indices;
    `expanded` the number of cells A* expanded.
    """

    path_world: np.ndarray
    length_m: float
    cells: np.ndarray
    expanded: int = 0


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
        voxels = octree_map.voxel_grid()
        resolution = voxels.resolution
        k = np.arange(voxels.state.shape[2])
        bottoms = voxels.origin[2] + k * resolution
        in_band = (bottoms + resolution > config.floor_clearance) & (bottoms < config.robot_height)
        band = voxels.state[:, :, in_band]
        cells = np.full(band.shape[:2], UNKNOWN, dtype=np.int8)
        cells[np.any(band == 0, axis=2)] = FREE
        cells[np.any(band == 1, axis=2)] = OCCUPIED
        # voxel arrays are indexed (x, y); grid rows are y
        return cls(cells.T.copy(), resolution, voxels.origin[:2], config.robot_radius)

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
        image = np.full(self.cells.shape, PGM_UNKNOWN, dtype=np.uint8)
        image[self.cells == FREE] = PGM_FREE
        image[self.cells == OCCUPIED] = PGM_OCCUPIED
        return image[::-1].copy()

    def save_map_server(self, directory: str | Path, name: str = 'map') -> dict[str, Path]:
        """Write `<name>.pgm` (P5), `<name>.yaml` (ROS map_server, trinary) and `<name>.png`.

        The files hold the grid as observed, not inflated (navigation stacks inflate themselves).
        Returns {'pgm': path, 'yaml': path, 'png': path}.
        """
        import cv2
        import yaml
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        image = self.to_image()
        rows, cols = image.shape
        paths = {'pgm': directory / f'{name}.pgm', 'yaml': directory / f'{name}.yaml',
                 'png': directory / f'{name}.png'}
        header = f'P5\n# CREATOR: kinect_slam {self.resolution:.3f} m/pix\n{cols} {rows}\n255\n'
        paths['pgm'].write_bytes(header.encode('ascii') + image.tobytes())
        meta = {'image': paths['pgm'].name, 'mode': 'trinary',
                'resolution': float(self.resolution),
                'origin': [float(self.origin[0]), float(self.origin[1]), 0.0], 'negate': 0,
                'occupied_thresh': OCCUPIED_THRESH, 'free_thresh': FREE_THRESH}
        paths['yaml'].write_text(yaml.safe_dump(meta, sort_keys=False, default_flow_style=None))
        if not cv2.imwrite(str(paths['png']), image):
            raise DataError(f'{paths["png"]}: cannot write the map image')
        return paths

    @classmethod
    def load_map_server(cls, yaml_path: str | Path,
                        robot_radius: float = 0.0) -> 'OccupancyGrid2D':
        """Read a map_server `map.yaml` and its image, with map_server's thresholds."""
        import cv2
        import yaml
        yaml_path = Path(yaml_path)
        try:
            meta = yaml.safe_load(yaml_path.read_text(encoding='utf-8'))
        except OSError as error:
            raise DataError(f'{yaml_path}: cannot read map ({error.strerror})') from None
        except UnicodeDecodeError:
            raise DataError(f'{yaml_path}: not a UTF-8 text file') from None
        except yaml.YAMLError as error:
            raise DataError(f'{yaml_path}: not valid YAML ({error})') from None
        if not isinstance(meta, dict):
            raise DataError(f'{yaml_path}: expected a mapping of map_server keys')
        for key in ('image', 'resolution', 'origin'):
            if key not in meta:
                raise DataError(f'{yaml_path}: missing key {key!r}')
        try:
            origin = [float(v) for v in meta['origin']]
            resolution = float(meta['resolution'])
            thresholds = (float(meta.get('occupied_thresh', OCCUPIED_THRESH)),
                          float(meta.get('free_thresh', FREE_THRESH)))
            negate = int(meta.get('negate', 0))
        except (TypeError, ValueError):
            raise DataError(f'{yaml_path}: resolution, origin [x, y, yaw], negate and the '
                            f'thresholds must be numbers') from None
        if not (np.isfinite(resolution) and resolution > 0):
            raise DataError(f'{yaml_path}: resolution must be positive, got {resolution}')
        if len(origin) != 3 or abs(origin[2]) > 1e-9:
            raise DataError(f'{yaml_path}: origin must be [x, y, 0] (rotated maps are not '
                            f'supported), got {meta["origin"]}')
        image_path = Path(meta['image'])
        if not image_path.is_absolute():
            image_path = yaml_path.parent / image_path
        image = cv2.imread(str(image_path), cv2.IMREAD_GRAYSCALE)
        if image is None:
            raise DataError(f'{yaml_path}: cannot read map image {image_path}')
        occupancy = image.astype(float) / 255.0
        if not negate:
            occupancy = 1.0 - occupancy
        cells = np.full(image.shape, UNKNOWN, dtype=np.int8)
        cells[occupancy > thresholds[0]] = OCCUPIED
        cells[occupancy < thresholds[1]] = FREE
        return cls(cells[::-1].copy(), resolution, origin[:2], robot_radius)


# ---- inflation ---------------------------------------------------------------------------------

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
    import cv2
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


# ---- A* ----------------------------------------------------------------------------------------

def _fmt(point) -> str:
    return '(' + ', '.join(f'{v:.2f}' for v in point) + ')'


def _moves(shape: tuple[int, ...]) -> list[tuple[int, float, tuple[int, ...]]]:
    """Neighbour moves in a C-ordered array of `shape`: (flat offset, step length in cells,
    flat offsets of the cells a diagonal step cuts past, which must be traversable too)."""
    strides = np.cumprod((1,) + tuple(shape[:0:-1]))[::-1]
    moves = []
    for step in itertools.product((-1, 0, 1), repeat=len(shape)):
        nonzero = [i for i, s in enumerate(step) if s]
        if not nonzero:
            continue
        guards = []
        for keep in itertools.product((0, 1), repeat=len(nonzero)):
            if 0 < sum(keep) < len(nonzero):
                sub = [0] * len(shape)
                for axis, k in zip(nonzero, keep):
                    sub[axis] = step[axis] * k
                guards.append(int(np.dot(sub, strides)))
        moves.append((int(np.dot(step, strides)), math.sqrt(len(nonzero)), tuple(guards)))
    return moves


def _octile(delta: list[int]) -> float:
    """Length of the shortest 8/26-connected path over a cell offset with no obstacles, cells."""
    d = sorted(delta)
    if len(d) == 2:
        return d[1] + (math.sqrt(2) - 1) * d[0]
    return d[2] + (math.sqrt(2) - 1) * d[1] + (math.sqrt(3) - math.sqrt(2)) * d[0]


def _astar(passable: np.ndarray, start: tuple[int, ...], goal: tuple[int, ...]):
    """A* on a boolean grid with 8 (2D) or 26 (3D) connectivity and no corner cutting.

    Returns (list of cell tuples start..goal, expanded count), or (None, expanded) when the goal
    cannot be reached. Works on flat indices of the grid padded by one blocked cell, so no step
    needs a bounds check.
    """
    padded = np.pad(passable, 1, constant_values=False)
    shape = padded.shape
    free = bytearray(padded.ravel().astype(np.uint8).tobytes())
    moves = _moves(shape)
    strides = [int(s) for s in np.cumprod((1,) + shape[:0:-1])[::-1]]
    flat_start = int(np.ravel_multi_index(tuple(s + 1 for s in start), shape))
    flat_goal = int(np.ravel_multi_index(tuple(g + 1 for g in goal), shape))
    goal_cell = [g + 1 for g in goal]

    def heuristic(index: int) -> float:
        delta = []
        for stride, g in zip(strides, goal_cell):
            coordinate, index = divmod(index, stride)
            delta.append(abs(coordinate - g))
        return _octile(delta)

    cost = {flat_start: 0.0}
    parent = {flat_start: -1}
    closed = bytearray(len(free))
    # ties in f go to the larger cost so far (nearer the goal): fewer expansions on open ground
    heap = [(heuristic(flat_start), -0.0, flat_start)]
    expanded = 0
    while heap:
        _, negative_cost, node = heapq.heappop(heap)
        g = -negative_cost
        if closed[node]:
            continue
        if node == flat_goal:
            break
        closed[node] = 1
        expanded += 1
        for offset, step, guards in moves:
            neighbour = node + offset
            if not free[neighbour] or closed[neighbour]:
                continue
            if guards and not all(free[node + guard] for guard in guards):
                continue
            new_cost = g + step
            if new_cost < cost.get(neighbour, math.inf):
                cost[neighbour] = new_cost
                parent[neighbour] = node
                heapq.heappush(heap, (new_cost + heuristic(neighbour), -new_cost, neighbour))
    else:
        return None, expanded
    path = [flat_goal]
    while parent[path[-1]] != -1:
        path.append(parent[path[-1]])
    cells = np.array(np.unravel_index(path[::-1], shape)).T - 1
    return cells, expanded


def _check_cell(name: str, point, inside: bool, state: int, blocked: bool, allow_unknown: bool,
                radius: float, extent: str) -> None:
    """Raise PlanningError naming the start or goal when the robot cannot stand there."""
    where = f'{name} {_fmt(point)}'
    if not inside:
        raise PlanningError(f'{where} is outside the map ({extent})')
    if state == OCCUPIED:
        raise PlanningError(f'{where} is in an occupied cell')
    if state == UNKNOWN and not allow_unknown:
        raise PlanningError(f'{where} is in unknown (unobserved) space; allow_unknown=True '
                            f'plans through unknown cells')
    if blocked:
        raise PlanningError(f'{where} is within the robot radius ({radius:.2f} m) of an obstacle')


def _no_path(start, goal, allow_unknown: bool, expanded: int) -> PlanningError:
    through = 'free space' if not allow_unknown else 'free or unknown space'
    return PlanningError(f'no path from start {_fmt(start)} to goal {_fmt(goal)}: the goal is '
                         f'not reachable through {through} ({expanded} cells searched)')


def astar_2d(grid: OccupancyGrid2D, start_xy, goal_xy, allow_unknown: bool = False) -> PlanResult:
    """Shortest 8-connected path between two world (x, y) points on the inflated grid, metres.

    Steps cost 1 or sqrt(2) cells; diagonal steps may not cut past a blocked cell; the octile
    heuristic is admissible and consistent, so the path is a shortest grid path. Raises
    PlanningError when the start or goal is outside the map, occupied, unknown (unless
    allow_unknown), within the robot radius of an obstacle, or when no path exists.
    """
    start_xy = np.asarray(start_xy, dtype=float).reshape(-1)[:2]
    goal_xy = np.asarray(goal_xy, dtype=float).reshape(-1)[:2]
    x0, x1, y0, y1 = grid.extent()
    extent = f'x {x0:.2f} to {x1:.2f} m, y {y0:.2f} to {y1:.2f} m'
    inflated = grid.inflated()
    endpoints = []
    for name, point in (('start', start_xy), ('goal', goal_xy)):
        cell = grid.world_to_cell(point)[0]
        inside = bool(grid.contains(cell)[0])
        state = int(grid.cells[tuple(cell)]) if inside else UNKNOWN
        blocked = bool(inflated[tuple(cell)]) if inside else True
        _check_cell(name, point, inside, state, blocked, allow_unknown, grid.robot_radius, extent)
        endpoints.append(tuple(int(c) for c in cell))
    cells, expanded = _astar(grid.traversable(allow_unknown), endpoints[0], endpoints[1])
    if cells is None:
        raise _no_path(start_xy, goal_xy, allow_unknown, expanded)
    path = grid.cell_to_world(cells)
    return PlanResult(path, _polyline_length(path), cells, expanded)


def astar_3d(octree_map, start_xyz, goal_xyz, robot_radius: float,
             allow_unknown: bool = False) -> PlanResult:
    """Shortest 26-connected path between two world points through the octree's voxels, metres.

    The robot is a ball of `robot_radius` round its centre: voxels from which the ball would
    touch an occupied voxel (the cube) are blocked. The search covers the known part of the map
    (its bounding box); unknown voxels are blocked unless allow_unknown. Raises PlanningError
    like astar_2d.
    """
    start_xyz = np.asarray(start_xyz, dtype=float).reshape(3)
    goal_xyz = np.asarray(goal_xyz, dtype=float).reshape(3)
    voxels = octree_map.voxel_grid()
    blocked = inflate(voxels.state == 1, robot_radius, voxels.resolution)
    passable = ~blocked & ((voxels.state == 0) | ((voxels.state == -1) & allow_unknown))
    low = voxels.origin
    high = voxels.origin + np.array(voxels.state.shape) * voxels.resolution
    extent = ', '.join(f'{axis} {a:.2f} to {b:.2f} m' for axis, a, b in zip('xyz', low, high))
    endpoints = []
    for name, point in (('start', start_xyz), ('goal', goal_xyz)):
        cell = voxels.index(point[None])[0]
        inside = bool(voxels.contains(cell)[0])
        state = {-1: UNKNOWN, 0: FREE, 1: OCCUPIED}[int(voxels.state[tuple(cell)])] if inside \
            else UNKNOWN
        _check_cell(name, point, inside, state, inside and bool(blocked[tuple(cell)]),
                    allow_unknown, robot_radius, extent)
        endpoints.append(tuple(int(c) for c in cell))
    cells, expanded = _astar(passable, endpoints[0], endpoints[1])
    if cells is None:
        raise _no_path(start_xyz, goal_xyz, allow_unknown, expanded)
    path = voxels.centers(cells)
    return PlanResult(path, _polyline_length(path), cells, expanded)


def _polyline_length(path: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum()) if len(path) > 1 else 0.0


def plot_path(png: str | Path, grid: OccupancyGrid2D, path=None, start=None, goal=None) -> Path:
    """PNG of the grid (free white, unknown grey, occupied black, inflation pink) with a path.

    path: a PlanResult or Nx2 world points; start, goal: world (x, y) markers (default: the
    path's ends). Axes in world metres, y up.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    rgb = np.full(grid.cells.shape + (3,), 0.6)
    rgb[grid.cells == FREE] = 1.0
    rgb[grid.inflated() & (grid.cells != OCCUPIED)] = (1.0, 0.75, 0.8)
    rgb[grid.cells == OCCUPIED] = 0.0
    figure = Figure(figsize=(7, 7 * grid.shape[0] / max(grid.shape[1], 1) + 0.5))
    FigureCanvasAgg(figure)
    axes = figure.add_subplot()
    axes.imshow(rgb, origin='lower', extent=grid.extent(), interpolation='nearest')
    points = path.path_world if isinstance(path, PlanResult) else path
    if points is not None and len(points):
        points = np.asarray(points)
        axes.plot(points[:, 0], points[:, 1], '-', color='tab:blue', lw=2, label='path')
        start = points[0] if start is None else start
        goal = points[-1] if goal is None else goal
    if start is not None:
        axes.plot(*np.asarray(start)[:2], 'o', color='tab:green', label='start')
    if goal is not None:
        axes.plot(*np.asarray(goal)[:2], '*', color='tab:red', ms=12, label='goal')
    title = f'{grid.resolution:.2f} m cells, robot radius {grid.robot_radius:.2f} m'
    if isinstance(path, PlanResult):
        title += f', path {path.length_m:.2f} m'
    axes.set_title(title)
    axes.set_xlabel('x [m]')
    axes.set_ylabel('y [m]')
    if axes.get_legend_handles_labels()[0]:
        axes.legend(loc='upper right')
    figure.tight_layout()
    png = Path(png)
    png.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(png, dpi=100)
    return png

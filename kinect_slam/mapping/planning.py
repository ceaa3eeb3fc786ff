"""Shortest paths on the map by A*: 2D on the inflated occupancy grid (ground robots), 3D in the
octree's voxels (flying robots). Map frame (z up), metres.
"""
from __future__ import annotations

import heapq
import itertools
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kinect_slam.config import Config, load_config
from kinect_slam.errors import ConfigError, DataError, PlanningError
from kinect_slam.mapping.grid import FREE, OCCUPIED, UNKNOWN, OccupancyGrid2D, inflate
from kinect_slam.mapping.octree import OctreeMap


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


def plan(octree_map: OctreeMap, start, goal, config: Config | None = None,
         allow_unknown: bool = False) -> tuple[PlanResult, OccupancyGrid2D | None]:
    """Shortest path from start to goal (both x, y: 2D on the grid; both x, y, z: 3D in the
    octree) with config.grid's band and robot radius; returns (path, the grid or None in 3D).
    Raises PlanningError when it cannot be planned (see astar_2d)."""
    config = config or Config()
    start, goal = list(start), list(goal)
    if len(start) != len(goal) or len(start) not in (2, 3):
        raise ConfigError('start and goal must both be 2D (x, y) or both 3D (x, y, z)')
    if len(start) == 3:
        return astar_3d(octree_map, start, goal, config.grid.robot_radius, allow_unknown), None
    grid = OccupancyGrid2D.from_octree(octree_map, config.grid)
    return astar_2d(grid, start, goal, allow_unknown), grid


def load_run_map(run_dir: str | Path, robot_radius: float | None = None
                 ) -> tuple[OctreeMap, Config]:
    """The octree (map.bt) and the configuration (config.yaml, else the defaults) of a run
    folder; robot_radius overrides grid.robot_radius. DataError names a missing map.bt."""
    run_dir = Path(run_dir)
    octree_path = run_dir / 'map.bt'
    if not octree_path.is_file():
        raise DataError(f'{octree_path}: missing (run `kinect-slam run ... --out {run_dir}`)')
    config_path = run_dir / 'config.yaml'
    config = load_config(config_path) if config_path.is_file() else Config()
    if robot_radius is not None:
        config.set('grid.robot_radius', robot_radius)
    return OctreeMap.load(octree_path, config.octree), config

"""2D grid from the octree, inflation, map_server files, A* in 2D and 3D against Dijkstra."""
import heapq
import itertools
import math

import cv2
import numpy as np
import pytest
import yaml

from kinect_slam.config import GridConfig, OctreeConfig
from kinect_slam.errors import DataError, PlanningError
from kinect_slam.mapping.grid import (FREE, OCCUPIED, UNKNOWN, OccupancyGrid2D, footprint_kernel,
                                      inflate)
from kinect_slam.mapping.octree import OctreeMap
from kinect_slam.mapping.planning import PlanResult, astar_2d, astar_3d
from kinect_slam.plotting import plot_path

# ---- an analytic scene: a room seen from inside, with boxes; world z up, floor at z = 0 ---------


def cast(origin, directions, room, boxes):
    """Nx3 hit points of rays from `origin` (unit Nx3 directions) against the inside of the room
    box and the outside of the boxes; every box is (low xyz, high xyz)."""
    origin = np.asarray(origin, float)
    with np.errstate(divide='ignore', invalid='ignore'):
        inverse = 1.0 / directions
        lo, hi = (np.asarray(b, float) for b in room)
        t = np.min(np.maximum((lo - origin) * inverse, (hi - origin) * inverse), axis=1)
        for lo, hi in boxes:
            t1, t2 = (np.asarray(lo) - origin) * inverse, (np.asarray(hi) - origin) * inverse
            near = np.max(np.minimum(t1, t2), axis=1)
            far = np.min(np.maximum(t1, t2), axis=1)
            hit = (near < far) & (near > 0) & (near < t)
            t = np.where(hit, near, t)
    return origin + directions * t[:, None]


def sphere_directions(step_deg: float = 0.6) -> np.ndarray:
    yaw, pitch = np.meshgrid(np.radians(np.arange(0, 360, step_deg)),
                             np.radians(np.arange(-89, 89, step_deg)))
    return np.stack([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)],
                    axis=-1).reshape(-1, 3)


def scan_scene(room, boxes, sensors, resolution) -> OctreeMap:
    octree_map = OctreeMap(OctreeConfig(resolution=resolution))
    directions = sphere_directions()
    for sensor in sensors:
        octree_map.insert(cast(sensor, directions, room, boxes), sensor)
    return octree_map


def distance_to_box(points, low, high):
    """Euclidean distance of points (N x d) to an axis-aligned box (0 inside)."""
    gap = np.maximum(np.maximum(np.asarray(low) - points, points - np.asarray(high)), 0.0)
    return np.linalg.norm(gap, axis=1)


def densify(path: np.ndarray, step: float = 0.005) -> np.ndarray:
    """Points every `step` metres along a polyline."""
    out = [path[:1]]
    for a, b in zip(path[:-1], path[1:]):
        n = max(int(np.ceil(np.linalg.norm(b - a) / step)), 1)
        out.append(a + (b - a) * (np.arange(1, n + 1) / n)[:, None])
    return np.concatenate(out)


def dijkstra(passable: np.ndarray, start, goal) -> float:
    """Reference shortest path length (cells) with the planner's moves: 8/26-connected, steps of
    length sqrt(number of axes moved), no step past a blocked cell."""
    steps = []
    for step in itertools.product((-1, 0, 1), repeat=passable.ndim):
        corners = {tuple(s * k for s, k in zip(step, keep))
                   for keep in itertools.product((0, 1), repeat=len(step))} - {(0,) * len(step)}
        if any(step):
            steps.append((math.sqrt(sum(map(abs, step))), step, sorted(corners)))
    padded = np.pad(passable, 1, constant_values=False)  # a blocked border: no bounds checks
    best = {tuple(start): 0.0}
    heap = [(0.0, tuple(start))]
    while heap:
        cost, cell = heapq.heappop(heap)
        if cell == tuple(goal):
            return cost
        if cost > best[cell]:
            continue
        for length, step, corners in steps:
            if not all(padded[tuple(c + 1 + o for c, o in zip(cell, corner))]
                       for corner in corners):
                continue
            target = tuple(c + s for c, s in zip(cell, step))
            if cost + length < best.get(target, math.inf):
                best[target] = cost + length
                heapq.heappush(heap, (cost + length, target))
    return math.inf


# ---- the 2D scene: one box in the band, a shelf above it and a step below it ------------------

RES = 0.05
ROOM = ((-2.0, -1.5, 0.0), (2.0, 1.5, 1.4))
BOX = ((-0.23, -0.72, 0.0), (0.27, 0.48, 0.6))
SHELF = ((-1.6, 0.8, 1.1), (-1.0, 1.2, 1.2))  # above robot_height: not an obstacle
STEP = ((1.0, -1.2, 0.0), (1.5, -0.8, 0.03))  # below floor_clearance: not an obstacle
SENSORS = [(-1.2, 0.0, 0.5), (1.2, 0.0, 0.5), (0.0, 1.1, 0.5), (0.0, -1.2, 0.5)]
CONFIG = GridConfig(floor_clearance=0.05, robot_height=1.0, robot_radius=0.2)


@pytest.fixture(scope='module')
def box_grid() -> OccupancyGrid2D:
    octree_map = scan_scene(ROOM, [BOX, SHELF, STEP], SENSORS, RES)
    return OccupancyGrid2D.from_octree(octree_map, CONFIG)


def test_grid_projects_the_band_of_a_box_obstacle(box_grid):
    grid = box_grid
    rows, cols = np.indices(grid.shape)
    centres = grid.cell_to_world(np.stack([rows.ravel(), cols.ravel()], 1)).reshape(*grid.shape, 2)
    footprint = distance_to_box(centres.reshape(-1, 2), BOX[0][:2], BOX[1][:2]).reshape(grid.shape)
    inside_room = distance_to_box(centres.reshape(-1, 2), np.add(ROOM[0][:2], RES),
                                  np.subtract(ROOM[1][:2], RES)).reshape(grid.shape) == 0
    occupied = grid.cells == OCCUPIED
    # every occupied cell inside the room touches the box footprint (shelf and step are ignored)
    assert np.all(footprint[occupied & inside_room] <= RES * np.sqrt(2) / 2 + 1e-9)
    # the box's outline is occupied all round (every face was seen by some sensor)
    outline = [(x, y) for x in np.arange(-0.2, 0.27, 0.05) for y in (-0.71, 0.47)]
    outline += [(x, y) for x in (-0.22, 0.26) for y in np.arange(-0.7, 0.48, 0.05)]
    assert np.all(grid.cells[tuple(grid.world_to_cell(np.array(outline)).T)] == OCCUPIED)
    # Rays over the box (sensors at 0.5 m, box top at 0.6 m) saw free band voxels above its
    # unseen top, so its inside projects as free (octomap_server's rule): the occupied outline
    # shuts it off.
    with pytest.raises(PlanningError, match='no path'):
        astar_2d(grid, (-1.2, 0.0), (0.02, -0.12))
    # open floor is free, the shelf's and the step's footprints included
    for xy in ((-1.2, 0.0), (-1.3, 1.0), (1.25, -1.0), (1.2, 0.8)):
        assert grid.cells[tuple(grid.world_to_cell(xy)[0])] == FREE, xy
    # the room's walls are occupied
    assert grid.cells[tuple(grid.world_to_cell((-1.98, 0.0))[0])] == OCCUPIED


@pytest.mark.parametrize('floor, ceiling', [(0.05, 1.0), (0.0, 0.04), (0.32, 0.38),
                                            (0.35, 0.42), (-1.0, 9.0), (5.0, 6.0)])
def test_the_band_s_columns_are_those_of_the_dense_voxel_grid(floor, ceiling):
    """OctreeMap.band_columns projects the leaves themselves: the same columns as the band of
    the dense voxel grid, whether the band cuts through pruned leaves (free air merges into
    leaves of 2-16 voxels here), holds one layer, or misses the map (all unknown)."""
    octree_map = scan_scene(ROOM, [BOX, SHELF, STEP], SENSORS, RES)
    _, sizes, _ = octree_map.leaves()
    assert len(np.unique(np.rint(sizes / RES))) >= 3  # leaves of several sizes
    voxels = octree_map.voxel_grid()
    bottoms = voxels.origin[2] + np.arange(voxels.state.shape[2]) * RES
    band = voxels.state[:, :, (bottoms + RES > floor) & (bottoms < ceiling)]
    expected = np.full(band.shape[:2], -1, dtype=np.int8)
    expected[np.any(band == 0, axis=2)] = 0
    expected[np.any(band == 1, axis=2)] = 1
    states, origin = octree_map.band_columns(floor, ceiling)
    np.testing.assert_array_equal(states, expected)
    np.testing.assert_array_equal(origin, voxels.origin)
    with pytest.raises(DataError, match='the map is empty'):
        OctreeMap(OctreeConfig(resolution=RES)).band_columns(floor, ceiling)


@pytest.mark.parametrize('radius', [0.0, 0.03, 0.1, 0.23])
def test_inflation_blocks_exactly_the_cells_the_robot_disc_would_touch(radius):
    cells = np.zeros((31, 41), np.int8)
    cells[15, 20] = OCCUPIED
    cells[0, 0] = OCCUPIED  # at the border: inflation is clipped, nothing wraps round
    grid = OccupancyGrid2D(cells, 0.05, (1.0, -2.0), robot_radius=radius)
    centres = grid.cell_to_world(np.stack([a.ravel() for a in np.indices(cells.shape)], 1))
    expected = np.zeros(cells.shape, bool)
    for row, col in ((15, 20), (0, 0)):
        low = grid.origin + np.array([col, row]) * 0.05
        touched = distance_to_box(centres, low, low + 0.05) <= radius + 1e-9
        expected |= touched.reshape(cells.shape)
    assert np.array_equal(grid.inflated(), expected)
    assert footprint_kernel(radius, 0.05).sum() == expected[5:26, 10:31].sum()


def test_map_server_files(tmp_path):
    cells = np.full((4, 6), FREE, np.int8)
    cells[3, 0] = OCCUPIED  # row 3 = maximum y: the PGM's top row
    cells[0, 5] = UNKNOWN
    grid = OccupancyGrid2D(cells, 0.05, (-1.5, 2.25))
    paths = grid.save_map_server(tmp_path, name='map')
    meta = yaml.safe_load(paths['yaml'].read_text())
    assert meta == {'image': 'map.pgm', 'mode': 'trinary', 'resolution': 0.05,
                    'origin': [-1.5, 2.25, 0.0], 'negate': 0, 'occupied_thresh': 0.65,
                    'free_thresh': 0.196}
    data = paths['pgm'].read_bytes()
    assert data.startswith(b'P5\n')
    header_lines = [line for line in data.split(b'\n')[:4] if not line.startswith(b'#')]
    assert header_lines[1:3] == [b'6 4', b'255']
    pixels = np.frombuffer(data[-24:], np.uint8).reshape(4, 6)
    assert pixels[0, 0] == 0 and pixels[3, 5] == 205 and pixels[1, 1] == 254
    assert set(np.unique(pixels)) == {0, 205, 254}
    assert np.array_equal(cv2.imread(str(paths['png']), cv2.IMREAD_GRAYSCALE), pixels)
    loaded = OccupancyGrid2D.load_map_server(paths['yaml'], robot_radius=0.1)
    assert np.array_equal(loaded.cells, cells)
    assert loaded.resolution == 0.05 and np.allclose(loaded.origin, (-1.5, 2.25))
    assert loaded.robot_radius == 0.1


@pytest.mark.parametrize('field, value, message', [
    ('origin', 5, 'must be numbers'), ('resolution', 'abc', 'must be numbers'),
    ('resolution', 0, 'resolution must be positive'), ('origin', [0, 0, 0.5], 'rotated maps'),
])
def test_map_server_yaml_with_a_bad_field_is_one_clear_error(tmp_path, field, value, message):
    grid = OccupancyGrid2D(np.full((4, 6), FREE, np.int8), 0.05, (-1.5, 2.25))
    path = grid.save_map_server(tmp_path, name='map')['yaml']
    meta = yaml.safe_load(path.read_text())
    meta[field] = value
    path.write_text(yaml.safe_dump(meta))
    with pytest.raises(DataError, match=message) as raised:
        OccupancyGrid2D.load_map_server(path)
    assert str(path) in str(raised.value)


def test_world_cell_conversions_round_trip():
    grid = OccupancyGrid2D(np.zeros((10, 20), np.int8), 0.1, (-1.0, 3.0))
    cells = np.array([[0, 0], [9, 19], [4, 7]])
    assert np.array_equal(grid.world_to_cell(grid.cell_to_world(cells)), cells)
    assert np.allclose(grid.cell_to_world([[0, 0]]), [[-0.95, 3.05]])
    assert np.array_equal(grid.world_to_cell([[-0.99, 3.99]]), [[9, 0]])  # (row = y, col = x)


def test_astar_straight_line_is_exact():
    grid = OccupancyGrid2D(np.zeros((20, 40), np.int8), 0.05, (0.0, 0.0))
    result = astar_2d(grid, (0.12, 0.52), (1.87, 0.52))
    assert isinstance(result, PlanResult)
    assert result.length_m == pytest.approx(1.75)
    assert np.allclose(result.path_world[:, 1], 0.525)
    diagonal = astar_2d(grid, (0.02, 0.02), (0.52, 0.52))
    assert diagonal.length_m == pytest.approx(10 * 0.05 * np.sqrt(2))


@pytest.mark.parametrize('seed', [0, 1, 2])
def test_astar_equals_dijkstra_on_cluttered_grids(seed):
    rng = np.random.default_rng(seed)
    cells = np.where(rng.random((30, 45)) < 0.25, OCCUPIED, FREE).astype(np.int8)
    cells[10, 5:40] = OCCUPIED  # a long wall to go round
    cells[0, 0] = cells[-1, -1] = FREE
    grid = OccupancyGrid2D(cells, 0.1, (0.0, 0.0))
    passable = grid.traversable()
    reference = dijkstra(passable, (0, 0), (29, 44))
    if math.isinf(reference):
        with pytest.raises(PlanningError, match='no path'):
            astar_2d(grid, grid.cell_to_world([[0, 0]])[0], grid.cell_to_world([[29, 44]])[0])
        return
    result = astar_2d(grid, grid.cell_to_world([[0, 0]])[0], grid.cell_to_world([[29, 44]])[0])
    assert result.length_m == pytest.approx(reference * 0.1, rel=1e-9)
    assert np.all(passable[tuple(result.cells.T)])
    steps = np.abs(np.diff(result.cells, axis=0))
    assert steps.max() == 1 and np.all(steps.sum(axis=1) >= 1)


def test_path_around_the_box_is_collision_free_and_optimal(box_grid, tmp_path):
    start, goal = (-1.4, -0.1), (1.4, -0.1)
    result = astar_2d(box_grid, start, goal)
    reference = dijkstra(box_grid.traversable(), *box_grid.world_to_cell([start, goal]))
    assert result.length_m <= 1.05 * reference * RES
    assert result.length_m == pytest.approx(reference * RES, rel=1e-9)
    # against the true geometry in the band, inflated by the robot radius
    points = densify(result.path_world)
    assert distance_to_box(points, BOX[0][:2], BOX[1][:2]).min() >= CONFIG.robot_radius
    wall_gap = np.min(np.concatenate([points - ROOM[0][:2], np.subtract(ROOM[1][:2], points)]))
    assert wall_gap >= CONFIG.robot_radius
    assert result.length_m > np.linalg.norm(np.subtract(goal, start))  # it went round
    png = plot_path(tmp_path / 'path.png', box_grid, result)
    assert cv2.imread(str(png)) is not None


def test_planning_errors_name_the_point_and_the_reason():
    cells = np.zeros((20, 20), np.int8)
    cells[5, 5] = OCCUPIED
    cells[15, 15] = UNKNOWN
    cells[2:7, 12] = cells[2:7, 16] = cells[2, 12:17] = cells[6, 12:17] = OCCUPIED  # a closed pen
    grid = OccupancyGrid2D(cells, 0.1, (0.0, 0.0), robot_radius=0.1)
    free_point = (0.15, 1.05)
    cases = [(((-0.5, 0.5), free_point), r'start \(-0.50, 0.50\) is outside the map'),
             ((free_point, (0.5, 2.5)), r'goal \(0.50, 2.50\) is outside the map'),
             (((0.55, 0.55), free_point), r'start \(0.55, 0.55\) is in an occupied cell'),
             ((free_point, (0.65, 0.55)), r'goal \(0.65, 0.55\) is within the robot radius'),
             ((free_point, (1.55, 1.55)), r'goal \(1.55, 1.55\) is in unknown'),
             ((free_point, (1.45, 0.45)),
              r'no path from start \(0.15, 1.05\) to goal \(1.45, 0.45\)')]
    for (start, goal), message in cases:
        with pytest.raises(PlanningError, match=message):
            astar_2d(grid, start, goal)
    grid.robot_radius = 0.0
    assert astar_2d(grid, free_point, (1.55, 1.55), allow_unknown=True).length_m > 0
    assert astar_2d(grid, free_point, (0.65, 0.55)).length_m > 0


def test_astar_3d_flies_round_a_wall():
    room = ((-1.5, -1.5, 0.0), (1.5, 1.5, 1.5))
    wall = ((-0.15, -0.65, 0.0), (0.15, 0.65, 1.5))  # floor to ceiling
    sensors = [(-1.0, 0.0, 0.75), (1.0, 0.0, 0.75), (0.0, 1.1, 0.75), (0.0, -1.1, 0.75),
               (0.0, 1.1, 0.3), (0.0, -1.1, 1.2)]
    resolution, radius = 0.1, 0.15
    octree_map = scan_scene(room, [wall], sensors, resolution)
    start, goal = (-1.0, 0.05, 0.75), (1.0, 0.05, 0.75)
    result = astar_3d(octree_map, start, goal, robot_radius=radius)
    assert result.path_world.shape[1] == 3
    points = densify(result.path_world)
    assert distance_to_box(points, *wall).min() >= radius
    assert np.min(np.concatenate([points - room[0], np.subtract(room[1], points)])) >= radius
    assert np.abs(result.path_world[:, 1]).max() >= 0.65 + radius  # it went round the wall
    voxels = octree_map.voxel_grid()
    passable = (voxels.state == 0) & ~inflate(voxels.state == 1, radius, resolution)
    reference = dijkstra(passable, *voxels.index(np.array([start, goal])))
    assert result.length_m == pytest.approx(reference * resolution, rel=1e-9)
    with pytest.raises(PlanningError, match=r'goal \(-0.15, 0.00, 0.75\) is in an occupied cell'):
        astar_3d(octree_map, start, (-0.15, 0.0, 0.75), robot_radius=radius)
    with pytest.raises(PlanningError, match=r'goal \(0.00, 0.00, 0.75\) is in unknown'):
        astar_3d(octree_map, start, (0.0, 0.0, 0.75), robot_radius=radius)
    with pytest.raises(PlanningError, match=r'goal \(0.00, 0.00, 5.00\) is outside the map'):
        astar_3d(octree_map, start, (0.0, 0.0, 5.0), robot_radius=radius)

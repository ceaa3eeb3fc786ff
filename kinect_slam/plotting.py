"""Plots written to PNG files (headless: matplotlib's Agg canvas, no pyplot): trajectories
against ground truth, and planned paths on the 2D grid."""
from __future__ import annotations

import os
from pathlib import Path
from typing import IO, Union

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from kinect_slam.evaluation import ate, transform_trajectory
from kinect_slam.files import atomic_output
from kinect_slam.mapping.grid import FREE, OCCUPIED, OccupancyGrid2D
from kinect_slam.mapping.planning import PlanResult
from kinect_slam.native import display
from kinect_slam.types import Trajectory

FIGURE_SIZE_IN = (6.4, 6.4)
DPI = 100  # 640x640 pixels
AXIS_NAMES = 'xyz'


def plane_axes(positions: np.ndarray) -> tuple[int, int]:
    """The two axes with the largest extent (max - min) of Nx3 positions, in index order.

    Falls back to (x, y) when the choice is unclear: fewer than 2 positions, or the third
    axis's extent within 20% of the second's.
    """
    if len(positions) < 2:
        return 0, 1
    extent = np.ptp(positions, axis=0)
    order = np.argsort(extent)[::-1]
    if extent[order[1]] <= 0 or extent[order[2]] >= 0.8 * extent[order[1]]:
        return 0, 1
    first, second = sorted(order[:2].tolist())
    return first, second


def plot_trajectory(path_png: Union[str, os.PathLike, IO[bytes]], estimate: Trajectory,
                    groundtruth: Trajectory | None = None, keyframes: Trajectory | None = None,
                    title: str = '') -> None:
    """Top view of the estimate (and keyframes), aligned to the ground truth when given.

    With ground truth, the estimate and keyframes are mapped by T_gt_est of ate() (SE(3),
    association within 0.02 s) and the title carries the ATE RMSE. The view plane is
    plane_axes() of the ground truth, else of the estimate; axes in metres, equal scale.
    """

    suffix = ''
    if groundtruth is not None:
        result = ate(groundtruth, estimate)
        estimate = transform_trajectory(estimate, result.T_gt_est, result.scale)
        if keyframes is not None:
            keyframes = transform_trajectory(keyframes, result.T_gt_est, result.scale)
        suffix = f'ATE RMSE {result.rmse:.3f} m ({result.pairs} pairs)'
    a, b = plane_axes((groundtruth if groundtruth is not None else estimate).positions)

    figure = Figure(figsize=FIGURE_SIZE_IN, dpi=DPI)
    FigureCanvasAgg(figure)
    axes = figure.add_subplot()
    if groundtruth is not None:
        axes.plot(groundtruth.positions[:, a], groundtruth.positions[:, b], color='0.3',
                  linestyle='--', linewidth=1.0, label='ground truth')
    label = 'estimate (aligned)' if groundtruth is not None else 'estimate'
    axes.plot(estimate.positions[:, a], estimate.positions[:, b], color='C0', linewidth=1.5,
              label=label)
    if keyframes is not None and len(keyframes):
        axes.scatter(keyframes.positions[:, a], keyframes.positions[:, b], s=12, color='C1',
                     zorder=3, label=f'keyframes ({len(keyframes)})')
    if len(estimate):
        axes.plot(*estimate.positions[0, [a, b]], marker='o', color='C2', linestyle='none',
                  label='start')
    axes.set_xlabel(f'{AXIS_NAMES[a]} [m]')
    axes.set_ylabel(f'{AXIS_NAMES[b]} [m]')
    axes.set_aspect('equal', adjustable='datalim')
    axes.grid(True, linewidth=0.3)
    axes.legend(loc='best', fontsize='small')
    axes.set_title('\n'.join(display(text) for text in (title, suffix) if text),
                   fontsize='medium')
    _save(figure, path_png)


def plot_path(png: str | Path, grid: OccupancyGrid2D, path=None, start=None, goal=None) -> Path:
    """PNG of the grid (free white, unknown grey, occupied black, inflation pink) with a path.

    path: a PlanResult or Nx2 world points; start, goal: world (x, y) markers (default: the
    path's ends). Axes in world metres, y up.
    """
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
    _save(figure, png, dpi=100)
    return png


def _save(figure: Figure, target, **options) -> None:
    """PNG of the figure into a binary handle, or into a path atomically."""
    if not isinstance(target, (str, os.PathLike)):
        figure.savefig(target, format='png', **options)
        return
    with atomic_output(target) as temporary:
        figure.savefig(temporary, format='png', **options)

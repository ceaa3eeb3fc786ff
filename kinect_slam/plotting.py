"""Plots written to PNG files (headless: matplotlib's Agg canvas, no pyplot): trajectories
against ground truth, planned paths on the 2D grid, and the figures of a run's report
(kinect_slam.report prepares their data): top and side views, errors and tracking over time,
per-stage time, the grid with the trajectory, loop closures, the 3D map, runs compared."""
from __future__ import annotations

import contextlib
import os
import warnings
from pathlib import Path
from dataclasses import dataclass, field
from typing import IO, Iterator, Union

import cv2
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.ticker import AutoLocator, MaxNLocator

from kinect_slam.errors import KinectSlamError
from kinect_slam.evaluation import ate, transform_trajectory
from kinect_slam.files import atomic_output
from kinect_slam.mapping.grid import FREE, OCCUPIED, OccupancyGrid2D
from kinect_slam.mapping.planning import PlanResult
from kinect_slam.native import display
from kinect_slam.types import Trajectory

FIGURE_SIZE_IN = (6.4, 6.4)
DPI = 100  # 640x640 pixels
# matplotlib widens an axis whose data has no extent (a run of one frame) itself, and says so
SINGULAR_LIMITS = 'Attempting to set identical'
AXIS_NAMES = 'xyz'
# major ticks an axis at most, less one (matplotlib's own choice: up to one per three label
# heights, 9-10 on the report's axes); each tick is two lines and a label made and drawn at every
# draw: teddy's seven report figures 513 -> 428 ms with 5 (median of six drawings in one
# process, 2026-12-25), 488 with 6
TICK_BINS = 5
# one PNG filter (each row less the row above) instead of libpng's choice among all five per
# row: the eight figures of a teddy run 188 -> 76 ms, the files within 6 % of the size; OpenCV
# before 4.11 (a distribution's python3-opencv) has no such parameter and encodes as before
PNG_PARAMETERS = [cv2.IMWRITE_PNG_COMPRESSION, 3] + (
    [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_UP] if hasattr(cv2, 'IMWRITE_PNG_FILTER')
    else [])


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
    figure, axes = _grid_figure(grid)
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
    if axes.get_legend_handles_labels()[0]:
        axes.legend(loc='upper right')
    return save_png(figure, png)


@contextlib.contextmanager
def _quiet_singular_limits() -> Iterator[None]:
    """A context in which matplotlib's warning about an axis without extent is not shown."""
    with warnings.catch_warnings():
        warnings.filterwarnings('ignore', SINGULAR_LIMITS)
        yield


def save_png(figure: Figure, png: str | Path, tight: bool = False) -> Path:
    """Write `figure` as a PNG at DPI; the folder is created. Its axes get fixed margins
    (fixed_margins), or with `tight` matplotlib's tight layout, which measures every label
    first: a third of the time of the report's figures. The ticks are thinned first
    (fewer_ticks), so that a layout measures the labels drawn."""
    fewer_ticks(figure)
    if tight:
        with _quiet_singular_limits():
            figure.tight_layout()
    else:
        fixed_margins(figure)
    png = Path(png)
    png.parent.mkdir(parents=True, exist_ok=True)
    _save(figure, png, dpi=DPI)
    return png


# margins around the axes of a one-column figure, inches: tick labels of up to 6 characters and
# an axis label on the left and the bottom, a title line (and its pad) per line at the top
MARGINS_IN = {'left': 0.85, 'right': 0.25, 'bottom': 0.6, 'top': 0.2, 'title_line': 0.22,
              'between': 0.25}


def fixed_margins(figure: Figure) -> None:
    """Place the axes of a figure of one column of panels (the report's, a plan) at fixed
    margins in inches (MARGINS_IN): what tight_layout finds for these figures, without
    measuring each label (tight_layout costs as much as drawing)."""
    width, height = figure.get_size_inches()
    panels = figure.axes
    if not panels:
        return
    title = panels[0].get_title() or ''
    lines = title.count('\n') + 1 if title else 0
    top = MARGINS_IN['top'] + MARGINS_IN['title_line'] * lines
    if getattr(panels[0], 'name', '') == '3d':  # its labels sit inside its box
        figure.subplots_adjust(left=0.02, right=0.98, bottom=0.02, top=1 - top / height)
        return
    rows, gap = len(panels), MARGINS_IN['between']
    panel_in = (height - top - MARGINS_IN['bottom'] - (rows - 1) * gap) / rows
    width_in = width - MARGINS_IN['left'] - MARGINS_IN['right']
    if min(panel_in, width_in) < 0.5:  # too small for fixed margins (a long, narrow grid)
        with _quiet_singular_limits():
            figure.tight_layout()
        return
    figure.subplots_adjust(left=MARGINS_IN['left'] / width,
                           right=1 - MARGINS_IN['right'] / width,
                           bottom=MARGINS_IN['bottom'] / height, top=1 - top / height,
                           hspace=gap / max(panel_in, 0.1))


def _grid_figure(grid: OccupancyGrid2D, width_in: float = 7.0) -> tuple[Figure, object]:
    """A figure of the grid (free white, unknown grey, occupied black, inflation by
    grid.robot_radius pink) in world metres, y up, each cell a square of pixels."""
    # 8-bit colours: matplotlib resamples them to the figure's pixels without normalising
    # floats (a 1280x1250 picture: 0.43 -> 0.2 s); with alpha, as RGBA, it does not copy the
    # resampled picture once more into RGBA (teddy's first grid figure in a process, the
    # report's case: 0.20 -> 0.13 s, the same pixels; 2026-12-25)
    rgb = np.full(grid.cells.shape + (4,), 153, dtype=np.uint8)
    rgb[grid.cells == FREE] = 255
    rgb[grid.inflated() & (grid.cells != OCCUPIED)] = (255, 191, 204, 255)
    rgb[grid.cells == OCCUPIED] = (0, 0, 0, 255)
    rgb[..., 3] = 255
    # at least 2 inches high: a long, narrow grid still leaves room for its labels
    figure = Figure(figsize=(width_in, max(2.0, width_in * grid.shape[0]
                                          / max(grid.shape[1], 1) + 0.5)))
    FigureCanvasAgg(figure)
    axes = figure.add_subplot()
    axes.imshow(rgb, origin='lower', extent=grid.extent(), interpolation='nearest')
    axes.set_xlabel('x [m]')
    axes.set_ylabel('y [m]')
    return figure, axes


def _figure(width_in: float, height_in: float, rows: int = 1, sharex: bool = False):
    figure = Figure(figsize=(width_in, height_in), dpi=DPI)
    FigureCanvasAgg(figure)
    axes = figure.subplots(rows, 1, sharex=sharex, squeeze=False)[:, 0]
    return figure, list(axes)


@dataclass
class TimelineMarks:
    """Times (s from the run's first frame) marked on the plots over time."""

    lost: np.ndarray = field(default_factory=lambda: np.empty(0))
    weak: np.ndarray = field(default_factory=lambda: np.empty(0))
    keyframes: np.ndarray = field(default_factory=lambda: np.empty(0))
    loop_closures: np.ndarray = field(default_factory=lambda: np.empty(0))

    def draw(self, axes, legend: bool) -> None:
        """Lost and weak frames as red / orange bands, loop closures as purple lines at their
        query keyframe, keyframes as ticks along the bottom edge."""
        for times, colour, name in ((self.lost, 'tab:red', 'lost'),
                                    (self.weak, 'tab:orange', 'weak')):
            for i, t in enumerate(times):
                axes.axvspan(t - 0.02, t + 0.02, color=colour, alpha=0.35, lw=0,
                             label=f'{name} ({len(times)})' if legend and i == 0 else None)
        for i, t in enumerate(self.loop_closures):
            axes.axvline(t, color='tab:purple', ls='--', lw=1.2,
                         label=(f'loop closure ({len(self.loop_closures)})'
                                if legend and i == 0 else None))
        if len(self.keyframes):
            axes.plot(self.keyframes, np.zeros(len(self.keyframes)), '|', color='0.35', ms=9,
                      transform=axes.get_xaxis_transform(), clip_on=False, linestyle='none',
                      label=f'keyframes ({len(self.keyframes)})' if legend else None)


def plot_view(positions: np.ndarray, groundtruth: np.ndarray | None,
              keyframes: np.ndarray | None, axis_pair: tuple[int, int], title: str) -> Figure:
    """One view of Nx3 map-frame positions (metres): the estimate, the ground truth (Mx3, in
    the same frame) and keyframes; axis_pair picks the plotted axes ((0, 1): from above)."""
    a, b = axis_pair
    figure, (axes,) = _figure(6.4, 5.2)
    if groundtruth is not None and len(groundtruth):
        axes.plot(groundtruth[:, a], groundtruth[:, b], color='0.3', ls='--', lw=1.0,
                  label='ground truth')
    axes.plot(positions[:, a], positions[:, b], color='C0', lw=1.5, label='estimate')
    if keyframes is not None and len(keyframes):
        axes.scatter(keyframes[:, a], keyframes[:, b], s=12, color='C1', zorder=3,
                     label=f'keyframes ({len(keyframes)})')
    if len(positions):
        axes.plot(*positions[0, [a, b]], 'o', color='C2', label='start')
    axes.set_xlabel(f'{AXIS_NAMES[a]} [m] (map frame)')
    axes.set_ylabel(f'{AXIS_NAMES[b]} [m] (map frame)')
    axes.set_aspect('equal', adjustable='datalim')
    axes.grid(True, lw=0.3)
    axes.legend(loc='best', fontsize='small')
    axes.set_title(title, fontsize='medium')
    return figure


def plot_over_time(series: list[tuple[str, np.ndarray, np.ndarray]], marks: TimelineMarks,
                   title: str) -> Figure:
    """One panel per (y label with its unit, times s, values), stacked on one time axis, each
    with the marks; the first panel carries the legend."""
    figure, panels = _figure(8.0, 2.2 * len(series) + 0.8, rows=len(series), sharex=True)
    for i, (axes, (label, times, values)) in enumerate(zip(panels, series)):
        axes.plot(times, values, color='C0', lw=1.0, marker='.', ms=3)
        marks.draw(axes, legend=i == 0)
        axes.set_ylabel(label)
        axes.set_ylim(bottom=0)
        axes.grid(True, lw=0.3)
    panels[0].set_title(title, fontsize='medium')
    if panels[0].get_legend_handles_labels()[0]:
        panels[0].legend(loc='upper right', fontsize='small', ncol=4)
    panels[-1].set_xlabel('time since the first frame [s]')
    return figure


def plot_stage_times(times: np.ndarray, stages: dict[str, np.ndarray],
                     decode: np.ndarray | None, marks: TimelineMarks,
                     frame_budget_ms: float = 1000.0 / 30) -> Figure:
    """Per-frame milliseconds of each tracking stage stacked over time, image decoding (on its
    own thread, so not stacked) as a line, and the 30 Hz frame budget."""
    figure, (axes,) = _figure(8.0, 4.2)
    if stages:
        axes.stackplot(times, *stages.values(), labels=list(stages), alpha=0.85, lw=0)
    if decode is not None:
        axes.plot(times, decode, color='k', lw=0.8, label='decode (reader thread)')
    axes.axhline(frame_budget_ms, color='tab:red', ls=':', lw=1.0, label='30 Hz budget')
    marks.draw(axes, legend=False)
    axes.set_xlabel('time since the first frame [s]')
    axes.set_ylabel('time per frame [ms]')
    axes.set_ylim(bottom=0)
    axes.grid(True, lw=0.3)
    axes.legend(loc='upper right', fontsize='small', ncol=3)
    axes.set_title('per-stage time of each frame', fontsize='medium')
    return figure


def plot_grid_run(grid: OccupancyGrid2D, trajectory_xy: np.ndarray,
                  keyframes_xy: np.ndarray | None, title: str) -> Figure:
    """The 2D grid (see _grid_figure) at a readable size, about 10 pixels a cell up to 16
    inches wide, with the trajectory and keyframes (map-frame x, y, metres) drawn on it."""
    width_in = min(16.0, max(7.0, grid.shape[1] * 10 / DPI + 1.5))
    figure, axes = _grid_figure(grid, width_in=width_in)
    if len(trajectory_xy):
        axes.plot(trajectory_xy[:, 0], trajectory_xy[:, 1], color='tab:blue', lw=1.5,
                  label='trajectory')
        axes.plot(*trajectory_xy[0], 'o', color='tab:green', label='start')
    if keyframes_xy is not None and len(keyframes_xy):
        axes.scatter(keyframes_xy[:, 0], keyframes_xy[:, 1], s=14, color='tab:orange',
                     zorder=3, label=f'keyframes ({len(keyframes_xy)})')
    axes.set_title(title, fontsize='medium')
    axes.legend(loc='upper right', fontsize='small')
    return figure


def plot_loop_closures(keyframes_xy: np.ndarray, odometry_edges: list[tuple[int, int]],
                       loop_edges: list[tuple[int, int, bool]], title: str) -> Figure:
    """Keyframes from above (map-frame x, y, metres) joined by their odometry edges, and the
    loop-closure edges: solid when kept, dotted when the final optimization removed them."""
    figure, (axes,) = _figure(6.4, 5.6)
    for n, (i, j) in enumerate(odometry_edges):
        axes.plot(*keyframes_xy[[i, j]].T, color='0.6', lw=1.0,
                  label='odometry edges' if n == 0 else None)
    axes.scatter(keyframes_xy[:, 0], keyframes_xy[:, 1], s=16, color='C0', zorder=3,
                 label=f'keyframes ({len(keyframes_xy)})')
    kept = removed = 0
    for i, j, active in loop_edges:
        first = kept == 0 if active else removed == 0
        label = 'loop closure' if active else 'removed by the final optimization'
        axes.plot(*keyframes_xy[[i, j]].T, color='tab:red', lw=1.6, ls='-' if active else ':',
                  label=label if first else None)
        kept, removed = kept + active, removed + (not active)
        for key in (i, j):
            axes.annotate(str(key), keyframes_xy[key], fontsize=7, color='tab:red',
                          xytext=(3, 3), textcoords='offset points')
    axes.set_xlabel('x [m] (map frame)')
    axes.set_ylabel('y [m] (map frame)')
    axes.set_aspect('equal', adjustable='datalim')
    axes.grid(True, lw=0.3)
    axes.legend(loc='best', fontsize='small')
    axes.set_title(title, fontsize='medium')
    return figure


def plot_cloud(points: np.ndarray, colours: np.ndarray | None, trajectory: np.ndarray,
               title: str) -> Figure:
    """The map cloud (Nx3 map frame, metres; colours Nx3 in [0, 1]) in perspective from above,
    with the trajectory; equal scale on all axes."""
    figure = Figure(figsize=(7.0, 6.0), dpi=DPI)
    FigureCanvasAgg(figure)
    axes = figure.add_subplot(projection='3d')
    axes.scatter(points[:, 0], points[:, 1], points[:, 2], s=1.2, depthshade=False,
                 c=colours if colours is not None else points[:, 2], linewidths=0)
    if len(trajectory):
        axes.plot(trajectory[:, 0], trajectory[:, 1], trajectory[:, 2], color='tab:red', lw=2,
                  label='trajectory')
        axes.legend(loc='upper right', fontsize='small')
    everything = np.concatenate([points, trajectory]) if len(trajectory) else points
    axes.set_box_aspect(np.maximum(np.ptp(everything, axis=0), 1e-3))
    axes.view_init(elev=35, azim=-120)
    axes.set_xlabel('x [m]')
    axes.set_ylabel('y [m]')
    axes.set_zlabel('z [m]')
    axes.set_title(title, fontsize='medium')
    return figure


def plot_comparison(names: list[str], ate_series: list[tuple[np.ndarray, np.ndarray] | None],
                    rows: list[dict]) -> Figure:
    """Several runs of one sequence side by side, as evo_res shows results: the position error
    over time of each run, its distribution (box plot), and RPE, fps and lost frames as bars.
    ate_series: (times s, errors m) per run, None without ground truth; rows: compare rows."""
    figure = Figure(figsize=(11.0, 7.5), dpi=DPI)
    FigureCanvasAgg(figure)
    layout = figure.add_gridspec(2, 3)
    over_time = figure.add_subplot(layout[0, :2])
    spread = figure.add_subplot(layout[0, 2])
    bars = [figure.add_subplot(layout[1, k]) for k in range(3)]
    colours = [f'C{k % 10}' for k in range(len(names))]
    with_truth = [k for k, series in enumerate(ate_series) if series is not None]
    for k in with_truth:
        times, errors = ate_series[k]
        over_time.plot(times, errors, color=colours[k], lw=1.0, label=names[k])
    if with_truth:
        spread.boxplot([ate_series[k][1] for k in with_truth], showfliers=False)
        spread.set_xticks(range(1, len(with_truth) + 1), [names[k] for k in with_truth],
                          rotation=30, ha='right', fontsize='small')
        over_time.legend(loc='upper right', fontsize='small')
    else:
        for axes in (over_time, spread):
            axes.text(0.5, 0.5, 'no ground truth in these run folders', ha='center',
                      transform=axes.transAxes)
    over_time.set_xlabel('time since the first frame [s]')
    over_time.set_ylabel('ATE [m]')
    over_time.set_title('position error after SE(3) alignment', fontsize='medium')
    spread.set_ylabel('ATE [m]')
    spread.set_title('ATE distribution', fontsize='medium')
    for axes, key, label in zip(bars, ('rpe_trans_rmse_m_per_s', 'fps', 'lost_frames'),
                                ('RPE RMSE [m/s]', 'frames per second [1/s]',
                                 'lost frames [count]')):
        values = [np.nan if row.get(key) is None else row[key] for row in rows]
        axes.bar(range(len(names)), values, color=colours)
        axes.set_xticks(range(len(names)), names, rotation=30, ha='right', fontsize='small')
        axes.set_ylabel(label)
        if max((v for v in values if np.isfinite(v)), default=0.0) <= 0:  # all zero (no lost
            axes.set_ylim(0.0, 1.0)  # frames): from 0, not matplotlib's -0.05 to 0.05
            if key == 'lost_frames':
                axes.set_yticks([0, 1])
        axes.grid(True, axis='y', lw=0.3)
    for axes in (over_time, spread):
        axes.grid(True, lw=0.3)
    return figure


BATCH_PANELS = (('ate_rmse_m', 'ATE RMSE [m]'), ('rpe_trans_rmse_m_per_s', 'RPE [m/s]'),
                ('fps', 'frames per second'))


def plot_batch_results(png: str | Path, rows: list[dict], configurations: list[str],
                       title: str = '') -> Path:
    """A batch's results as evo_res's statistics plot draws them: horizontal bars, one panel
    per metric (ATE RMSE, RPE, fps), one group per sequence, one bar (colour) per configuration
    in SPEC order; a run without the value (failed, no ground truth) has no bar.

    rows: kinect_slam.batch.result_rows() (keys sequence, configuration and the metrics).
    """
    sequences = list(dict.fromkeys(row['sequence'] for row in rows))
    value = {(row['sequence'], row['configuration']): row for row in rows}
    height = 0.8 / max(len(configurations), 1)
    figure = Figure(figsize=(4.0 * len(BATCH_PANELS),
                             1.2 + 0.3 * len(sequences) * max(len(configurations), 2)))
    FigureCanvasAgg(figure)
    for panel, (column, label) in enumerate(BATCH_PANELS):
        axes = figure.add_subplot(1, len(BATCH_PANELS), panel + 1)
        for c, configuration in enumerate(configurations):
            offsets = np.arange(len(sequences)) - 0.4 + (c + 0.5) * height
            widths = [value.get((sequence, configuration), {}).get(column) for sequence in
                      sequences]
            shown = [i for i, width in enumerate(widths) if width is not None]
            axes.barh(offsets[shown], [widths[i] for i in shown], height=height,
                      color=f'C{c % 10}', label=configuration)
        axes.set_yticks(np.arange(len(sequences)))
        axes.set_yticklabels(sequences if panel == 0 else [''] * len(sequences),
                             fontsize='small')
        axes.invert_yaxis()  # SPEC order from the top
        axes.set_xlabel(label)
        axes.grid(True, axis='x', linewidth=0.3)
    handles, labels = figure.axes[0].get_legend_handles_labels()
    figure.legend(handles, labels, loc='lower center', ncol=min(len(labels), 4) or 1,
                  fontsize='small')
    figure.suptitle(title, fontsize='medium')
    fewer_ticks(figure)  # before the layout measures the labels
    figure.tight_layout(rect=(0, 0.04 + 0.03 * ((len(labels) + 3) // 4), 1, 0.95))
    png = Path(png)
    _save(figure, png, dpi=100)
    return png


def _save(figure: Figure, target, dpi: float | None = None) -> None:
    """PNG of the figure into a binary handle, or into a path atomically."""
    data = png_bytes(figure, dpi)
    if not isinstance(target, (str, os.PathLike)):
        target.write(data)
        return
    with atomic_output(target) as temporary:
        Path(temporary).write_bytes(data)


def fewer_ticks(figure: Figure) -> None:
    """At most TICK_BINS + 1 major ticks on each axis whose ticks matplotlib places itself
    (AutoLocator; an axis given other ticks keeps them), at the same round steps. Before a
    layout is computed (save_png does it first), since the labels may change."""
    for axes in figure.axes:
        for axis in (getattr(axes, name, None) for name in ('xaxis', 'yaxis', 'zaxis')):
            if axis is not None and type(axis.get_major_locator()) is AutoLocator:
                axis.set_major_locator(MaxNLocator(nbins=TICK_BINS, steps=[1, 2, 2.5, 5, 10]))


def png_bytes(figure: Figure, dpi: float | None = None) -> bytes:
    """The figure drawn once on its Agg canvas, with fewer_ticks, and encoded by OpenCV: what
    Figure.savefig writes, in half its time (savefig draws the figure twice; a report's seven
    figures took 1.5 s that way, 0.85 s so)."""
    if dpi is not None:
        figure.set_dpi(dpi)
    fewer_ticks(figure)
    canvas = figure.canvas if isinstance(figure.canvas, FigureCanvasAgg) \
        else FigureCanvasAgg(figure)
    with _quiet_singular_limits():
        canvas.draw()
    rgb = cv2.cvtColor(np.asarray(canvas.buffer_rgba()), cv2.COLOR_RGBA2BGR)
    ok, encoded = cv2.imencode('.png', rgb, PNG_PARAMETERS)
    if not ok:
        raise KinectSlamError(f'cannot encode a {rgb.shape[1]}x{rgb.shape[0]} figure as PNG')
    return encoded.tobytes()

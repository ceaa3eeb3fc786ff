"""A run folder's report, built from its files alone, and several runs compared.

`write_report(folder)` writes `report.html` (self-contained: its images are PNG data URIs, no
script, nothing fetched) and the same figures as PNG files in `report/`:

- trajectory_top.png, trajectory_side.png: the estimate against the ground truth, from above
  and from the side, in the z-up map frame (the ground truth is aligned onto the estimate);
- errors.png: ATE and RPE over time, and the inliers of each frame, with lost / weak /
  keyframe / loop-closure marks;
- stage_times.png: per-stage milliseconds of every frame;
- grid.png: the 2D occupancy grid at a readable size with the trajectory and keyframes;
- loop_closures.png: the keyframes, their odometry edges and the loop-closure edges;
- map_3d.png: the coloured map cloud with the trajectory.

Files read (each optional but trajectory.tum): trajectory.tum, keyframes.tum, groundtruth.tum
(the run's ground truth, written by the pipeline), frames.csv (columns read by name; statuses
it does not know are counted, not drawn), metrics.json, config.yaml, map/map.json (keyframes,
edges of kind 'loop', T_map_world), map.yaml + map.pgm, cloud.ply.
`compare_runs` reads the same files of several folders (evo_res-style table and plot).
"""
from __future__ import annotations

import base64
import csv
import datetime
import html
import json
import logging
import math
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from kinect_slam.errors import DataError, KinectSlamError
from kinect_slam.evaluation import AteResult, RpeResult, ate, rpe
from kinect_slam.files import write_text_atomic
from kinect_slam.io.map_server import read_map_server
from kinect_slam.io.trajectory import read_tum_trajectory
from kinect_slam.mapping.dense import read_cloud_ply
from kinect_slam.mapping.floor import level_map_frame
from kinect_slam.mapping.grid import OccupancyGrid2D
from kinect_slam.native import display
from kinect_slam.types import Trajectory

log = logging.getLogger(__name__)

REPORT = 'report.html'
FIGURE_DIR = 'report'
GROUNDTRUTH = 'groundtruth.tum'
MAX_CLOUD_POINTS = 20000  # the 3D picture samples the cloud down to this (drawn 1.2 pt^2 each)
# metrics.json keys in the summary table: label and format (interrupted only when true)
SUMMARY = [('sequence', 'sequence', ''), ('frames', 'frames processed', ''),
           ('skipped_frames', 'frames skipped', ''), ('lost_frames', 'lost', ''),
           ('weak_frames', 'weak', ''), ('recovered_frames', 'recovered', ''),
           ('keyframes', 'keyframes', ''),
           ('loop_closures_accepted', 'loop closures accepted', ''),
           ('loop_closures_rejected', 'loop closures rejected', ''),
           ('fps', 'frames per second', '.1f'), ('elapsed_s', 'wall time [s]', '.1f'),
           ('tracking_ms', 'tracking per frame [ms, median]', '.1f'),
           ('tracking_ms_p95', 'tracking per frame [ms, 95th percentile]', '.1f'),
           ('ate_rmse_m', 'ATE RMSE [m]', '.4f'), ('ate_median_m', 'ATE median [m]', '.4f'),
           ('ate_max_m', 'ATE max [m]', '.4f'),
           ('rpe_trans_rmse_m_per_s', 'RPE RMSE [m/s]', '.4f'),
           ('rpe_rot_rmse_deg_per_s', 'RPE RMSE [deg/s]', '.3f'),
           ('gross_steps', 'gross steps (motion to the next frame > 3 cm or 3 deg wrong)', ''),
           ('gross_steps_tracked', 'gross steps between tracked frames', ''),
           ('interrupted', 'interrupted', ''), ('error', 'error', '')]


@dataclass
class RunFolder:
    """The files of a run folder that a report or a comparison reads (see the module doc)."""

    path: Path
    trajectory: Trajectory
    metrics: dict = field(default_factory=dict)
    frames: list[dict] = field(default_factory=list)
    keyframes: Trajectory | None = None
    groundtruth: Trajectory | None = None
    map_document: dict | None = None
    grid: OccupancyGrid2D | None = None
    config_text: str = ''
    _evaluation: tuple | None = field(default=None, repr=False)

    @classmethod
    def read(cls, path: str | Path, grid: bool = True,
             map_document: dict | None = None, map_json: bool = True) -> 'RunFolder':
        """DataError naming the folder when it holds no trajectory.tum. grid: read map.yaml +
        map.pgm too (else read_grid() reads them later, once they are written). map_document:
        map/map.json's content as the run that writes it gave it (the folder's is not read).
        map_json: read the folder's map/map.json (the pose graph of the report's loop figure),
        when map_document is not given."""
        path = Path(path)
        if not (path / 'trajectory.tum').is_file():
            raise DataError(f'{path}: not a run folder (no trajectory.tum)')
        run = cls(path, read_tum_trajectory(path / 'trajectory.tum'))
        if (path / 'metrics.json').is_file():
            run.metrics = _check_metrics(_read_json(path / 'metrics.json'), path / 'metrics.json')
        if (path / 'frames.csv').is_file():
            run.frames = read_frames_csv(path / 'frames.csv')
        for name, attribute in (('keyframes.tum', 'keyframes'), (GROUNDTRUTH, 'groundtruth')):
            if (path / name).is_file():
                setattr(run, attribute, read_tum_trajectory(path / name))
        if map_document is not None:
            run.map_document = map_document
        elif map_json and (path / 'map' / 'map.json').is_file():  # checked as a map load does
            from kinect_slam.io import map_store
            folder, run.map_document = map_store.read_document(path / 'map')
            map_store.check_document(run.map_document, folder / map_store.DOCUMENT)
        if (path / 'config.yaml').is_file():
            run.config_text = (path / 'config.yaml').read_text(encoding='utf-8',
                                                               errors='replace')
        if grid:
            run.read_grid()
        return run

    def read_grid(self) -> None:
        """The 2D grid of map.yaml + map.pgm, when there (None otherwise)."""
        self.grid = None
        if (self.path / 'map.yaml').is_file():
            cells, resolution, origin = read_map_server(self.path / 'map.yaml')
            self.grid = OccupancyGrid2D(cells, resolution, origin, self._robot_radius())

    @property
    def name(self) -> str:
        return self.metrics.get('sequence') or self.path.name

    @property
    def start_stamp(self) -> float:
        """Time zero of the plots over time: the first frame's stamp."""
        stamps = [self.trajectory.stamps.min()] if len(self.trajectory) else []
        stamps += [row['stamp'] for row in self.frames[:1] if _is_number(row.get('stamp'))]
        return float(min(stamps)) if stamps else 0.0

    @property
    def T_map_world(self) -> np.ndarray:
        """The map frame of the saved map; without one, a level first camera 1 m up."""
        document = self.map_document or {}
        if document.get('T_map_world') is not None:
            return np.asarray(document['T_map_world'], dtype=np.float64)
        return level_map_frame(1.0)

    def evaluation(self) -> tuple[AteResult | None, RpeResult | None]:
        """ATE and RPE (1 s) of trajectory.tum against groundtruth.tum, None where it cannot be
        computed (no ground truth, too short)."""
        if self._evaluation is None:
            absolute = relative = None
            if self.groundtruth is not None and len(self.trajectory) >= 2:
                try:
                    absolute = ate(self.groundtruth, self.trajectory)
                    relative = rpe(self.groundtruth, self.trajectory, 1.0, 's')
                except DataError as error:
                    log.info('%s: %s', self.path, error)
            self._evaluation = (absolute, relative)
        return self._evaluation

    def in_map(self, positions_world: np.ndarray) -> np.ndarray:
        """Nx3 world (first camera) positions in the map frame."""
        T = self.T_map_world
        return positions_world @ T[:3, :3].T + T[:3, 3]

    def groundtruth_in_map(self) -> np.ndarray | None:
        """Ground-truth positions aligned onto the estimate (the inverse of ATE's alignment),
        in the map frame; None without an evaluation."""
        absolute, _ = self.evaluation()
        if absolute is None:
            return None
        R, t = absolute.T_gt_est[:3, :3], absolute.T_gt_est[:3, 3]
        stamps = self.trajectory.stamps  # the span the estimate covers, not the file's margin
        during = (self.groundtruth.stamps >= stamps.min()) & (self.groundtruth.stamps
                                                              <= stamps.max())
        world = (self.groundtruth.positions[during] - t) @ R / absolute.scale
        return self.in_map(world)

    def column(self, name: str) -> np.ndarray:
        """frames.csv column as floats (NaN where missing or not a number)."""
        return np.array([row[name] if _is_number(row.get(name)) else np.nan
                         for row in self.frames], dtype=np.float64)

    def frame_times(self) -> np.ndarray:
        return self.column('stamp') - self.start_stamp

    def keyframe_entries(self) -> dict[int, dict]:
        """map.json keyframes by id."""
        return {entry['id']: entry for entry in (self.map_document or {}).get('keyframes', [])
                if isinstance(entry, dict) and 'id' in entry}

    def loop_edges(self) -> list[tuple[int, int, bool]]:
        """(match keyframe, query keyframe, kept) of map.json's edges of kind 'loop'."""
        return [(edge['i'], edge['j'], bool(edge.get('active', True)))
                for edge in (self.map_document or {}).get('edges', [])
                if isinstance(edge, dict) and edge.get('kind') == 'loop']

    def marks(self):
        """TimelineMarks of frames.csv's lost and weak frames and keyframes, and the query
        keyframe of each kept loop closure."""
        from kinect_slam.plotting import TimelineMarks
        times = self.frame_times()
        statuses = np.array([str(row.get('status', '')) for row in self.frames])
        keyframe = np.array([row.get('keyframe') is True for row in self.frames], dtype=bool)
        entries = self.keyframe_entries()
        loops = [entries[j]['stamp'] - self.start_stamp for _, j, kept in self.loop_edges()
                 if kept and j in entries]
        if not len(times) and self.keyframes is not None:
            keyframe_times = self.keyframes.stamps - self.start_stamp
        else:
            keyframe_times = times[keyframe] if len(times) else np.empty(0)
        return TimelineMarks(lost=times[statuses == 'lost'] if len(times) else np.empty(0),
                             weak=times[statuses == 'weak'] if len(times) else np.empty(0),
                             keyframes=keyframe_times, loop_closures=np.array(loops))

    def _robot_radius(self) -> float:
        try:
            config = yaml.safe_load((self.path / 'config.yaml').read_text())
            return float(config['grid']['robot_radius'])
        except (OSError, KeyError, TypeError, ValueError, yaml.YAMLError):
            return 0.0


def read_frames_csv(path: Path) -> list[dict]:
    """frames.csv rows by column name: numbers as floats (integers as int), True / False as
    booleans, empty cells dropped, other text kept (a status or cause)."""
    with open(path, newline='', encoding='utf-8', errors='replace') as handle:
        try:
            return [{key: _cell(value) for key, value in row.items()
                     if key is not None and value not in ('', None)}
                    for row in csv.DictReader(handle)]
        except csv.Error as error:  # e.g. a field over csv's limit of 131072 characters
            raise DataError(f'{display(path)}: unreadable ({error})') from None


def _cell(text: str):
    if text in ('True', 'False'):
        return text == 'True'
    try:
        return int(text)
    except ValueError:
        pass
    try:
        return float(text)
    except ValueError:
        return text


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _check_metrics(metrics: dict, path: Path) -> dict:
    """`metrics` when the fields the report shows have their types (DataError naming the file
    and field otherwise: a damaged metrics.json ended `report` in a format error)."""
    for key, _, _ in SUMMARY:
        value = metrics.get(key)
        if value is None:
            continue
        if key in ('sequence', 'error'):
            ok, wanted = isinstance(value, str), 'text'
        elif key == 'interrupted':
            ok, wanted = isinstance(value, bool), 'true or false'
        else:
            ok = _is_number(value) and math.isfinite(value)
            wanted = 'a finite number'
        if not ok:
            raise DataError(f'{display(path)}: {key}: expected {wanted}, got {value!r}'[:200])
    if not isinstance(metrics.get('skip_reasons', []), list):
        raise DataError(f'{display(path)}: skip_reasons: expected a list')
    return metrics


def _read_json(path: Path) -> dict:
    try:
        document = json.loads(path.read_text(encoding='utf-8'))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise DataError(f'{path}: unreadable ({error})') from None
    if not isinstance(document, dict):
        raise DataError(f'{path}: expected a JSON object')
    return document


# --- figures -------------------------------------------------------------------------------

@dataclass
class ReportFigure:
    name: str  # file stem under report/
    title: str
    caption: str
    figure: object  # matplotlib Figure


# the figures in the order of the page; the last two read the map files (map.yaml, cloud.ply)
FIGURE_ORDER = ('trajectory_top', 'trajectory_side', 'errors', 'stage_times', 'grid',
                'loop_closures', 'map_3d')


def build_figures(run: RunFolder) -> list[ReportFigure]:
    """The report's figures for what the folder holds (each one skipped when its data is not
    there), in FIGURE_ORDER."""
    return _in_order(run_figures(run) + map_figures(run))


def _in_order(figures: list[ReportFigure]) -> list[ReportFigure]:
    return sorted(figures, key=lambda item: FIGURE_ORDER.index(item.name))


def run_figures(run: RunFolder, names=None) -> list[ReportFigure]:
    """The figures of the trajectory, errors, stage times and loop closures: what needs no
    map file but map/map.json. names: only those of these figures (None: every one)."""
    from kinect_slam import plotting

    def wanted(name: str) -> bool:
        return names is None or name in names
    figures = []
    positions = run.in_map(run.trajectory.positions)
    keyframes = run.in_map(run.keyframes.positions) if run.keyframes is not None else None
    groundtruth = run.groundtruth_in_map()
    absolute, relative = run.evaluation()
    accuracy = (f'ATE RMSE {absolute.rmse:.4f} m over {absolute.pairs} poses'
                if absolute is not None else 'no ground truth')
    horizontal = 0 if np.ptp(positions[:, 0]) >= np.ptp(positions[:, 1]) else 1
    truth = ' and ground truth (aligned onto it, SE(3))' if groundtruth is not None else ''
    for name, pair, view in (('trajectory_top', (0, 1), 'from above'),
                             ('trajectory_side', (horizontal, 2), 'from the side')):
        if not wanted(name):
            continue
        figures.append(ReportFigure(
            name, f'Trajectory {view}',
            f'Estimate{truth} {view}, in the map frame (z up, on the floor); {accuracy}.',
            plotting.plot_view(positions, groundtruth, keyframes, pair,
                               f'{run.name}, {view}\n{accuracy}')))
    if wanted('errors'):
        figures.append(_errors_figure(run, absolute, relative))
    if run.frames and wanted('stage_times'):
        figures.append(_stage_figure(run))
    loops = _loop_figure(run) if wanted('loop_closures') else None
    if loops is not None:
        figures.append(loops)
    return figures


def map_figures(run: RunFolder, names=None) -> list[ReportFigure]:
    """The figures of the map files: the 2D grid (map.yaml) and the 3D map (cloud.ply).
    names: only those of these figures (None: both)."""
    from kinect_slam import plotting
    figures = []
    positions = run.in_map(run.trajectory.positions)
    keyframes = run.in_map(run.keyframes.positions) if run.keyframes is not None else None
    if run.grid is not None and (names is None or 'grid' in names):
        keyframes_xy = keyframes[:, :2] if keyframes is not None else None
        figures.append(ReportFigure(
            'grid', '2D occupancy grid',
            f'map.pgm ({run.grid.shape[1]}x{run.grid.shape[0]} cells of '
            f'{run.grid.resolution:.2f} m) drawn at a readable size: free white, unknown grey, '
            f'occupied black, within the robot radius ({run.grid.robot_radius:.2f} m) pink; '
            f'trajectory and keyframes on it.',
            plotting.plot_grid_run(run.grid, positions[:, :2], keyframes_xy,
                                   f'{run.name}: {run.grid.resolution:.2f} m cells')))
    cloud = _cloud_figure(run, positions) if names is None or 'map_3d' in names else None
    if cloud is not None:
        figures.append(cloud)
    return figures


def _errors_figure(run: RunFolder, absolute, relative) -> ReportFigure:
    from kinect_slam.plotting import plot_over_time
    start = run.start_stamp
    series, what = [], []  # the panels (y label, times, values) and the caption's names
    if absolute is not None:
        series.append(('ATE [m]', absolute.stamps - start, absolute.errors))
        what.append('ATE')
    if relative is not None:
        series.append(('RPE over 1 s [m]', relative.stamps_i - start, relative.trans_errors))
        series.append(('RPE over 1 s [deg]', relative.stamps_i - start,
                       relative.rot_errors_deg))
        what.append('RPE (translation and rotation)')
    if run.frames:
        series.append(('inliers [count]', run.frame_times(), run.column('inliers')))
        what.append('inliers')
    if not series:  # neither ground truth nor frames.csv: the trajectory's speed at least
        steps = np.linalg.norm(np.diff(run.trajectory.positions, axis=0), axis=1)
        series.append(('step [m]', run.trajectory.stamps[1:] - start, steps))
        what.append('step')
    marks = run.marks()
    what = ', '.join(what)
    return ReportFigure(
        'errors', 'Errors and tracking over time',
        f'{what} over time. ATE: position error of each pose after SE(3) alignment; RPE: '
        f'error of the motion over 1 s from each pose. Red bands: lost frames '
        f'({len(marks.lost)}), orange: weak ({len(marks.weak)}), purple dashed lines: loop '
        f'closures at their query keyframe ({len(marks.loop_closures)}), ticks at the bottom: '
        f'keyframes ({len(marks.keyframes)}).'
        + ('' if absolute is not None else ' No ground truth in this run folder.'),
        plot_over_time(series, marks, f'{run.name}: errors and tracking over time'))


def _stage_figure(run: RunFolder) -> ReportFigure:
    from kinect_slam.plotting import plot_stage_times
    names = [key for key in dict.fromkeys(k for row in run.frames for k in row)
             if key.endswith('_ms') and key != 'decode_ms']
    stages = {name[:-3]: np.nan_to_num(run.column(name)) for name in names}
    decode = run.column('decode_ms') if any('decode_ms' in row for row in run.frames) else None
    totals = sum(stages.values()) if stages else np.zeros(len(run.frames))
    median = float(np.median(totals)) if len(totals) else 0.0
    return ReportFigure(
        'stage_times', 'Time per stage',
        f'Milliseconds of each tracking stage per frame (stacked; median total '
        f'{median:.1f} ms), image decoding on the reader thread as a line, the 30 Hz budget '
        f'dotted. A keyframe\'s back-end (the window, loop closure, the map\'s share) is its '
        f'frame\'s "backend" band; the octree insertion and rebuilds run on other threads '
        f'(metrics.json).',
        plot_stage_times(run.frame_times(), stages, decode, run.marks()))


def _loop_figure(run: RunFolder) -> ReportFigure | None:
    from kinect_slam.plotting import plot_loop_closures
    entries = run.keyframe_entries()
    if not entries:
        return None
    ids = sorted(entries)
    index = {key: n for n, key in enumerate(ids)}
    world = np.array([np.asarray(entries[key]['T_world_cam'])[:3, 3] for key in ids])
    xy = run.in_map(world)[:, :2]
    edges = (run.map_document or {}).get('edges', [])
    odometry = [(index[e['i']], index[e['j']]) for e in edges
                if isinstance(e, dict) and e.get('kind') != 'loop'
                and e.get('i') in index and e.get('j') in index]
    if not odometry:  # no pose graph (loop closure off): consecutive keyframes
        odometry = [(n - 1, n) for n in range(1, len(ids))]
    loops = [(index[i], index[j], kept) for i, j, kept in run.loop_edges()
             if i in index and j in index]
    kept = sum(k for _, _, k in loops)
    title = (f'{run.name}: {kept} loop closures'
             + (f', {len(loops) - kept} removed by the final optimization'
                if len(loops) > kept else ''))
    return ReportFigure(
        'loop_closures', 'Loop closures',
        f'Keyframes from above (map frame) joined by their odometry edges, and the loop-closure '
        f'edges of the pose graph (map/map.json): {kept} kept'
        + (f', {len(loops) - kept} removed by the final optimization (dotted)'
           if len(loops) > kept else '') + '. Numbers: keyframe ids at the ends of loops.',
        plot_loop_closures(xy, odometry, loops, title))


def _cloud_figure(run: RunFolder, positions: np.ndarray) -> ReportFigure | None:
    from kinect_slam.plotting import plot_cloud
    path = run.path / 'cloud.ply'
    if not path.is_file():
        return None
    points, colours = read_cloud_ply(path)
    total = len(points)
    if not total:
        return None
    if len(points) > MAX_CLOUD_POINTS:
        keep = np.random.default_rng(0).choice(len(points), MAX_CLOUD_POINTS, replace=False)
        points = points[keep]
        colours = colours[keep] if colours is not None else None
    return ReportFigure(
        'map_3d', '3D map',
        f'cloud.ply ({total} points, {len(points)} drawn) in the map frame with the '
        f'trajectory (red). Open cloud.ply, map.bt or (a run with --mesh) mesh.ply in a 3D '
        f'viewer to turn it.',
        plot_cloud(points, colours, positions, f'{run.name}: coloured map cloud'))


# --- the page ------------------------------------------------------------------------------

PAGE_STYLE = '''
body { font-family: sans-serif; margin: 1.5em auto; max-width: 1400px; padding: 0 1em;
color: #222; }
h1 { font-size: 1.5em; } h2 { font-size: 1.1em; margin: 1.2em 0 0.4em; }
.tables { display: flex; gap: 3em; flex-wrap: wrap; }
.figures { display: grid; grid-template-columns: repeat(auto-fit, minmax(480px, 1fr));
gap: 0 2em; }
table { border-collapse: collapse; } td, th { padding: 2px 10px; border-bottom: 1px solid #ddd;
text-align: left; } td.number { text-align: right; font-variant-numeric: tabular-nums; }
figure { margin: 1em 0; } figure img { max-width: 100%; border: 1px solid #ccc; }
figcaption { font-size: 0.9em; color: #444; max-width: 800px; }
pre { background: #f6f6f6; padding: 0.6em; overflow-x: auto; font-size: 0.85em; }
'''


def write_report(folder: str | Path) -> Path:
    """Write report.html and report/*.png of a run folder from its files; returns the page."""
    drawing = ReportDrawing(folder)
    drawing.draw_run_figures()
    return drawing.finish()


class ReportDrawing:
    """A report drawn in two steps, as a run writes the files they read (report_process):
    draw_run_figures() once trajectory.tum, frames.csv, metrics.json and map/ are written (or
    with map/map.json's content given),
    finish() once the map files are (it reads map.yaml and cloud.ply then), writing the page.

    names: the figures this drawing draws (None: all). Two report processes share the figures
    that way; one writes the page (write_page) with the other's figures (`entries()`: name,
    title and caption), whose pictures it reads from report/."""

    def __init__(self, folder: str | Path, names=None, map_document: dict | None = None):
        # finish() reads the grid; map_document: see RunFolder.read
        self.run = RunFolder.read(folder, grid=False, map_document=map_document)
        if not len(self.run.trajectory):
            raise DataError(f'{display(self.run.path / "trajectory.tum")}: no pose (the run '
                            f'tracked no frame): nothing to report')
        self.names = None if names is None else frozenset(names)
        self.figures: list[ReportFigure] = []
        self.images: dict[str, str] = {}  # base64 PNG by figure name

    def draw_run_figures(self) -> None:
        self._save(run_figures(self.run, self.names))

    def draw_map_figures(self) -> None:
        if self.names is None or 'grid' in self.names:
            self.run.read_grid()  # written since the run figures were drawn
        self._save(map_figures(self.run, self.names))

    def finish(self) -> Path:
        self.draw_map_figures()
        return self.write_page()

    def entries(self) -> list[dict]:
        """The figures drawn here: name, title, caption (their PNGs are in report/)."""
        return [{'name': item.name, 'title': item.title, 'caption': item.caption}
                for item in self.figures]

    def write_page(self, others: list[dict] = ()) -> Path:
        """report.html with the figures drawn here and `others` (entries() of another drawing
        of this folder)."""
        figures, images = list(self.figures), dict(self.images)
        for entry in others:
            name = str(entry['name'])
            if name not in FIGURE_ORDER:
                raise DataError(f'report: unknown figure {name!r}')
            png = self.run.path / FIGURE_DIR / f'{name}.png'
            images[name] = base64.b64encode(png.read_bytes()).decode('ascii')
            figures.append(ReportFigure(name, str(entry['title']), str(entry['caption']), None))
        page = self.run.path / REPORT
        write_text_atomic(page, render_page(self.run, _in_order(figures), images))
        return page

    def _save(self, figures: list[ReportFigure]) -> None:
        from kinect_slam.plotting import save_png
        for item in figures:
            png = save_png(item.figure, self.run.path / FIGURE_DIR / f'{item.name}.png')
            self.images[item.name] = base64.b64encode(png.read_bytes()).decode('ascii')
            item.figure = None  # drawn: its memory is not needed any more
            self.figures.append(item)


def plot_run_trajectory(folder: str | Path | RunFolder) -> Path:
    """trajectory.png of a run folder (or of a RunFolder already read): the estimate with its
    keyframes, against groundtruth.tum when they overlap (alone, with a warning, when they do
    not)."""
    from kinect_slam.plotting import plot_trajectory
    run = folder if isinstance(folder, RunFolder) else RunFolder.read(folder, grid=False)
    png = run.path / 'trajectory.png'
    title = display(run.metrics.get('sequence') or '')
    try:
        plot_trajectory(png, run.trajectory, run.groundtruth, keyframes=run.keyframes,
                        title=title)
    except KinectSlamError as failure:  # e.g. no overlap with the ground truth
        if run.groundtruth is None:
            raise
        log.warning('plot against ground truth failed (%s), plotting the estimate alone',
                    failure)
        plot_trajectory(png, run.trajectory, None, keyframes=run.keyframes, title=title)
    return png


def warm_up() -> None:
    """Import matplotlib and load its fonts by drawing a small figure (what a report process
    does while the run tracks its frames)."""
    from kinect_slam.plotting import png_bytes
    from matplotlib.figure import Figure
    figure = Figure(figsize=(1, 1), dpi=20)
    axes = figure.add_subplot()
    axes.plot([0, 1], [0, 1], label='warm-up')
    axes.set_title('warm-up')
    axes.legend()
    png_bytes(figure)


def render_page(run: RunFolder, figures: list[ReportFigure], images: dict[str, str]) -> str:
    """The HTML of the report; images: base64 PNG by figure name."""
    e = html.escape
    metrics = run.metrics
    rows = [(label, format(metrics[key], spec)) for key, label, spec in SUMMARY
            if metrics.get(key) is not None and (key != 'interrupted' or metrics[key])]
    statuses = Counter(str(row.get('status', '?')) for row in run.frames)
    parts = [
        '<!DOCTYPE html>', '<html lang="en"><head><meta charset="utf-8">',
        f'<title>kinect_slam report: {e(run.name)}</title>',
        f'<style>{PAGE_STYLE}</style></head><body>',
        f'<h1>kinect_slam run: {e(run.name)}</h1>',
        f'<p>Run folder <code>{e(str(run.path))}</code>; report written '
        f'{datetime.datetime.now().isoformat(timespec="seconds")}.</p>',
        '<div class="tables"><div><h2>Summary</h2><table>',
        *[f'<tr><th>{e(label)}</th><td class="number">{e(value)}</td></tr>'
          for label, value in rows], '</table></div>']
    if statuses:
        parts += ['<div><h2>Frames by status</h2><table>',
                  *[f'<tr><th>{e(status)}</th><td class="number">{count}</td></tr>'
                    for status, count in statuses.most_common()], '</table></div>']
    parts.append('</div><div class="figures">')
    for item in figures:
        parts.append(f'<figure><h2>{e(item.title)}</h2><img alt="{e(item.name)}" '
                     f'src="data:image/png;base64,{images[item.name]}">'
                     f'<figcaption>{e(item.caption)} (<code>{FIGURE_DIR}/{item.name}.png'
                     f'</code>)</figcaption></figure>')
    parts.append('</div>')
    reasons = metrics.get('skip_reasons') or []
    if reasons:
        parts += [f'<h2>Skipped frames ({len(reasons)})</h2><pre>',
                  e('\n'.join(str(r) for r in reasons[:50])), '</pre>']
    parts += ['<h2>Files</h2><ul>',
              *[f'<li><a href="{e(path.name)}">{e(path.name)}</a></li>'
                for path in sorted(run.path.iterdir())
                # not the marker of a run writing its results, nor a file being written
                if path.name not in (REPORT, 'INCOMPLETE') and not path.name.startswith('.')],
              '</ul>']
    if run.config_text:
        parts += ['<details><summary>config.yaml</summary><pre>', e(run.config_text),
                  '</pre></details>']
    if metrics:
        parts += ['<details><summary>metrics.json</summary><pre>',
                  e(json.dumps(metrics, indent=2)), '</pre></details>']
    parts.append('</body></html>')
    return '\n'.join(parts) + '\n'


def _format(value) -> str:
    if isinstance(value, float):
        return f'{value:.4f}' if abs(value) < 10 else f'{value:.1f}'
    return str(value)


# --- several runs --------------------------------------------------------------------------

COMPARED = [('frames', 'frames'), ('lost_frames', 'lost'), ('keyframes', 'keyframes'),
            ('loop_closures_accepted', 'loops'), ('fps', 'fps'), ('ate_rmse_m', 'ATE RMSE [m]'),
            ('ate_mean_m', 'ATE mean [m]'), ('ate_median_m', 'ATE median [m]'),
            ('ate_max_m', 'ATE max [m]'), ('rpe_trans_rmse_m_per_s', 'RPE RMSE [m/s]'),
            ('rpe_rot_rmse_deg_per_s', 'RPE RMSE [deg/s]')]


@dataclass
class Comparison:
    rows: list[dict]  # one per run: 'run', 'sequence' and the COMPARED keys
    png: Path | None  # the plot, once written
    # each run's ATE over time (s from its first frame, m), None without ground truth
    series: list[tuple[np.ndarray, np.ndarray] | None] = field(default_factory=list)

    def plot(self, png: str | Path) -> Path:
        """Write the comparison plot (ATE over time, the COMPARED figures as bars) into png."""
        from kinect_slam.plotting import plot_comparison, save_png
        self.png = save_png(plot_comparison([row['run'] for row in self.rows], self.series,
                                            self.rows), png, tight=True)
        return self.png


def compare_runs(folders: list[str | Path], png: str | Path | None = None) -> Comparison:
    """A row per run folder (ATE and RPE computed again from trajectory.tum and groundtruth.tum
    when both are there, else taken from metrics.json) and, given png, the comparison plot
    there (Comparison.plot). A warning when the runs are not all of one sequence."""
    # the trajectories, metrics and ground truth only: a damaged map file is no reason not to
    runs = [RunFolder.read(folder, grid=False, map_json=False) for folder in folders]
    names = _short_names([run.path for run in runs])
    sequences = sorted({str(run.metrics.get('sequence', '?')) for run in runs})
    if len(sequences) > 1:
        log.warning('the runs are of different sequences (%s): their errors do not compare',
                    ', '.join(sequences))
    rows, series = [], []
    for name, run in zip(names, runs):
        row = {'run': name, 'sequence': run.metrics.get('sequence')}
        row.update({key: run.metrics.get(key) for key, _ in COMPARED})
        row['frames'] = row['frames'] if row['frames'] is not None else len(run.trajectory)
        absolute, relative = run.evaluation()
        if absolute is not None:
            row.update(ate_rmse_m=absolute.rmse, ate_mean_m=absolute.mean,
                       ate_median_m=absolute.median, ate_max_m=absolute.max)
            series.append((absolute.stamps - run.start_stamp, absolute.errors))
        else:
            series.append(None)
        if relative is not None:
            row.update(rpe_trans_rmse_m_per_s=relative.trans_rmse,
                       rpe_rot_rmse_deg_per_s=relative.rot_rmse_deg)
        rows.append(row)
    comparison = Comparison(rows, None, series)
    if png is not None:
        comparison.plot(png)
    return comparison


def format_comparison(rows: list[dict]) -> str:
    """Fixed-width table of compare_runs rows (a dash where a value is missing)."""
    header = ['run'] + [label for _, label in COMPARED]
    table = [[row['run']] + ['-' if row.get(key) is None else _format(row[key])
                             for key, _ in COMPARED] for row in rows]
    widths = [max(len(line[k]) for line in [header] + table) for k in range(len(header))]
    lines = ['  '.join(cell.ljust(w) if k == 0 else cell.rjust(w)
                       for k, (cell, w) in enumerate(zip(line, widths)))
             for line in [header] + table]
    return '\n'.join([lines[0], '-' * len(lines[0])] + lines[1:])


def _short_names(paths: list[Path]) -> list[str]:
    """Folder names, with parents added until they differ."""
    for depth in range(1, 6):
        names = ['/'.join(path.resolve().parts[-depth:]) for path in paths]
        if len(set(names)) == len(names):
            return names
    return [str(path) for path in paths]


__all__ = ['ReportDrawing', 'RunFolder', 'build_figures', 'compare_runs', 'format_comparison',
           'plot_run_trajectory', 'read_frames_csv', 'write_report']

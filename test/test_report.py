"""report.html of a run folder (opened in real headless Chromium), its figures checked for
content against the run's own numbers, frames.csv read defensively, and `compare` against evo."""
import base64
import csv
import json
import re
import shutil
import subprocess
import tempfile
from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import SMALL_INTRINSICS
from kinect_slam.cli import main
from kinect_slam.evaluation import ate
from kinect_slam.io.trajectory import read_tum_trajectory
from kinect_slam.report import RunFolder, build_figures, write_report

CHROMIUM_FLAGS = ['--headless', '--no-sandbox', '--disable-gpu', '--disable-quic',
                  '--no-first-run', '--disable-background-networking',
                  '--disable-component-update', '--disable-sync']
FIGURES = ['trajectory_top', 'trajectory_side', 'errors', 'stage_times', 'grid',
           'loop_closures', 'map_3d']


@pytest.fixture(scope='module')
def sequence_folder(tmp_path_factory):
    """45 synthetic 320x240 frames (1.5 s: long enough for RPE over 1 s) as a TUM folder."""
    from kinect_slam.datasets.synthetic import SyntheticSequence, write_tum_folder
    return write_tum_folder(SyntheticSequence(num_frames=45, width=320, height=240),
                            tmp_path_factory.mktemp('report_sequence') / 'small')


@pytest.fixture(scope='module')
def small_run(tmp_path_factory, sequence_folder):
    out = tmp_path_factory.mktemp('report') / 'run'
    assert main(['run', str(sequence_folder), '--out', str(out), '--intrinsics',
                 SMALL_INTRINSICS, '-q']) == 0
    return out


def _chromium():
    path = shutil.which('chromium') or shutil.which('chromium-browser')
    if path is None:
        pytest.skip('Chromium is not installed (./run.sh test installs the Debian package)')
    return path


def _browse(page, *arguments):
    """Chromium's output for `page` with `arguments`, in a fresh profile."""
    with tempfile.TemporaryDirectory() as profile:
        return subprocess.run([_chromium(), *CHROMIUM_FLAGS, f'--user-data-dir={profile}',
                               *arguments, page.as_uri()], capture_output=True, text=True,
                              timeout=120)


def test_every_run_folder_gets_a_self_contained_report(small_run):
    page = (small_run / 'report.html').read_text()
    sources = re.findall(r'<img [^>]*src="([^"]+)"', page)
    assert len(sources) == len(FIGURES)
    assert all(source.startswith('data:image/png;base64,') for source in sources)
    assert not re.search(r'(src|href)="(https?:)?//', page)  # nothing fetched
    assert '<script' not in page
    for name in FIGURES:  # the same figures as PNG files
        png = (small_run / 'report' / f'{name}.png').read_bytes()
        assert f'base64,{base64.b64encode(png).decode()}"' in page, name
    assert 'ATE RMSE [m]' in page and 'loop closures accepted' in page
    assert 'gross steps between tracked frames' in page
    metrics = json.loads((small_run / 'metrics.json').read_text())
    assert f"{metrics['ate_rmse_m']:.4f}" in page


def test_the_report_renders_in_chromium_with_every_image(small_run, tmp_path):
    """A copy of the page with a script that records, after load, each image's state."""
    probe = tmp_path / 'probe.html'
    probe.write_text((small_run / 'report.html').read_text().replace('</body>', '''<script>
window.addEventListener('load', () => { document.body.setAttribute('data-images',
  JSON.stringify([...document.images].map(i => [i.alt, i.complete, i.naturalWidth,
                                                 i.naturalHeight]))); });
</script></body>'''))
    result = _browse(probe, '--virtual-time-budget=5000', '--dump-dom')
    match = re.search(r'data-images="([^"]*)"', result.stdout)
    assert match, result.stderr[-2000:]
    images = json.loads(match.group(1).replace('&quot;', '"'))
    assert [image[0] for image in images] == FIGURES
    for name, complete, width, height in images:
        png = cv2.imread(str(small_run / 'report' / f'{name}.png'))
        assert complete and (width, height) == (png.shape[1], png.shape[0]), name
    screenshot = tmp_path / 'page.png'
    _browse(small_run / 'report.html', f'--screenshot={screenshot}', '--window-size=1100,1400',
            '--hide-scrollbars')
    picture = cv2.imread(str(screenshot))
    assert picture is not None and picture.shape[:2] == (1400, 1100)
    assert (picture < 200).any(axis=2).mean() > 0.02  # text and plots, not a blank page


def _ink(png_path) -> tuple[float, float]:
    """Shares of pixels that are not near-white, and of coloured ones (data: axes, text and
    grid lines are grey)."""
    image = cv2.imread(str(png_path)).astype(int)
    colourful = image.max(axis=2) - image.min(axis=2) > 60
    return float((image < 230).any(axis=2).mean()), float(colourful.mean())


def _labels(figure) -> list[tuple[str, str]]:
    return [(axes.get_xlabel(), axes.get_ylabel()) for axes in figure.axes
            if axes.get_visible() and (axes.get_xlabel() or axes.get_ylabel())]


def test_plots_have_content_labelled_axes_and_units(small_run):
    run = RunFolder.read(small_run)
    figures = {item.name: item for item in build_figures(run)}
    assert list(figures) == FIGURES
    for name, item in figures.items():
        ink, colour = _ink(small_run / 'report' / f'{name}.png')
        assert ink > 0.01 and colour > 0.0003, (name, ink, colour)
        for axes in item.figure.axes:
            if axes.get_xlabel():  # every labelled axis names its unit
                assert re.search(r'\[[^\]]+\]', axes.get_xlabel()), (name, axes.get_xlabel())
            assert not axes.get_ylabel() or re.search(r'\[[^\]]+\]', axes.get_ylabel()), name
        assert _labels(item.figure), name
    # the data drawn are the run's: ATE of trajectory.tum against groundtruth.tum ...
    truth = ate(read_tum_trajectory(small_run / 'groundtruth.tum'),
                read_tum_trajectory(small_run / 'trajectory.tum'))
    ate_panel = figures['errors'].figure.axes[0]
    assert ate_panel.get_ylabel() == 'ATE [m]'
    np.testing.assert_allclose(ate_panel.lines[0].get_ydata(), truth.errors)
    # ... the top view is the trajectory in the map frame, keyframes as in keyframes.tum
    T_map_world = np.array(json.loads((small_run / 'map' / 'map.json').read_text())
                           ['T_map_world'])
    positions = read_tum_trajectory(small_run / 'trajectory.tum').positions
    in_map = positions @ T_map_world[:3, :3].T + T_map_world[:3, 3]
    top = figures['trajectory_top'].figure.axes[0]
    estimate = [line for line in top.lines if line.get_label() == 'estimate'][0]
    np.testing.assert_allclose(np.c_[estimate.get_xdata(), estimate.get_ydata()], in_map[:, :2])
    side = figures['trajectory_side'].figure.axes[0]
    assert side.get_ylabel() == 'z [m] (map frame)'
    grid_axes = figures['grid'].figure.axes[0]
    drawn = [line for line in grid_axes.lines if line.get_label() == 'trajectory'][0]
    np.testing.assert_allclose(drawn.get_xydata(), in_map[:, :2])
    keyframes = len(read_tum_trajectory(small_run / 'keyframes.tum'))
    assert f'keyframes ({keyframes})' in [text.get_text() for text in
                                          grid_axes.get_legend().get_texts()]
    # the grid is drawn at a readable size: at least 8 pixels per cell
    grid_png = cv2.imread(str(small_run / 'report' / 'grid.png'))
    assert grid_png.shape[1] / run.grid.shape[1] >= 8
    # per-stage time: one stacked band per stage column of frames.csv
    with open(small_run / 'frames.csv') as handle:
        columns = next(csv.reader(handle))
    stages = [c[:-3] for c in columns if c.endswith('_ms') and c != 'decode_ms']
    legend = [t.get_text() for t in figures['stage_times'].figure.axes[0].get_legend().get_texts()]
    assert legend[:len(stages)] == stages


def _edit_json(name: str, edit):
    def damage(folder: Path):
        document = json.loads((folder / name).read_text())
        edit(document)
        (folder / name).write_text(json.dumps(document))
    return damage


@pytest.mark.parametrize('damage, message', [
    (_edit_json('metrics.json', lambda m: m.update(fps='fast')),
     "metrics.json: fps: expected a finite number, got 'fast'"),
    (_edit_json('metrics.json', lambda m: m.update(sequence=[1, 2])),
     'metrics.json: sequence: expected text, got [1, 2]'),
    (_edit_json('metrics.json', lambda m: m.update(skip_reasons=5)),
     'metrics.json: skip_reasons: expected a list'),
    (lambda folder: (folder / 'frames.csv').write_text('stamp,status\n1,' + 'x' * 200_000 + '\n'),
     'frames.csv: unreadable (field larger than field limit'),
    (_edit_json('map/map.json', lambda d: d.update(T_map_world='x')),
     "map/map.json: T_map_world: expected a 4x4 matrix of finite numbers, got 'x'"),
    (_edit_json('map/map.json', lambda d: d['keyframes'][1].update(stamp='x')),
     "map/map.json: keyframes[1].stamp: expected a finite number, got 'x'"),
    (lambda folder: (folder / 'map.yaml').write_text((folder / 'map.yaml').read_text().replace(
        'resolution: 0.', 'resolution: 1.0e-300 #')),
     'map.yaml: resolution must be positive (at least 0.0001 m), got 1e-300'),
    (lambda folder: (folder / 'cloud.ply').write_bytes(
        b'ply\nformat ascii 1.0\nelement vertex 100000000000\nproperty float x\n'
        b'property float y\nproperty float z\nend_header\n0 0 0\n'),
     'cloud.ply: its header claims 100000000000 points in 117 bytes'),
])
def test_a_damaged_run_folder_is_one_line(small_run, tmp_path, capfd, damage, message):
    """What a fault-injection pass found ending `report` in a traceback: metrics.json fields
    of another type, a frames.csv field over csv's limit, a map.json that a map load would
    refuse, a map.yaml resolution of 1e-300, a PLY header claiming 1e11 points (std::bad_alloc
    in open3d)."""
    run_copy = Path(shutil.copytree(small_run, tmp_path / 'run'))
    damage(run_copy)
    capfd.readouterr()
    assert main(['report', str(run_copy)]) == 1
    err = capfd.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0] and err[0].startswith('kinect-slam: error: '), err


def test_unknown_columns_and_statuses_are_read_defensively(small_run, tmp_path):
    """frames.csv from a newer version: a column gone, a new one, a 'weak' status and one the
    report does not know."""
    run_copy = shutil.copytree(small_run, tmp_path / 'run')
    with open(run_copy / 'frames.csv') as handle:
        rows = list(csv.DictReader(handle))
    for row in rows:
        del row['inliers']
        row['hypothesis'] = 'features'
    rows[5]['status'], rows[9]['status'] = 'weak', 'mystery'
    with open(run_copy / 'frames.csv', 'w', newline='') as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    write_report(run_copy)
    run = RunFolder.read(run_copy)
    marks = run.marks()
    start = run.start_stamp
    np.testing.assert_allclose(marks.weak, [float(rows[5]['stamp']) - start])
    assert len(marks.lost) == 0
    page = (run_copy / 'report.html').read_text()
    assert '<th>mystery</th><td class="number">1</td>' in page
    assert '<th>weak</th><td class="number">1</td>' in page
    errors = {item.name: item for item in build_figures(run)}['errors'].figure
    assert [axes.get_ylabel() for axes in errors.axes] == [
        'ATE [m]', 'RPE over 1 s [m]', 'RPE over 1 s [deg]', 'inliers [count]']
    assert np.isnan(errors.axes[3].lines[0].get_ydata()).all()  # the column is gone


def test_a_folder_with_only_a_trajectory_still_gets_a_report(small_run, tmp_path):
    folder = tmp_path / 'bare'
    folder.mkdir()
    shutil.copy(small_run / 'trajectory.tum', folder)
    write_report(folder)
    assert sorted(p.name for p in (folder / 'report').iterdir()) == [
        'errors.png', 'trajectory_side.png', 'trajectory_top.png']
    assert main(['report', str(tmp_path / 'nothing')]) == 1


def test_a_run_folder_without_poses_is_one_line(small_run, tmp_path, capsys):
    """trajectory.tum with its header only (a run that tracked nothing; such runs write no
    report themselves): `kinect-slam report` says so in one line, exit 1."""
    folder = shutil.copytree(small_run, tmp_path / 'empty')
    (folder / 'trajectory.tum').write_text('# timestamp tx ty tz qx qy qz qw\n')
    capsys.readouterr()
    assert main(['report', str(folder)]) == 1
    assert capsys.readouterr().err.strip() == (
        f'kinect-slam: error: {folder / "trajectory.tum"}: no pose (the run tracked no frame): '
        f'nothing to report')


def test_report_command_rebuilds_the_page(small_run, tmp_path, capsys):
    run_copy = shutil.copytree(small_run, tmp_path / 'run')
    shutil.rmtree(run_copy / 'report')
    (run_copy / 'report.html').unlink()
    assert main(['report', str(run_copy)]) == 0
    assert capsys.readouterr().out.strip() == f'report: {run_copy / "report.html"}'
    assert len(list((run_copy / 'report').glob('*.png'))) == len(FIGURES)


def _evo_ape_rmse(groundtruth, estimate) -> float:
    from evo.core import metrics, sync
    from evo.tools import file_interface
    reference = file_interface.read_tum_trajectory_file(str(groundtruth))
    trajectory = file_interface.read_tum_trajectory_file(str(estimate))
    reference, trajectory = sync.associate_trajectories(reference, trajectory, max_diff=0.02)
    trajectory.align(reference)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((reference, trajectory))
    return ape.get_statistic(metrics.StatisticsType.rmse)


def test_compare_tables_and_plots_runs_as_evo_measures_them(small_run, sequence_folder,
                                                             tmp_path, capsys):
    pytest.importorskip('evo')
    other = tmp_path / 'sift'
    assert main(['run', str(sequence_folder), '--out', str(other), '--intrinsics',
                 SMALL_INTRINSICS, '--features', 'sift', '--no-loop-closure', '-q']) == 0
    capsys.readouterr()
    png = tmp_path / 'compare.png'
    assert main(['compare', str(small_run), str(other), '--png', str(png), '--json']) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [row['run'] for row in rows] == ['run', 'sift']
    for row, folder in zip(rows, (small_run, other)):
        expected = _evo_ape_rmse(folder / 'groundtruth.tum', folder / 'trajectory.tum')
        assert row['ate_rmse_m'] == pytest.approx(expected, rel=1e-6)
        metrics = json.loads((folder / 'metrics.json').read_text())
        assert row['fps'] == metrics['fps'] and row['lost_frames'] == metrics['lost_frames']
        assert row['rpe_trans_rmse_m_per_s'] == pytest.approx(metrics['rpe_trans_rmse_m_per_s'])
        assert row['rpe_trans_rmse_m_per_s'] > 0
    assert _ink(png)[1] > 0.01
    assert main(['compare', str(small_run), str(other), '--png', str(png)]) == 0
    table = capsys.readouterr().out.splitlines()
    assert table[0].split()[:3] == ['run', 'frames', 'lost']
    assert table[2].split()[0] == 'run' and table[3].split()[0] == 'sift'
    assert f"{rows[1]['ate_rmse_m']:.4f}" in table[3]


def test_compare_reads_no_map_file(small_run, tmp_path, capsys):
    """compare needs the trajectories and metrics: a damaged map.yaml or map/map.json of a run
    does not stop it (a report of that folder still says which file is at fault)."""
    other = shutil.copytree(small_run, tmp_path / 'damaged')
    (other / 'map.yaml').write_text('image: [unclosed\n')
    (other / 'map' / 'map.json').write_text('{"keyframes": ')
    png = tmp_path / 'c.png'
    assert main(['compare', str(small_run), str(other), '--png', str(png), '--json']) == 0
    first, second = json.loads(capsys.readouterr().out)
    assert first['ate_rmse_m'] == pytest.approx(second['ate_rmse_m']) and png.is_file()
    assert main(['report', str(other)]) == 1
    assert 'map/map.json: unreadable map' in capsys.readouterr().err


def test_compare_warns_about_runs_of_different_sequences(small_run, tmp_path, capsys):
    other = shutil.copytree(small_run, tmp_path / 'other')
    metrics = json.loads((other / 'metrics.json').read_text())
    (other / 'metrics.json').write_text(json.dumps(dict(metrics, sequence='another')))
    assert main(['compare', str(small_run), str(other), '--png', str(tmp_path / 'c.png')]) == 0
    assert 'different sequences (another, small)' in capsys.readouterr().err


@pytest.mark.slow
def test_loop_closures_are_drawn_where_the_pose_graph_has_them(tmp_path):
    """synthetic:loop (300 frames; 118 s in the full suite on 2026-12-17, two cores shared at
    a load average of about 10): the loop-closure figure and the marks over time follow
    map.json's loop edges."""
    out = tmp_path / 'loop'
    assert main(['run', 'synthetic:loop', '--out', str(out), '-q']) == 0
    metrics = json.loads((out / 'metrics.json').read_text())
    document = json.loads((out / 'map' / 'map.json').read_text())
    loops = [e for e in document['edges'] if e['kind'] == 'loop' and e['active']]
    assert metrics['loop_closures_accepted'] == len(loops) > 0
    run = RunFolder.read(out)
    figures = {item.name: item for item in build_figures(run)}
    axes = figures['loop_closures'].figure.axes[0]
    solid = [line for line in axes.lines if line.get_color() == 'tab:red'
             and line.get_linestyle() == '-']
    assert len(solid) == len(loops)
    stamps = {k['id']: k['stamp'] for k in document['keyframes']}
    expected = sorted(stamps[e['j']] - run.start_stamp for e in loops)
    np.testing.assert_allclose(sorted(run.marks().loop_closures), expected)
    errors = figures['errors'].figure.axes[0]
    purple = [line for line in errors.lines if line.get_color() == 'tab:purple']
    np.testing.assert_allclose(sorted(line.get_xdata()[0] for line in purple), expected)


# --- the report process ---------------------------------------------------------------------

def _without_report(run_folder, copy):
    shutil.copytree(run_folder, copy)
    shutil.rmtree(copy / 'report')
    for name in ('report.html', 'trajectory.png'):
        (copy / name).unlink(missing_ok=True)
    return copy


def _running(pid: int) -> bool:
    """Whether process `pid` runs (a zombie, or gone: no)."""
    try:
        with open(f'/proc/{pid}/stat') as stat:
            return stat.read().rsplit(')', 1)[1].split()[0] != 'Z'
    except FileNotFoundError:
        return False


@pytest.mark.parametrize('processes, handed', [(2, False), (1, False), (2, True)])
def test_the_report_process_draws_what_this_process_draws(small_run, tmp_path, processes,
                                                          handed):
    """The same figures, byte for byte, and the same page (but for its time) from the report
    processes, sharing the figures or one alone, as from write_report here; also with map/
    not written yet and map.json's content handed over (a run writes map/ meanwhile). The
    processes are not in this one's process group (a terminal's Ctrl-C is
    for the run)."""
    import os

    from kinect_slam.report import plot_run_trajectory
    from kinect_slam.report_process import SHARES, ReportProcess
    assert sorted(sum(SHARES, ())) == sorted(FIGURES)
    there = _without_report(small_run, tmp_path / 'there')
    here = _without_report(small_run, tmp_path / 'here')
    document = None
    if handed:
        document = json.loads((there / 'map' / 'map.json').read_text())
        shutil.move(there / 'map', tmp_path / 'map')
    with ReportProcess.start(processes) as report:
        pids = report.pids
        assert len(pids) == processes
        assert all(os.getpgid(pid) != os.getpgid(0) for pid in pids)
        report.begin(there, trajectory_png=True, map_document=document)
        if handed:  # written once the children drew the figures of the run without it
            import time
            drawn = [there / 'trajectory.png'] + [there / 'report' / f'{name}.png' for name in
                                                  FIGURES if name not in ('grid', 'map_3d')]
            deadline = time.monotonic() + 60
            while not all(path.is_file() for path in drawn) and time.monotonic() < deadline:
                time.sleep(0.02)
            shutil.move(tmp_path / 'map', there / 'map')
        assert sorted(report.finish()) == ['report.html', 'trajectory.png']
    import time
    deadline = time.monotonic() + 5.0  # the context's close() killed both, neither owing
    while any(_running(pid) for pid in pids) and time.monotonic() < deadline:  # anything
        time.sleep(0.01)
    assert not any(_running(pid) for pid in pids)
    plot_run_trajectory(here)  # first, as a run draws them: the page lists the files there
    write_report(here)
    page = (there / 'report.html').read_text()
    assert len(re.findall(r'<img [^>]*src="data:image/png;base64,', page)) == len(FIGURES)
    for name in [f'report/{figure}.png' for figure in FIGURES] + ['trajectory.png']:
        assert (there / name).read_bytes() == (here / name).read_bytes(), name
    def without_folder_and_time(text: str, folder) -> str:
        return re.sub(r'report written [0-9T:-]+', '', text.replace(str(folder), 'FOLDER'))
    import difflib
    diff = list(difflib.unified_diff(
        without_folder_and_time(page, there).splitlines(),
        without_folder_and_time((here / 'report.html').read_text(), here).splitlines(),
        lineterm='', n=0))
    assert not diff, '\n'.join(line[:200] for line in diff[:12])


def test_with_no_pipes_for_the_second_report_process_the_first_draws_alone(small_run, tmp_path,
                                                                          monkeypatch):
    """Out of file descriptors for the second's pipes: one process draws every figure, and the
    pipe made before the failure is closed."""
    import os

    from kinect_slam import report_process
    real, calls = os.pipe, []

    def pipe():
        calls.append(1)
        if len(calls) == 2:  # start()'s second pipe
            raise OSError(24, 'Too many open files')
        return real()
    open_fds = len(os.listdir('/proc/self/fd'))
    monkeypatch.setattr(report_process.os, 'pipe', pipe)
    folder = _without_report(small_run, tmp_path / 'run')
    with report_process.ReportProcess.start(2) as report:
        monkeypatch.setattr(report_process.os, 'pipe', real)
        assert len(report.pids) == 1
        report.begin(folder, trajectory_png=True)
        assert sorted(report.finish()) == ['report.html', 'trajectory.png']
    assert all((folder / 'report' / f'{name}.png').is_file() for name in FIGURES)
    assert len(os.listdir('/proc/self/fd')) == open_fds


def test_a_report_process_error_names_its_cause(tmp_path):
    from kinect_slam.report_process import ReportProcess, ReportProcessError
    with ReportProcess.start() as report:
        report.begin(tmp_path, trajectory_png=False)
        with pytest.raises(ReportProcessError, match='not a run folder'):
            report.finish()


def test_a_run_whose_report_process_died_draws_the_report_itself(sequence_folder, tmp_path):
    from kinect_slam.config import Config
    from kinect_slam.datasets import open_sequence
    from kinect_slam.pipeline import run
    from kinect_slam.report_process import ReportProcess
    from kinect_slam.types import Intrinsics
    report = ReportProcess.start()
    for child in report._children:
        child.process.kill()
        child.process.wait()
    config = Config()
    config.set('data.max_frames', 12)
    sequence = open_sequence(sequence_folder, intrinsics=Intrinsics.parse(SMALL_INTRINSICS))
    result = run(sequence, config, tmp_path / 'out', report=report)
    report.close()
    assert result.error is None
    assert not (tmp_path / 'out' / 'INCOMPLETE').exists()
    page = (tmp_path / 'out' / 'report.html').read_text()
    assert len(re.findall(r'<img ', page)) == len(FIGURES)
    assert cv2.imread(str(tmp_path / 'out' / 'trajectory.png')) is not None


def test_the_report_process_ends_with_the_process_that_started_it():
    """A run killed while writing gets no report drawn after it (PR_SET_PDEATHSIG)."""
    import sys
    import time
    parent = subprocess.run(
        [sys.executable, '-c', 'import os\nfrom kinect_slam.report_process import ReportProcess\n'
         'print(*ReportProcess.start().pids, flush=True)\nos._exit(0)'],
        capture_output=True, text=True, timeout=60)
    children = [int(pid) for pid in parent.stdout.split()]
    assert len(children) == 2

    def alive(child: int) -> bool:
        try:
            with open(f'/proc/{child}/stat') as stat:
                return not stat.read().split(') ')[1].startswith('Z')  # a zombie has ended
        except FileNotFoundError:
            return False
    deadline = time.monotonic() + 10
    while any(alive(child) for child in children) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not any(alive(child) for child in children)


def test_the_report_processes_started_early_are_the_run_s(tmp_path):
    """`python -m kinect_slam run` starts its report processes before the command line's
    imports (report_process.start_early), and the run takes them: they draw the report, at the
    run's log level (started before -v was read, they get it with `begin`: the report's INFO
    line reaches stderr). Processes no command took end when the program does."""
    import sys
    out = tmp_path / 'run'
    done = subprocess.run([sys.executable, '-m', 'kinect_slam', 'run', 'synthetic',
                           '--max-frames', '3', '--out', str(out), '-v'],
                          capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert (out / 'report.html').is_file() and (out / 'report' / 'map_3d.png').is_file()
    assert f'INFO: {out}: RPE: no pose pairs' in done.stderr  # a report process's record
    from kinect_slam import report_process
    report_process.start_early()
    early = report_process._EARLY[0]
    try:
        assert report_process.ReportProcess.start() is early and not report_process._EARLY
    finally:
        early.close()
    code = ('import atexit, time\n'
            'from kinect_slam import report_process\n'
            'def alive(pid):\n'
            '    try:\n'
            '        return not open(f"/proc/{pid}/stat").read().split(") ")[1].startswith("Z")\n'
            '    except FileNotFoundError:\n'
            '        return False\n'
            'def at_exit():  # after report_process\'s own, which was registered later\n'
            '    deadline = time.monotonic() + 5\n'
            '    while any(map(alive, pids)) and time.monotonic() < deadline:\n'
            '        time.sleep(0.01)\n'
            '    print("alive at exit", *map(alive, pids))\n'
            'atexit.register(at_exit)\n'
            'report_process.start_early()\n'
            'pids = report_process._EARLY[0].pids\n'
            'print("alive", *map(alive, pids))\n')
    lines = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                           timeout=60).stdout.splitlines()
    assert lines == ['alive True True', 'alive at exit False False']


def test_every_label_of_the_report_figures_is_inside_its_picture(small_run):
    """The fixed margins (plotting.fixed_margins, instead of tight_layout) cut nothing off."""
    from kinect_slam.plotting import fewer_ticks, fixed_margins
    run = RunFolder.read(small_run)
    for item in build_figures(run):
        figure = item.figure
        fewer_ticks(figure)  # the ticks written (save_png)
        fixed_margins(figure)
        figure.canvas.draw()
        renderer = figure.canvas.get_renderer()
        width, height = figure.bbox.width, figure.bbox.height
        for axes in figure.axes:  # its drawn tick labels, axis labels, title and legend
            box = axes.get_tightbbox(renderer)
            assert box.x0 >= -1 and box.y0 >= -1, (item.name, box)
            assert box.x1 <= width + 1 and box.y1 <= height + 1, (item.name, box)


def test_the_report_figures_have_few_ticks_at_round_steps(small_run):
    """plotting.fewer_ticks: at most TICK_BINS + 1 major ticks in view on each axis matplotlib
    ticks itself, at least two, evenly spaced at round steps (1, 2, 2.5 or 5 times a power of
    ten); an axis given its own ticks keeps them."""
    from matplotlib.ticker import FixedLocator

    from kinect_slam.plotting import TICK_BINS, png_bytes
    run = RunFolder.read(small_run)
    figures = build_figures(run)
    fixed = figures[0].figure.axes[0].xaxis
    fixed.set_major_locator(FixedLocator([0.0, 0.01, 0.02, 0.03, 0.04, 0.05, 0.06, 0.07]))
    axes_seen = 0
    for item in figures:
        png_bytes(item.figure)  # as the report writes them
        for axes in item.figure.axes:
            for axis in (getattr(axes, name, None) for name in ('xaxis', 'yaxis', 'zaxis')):
                if axis is None or axis is fixed:
                    continue
                low, high = sorted(axis.get_view_interval())
                ticks = [t for t in axis.get_majorticklocs() if low - 1e-12 <= t <= high + 1e-12]
                assert 2 <= len(ticks) <= TICK_BINS + 1, (item.name, ticks)
                step = np.diff(ticks)
                assert np.allclose(step, step[0])
                mantissa = step[0] / 10 ** np.floor(np.log10(step[0]))
                assert np.isclose(mantissa, [1, 2, 2.5, 5, 10]).any(), (item.name, ticks)
                axes_seen += 1
    assert axes_seen >= 10
    assert len(fixed.get_majorticklocs()) == 8


def test_a_long_narrow_grid_is_drawn_without_cutting_its_labels(tmp_path):
    """Too flat for the fixed margins (a corridor of 20 x 1000 cells): laid out tightly."""
    from kinect_slam.mapping.grid import OccupancyGrid2D
    from kinect_slam.plotting import plot_grid_run, plot_path, save_png
    cells = np.zeros((20, 1000), np.int8)
    cells[[0, -1]] = 100
    grid = OccupancyGrid2D(cells, 0.05, np.zeros(2), 0.1)
    figure = plot_grid_run(grid, np.array([[1.0, 0.5], [40.0, 0.5]]), None, 'corridor')
    png = save_png(figure, tmp_path / 'grid.png')
    renderer = figure.canvas.get_renderer()
    box = figure.axes[0].get_tightbbox(renderer)
    assert box.x0 >= -1 and box.y0 >= -1 and box.y1 <= figure.bbox.height + 1
    assert cv2.imread(str(png)) is not None
    assert cv2.imread(str(plot_path(tmp_path / 'plan.png', grid,
                                    [[1.0, 0.5], [40.0, 0.5]]))) is not None


def test_answers_the_process_gave_count_after_a_stop(small_run, tmp_path):
    """A second signal while waiting ends the process, but what it confirmed before is kept
    (not listed as missing)."""
    import time

    from kinect_slam.report_process import ReportProcess
    folder = _without_report(small_run, tmp_path / 'run')
    with ReportProcess.start() as report:
        report.begin(folder, trajectory_png=True)
        deadline = time.monotonic() + 60
        while not all((folder / 'report' / f'{name}.png').exists()  # begin's last figures
                      for name in ('trajectory_side', 'loop_closures')):
            assert time.monotonic() < deadline
            time.sleep(0.05)
        time.sleep(0.5)  # their answers are on the way
        assert report.finish(stop=lambda: True) == ['trajectory.png']
    assert not (folder / 'report.html').exists()

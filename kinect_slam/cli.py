"""`kinect-slam` command line: run, eval, demo, synth, localize, plan, eval-map, batch, report,
compare.

Every command takes -q (errors only, no progress) and -v (-vv: debug); long ones show progress
on stderr (kinect_slam.progress): a bar on a terminal, a line every --progress-every seconds
elsewhere, and repeated warnings held back per cause with a count at the end.

Every failure the library reports on purpose becomes one line on stderr and exit code 1. Each
command calls library functions; the modules it needs are imported when it runs, so a command
does not wait for the others' (open3d alone takes about 2 s to import).
"""
from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import os
import re
import signal
import sys
import warnings
from pathlib import Path

from kinect_slam import interrupts
from kinect_slam.config import Config, load_config
from kinect_slam.datasets import open_configured
from kinect_slam.errors import ConfigError, KinectSlamError
from kinect_slam.files import check_output_file
from kinect_slam.evaluation import evaluate_files
from kinect_slam.geometry import pose_to_tum
from kinect_slam.native import display
from kinect_slam.types import KINECT_READOUT_S, Intrinsics

log = logging.getLogger('kinect_slam')


def _add_run_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('--out', type=Path, default=None, help='result folder (default: '
                        'results/<sequence name>)')
    parser.add_argument('--config', type=Path, help='YAML configuration file')
    parser.add_argument('--features', choices=('orb', 'sift', 'surf'))
    parser.add_argument('--max-frames', type=int, help='read only the first N colour/depth pairs '
                        'of the source (unusable ones included)')
    parser.add_argument('--intrinsics', help='fx,fy,cx,cy in pixels, optionally followed by '
                        'the lens distortion k1,k2,p1,p2[,k3] (overrides the source)')
    parser.add_argument('--depth-scale', type=float, help='depth units per metre (TUM: 5000)')
    parser.add_argument('--association', type=float, help='colour/depth association window, s')
    parser.add_argument('--rgb-topic')
    parser.add_argument('--depth-topic')
    parser.add_argument('--info-topic')
    parser.add_argument('--no-loop-closure', action='store_true',
                        help='odometry only (no loop closure or pose-graph optimization)')
    parser.add_argument('--mesh', action='store_true',
                        help='also write mesh.ply, a Poisson surface of the cloud (optional: '
                        'seconds at the end of a run; mapping.mesh)')
    parser.add_argument('--set', action='append', default=[], metavar='SECTION.KEY=VALUE',
                        help='override one config key (repeatable)')
    parser.add_argument('--viewer', metavar='rerun[:FILE.rrd]',
                        help='live 3D view in rerun (needs rerun-sdk, the [viewer] extra): the '
                        'viewer when a display exists, else a recording in the run folder; '
                        'rerun:FILE.rrd saves the recording to FILE.rrd')


def add_output_arguments(parser: argparse.ArgumentParser, defaults: bool) -> None:
    """-q, -v and --progress-every, on the main parser (defaults=True) and on every command
    (without defaults, so `kinect-slam -v run` and `kinect-slam run -v` both work)."""
    def default(value):
        return value if defaults else argparse.SUPPRESS

    parser.add_argument('-q', '--quiet', action='count', default=default(0),
                        help='errors only, no progress')
    parser.add_argument('-v', '--verbose', action='count', default=default(0),
                        help='more messages (-vv: debug)')
    parser.add_argument('--progress-every', type=SECONDS, metavar='SECONDS', default=default(10.0),
                        help='seconds between progress lines when stderr is not a terminal '
                        '(default 10)')


class _Parser(argparse.ArgumentParser):
    """argparse with its errors in one line (`kinect-slam run: error: ...`), exit code 2."""

    def error(self, message: str):
        self.exit(2, f'{self.prog}: error: {one_line(message)} (see {self.prog} --help)\n')


def _number(kind: type, low: float, strict: bool, high: float | None = None):
    """argparse type: a finite `kind` above (strict) or at least `low`, at most `high`."""
    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            wanted = 'an integer' if kind is int else 'a number'
            raise argparse.ArgumentTypeError(f'expected {wanted}, got {text!r}') from None
        if not math.isfinite(value) or (value <= low if strict else value < low):
            raise argparse.ArgumentTypeError(f'must be {">" if strict else ">="} {low:g}, got '
                                             f'{text!r}')
        if high is not None and value > high:
            raise argparse.ArgumentTypeError(f'must be <= {high:g}, got {text!r}')
        return value
    return parse


POSITIVE, COUNT, SEED = _number(float, 0, True), _number(int, 1, False), _number(int, 0, False)
SYNTHETIC_FRAMES = _number(int, 1, False, high=1_000_000)  # a rendered sequence's length
SECONDS = _number(float, 0, False)
READOUT = _number(float, 0, False, high=1.0)  # a rolling shutter's, as data.readout_s
# stages that run on some frames only: their median is over those
PARTIAL_STAGES = {'arbiter': ' where run', 'backend': ' of keyframes',
                  'relocalize': ' where lost'}


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog='kinect-slam', description='RGB-D SLAM for Kinect-class '
                     'cameras: offline replay, evaluation and synthetic data.')
    add_output_arguments(parser, defaults=True)
    commands = parser.add_subparsers(dest='command', required=True, parser_class=_Parser)

    run = commands.add_parser('run', help='run on a TUM folder, a bag or "synthetic[:loop]"')
    run.add_argument('data', help='TUM RGB-D folder, ROS 1/2 bag, or '
                     'synthetic[:loop|:repeated|:shake]')
    _add_run_arguments(run)

    evaluate = commands.add_parser('eval', help='ATE and RPE of a trajectory against ground truth')
    evaluate.add_argument('groundtruth', type=Path)
    evaluate.add_argument('estimate', type=Path)
    evaluate.add_argument('--json', action='store_true', help='print JSON')
    evaluate.add_argument('--max-diff', type=POSITIVE, default=0.02,
                          help='association window, s')

    demo = commands.add_parser('demo', help='synthetic sequence -> run -> eval')
    demo.add_argument('dir', nargs='?', type=Path, default=Path('results/demo'))
    demo.add_argument('--frames', type=SYNTHETIC_FRAMES, default=120)
    demo.add_argument('--seed', type=SEED, default=0)

    localize = commands.add_parser('localize', help='localize colour images in a saved map')
    localize.add_argument('map', type=Path, help='map folder (or the run folder holding map/)')
    localize.add_argument('images', type=Path, nargs='+', metavar='image',
                          help='colour images (PNG or JPEG)')
    localize.add_argument('--depth', type=Path, action='append',
                          help='registered depth image (16-bit PNG); once per image, in order')
    localize.add_argument('--depth-scale', type=POSITIVE, default=5000.0,
                          help='depth units per metre (default 5000, TUM)')
    localize.add_argument('--intrinsics', help='fx,fy,cx,cy[,k1,k2,p1,p2[,k3]] (default: the '
                          'map camera, its distortion included)')
    localize.add_argument('--json', action='store_true', help='print JSON')

    plan = commands.add_parser('plan', help='shortest obstacle-free path in a run\'s map')
    plan.add_argument('mapdir', type=Path, help='run folder holding map.bt (and config.yaml)')
    plan.add_argument('--start', required=True, help='x,y (2D grid) or x,y,z (3D octree), metres '
                      'in the map frame')
    plan.add_argument('--goal', required=True, help='x,y or x,y,z')
    plan.add_argument('--robot-radius', type=float, help='metres (default: grid.robot_radius)')
    plan.add_argument('--allow-unknown', action='store_true', help='plan through unknown space')
    plan.add_argument('--png', type=Path, help='picture of the path (default MAPDIR/plan.png)')

    eval_map = commands.add_parser('eval-map', help='distance of a reconstruction to a reference')
    eval_map.add_argument('reconstruction', type=Path, help='cloud or mesh (.ply, .pcd, .obj...)')
    eval_map.add_argument('reference', type=Path, help='reference cloud or mesh')
    eval_map.add_argument('--align', action='store_true', help='ICP-align first')
    eval_map.add_argument('--json', action='store_true')

    synth = commands.add_parser('synth', help='write a synthetic sequence as a TUM folder')
    synth.add_argument('out', type=Path)
    synth.add_argument('--frames', type=SYNTHETIC_FRAMES, default=120)
    synth.add_argument('--seed', type=SEED, default=0)
    synth.add_argument('--trajectory', choices=('sweep', 'loop', 'shake'), default='sweep',
                       help='shake: turning on the spot, as fr1/rpy does')
    synth.add_argument('--readout', type=READOUT, default=0.0, metavar='SECONDS',
                       help='render through a rolling shutter of this readout (a Kinect: '
                       f'{KINECT_READOUT_S:.4f}); default 0, a global shutter')
    synth.add_argument('--scene', choices=('room', 'repeated'), default='room')

    batch = commands.add_parser('batch', help='every sequence x configuration of a SPEC, on Dask')
    batch.add_argument('spec', type=Path, help='batch SPEC (YAML: sequences, configurations)')
    batch.add_argument('--out', type=Path, help='batch folder (default: the SPEC\'s out, else '
                       'results/<SPEC name>)')
    batch.add_argument('--scheduler', metavar='tcp://HOST:PORT', help='an existing Dask cluster '
                       '(default: a local cluster)')
    batch.add_argument('--workers', type=int, help='local cluster size (default: one per core)')

    report = commands.add_parser('report', help='(re)build report.html of run folders')
    report.add_argument('runs', type=Path, nargs='+', metavar='run', help='run folder')

    compare = commands.add_parser('compare', help='one table and one plot of several runs of '
                                  'the same sequence (ATE, RPE, fps, lost)')
    compare.add_argument('runs', type=Path, nargs='+', metavar='run', help='run folder')
    compare.add_argument('--png', type=Path, default=Path('compare.png'),
                         help='the plot (default compare.png)')
    compare.add_argument('--json', action='store_true', help='print JSON instead of the table')
    for command in commands.choices.values():
        add_output_arguments(command, defaults=False)
    return parser


def resolve_config(args: argparse.Namespace) -> Config:
    """The config file, then the flags, then --set overrides."""
    config = load_config(args.config)
    if args.features:
        config.set('features.type', args.features)
    if args.max_frames is not None:
        config.set('data.max_frames', args.max_frames)
    if args.depth_scale is not None:
        config.set('data.depth_scale', args.depth_scale)
    if args.association is not None:
        config.set('data.association_max_diff', args.association)
    if args.no_loop_closure:
        config.set('loop_closure.enabled', False)
    if args.mesh:
        config.set('mapping.mesh', True)
    return config.apply_overrides(args.set)


def cmd_run(args: argparse.Namespace) -> int:
    with _report_process() as report:
        config = resolve_config(args)
        intrinsics = Intrinsics.parse(args.intrinsics) if args.intrinsics else None
        sequence = open_configured(args.data, config.data, intrinsics=intrinsics,
                                   rgb_topic=args.rgb_topic, depth_topic=args.depth_topic,
                                   info_topic=args.info_topic)
        out = args.out or Path('results') / (sequence.name or 'run')
        return _exit_status(_run_with_progress(sequence, config, out, args, report))


@contextlib.contextmanager
def _report_process():
    """A ReportProcess (or None when it cannot start), started first so that it imports
    matplotlib while this process imports and opens the rest, and ended after the run."""
    from kinect_slam.report_process import ReportProcess
    report = ReportProcess.start()
    try:
        yield report
    finally:
        if report is not None:
            report.close()


def _run_with_progress(sequence, config: Config, out: Path, args: argparse.Namespace,
                       report=None):
    """pipeline.run with progress (and the viewer of --viewer), then the summary table. A
    signal during the run ends it with its results written (interrupts.saving_on_signal).
    report: the ReportProcess that draws the report (pipeline.run)."""
    from kinect_slam.pipeline import run
    from kinect_slam.progress import RunProgress
    total = len(sequence) if config.data.max_frames is None else min(len(sequence),
                                                                     config.data.max_frames)
    from kinect_slam.pipeline import prepare_run_folder
    observers = [RunProgress(total, display(sequence.name), args.progress_every,
                             not args.quiet)]
    if getattr(args, 'viewer', None):
        from kinect_slam.viewer import open_viewer
        prepare_run_folder(out)  # before the viewer puts its recording there
        observers.append(open_viewer(args.viewer, out))
    with interrupts.saving_on_signal():
        try:
            result = run(sequence, config, out, observers=observers, report=report)
        except BaseException:  # before the first frame (an unusable --out, a bad config)
            for observer in observers:  # the progress line ends, the viewer drops its file
                with contextlib.suppress(Exception):
                    observer.on_finish(None)
            raise
    with contextlib.suppress(OSError):  # stdout gone (a closed terminal): the results are saved
        mapping = config.mapping
        print_summary(result.metrics, out, optional_mesh=mapping.enabled and mapping.keep_images
                      and not mapping.mesh)
    return result


def _exit_status(result) -> int:
    """1 after an error, 128 + the signal (130 Ctrl-C) or 130 after an interruption, else 0."""
    if result.error:
        _print_error(one_line(result.error))
        return 1
    if interrupts.received() is not None:
        return interrupts.exit_code(interrupts.received())
    return 130 if result.interrupted else 0


def print_summary(metrics: dict, out: Path | None = None, optional_mesh: bool = False) -> None:
    """The table after a run; optional_mesh: say that mesh.ply was left out on purpose."""
    rows = [('frames', metrics['frames']), ('lost frames', metrics['lost_frames']),
            ('weak frames', metrics.get('weak_frames', 0)),
            ('skipped frames', metrics['skipped_frames']), ('keyframes', metrics['keyframes']),
            ('fps', f"{metrics['fps']:.1f}")]
    if 'ate_rmse_m' in metrics:
        rows.append(('ATE RMSE [m]', f"{metrics['ate_rmse_m']:.4f}"))
    if 'gross_steps_tracked' in metrics:  # frame-to-frame motions > 3 cm or 3 degrees wrong
        rows.append(('gross steps', f"{metrics['gross_steps']} "
                                    f"({metrics['gross_steps_tracked']} between tracked frames)"))
    if metrics.get('rpe_trans_rmse_m_per_s') is not None:
        rows.append(('RPE trans RMSE [m/s]', f"{metrics['rpe_trans_rmse_m_per_s']:.4f}"))
        rows.append(('RPE rot RMSE [deg/s]', f"{metrics['rpe_rot_rmse_deg_per_s']:.3f}"))
    for stage, ms in sorted(metrics['stage_ms'].items(),
                            key=lambda item: item[0] in PARTIAL_STAGES):  # those last
        rows.append((f'{stage} [ms, median{PARTIAL_STAGES.get(stage, "")}]', f'{ms:.1f}'))
    if 'tracking_ms' in metrics:
        rows.append(('per frame [ms, median, 95th]',
                     f"{metrics['tracking_ms']:.1f}, {metrics.get('tracking_ms_p95', 0.0):.1f}"))
    if out is not None:
        rows.append(('results', display(out)))
        if optional_mesh:
            rows.append(('mesh.ply', 'not built (optional: `kinect-slam run --mesh`)'))
    width = max(len(name) for name, _ in rows)
    for name, value in rows:
        print(f'{name:<{width}}  {value}')


def cmd_eval(args: argparse.Namespace) -> int:
    print_evaluation(evaluate_files(args.groundtruth, args.estimate, args.max_diff), args.json)
    return 0


def print_evaluation(summary: dict, as_json: bool = False) -> None:
    if as_json:
        print(json.dumps(summary, indent=2))
    else:
        width = max(len(k) for k in summary)
        for key, value in summary.items():
            print(f'{key:<{width}}  {value:.6f}' if isinstance(value, float) else
                  f'{key:<{width}}  {value}')


def cmd_localize(args: argparse.Namespace) -> int:
    """One image: its pose (exit 0) or why not (exit 2). Several: one line (or JSON object)
    per image, named; an image that cannot be read is a warning and exit 1 at the end, after
    the others; else exit 2 when any is not localized."""
    from kinect_slam.localization import Localizer
    from kinect_slam.progress import track
    from kinect_slam.slam import Slam

    depths = args.depth or []
    if depths and len(depths) != len(args.images):
        raise ConfigError(f'--depth given {len(depths)} times for {len(args.images)} images: '
                          f'give one per image, in order')
    localizer = Localizer(Slam.load(args.map))
    intrinsics = Intrinsics.parse(args.intrinsics) if args.intrinsics else None
    several = len(args.images) > 1
    pairs = list(zip(args.images, depths or [None] * len(args.images)))
    failed = not_localized = 0
    for image, depth in track(pairs, 'localize', unit='image', interval_s=args.progress_every,
                              enabled=several and not args.quiet):
        try:
            result = localizer.localize_file(image, depth, args.depth_scale, intrinsics)
        except KinectSlamError as error:
            if not several:
                raise
            log.warning('%s', error)
            failed += 1
            continue
        not_localized += not result.localized
        print_localization(result, args.json, image if several else None)
    if failed:
        _print_error(f'{failed} of {len(pairs)} images could not be localized (see the '
                     f'warnings above)')
        return 1
    return 2 if not_localized else 0


def print_localization(result, as_json: bool, image: Path | None = None) -> None:
    """A localization as JSON or text; `image` names it (several images)."""
    summary = {'localized': result.localized, 'inliers': result.inliers,
               'correspondences': result.correspondences,
               'confidence': round(result.confidence, 3),
               'keyframes': result.keyframes}
    if result.localized:
        summary['pose_tum'] = [float(v) for v in pose_to_tum(result.T_world_cam)]
    else:
        summary['reason'] = result.reason
    prefix = f'{image}: ' if image is not None else ''
    if as_json:
        print(json.dumps(summary if image is None else {'image': str(image), **summary}))
    elif result.localized:
        pose = ' '.join(f'{v:.6f}' for v in summary['pose_tum'])
        print(f'{prefix}pose (tx ty tz qx qy qz qw): {pose}')
        print(f'{prefix}inliers {result.inliers} of {result.correspondences}, '
              f'confidence {result.confidence:.2f}')
    else:
        print(f'{prefix}not localized: {result.reason}')


# options whose value is a list of numbers, the first of which may be negative: argparse takes
# `--goal -0.5,-1.5` for two options (only a plain number such as -0.5 passes as a value)
NUMBER_LISTS = ('--start', '--goal', '--intrinsics')
_NEGATIVE_LIST = re.compile(r'-(\d|\.\d)[^=\s]*,')


def number_lists_joined(argv: list[str]) -> list[str]:
    """`--goal -0.5,-1.5` as `--goal=-0.5,-1.5`, which argparse reads as the user meant."""
    joined: list[str] = []
    for token in argv:
        if (joined and joined[-1] in NUMBER_LISTS and _NEGATIVE_LIST.match(token)
                and '--' not in joined):
            joined[-1] = f'{joined[-1]}={token}'
        else:
            joined.append(token)
    return joined


def _point(text: str, flag: str):
    try:
        values = [float(v) for v in text.split(',')]
    except ValueError:
        values = []
    if len(values) not in (2, 3) or not all(abs(v) <= 1e6 for v in values):  # NaN fails too
        raise ConfigError(f'{flag}: expected x,y or x,y,z in metres (finite, within 1e6), got '
                          f'{text!r}')
    return values


def cmd_plan(args: argparse.Namespace) -> int:
    from kinect_slam.mapping.planning import load_run_map, plan
    from kinect_slam.plotting import plot_path

    start, goal = _point(args.start, '--start'), _point(args.goal, '--goal')
    if len(start) != len(goal):
        raise ConfigError('--start and --goal must both be 2D (x,y) or both 3D (x,y,z)')
    octree, config = load_run_map(args.mapdir, args.robot_radius)
    png = args.png or args.mapdir / 'plan.png'
    if len(start) == 2:  # a 2D plan is drawn: its picture can be written, before planning
        check_output_file(png, '--png' if args.png else 'the picture')
    result, grid = plan(octree, start, goal, config, args.allow_unknown)
    # the path first: a picture that fails loses nothing computed
    closed = _printed([f'path length {result.length_m:.3f} m, {len(result.path_world)} '
                       f'waypoints:'] + [' '.join(f'{v:.3f}' for v in point)
                                         for point in result.path_world])
    if grid is not None:
        plot_path(png, grid, result.path_world, start, goal)
        closed = closed or _printed([f'picture: {png}'])
    if closed is not None:
        raise closed
    return 0


def cmd_eval_map(args: argparse.Namespace) -> int:
    from kinect_slam.mapping.dense import evaluate_cloud
    summary = evaluate_cloud(args.reconstruction, args.reference, align=args.align)
    summary = {k: (v.tolist() if hasattr(v, 'tolist') else v) for k, v in summary.items()}
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        for key, value in summary.items():
            if isinstance(value, float):
                print(f'{key:<28}{value:.6f}')
            elif not isinstance(value, list):
                print(f'{key:<28}{value}')
    return 0


def cmd_synth(args: argparse.Namespace) -> int:
    from kinect_slam.datasets.synthetic import SyntheticSequence, write_tum_folder
    from kinect_slam.progress import Progress
    sequence = SyntheticSequence(num_frames=args.frames, seed=args.seed,
                                 trajectory=args.trajectory, scene=args.scene,
                                 readout_s=args.readout)
    with Progress(len(sequence), 'synth', 'frame', args.progress_every,
                  enabled=not args.quiet) as progress:
        path = write_tum_folder(sequence, args.out, on_frame=lambda _: progress.update(1))
    print(f'wrote {len(sequence)} frames to {path}')
    if args.readout:  # a TUM folder names no readout (only freiburg folders get a Kinect's)
        print(f'rolling shutter: track it with --set data.readout_s={args.readout:g}')
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    """Generate a synthetic TUM folder, run on it, evaluate against its exact ground truth."""
    from kinect_slam.pipeline import demo_sequence

    with _report_process() as report:
        sequence = demo_sequence(args.dir / 'synthetic_sequence', args.frames, args.seed)
        print(f'wrote {len(sequence)} frames to {sequence.path}')
        status = _exit_status(_run_with_progress(sequence, Config(), args.dir / 'run', args,
                                                 report))
    if status == 0:
        print()
        print_evaluation(evaluate_files(sequence.path / 'groundtruth.txt',
                                        args.dir / 'run' / 'trajectory.tum'))
    return status


def cmd_batch(args: argparse.Namespace) -> int:
    """Run a batch SPEC; a line per task as it ends (and a bar on a terminal), then the table."""
    from tqdm import tqdm

    from kinect_slam.batch import load_spec, run_batch

    spec = load_spec(args.spec, args.out)
    if not args.verbose:  # Dask sets its loggers to INFO on import (every worker, client)
        os.environ.setdefault('DASK_DISTRIBUTED__LOGGING__DISTRIBUTED', 'warning')
    progress = None

    def on_start(to_compute: int, finished: int) -> None:
        nonlocal progress
        if not args.quiet:
            print(f'{to_compute + finished} runs ({len(spec.sequences)} sequences x '
                  f'{len(spec.configurations)} configurations) in {spec.out}: {finished} '
                  f'finished before, {to_compute} to compute', file=sys.stderr)
        # a bar on a terminal only (disable=None); tqdm.write prints the lines either way
        progress = tqdm(total=to_compute, desc='batch', unit='run', file=sys.stderr,
                        disable=True if args.quiet else None)

    def on_task(outcome, done: int, total: int) -> None:
        seconds = '' if outcome.wall_s is None else f'{outcome.wall_s:.1f} s '
        detail = outcome.error or f'{seconds}on {outcome.worker}'
        line = f'[{done}/{total}] {outcome.status} {outcome.task.label}: {detail}'
        if not args.quiet:
            progress.write(line, file=sys.stderr)
        progress.update(1)

    with interrupts.raising_on_signal():  # SIGTERM and SIGHUP cancel the batch like Ctrl-C
        result = run_batch(spec, scheduler=args.scheduler, workers=args.workers,
                           on_start=on_start, on_task=on_task)
    if progress is not None:
        progress.close()
    print(result.files['md'].read_text(), end='')
    print(f'\ntables: {result.files["csv"]} {result.files["md"]} {result.files["png"]}')
    _warning_summary()
    for outcome in result.failed:
        print(f'kinect-slam: error: {outcome.task.label}: {outcome.error}', file=sys.stderr)
    if result.interrupted:
        left = sum(outcome.status == 'not run' for outcome in result.outcomes)
        print(f'kinect-slam: interrupted: {left} runs not computed (run the batch again to '
              f'compute them)', file=sys.stderr)
    if result.interrupted:
        return interrupts.exit_code(interrupts.received() or signal.SIGINT)
    return 1 if result.failed else 0


def cmd_report(args: argparse.Namespace) -> int:
    from kinect_slam.report import write_report
    for run in args.runs:
        print(f'report: {write_report(run)}')
    return 0


def cmd_compare(args: argparse.Namespace) -> int:
    from kinect_slam.report import compare_runs, format_comparison
    check_output_file(args.png, '--png')
    comparison = compare_runs(args.runs)
    # the table first: it stays when the plot cannot be written
    closed = _printed([json.dumps(comparison.rows, indent=2) if args.json
                       else format_comparison(comparison.rows)])
    comparison.plot(args.png)
    if not args.json:
        closed = closed or _printed([f'plot: {args.png}'])
    if closed is not None:
        raise closed
    return 0


def _printed(lines: list[str]) -> BrokenPipeError | None:
    """Print `lines` and flush them; the BrokenPipeError when stdout's reader has ended (for
    the caller to raise once it has written its files)."""
    try:
        for line in lines:
            print(line)
        sys.stdout.flush()
    except BrokenPipeError as closed:
        return closed
    return None


COMMANDS = {'run': cmd_run, 'eval': cmd_eval, 'demo': cmd_demo, 'synth': cmd_synth,
            'localize': cmd_localize, 'plan': cmd_plan, 'eval-map': cmd_eval_map,
            'batch': cmd_batch, 'report': cmd_report, 'compare': cmd_compare}


_held_back: list = []  # the command's WarningThrottle, until its summary is printed


def _warning_summary() -> None:
    """Print, once, how many warnings were held back: before the error line (which stays the
    last line), or at the end of the command."""
    while _held_back:
        for line in _held_back.pop().summary():
            print(f'kinect-slam: {line}', file=sys.stderr)


def _print_error(text: str) -> None:
    """`kinect-slam: error: TEXT` as the last line on stderr."""
    _warning_summary()
    print(f'kinect-slam: error: {text}', file=sys.stderr)


def _stdout_to_null() -> None:
    """Later writes and the final flush of stdout go nowhere (its pipe is closed)."""
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, sys.stdout.fileno())
    except (OSError, ValueError):  # stdout is not a file (a test's capture)
        pass
    finally:
        os.close(null)


def one_line(message: object) -> str:
    """A message as one printable line: line breaks escaped, bytes of file names that are not
    UTF-8 shown as \\x escapes."""
    text = str(message).encode('utf-8', 'surrogateescape').decode('utf-8', 'backslashreplace')
    return text.replace('\r', '\\r').replace('\n', '\\n')


def main(argv: list[str] | None = None) -> int:
    """Exit codes: 0 done; 1 bad input or a failure (one line on stderr); 2 a command line that
    cannot be parsed; 2 also `localize` without a pose; 128 + the signal after SIGINT (130),
    SIGTERM (143) or SIGHUP (129), and 141 (SIGPIPE's) when stdout's reader has ended."""
    from kinect_slam.progress import configure_logging
    args = build_parser().parse_args(number_lists_joined(
        sys.argv[1:] if argv is None else list(argv)))
    throttle = configure_logging(args.quiet, args.verbose)
    _held_back[:] = [throttle] if throttle is not None and not args.quiet else []
    if not args.verbose:  # numpy's overflow notes would break the one line; inputs are checked
        warnings.filterwarnings('ignore', category=RuntimeWarning)
    try:
        return COMMANDS[args.command](args)
    except BrokenPipeError:  # what reads stdout has ended (`| head`): no error line, as cat
        _stdout_to_null()  # says none (a command's files are written: run's before it prints,
        return 128 + signal.SIGPIPE  # plan's and compare's before they raise this)
    except KinectSlamError as error:
        _print_error(one_line(error))
        return 1
    except OSError as error:  # a file the command reads or writes, named by the OS
        where = f'{display(error.filename)}: ' if error.filename else ''
        _print_error(one_line(where + (error.strerror or str(error))))
        return 1
    except KeyboardInterrupt:
        _warning_summary()
        print('kinect-slam: interrupted', file=sys.stderr)
        return 130
    finally:
        _warning_summary()


if __name__ == '__main__':
    sys.exit(main())

"""`kinect-slam` command line: run, eval, demo, synth, localize, plan, eval-map.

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
import sys
import warnings
from pathlib import Path

from kinect_slam import interrupts
from kinect_slam.config import Config, load_config
from kinect_slam.datasets import open_sequence
from kinect_slam.errors import ConfigError, KinectSlamError
from kinect_slam.evaluation import evaluate_files
from kinect_slam.geometry import pose_to_tum
from kinect_slam.native import display
from kinect_slam.types import Intrinsics

log = logging.getLogger('kinect_slam')


def _add_run_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('--out', type=Path, default=None, help='result folder (default: '
                        'results/<sequence name>)')
    parser.add_argument('--config', type=Path, help='YAML configuration file')
    parser.add_argument('--features', choices=('orb', 'sift', 'surf'))
    parser.add_argument('--max-frames', type=int, help='read only the first N colour/depth pairs '
                        'of the source (unusable ones included)')
    parser.add_argument('--intrinsics', help='fx,fy,cx,cy in pixels (overrides the source)')
    parser.add_argument('--depth-scale', type=float, help='depth units per metre (TUM: 5000)')
    parser.add_argument('--association', type=float, help='colour/depth association window, s')
    parser.add_argument('--rgb-topic')
    parser.add_argument('--depth-topic')
    parser.add_argument('--info-topic')
    parser.add_argument('--no-loop-closure', action='store_true',
                        help='odometry only (no loop closure or pose-graph optimization)')
    parser.add_argument('--set', action='append', default=[], metavar='SECTION.KEY=VALUE',
                        help='override one config key (repeatable)')


class _Parser(argparse.ArgumentParser):
    """argparse with its errors in one line (`kinect-slam run: error: ...`), exit code 2."""

    def error(self, message: str):
        self.exit(2, f'{self.prog}: error: {one_line(message)} (see {self.prog} --help)\n')


def _number(kind: type, low: float, strict: bool):
    """argparse type: a finite `kind` above (strict) or at least `low`."""
    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            wanted = 'an integer' if kind is int else 'a number'
            raise argparse.ArgumentTypeError(f'expected {wanted}, got {text!r}') from None
        if not math.isfinite(value) or (value <= low if strict else value < low):
            raise argparse.ArgumentTypeError(f'must be {">" if strict else ">="} {low:g}, got '
                                             f'{text!r}')
        return value
    return parse


POSITIVE, COUNT, SEED = _number(float, 0, True), _number(int, 1, False), _number(int, 0, False)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog='kinect-slam', description='RGB-D SLAM for Kinect-class '
                     'cameras: offline replay, evaluation and synthetic data.')
    parser.add_argument('-v', '--verbose', action='store_true', help='debug logging')
    commands = parser.add_subparsers(dest='command', required=True, parser_class=_Parser)

    run = commands.add_parser('run', help='run on a TUM folder, a bag or "synthetic[:loop]"')
    run.add_argument('data', help='TUM RGB-D folder, ROS 1/2 bag, or synthetic[:loop|:repeated]')
    _add_run_arguments(run)

    evaluate = commands.add_parser('eval', help='ATE and RPE of a trajectory against ground truth')
    evaluate.add_argument('groundtruth', type=Path)
    evaluate.add_argument('estimate', type=Path)
    evaluate.add_argument('--json', action='store_true', help='print JSON')
    evaluate.add_argument('--max-diff', type=POSITIVE, default=0.02,
                          help='association window, s')

    demo = commands.add_parser('demo', help='synthetic sequence -> run -> eval')
    demo.add_argument('dir', nargs='?', type=Path, default=Path('results/demo'))
    demo.add_argument('--frames', type=COUNT, default=120)
    demo.add_argument('--seed', type=SEED, default=0)

    localize = commands.add_parser('localize', help='localize one colour image in a saved map')
    localize.add_argument('map', type=Path, help='map folder (or the run folder holding map/)')
    localize.add_argument('image', type=Path, help='colour image (PNG or JPEG)')
    localize.add_argument('--depth', type=Path, help='registered depth image (16-bit PNG)')
    localize.add_argument('--depth-scale', type=POSITIVE, default=5000.0,
                          help='depth units per metre (default 5000, TUM)')
    localize.add_argument('--intrinsics', help='fx,fy,cx,cy (default: the map camera)')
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
    synth.add_argument('--frames', type=COUNT, default=120)
    synth.add_argument('--seed', type=SEED, default=0)
    synth.add_argument('--trajectory', choices=('sweep', 'loop'), default='sweep')
    synth.add_argument('--scene', choices=('room', 'repeated'), default='room')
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
    return config.apply_overrides(args.set)


def cmd_run(args: argparse.Namespace) -> int:

    config = resolve_config(args)
    intrinsics = Intrinsics.parse(args.intrinsics) if args.intrinsics else None
    sequence = open_sequence(args.data, max_diff=config.data.association_max_diff,
                             depth_scale=config.data.depth_scale, intrinsics=intrinsics,
                             rgb_topic=args.rgb_topic, depth_topic=args.depth_topic,
                             info_topic=args.info_topic)
    out = args.out or Path('results') / (sequence.name or 'run')
    return _exit_status(_run_with_progress(sequence, config, out))


def _run_with_progress(sequence, config: Config, out: Path):
    """pipeline.run with a progress bar, then the summary table. A signal during the run ends
    it with its results written (interrupts.saving_on_signal)."""
    from kinect_slam.pipeline import run
    total = len(sequence) if config.data.max_frames is None else min(len(sequence),
                                                                     config.data.max_frames)
    progress = _progress(total, display(sequence.name))
    with interrupts.saving_on_signal():
        try:
            result = run(sequence, config, out, on_frame=lambda _: progress.update(1))
        finally:
            progress.close()
    with contextlib.suppress(OSError):  # stdout gone (a closed terminal): the results are saved
        print_summary(result.metrics, out)
    return result


def _exit_status(result) -> int:
    """1 after an error, 128 + the signal (130 Ctrl-C) or 130 after an interruption, else 0."""
    if result.error:
        print(f'kinect-slam: error: {one_line(result.error)}', file=sys.stderr)
        return 1
    if interrupts.received() is not None:
        return interrupts.exit_code(interrupts.received())
    return 130 if result.interrupted else 0


def _progress(total: int, name: str):
    try:
        from tqdm import tqdm
    except ImportError:  # progress is a nicety, not a dependency of the library
        class _Silent:
            def update(self, n): pass
            def close(self): pass
        return _Silent()
    return tqdm(total=total, desc=name or 'frames', unit='frame', file=sys.stderr, disable=None,
                leave=False)


def print_summary(metrics: dict, out: Path | None = None) -> None:
    rows = [('frames', metrics['frames']), ('lost frames', metrics['lost_frames']),
            ('skipped frames', metrics['skipped_frames']), ('keyframes', metrics['keyframes']),
            ('fps', f"{metrics['fps']:.1f}")]
    if 'ate_rmse_m' in metrics:
        rows.append(('ATE RMSE [m]', f"{metrics['ate_rmse_m']:.4f}"))
    if metrics.get('rpe_trans_rmse_m_per_s') is not None:
        rows.append(('RPE trans RMSE [m/s]', f"{metrics['rpe_trans_rmse_m_per_s']:.4f}"))
        rows.append(('RPE rot RMSE [deg/s]', f"{metrics['rpe_rot_rmse_deg_per_s']:.3f}"))
    for stage, ms in metrics['stage_ms'].items():
        rows.append((f'{stage} [ms, median]', f'{ms:.1f}'))
    if out is not None:
        rows.append(('results', display(out)))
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
    from kinect_slam.localization import Localizer
    from kinect_slam.slam import Slam

    localizer = Localizer(Slam.load(args.map))
    intrinsics = Intrinsics.parse(args.intrinsics) if args.intrinsics else None
    result = localizer.localize_file(args.image, args.depth, args.depth_scale, intrinsics)
    summary = {'localized': result.localized, 'inliers': result.inliers,
               'correspondences': result.correspondences,
               'confidence': round(result.confidence, 3),
               'keyframes': result.keyframes}
    if result.localized:
        summary['pose_tum'] = [float(v) for v in pose_to_tum(result.T_world_cam)]
    else:
        summary['reason'] = result.reason
    if args.json:
        print(json.dumps(summary))
    elif result.localized:
        print('pose (tx ty tz qx qy qz qw): ' + ' '.join(f'{v:.6f}' for v in summary['pose_tum']))
        print(f'inliers {result.inliers} of {result.correspondences}, '
              f'confidence {result.confidence:.2f}')
    else:
        print(f'not localized: {result.reason}')
    return 0 if result.localized else 2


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
    result, grid = plan(octree, start, goal, config, args.allow_unknown)
    if grid is not None:
        png = args.png or args.mapdir / 'plan.png'
        plot_path(png, grid, result.path_world, start, goal)
        print(f'picture: {png}')
    print(f'path length {result.length_m:.3f} m, {len(result.path_world)} waypoints:')
    for point in result.path_world:
        print(' '.join(f'{v:.3f}' for v in point))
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
    sequence = SyntheticSequence(num_frames=args.frames, seed=args.seed,
                                 trajectory=args.trajectory, scene=args.scene)
    path = write_tum_folder(sequence, args.out)
    print(f'wrote {len(sequence)} frames to {path}')
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    """Generate a synthetic TUM folder, run on it, evaluate against its exact ground truth."""
    from kinect_slam.pipeline import demo_sequence

    sequence = demo_sequence(args.dir / 'synthetic_sequence', args.frames, args.seed)
    print(f'wrote {len(sequence)} frames to {sequence.path}')
    status = _exit_status(_run_with_progress(sequence, Config(), args.dir / 'run'))
    if status == 0:
        print()
        print_evaluation(evaluate_files(sequence.path / 'groundtruth.txt',
                                        args.dir / 'run' / 'trajectory.tum'))
    return status


COMMANDS = {'run': cmd_run, 'eval': cmd_eval, 'demo': cmd_demo, 'synth': cmd_synth,
            'localize': cmd_localize, 'plan': cmd_plan, 'eval-map': cmd_eval_map}


def one_line(message: object) -> str:
    """A message as one printable line: line breaks escaped, bytes of file names that are not
    UTF-8 shown as \\x escapes."""
    text = str(message).encode('utf-8', 'surrogateescape').decode('utf-8', 'backslashreplace')
    return text.replace('\r', '\\r').replace('\n', '\\n')


def main(argv: list[str] | None = None) -> int:
    """Exit codes: 0 done; 1 bad input or a failure (one line on stderr); 2 a command line that
    cannot be parsed; 2 also `localize` without a pose; 128 + the signal after SIGINT (130),
    SIGTERM (143) or SIGHUP (129)."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING,
                        format='%(levelname)s: %(message)s')
    if not args.verbose:  # numpy's overflow notes would break the one line; inputs are checked
        warnings.filterwarnings('ignore', category=RuntimeWarning)
    try:
        return COMMANDS[args.command](args)
    except KinectSlamError as error:
        print(f'kinect-slam: error: {one_line(error)}', file=sys.stderr)
        return 1
    except OSError as error:  # a file the command reads or writes, named by the OS
        where = f'{display(error.filename)}: ' if error.filename else ''
        print(f'kinect-slam: error: {one_line(where + (error.strerror or str(error)))}',
              file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print('kinect-slam: interrupted', file=sys.stderr)
        return 130


if __name__ == '__main__':
    sys.exit(main())

"""Offline replay: iterate a sequence, time every stage, evaluate, write the results.

Outputs in the run folder: trajectory.tum, keyframes.tum, frames.csv (per-frame diagnostics),
metrics.json, config.yaml, trajectory.png, groundtruth.tum (when the sequence has one), the map
files and report.html (kinect_slam.report). Results computed before an error or Ctrl-C are still
written. Observers (RunObserver: the CLI's progress display, the live viewer) are told about
every frame and the end of the run.
"""
from __future__ import annotations

import csv
import json
import logging
import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Iterator, Protocol

import numpy as np

from kinect_slam.config import Config, save_config
from kinect_slam.datasets.base import Sequence
from kinect_slam.datasets.synthetic import SyntheticSequence, write_tum_folder
from kinect_slam.datasets.tum import TumSequence
from kinect_slam.errors import KinectSlamError, first_line
from kinect_slam.evaluation import evaluate as evaluate_trajectory
from kinect_slam.evaluation import ate, evaluate_files
from kinect_slam.frontend.odometry import TrackingResult
from kinect_slam.io.trajectory import write_tum_trajectory
from kinect_slam.slam import Slam
from kinect_slam.types import RgbdFrame, Trajectory

log = logging.getLogger(__name__)


def prefetch(frames: Iterable[RgbdFrame], depth: int = 4) -> Iterator[tuple[RgbdFrame, float]]:
    """Yield (frame, decode ms) while a background thread reads ahead.

    Image decoding (OpenCV, zlib) releases the GIL, so on two cores it overlaps with tracking.
    An exception in the reader is re-raised in the consumer.
    """
    items: queue.Queue = queue.Queue(maxsize=depth)
    done = object()
    stop = threading.Event()

    def reader():
        try:
            iterator = iter(frames)
            while not stop.is_set():
                start = time.perf_counter()
                try:
                    frame = next(iterator)
                except StopIteration:
                    break
                items.put((frame, (time.perf_counter() - start) * 1e3))
        except BaseException as error:  # handed to the consumer
            items.put(error)
        items.put(done)

    thread = threading.Thread(target=reader, name='kinect_slam-prefetch', daemon=True)
    thread.start()
    try:
        while True:
            item = items.get()
            if item is done:
                return
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        stop.set()
        while thread.is_alive():  # unblock a reader waiting on a full queue
            try:
                items.get_nowait()
            except queue.Empty:
                thread.join(0.05)


class RunObserver(Protocol):
    """What run() tells about a run while it goes (the CLI's progress display, the viewer)."""

    def on_frame(self, frame: RgbdFrame, result: TrackingResult | None, slam: Slam) -> None:
        """After Slam.process of `frame` (result None: the frame was skipped)."""

    def on_finish(self, result: 'RunResult') -> None:
        """After the final optimization and the results are written."""


@dataclass
class RunResult:
    out_dir: Path | None
    metrics: dict
    slam: Slam
    interrupted: bool = False
    error: str | None = None
    stage_ms: dict[str, list[float]] = field(default_factory=dict)
    frames: list[dict] = field(default_factory=list)  # one frames.csv record per frame


def run(sequence: Sequence, config: Config, out_dir: str | Path | None = None,
        on_frame: Callable[[TrackingResult | None], None] | None = None,
        evaluate: bool = True, observers: Iterable[RunObserver] = ()) -> RunResult:
    """Process every frame of `sequence`, then evaluate and write results into out_dir."""
    observers = tuple(observers)
    slam = Slam(config)
    stage_ms: dict[str, list[float]] = {}
    records: list[dict] = []
    interrupted, error = False, None
    max_frames = config.data.max_frames
    start = time.perf_counter()
    try:
        for frame, decode_ms in prefetch(sequence):
            if (max_frames is not None
                    and slam.counters.frames + slam.counters.skipped >= max_frames):
                break
            result = slam.process(frame)
            stage_ms.setdefault('decode', []).append(decode_ms)
            records.append(frame_record(frame, result, slam, decode_ms))
            if result is not None:
                for stage, ms in result.stage_ms.items():
                    stage_ms.setdefault(stage, []).append(ms)
            if on_frame is not None:
                on_frame(result)
            for observer in observers:
                observer.on_frame(frame, result, slam)
    except KeyboardInterrupt:
        interrupted = True
        log.warning('interrupted: writing the %d frames processed so far', slam.counters.frames)
    except KinectSlamError as failure:
        error = str(failure)
        log.error('%s: stopping, writing the %d frames processed so far', error,
                  slam.counters.frames)
    except Exception as failure:  # a library below (GTSAM, Open3D, OpenCV): keep what we have
        error = _one_line(failure)
        log.exception('unexpected error: stopping, writing the %d frames processed so far',
                      slam.counters.frames)
    try:
        slam.finish()
    except KeyboardInterrupt:
        interrupted = True
    except Exception as failure:  # the trajectory so far is still written
        error = error or f'final optimization failed: {_one_line(failure)}'
        log.exception('final optimization failed; writing the results as they are')
    elapsed = time.perf_counter() - start
    metrics = _metrics(sequence, slam, stage_ms, elapsed, evaluate)
    metrics['interrupted'] = interrupted
    if error:
        metrics['error'] = error
    out = Path(out_dir) if out_dir is not None else None
    if out is not None:
        write_results(out, slam, config, metrics, sequence, records)
    outcome = RunResult(out, metrics, slam, interrupted, error, stage_ms, records)
    for observer in observers:
        try:
            observer.on_finish(outcome)
        except Exception as failure:  # the results are written; a viewer's failure is not theirs
            log.warning('%s at the end of the run: %s', type(observer).__name__,
                        _one_line(failure))
    return outcome


def frame_record(frame: RgbdFrame, result: TrackingResult | None, slam: Slam,
                 decode_ms: float) -> dict:
    """frames.csv's row of one frame given to Slam.process: its index, the tracking
    diagnostics (TrackingResult.diagnostics()), or status 'skipped' and the reason."""
    if result is None:
        reasons = slam.counters.skip_reasons
        record = {'stamp': frame.stamp, 'status': 'skipped',
                  'cause': reasons[-1] if reasons else ''}
    else:
        record = result.diagnostics()
    return {'frame': frame.index, **record, 'decode_ms': decode_ms}


def write_frames_csv(path: Path, records: list[dict]) -> None:
    """One row per frame; the columns are the union of the records' keys in first-seen order
    (stage columns only where a stage ran)."""
    columns: dict[str, None] = {}
    for record in records:
        columns.update(dict.fromkeys(record))
    with open(path, 'w', newline='') as handle:
        writer = csv.DictWriter(handle, fieldnames=list(columns), restval='')
        writer.writeheader()
        for record in records:
            writer.writerow({key: (f'{value:.6f}' if isinstance(value, float) else value)
                             for key, value in record.items()})


def _one_line(failure: Exception) -> str:
    """`Type: first line of the message`."""
    text = first_line(failure)
    return f'{type(failure).__name__}: {text}' if text else type(failure).__name__


def _metrics(sequence: Sequence, slam: Slam, stage_ms: dict[str, list[float]], elapsed: float,
             evaluate: bool) -> dict:
    counters = slam.counters
    skipped = len(sequence.skipped) + counters.skipped
    metrics = {
        'sequence': sequence.name,
        'frames': counters.frames,
        'skipped_frames': skipped,
        'skip_reasons': list(sequence.skipped) + list(counters.skip_reasons),
        **slam.metrics(),
        'fps': counters.frames / elapsed if elapsed > 0 else 0.0,
        'elapsed_s': elapsed,
        'stage_ms': {stage: float(np.median(values)) for stage, values in stage_ms.items()},
    }
    tracking = [k for k in metrics['stage_ms'] if k != 'decode']
    metrics['tracking_ms'] = float(sum(metrics['stage_ms'][k] for k in tracking))
    if evaluate and sequence.groundtruth is not None and counters.frames >= 2:
        try:
            metrics.update(evaluate_trajectory(sequence.groundtruth, slam.trajectory()))
            # the poses as they were published, before later corrections moved them
            metrics['online_ate_rmse_m'] = ate(sequence.groundtruth,
                                               slam.online_trajectory()).rmse
        except KinectSlamError as failure:
            log.warning('evaluation skipped: %s', failure)
            metrics['evaluation_error'] = str(failure)
    return metrics


def write_results(out: Path, slam: Slam, config: Config, metrics: dict,
                  sequence: Sequence | None = None, records: list[dict] | None = None) -> None:
    out.mkdir(parents=True, exist_ok=True)
    trajectory = slam.trajectory()
    write_tum_trajectory(out / 'trajectory.tum', trajectory)
    if records is not None:
        write_frames_csv(out / 'frames.csv', records)
    write_tum_trajectory(out / 'keyframes.tum', slam.keyframe_trajectory())
    if sequence is not None and sequence.groundtruth is not None and len(trajectory):
        write_tum_trajectory(out / 'groundtruth.tum',
                             groundtruth_window(sequence.groundtruth, trajectory))
    save_config(config, out / 'config.yaml')
    if slam.config.odometry.keep_keyframes:
        log.warning('odometry.keep_keyframes is set: no map/ folder (older keyframes kept their '
                    'pose only), trajectory.tum holds the latest frames')
    elif slam.keyframes:
        slam.save(out / 'map')
    if slam.mapper is not None:
        from kinect_slam.mapping.export import write_map_outputs  # pyoctomap: only when mapping
        write_map_outputs(out, slam.mapper, slam.keyframes)
    (out / 'metrics.json').write_text(json.dumps(metrics, indent=2) + '\n')
    if len(trajectory) >= 2:
        from kinect_slam.plotting import plot_trajectory
        groundtruth = sequence.groundtruth if sequence is not None else None
        try:
            plot_trajectory(out / 'trajectory.png', trajectory, groundtruth,
                            keyframes=slam.keyframe_trajectory(),
                            title=metrics.get('sequence', ''))
        except KinectSlamError as failure:  # e.g. no overlap with the ground truth
            log.warning('plot against ground truth failed (%s), plotting the estimate alone',
                        failure)
            plot_trajectory(out / 'trajectory.png', trajectory, None,
                            keyframes=slam.keyframe_trajectory(),
                            title=metrics.get('sequence', ''))
    from kinect_slam.report import write_report
    try:
        write_report(out)
    except Exception as failure:  # the results above are what matters; the report can be rebuilt
        log.warning('report.html not written (%s); `kinect-slam report %s` tries again',
                    _one_line(failure), out)


def groundtruth_window(groundtruth: Trajectory, trajectory: Trajectory,
                       margin_s: float = 1.0) -> Trajectory:
    """The ground-truth poses within margin_s of the trajectory's time span (a run folder keeps
    what its evaluation needs, not a whole recording's motion capture)."""
    start, end = trajectory.stamps.min() - margin_s, trajectory.stamps.max() + margin_s
    keep = (groundtruth.stamps >= start) & (groundtruth.stamps <= end)
    return Trajectory(groundtruth.stamps[keep], groundtruth.poses[keep])


def demo_sequence(folder: str | Path, frames: int = 120, seed: int = 0) -> TumSequence:
    """The demo's data: a synthetic sweep through the room written as a TUM folder (with its
    exact ground truth), opened."""
    path = write_tum_folder(SyntheticSequence(num_frames=frames, seed=seed, trajectory='sweep',
                                              scene='room'), folder)
    return TumSequence(path)


def run_demo(out_dir: str | Path, frames: int = 120, seed: int = 0) -> tuple[RunResult, dict]:
    """What `kinect-slam demo` does: demo_sequence() into out_dir/synthetic_sequence, run() with
    the default config into out_dir/run, and evaluate() of the written trajectory."""
    out_dir = Path(out_dir)
    sequence = demo_sequence(out_dir / 'synthetic_sequence', frames, seed)
    result = run(sequence, Config(), out_dir / 'run')
    return result, evaluate_files(sequence.path / 'groundtruth.txt',
                                  out_dir / 'run' / 'trajectory.tum')

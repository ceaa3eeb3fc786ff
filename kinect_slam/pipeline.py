"""Offline replay: iterate a sequence, time every stage, evaluate, write the results.

Outputs in the run folder: trajectory.tum, keyframes.tum, frames.csv (per-frame diagnostics),
metrics.json, config.yaml, trajectory.png, groundtruth.tum (when the sequence has one), the map
files and report.html (kinect_slam.report). Results computed before an error or Ctrl-C are still
written. Observers (RunObserver: the CLI's progress display, the live viewer) are told about
every frame and the end of the run.
"""
from __future__ import annotations

import contextlib
import csv
import io
import json
import logging
import queue
import signal
import threading
import time
from concurrent.futures import Future, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Iterator, Protocol

import numpy as np

from kinect_slam import interrupts
from kinect_slam.config import Config, save_config
from kinect_slam.datasets.base import Sequence
from kinect_slam.datasets.synthetic import SyntheticSequence, write_tum_folder
from kinect_slam.datasets.tum import TumSequence
from kinect_slam.errors import KinectSlamError, first_line
from kinect_slam.evaluation import evaluate as evaluate_trajectory
from kinect_slam.evaluation import ate, evaluate_files, gross_steps
from kinect_slam.frontend.odometry import TrackingResult
from kinect_slam.files import prepare_output_folder, write_text_atomic
from kinect_slam.io import map_store
from kinect_slam.io.trajectory import write_tum_trajectory
from kinect_slam.native import display
from kinect_slam.report_process import ReportProcess, ReportProcessError
from kinect_slam.slam import Slam
from kinect_slam.stats import median, percentile
from kinect_slam.threads import on_thread
from kinect_slam.types import RgbdFrame, TrackingStatus, Trajectory

log = logging.getLogger(__name__)


READER_JOIN_S = 5.0  # how long the end of a run waits for a reader thread in a read


def prefetch(frames: Iterable[RgbdFrame], depth: int = 4,
             should_stop: Callable[[], bool] = lambda: False,
             prepare: Callable[[RgbdFrame], object] | None = None) -> Iterator[tuple]:
    """Yield (frame, decode ms) while a background thread reads ahead; with `prepare`,
    (frame, decode ms, prepare(frame)), prepare() called on a second thread while the first
    reads the next frame (None for a frame on which prepare raised, as Slam.preparer's does on
    a frame RgbdFrame.validate refuses: the consumer then finds out itself, as without it).

    Image decoding (libdeflate, OpenCV) and ORB release the GIL, so on two cores they overlap
    with each other and with tracking (teddy odometry, A/B x4 in one process, 2026-12-24:
    Slam.preparer's keypoints found on the reader thread 45.2 -> 56.7 fps; on a second one,
    median 45.3 -> 51.3 at that hour's load). An exception in a reader is re-raised in the
    consumer. While waiting for a slow reader the consumer looks at should_stop() every 0.1 s
    and ends when it says so.
    """
    items: queue.Queue = queue.Queue(maxsize=depth)
    decoded: queue.Queue = queue.Queue(maxsize=2) if prepare is not None else items
    done = object()
    stop = threading.Event()

    def put(into: queue.Queue, item) -> bool:  # False once the consumer has stopped
        while not stop.is_set():
            try:
                into.put(item, timeout=0.05)
                return True
            except queue.Full:
                continue
        return False

    def reader():
        try:
            iterator = iter(frames)
            while not stop.is_set():
                start = time.perf_counter()
                try:
                    frame = next(iterator)
                except StopIteration:
                    break
                if not put(decoded, (frame, (time.perf_counter() - start) * 1e3)):
                    return
        except BaseException as error:  # handed to the consumer
            put(decoded, error)
        put(decoded, done)

    def preparer():
        while not stop.is_set():
            try:
                item = decoded.get(timeout=0.05)
            except queue.Empty:
                continue
            if item is done or isinstance(item, BaseException):
                put(items, item)
                return
            if not put(items, item + (_prepared(item[0], prepare),)):
                return

    threads = [threading.Thread(target=reader, name='kinect_slam-prefetch', daemon=True)]
    if prepare is not None:
        threads.append(threading.Thread(target=preparer, name='kinect_slam-prepare',
                                        daemon=True))
    for thread in threads:
        thread.start()
    try:
        while True:
            try:
                item = items.get(timeout=0.1)
            except queue.Empty:
                if should_stop():
                    return
                continue
            if item is done:
                return
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        stop.set()
        for thread in threads:  # each gives up within 0.05 s (a frame being read is finished)
            thread.join(timeout=READER_JOIN_S)
            if thread.is_alive():  # stuck in a read (a stalled network file system): a daemon
                log.warning('a frame reader is still reading after %g s; the run ends '
                            'without it', READER_JOIN_S)


def _prepared(frame: RgbdFrame, prepare: Callable[[RgbdFrame], object]):
    try:
        return prepare(frame)
    except Exception:  # a bad frame: Slam.process says what is wrong with it
        return None


class RunObserver(Protocol):
    """What run() tells about a run while it goes (the CLI's progress display, the viewer)."""

    def on_frame(self, frame: RgbdFrame, result: TrackingResult | None, slam: Slam) -> None:
        """After Slam.process of `frame` (result None: the frame was skipped)."""

    def on_finish(self, result: 'RunResult') -> None:
        """After the final optimization and the results are written (the command line also
        calls it with None when run() raised before the first frame)."""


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
        evaluate: bool = True, observers: Iterable[RunObserver] = (),
        report: ReportProcess | None = None) -> RunResult:
    """Process the frames of `sequence` (its first config.data.max_frames, usable or not),
    then evaluate and write the results into out_dir.

    report: a started ReportProcess to draw trajectory.png and report.html while the other
    results are written (the command line's; without one they are drawn here, after them).

    out_dir is checked before the first frame (DataError when results cannot be written
    there). The run ends early on an error, on Ctrl-C (KeyboardInterrupt) and on a signal the
    command line handles (interrupts.stop_requested()); what was computed is written either
    way. A run in which no frame was usable reports it as its error.
    """
    observers = tuple(observers)
    slam = Slam(config)  # checks the config first
    out = Path(out_dir) if out_dir is not None else None
    if out is not None:
        prepare_run_folder(out)
    stage_ms: dict[str, list[float]] = {}
    frame_ms: list[float] = []  # each processed frame's stages together (decoding apart)
    records: list[dict] = []
    interrupted, error = False, None
    max_frames = config.data.max_frames
    previous_limit = sequence.frame_limit
    if max_frames is not None:
        sequence.limit(max_frames)
    reader_skips = _ReaderSkips(sequence)
    last_index = None  # of the last frame given to tracking
    read_to_the_end = False
    start = time.perf_counter()
    try:
        for frame, decode_ms, prepared in prefetch(sequence, should_stop=interrupts.stop_requested,
                                                   prepare=slam.preparer()):
            if (max_frames is not None  # a source that does not honour limit()
                    and slam.counters.frames + slam.counters.skipped >= max_frames):
                break
            reader_skips.add_rows(records, frame.index)
            last_index = frame.index
            result = slam.process(frame, prepared)
            stage_ms.setdefault('decode', []).append(decode_ms)
            if result is not None and result.keyframe_from_previous:
                mark_keyframe(records, slam.odometry.keyframe.stamp)
            records.append(frame_record(frame, result, slam, decode_ms))
            if result is not None:
                for stage, ms in result.stage_ms.items():
                    stage_ms.setdefault(stage, []).append(ms)
                frame_ms.append(sum(result.stage_ms.values()))
            if on_frame is not None:
                on_frame(result)
            for observer in observers:
                observer.on_frame(frame, result, slam)
            if interrupts.stop_requested():
                break
        else:  # prefetch ends early, too, when a stop is requested
            read_to_the_end = not interrupts.stop_requested()
    except KeyboardInterrupt:
        interrupted = True
    except KinectSlamError as failure:
        error = str(failure)
        log.error('%s: stopping, writing the %d frames processed so far', error,
                  slam.counters.frames)
    except Exception as failure:  # a library below (GTSAM, Open3D, OpenCV): keep what we have
        error = _one_line(failure)
        log.exception('unexpected error: stopping, writing the %d frames processed so far',
                      slam.counters.frames)
    finally:
        sequence.limit(previous_limit)
    # the reader's skips after the last frame tracked: rows when the reader got to the end,
    # not when the run stopped early (those it had read ahead tracking never reached)
    reader_skips.add_rows(records, None if read_to_the_end else (
        -1 if last_index is None else last_index + 1))
    sequence.log_last_skip()
    reader_reasons = reader_skips.reasons()
    interrupted = interrupted or interrupts.stop_requested()
    if interrupted:
        log.warning('interrupted: writing the %d frames processed so far (no bundle '
                    'adjustment)', slam.counters.frames)
    try:
        slam.finish(bundle_adjust=not interrupted)  # a stopped run is not kept waiting
    except KeyboardInterrupt:
        interrupted = True
    except Exception as failure:  # the trajectory so far is still written
        error = error or f'final optimization failed: {_one_line(failure)}'
        log.exception('final optimization failed; writing the results as they are')
    elapsed = time.perf_counter() - start
    metrics = _metrics(sequence, slam, stage_ms, frame_ms, elapsed, evaluate, records,
                       reader_reasons)
    metrics['interrupted'] = interrupted
    if error is None and not interrupted and slam.counters.frames == 0:
        error = no_usable_frame(sequence, slam, reader_reasons)
    if error:
        metrics['error'] = error
    if out is not None:
        problems = write_results(out, slam, config, metrics, sequence, records,
                                 stop=interrupts.abandon_requested, report=report)
        if problems and interrupts.abandon_requested():
            log.warning('interrupted again while writing: %d result(s) not written, listed in '
                        '%s', len(problems), display(out / INCOMPLETE))
        elif problems and not error:
            error = (f'{display(out / INCOMPLETE)}: {len(problems)} result(s) not written: '
                     f'{problems[0]}')
        late = interrupts.received()
        if late is not None and not interrupted and not problems:  # the exit status says it
            log.warning('%s while the results were written, after the last frame: all of '
                        'them were written', signal.Signals(late).name)
    outcome = RunResult(out, metrics, slam, interrupted, error, stage_ms, records)
    for observer in observers:
        try:
            observer.on_finish(outcome)
        except Exception as failure:  # the results are written; a viewer's failure is not theirs
            log.warning('%s at the end of the run: %s', type(observer).__name__,
                        _one_line(failure))
    return outcome


def no_usable_frame(sequence: Sequence, slam: Slam, reader_reasons: list[str]) -> str:
    """The error of a run in which every frame was skipped: the counts and the first reason
    (reader_reasons: the reader's skips of the run, _ReaderSkips.reasons())."""
    reasons = reader_reasons + list(slam.counters.skip_reasons)
    read, rejected = len(reader_reasons), slam.counters.skipped
    first = f'; first: {reasons[0]}' if reasons else ''
    return (f'no usable frame in {display(sequence.name or "the sequence")}: {read + rejected} '
            f'frames skipped ({read} by the reader, {rejected} by tracking){first}')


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


class _ReaderSkips:
    """frames.csv rows (status 'skipped', the reader's reason) for the frames the reader
    skipped (sequence.skipped_frames, from those of this run on), each put in its place: the
    reader runs ahead of tracking, and a bag's reader may record a pair's skip after a later
    pair's (when its last message comes later in the bag). When frame N reaches tracking,
    every skip of a frame before N is recorded. reasons(): what metrics.json counts, the
    same skips, with those the source recorded on opening."""

    def __init__(self, sequence: Sequence):
        self.sequence = sequence
        if sequence.opening_skips is None:  # the first run: the skips so far are the opening's
            sequence.opening_skips = len(sequence.skipped)
        self.seen = len(sequence.skipped_frames)  # those of an earlier run have no row here
        self.first = self.last = len(sequence.skipped)  # this run's skips: [first, last)
        self.pending: list[tuple[int, float, str]] = []

    def reasons(self) -> list[str]:
        """The skips the source recorded on opening, then the reader's of this run up to the
        last add_rows, but those of frames it had read ahead of a stop (still pending then:
        tracking never got to them)."""
        skipped = self.sequence.skipped
        reasons = skipped[:self.sequence.opening_skips] + skipped[self.first:self.last]
        for _, _, message in self.pending:  # its last occurrence: those read ahead came last
            found = [i for i, reason in enumerate(reasons) if reason == message]
            if found:
                del reasons[found[-1]]
        return reasons

    def add_rows(self, records: list[dict], before: int | None = None) -> None:
        """Append the rows of the skipped frames before frame index `before` (None: all)."""
        skipped = self.sequence.skipped_frames
        count = len(skipped)  # the reader thread may append more meanwhile: those come later
        # skip() appends the message before the row, so these hold every message of the rows
        self.last = len(self.sequence.skipped)
        self.pending += skipped[self.seen:count]
        self.seen = count
        due = sorted((entry for entry in self.pending if before is None or entry[0] < before),
                     key=lambda entry: entry[0])
        self.pending = [] if before is None else [
            entry for entry in self.pending if entry[0] >= before]
        for index, stamp, message in due:
            records.append({'frame': index, 'stamp': stamp, 'status': 'skipped',
                            'cause': message})


def mark_keyframe(records: list[dict], stamp: float) -> None:
    """The record of the frame at `stamp` says it became a keyframe (one frame late: see
    odometry.keyframe_from_previous); the frames between, if any, were skipped."""
    for record in reversed(records):
        if record['stamp'] == stamp and record['status'] != 'skipped':
            record['keyframe'] = True
            return


def write_frames_csv(path: Path, records: list[dict]) -> None:
    """One row per frame; the columns are the union of the records' keys in first-seen order
    (stage columns only where a stage ran). Written atomically."""
    columns: dict[str, None] = {}
    for record in records:
        columns.update(dict.fromkeys(record))
    text = io.StringIO(newline='')
    writer = csv.DictWriter(text, fieldnames=list(columns), restval='')
    writer.writeheader()
    for record in records:
        writer.writerow({key: (f'{value:.6f}' if isinstance(value, float) else value)
                         for key, value in record.items()})
    write_text_atomic(path, text.getvalue())


def _reason(failure: Exception) -> str:
    """An error's message for a one-line report (an OSError's reason and file)."""
    if isinstance(failure, OSError) and failure.strerror:
        where = f' ({display(failure.filename)})' if failure.filename else ''
        return f'{failure.strerror}{where}'
    return str(failure) if isinstance(failure, KinectSlamError) else _one_line(failure)


def _one_line(failure: Exception) -> str:
    """`Type: first line of the message`."""
    text = first_line(failure)
    return f'{type(failure).__name__}: {text}' if text else type(failure).__name__


# statuses whose pose tracking vouched for (frames.csv records hold their str values)
TRUSTED = (TrackingStatus.FIRST, TrackingStatus.TRACKED, TrackingStatus.RECOVERED)


def _metrics(sequence: Sequence, slam: Slam, stage_ms: dict[str, list[float]],
             frame_ms: list[float], elapsed: float, evaluate: bool, records: list[dict],
             reader_reasons: list[str]) -> dict:
    """metrics.json. stage_ms: each stage's median over the frames it ran on (the arbiter, the
    keyframes' back-end and relocalization run on some only); tracking_ms and
    tracking_ms_p95: the median and 95th percentile of each frame's stages together (what a
    live camera's frame period must hold, keyframes with their back-end included)."""
    counters = slam.counters
    metrics = {
        'sequence': sequence.name,
        'frames': counters.frames,
        'skipped_frames': len(reader_reasons) + counters.skipped,
        'skip_reasons': reader_reasons + list(counters.skip_reasons),
        **slam.metrics(),
        'fps': counters.frames / elapsed if elapsed > 0 else 0.0,
        'elapsed_s': elapsed,
        'stage_ms': {stage: median(values) for stage, values in stage_ms.items()},
    }
    metrics['tracking_ms'] = median(frame_ms) if frame_ms else 0.0
    metrics['tracking_ms_p95'] = percentile(frame_ms, 95) if frame_ms else 0.0
    if evaluate and sequence.groundtruth is not None and counters.frames >= 2:
        try:
            trajectory = slam.trajectory()
            metrics.update(evaluate_trajectory(sequence.groundtruth, trajectory))
            # gross steps between frames tracking vouched for: the errors it did not flag (the
            # frames of a loaded map, not in this run's records, count as vouched for)
            flagged = {record['stamp'] for record in records
                       if record['status'] not in TRUSTED}
            metrics['gross_steps_tracked'] = gross_steps(
                sequence.groundtruth, trajectory,
                trusted=np.array([stamp not in flagged for stamp in trajectory.stamps]))
            # the poses as they were published, before later corrections moved them
            metrics['online_ate_rmse_m'] = ate(sequence.groundtruth,
                                               slam.online_trajectory()).rmse
        except KinectSlamError as failure:
            log.warning('evaluation skipped: %s', failure)
            metrics['evaluation_error'] = str(failure)
    return metrics


# What write_results may put into a run folder (checked before a run, stale ones removed).
RESULT_FILES = ('trajectory.tum', 'keyframes.tum', 'frames.csv', 'config.yaml', 'metrics.json',
                'groundtruth.tum', 'map.bt', 'map.pgm', 'map.yaml', 'map.png', 'cloud.ply',
                'mesh.ply', 'trajectory.png', 'report.html')
# What other commands draw from a run's results (`kinect-slam plan`: plan.png from map.bt);
# removed when another run's results are written over those
DERIVED_FILES = ('plan.png',)
REPORT = 'report.html'  # kinect_slam.report.REPORT, its figures in report/ (FIGURE_DIR)
MAP_FOLDER = 'map'
# Present while results are written, and after a write that did not finish (lists why).
INCOMPLETE = 'INCOMPLETE'


def prepare_run_folder(out: str | Path, flag: str = '--out') -> Path:
    """Create the run folder and check results can be written there, before any work
    (DataError in one line, naming it after `flag`, otherwise; files.prepare_output_folder)."""
    return prepare_output_folder(out, RESULT_FILES, (MAP_FOLDER, 'report'), flag)


def write_results(out: Path, slam: Slam, config: Config, metrics: dict,
                  sequence: Sequence | None = None, records: list[dict] | None = None,
                  stop: Callable[[], bool] = lambda: False,
                  report: ReportProcess | None = None) -> list[str]:
    """Write the results into `out`, each file atomically, the most valuable first; returns the
    problems, one line each (empty when every result was written).

    report: a ReportProcess, which then draws trajectory.png and report.html from the files
    (and map/map.json's content, handed over) while this writes map/ (on a thread) and the map
    files; what it does not confirm is drawn here.

    A file that cannot be written (disk full, a library error) is reported and the others are
    still written. stop() is asked before each file: when it says so (a second signal) the
    rest are not written. `out/INCOMPLETE` exists from the start and is removed only when every
    result was written; otherwise it lists what is missing. Files of an earlier run in `out`
    that this run does not produce are removed then, so a folder without INCOMPLETE holds one
    run's results only; what other commands drew from an earlier run's (DERIVED_FILES) is
    removed first.
    """
    out.mkdir(parents=True, exist_ok=True)
    problems = []
    try:
        write_text_atomic(out / INCOMPLETE, 'kinect-slam is writing results into this folder '
                          '(or was, and stopped before it had written all of them)\n')
    except OSError as failure:  # a full disk: the results may still fit, or say why not
        problems.append(f'{INCOMPLETE}: {_reason(failure)}')
    for name in DERIVED_FILES:  # of the results these replace (and not in this report)
        with contextlib.suppress(OSError):
            (out / name).unlink(missing_ok=True)
    trajectory = slam.trajectory()
    groundtruth = sequence.groundtruth if sequence is not None else None
    # (name, write, slow): the small text files take milliseconds and are always written;
    # stop() can leave out the slow ones
    steps: list[tuple[str, Callable[[], object], bool]] = [
        ('trajectory.tum', lambda: write_tum_trajectory(out / 'trajectory.tum', trajectory),
         False),
        ('metrics.json', lambda: write_text_atomic(out / 'metrics.json',
                                                   json.dumps(metrics, indent=2) + '\n'), False),
        ('keyframes.tum', lambda: write_tum_trajectory(out / 'keyframes.tum',
                                                       slam.keyframe_trajectory()), False),
        ('config.yaml', lambda: save_config(config, out / 'config.yaml'), False),
    ]
    if records is not None:
        steps.append(('frames.csv', lambda: write_frames_csv(out / 'frames.csv', records),
                      False))
    if groundtruth is not None and len(trajectory):
        steps.append(('groundtruth.tum', lambda: write_tum_trajectory(
            out / 'groundtruth.tum', groundtruth_window(groundtruth, trajectory)), False))
    map_document: dict = {}  # map/map.json's content, handed to the report process
    if slam.config.odometry.keep_keyframes:
        log.warning('odometry.keep_keyframes is set: no map/ folder (older keyframes kept their '
                    'pose only), trajectory.tum holds the latest frames')
    elif slam.keyframes:
        def map_folder():  # written on a thread while the report starts and the map files
            state = slam.state()  # are written (savez_compressed's zlib releases the GIL)
            map_document.update(state.document)
            return on_thread(lambda: map_store.save_map(out / MAP_FOLDER, state),
                             'kinect_slam-results')
        steps.append((f'{MAP_FOLDER}/', map_folder, True))
    written: set[str] = set()
    drawing = []  # the report process, once it was given the folder

    def begin_report():  # it draws from the files above while the map files are written
        if stop() or 'trajectory.tum' not in written:  # no new work; nor any on stale files
            return
        try:
            report.begin(out, trajectory_png=len(trajectory) >= 2,
                         map_document=map_document or None)
            drawing.append(report)
        except ReportProcessError as failure:
            log.info('%s; the report is drawn here', failure)
    if report is not None and len(trajectory):
        steps.append(('report process', begin_report, False))
    if slam.mapper is not None:
        from kinect_slam.mapping.export import write_map_outputs  # pyoctomap: only when mapping

        def map_files():
            paths = sorted(path.name for path in write_map_outputs(
                out, slam.mapper, slam.keyframes, stop).values())
            written.update(paths)
            if stop():  # it may have left some out
                raise KinectSlamError(f'interrupted while writing; written: {", ".join(paths)}')
        steps.append(('map files', map_files, True))

    def attempt(name: str, step: Callable[[], object]) -> object:
        """step(); a failure is a problem of `name` (the other results are still written)."""
        try:
            outcome = step()
        except (KinectSlamError, OSError) as failure:
            problems.append(f'{name}: {_reason(failure)}')
            (log.warning if stop() else log.error)('not written: %s', problems[-1])
        except Exception as failure:  # a library below: the other results are still written
            problems.append(f'{name}: {_one_line(failure)}')
            log.exception('%s not written', name)
        else:
            if not isinstance(outcome, Future):  # written once its thread is done
                written.add(name.rstrip('/'))
            return outcome
        return None
    beside = []
    try:
        for name, step, slow in steps:
            if slow and stop():
                problems.append(f'{name}: not written (interrupted while writing)')
                continue
            outcome = attempt(name, step)
            if isinstance(outcome, Future):
                beside.append((name, outcome))
    finally:  # a file of a thread is whole or removed before this returns (also on Ctrl-C)
        wait([writing for _, writing in beside])
    for name, writing in beside:
        attempt(name, writing.result)
    written.discard('report process')
    for process in drawing:
        try:  # what the report process confirms is not drawn again below
            written.update(process.finish(stop))
        except ReportProcessError as failure:
            if not stop():
                log.info('%s; the rest of the report is drawn here', failure)
            written.update(process.written)
    if len(trajectory) >= 2 and 'trajectory.png' not in written:
        if stop():
            problems.append('trajectory.png: not written (interrupted while writing)')
        elif 'trajectory.tum' not in written:  # it is drawn from the files of this run only
            problems.append('trajectory.png: not drawn (trajectory.tum was not written)')
        else:
            from kinect_slam.report import plot_run_trajectory
            try:
                plot_run_trajectory(out)
                written.add('trajectory.png')
            except (KinectSlamError, OSError) as failure:
                problems.append(f'trajectory.png: {_reason(failure)}')
                log.error('not written: %s', problems[-1])
            except Exception as failure:  # a library below: the other results are written
                problems.append(f'trajectory.png: {_one_line(failure)}')
                log.exception('trajectory.png not written')
    if REPORT in written:
        pass  # by the report process
    elif stop():
        problems.append(f'{REPORT}: not written (interrupted while writing)')
    elif len(trajectory) and 'trajectory.tum' not in written:
        problems.append(f'{REPORT}: not drawn (trajectory.tum was not written)')
    elif len(trajectory):  # last: it reads the files above (and has nothing to show without)
        from kinect_slam.report import write_report
        try:
            write_report(out)
            written.add(REPORT)
        except Exception as failure:  # the results are what matters; the report can be rebuilt
            log.warning('%s not written (%s); `kinect-slam report %s` tries again', REPORT,
                        _one_line(failure), display(out))
    if problems:
        text = ('These results were not written (each file present is whole, but may be from '
                'an earlier run):\n' + ''.join(f'{problem}\n' for problem in problems))
        try:
            write_text_atomic(out / INCOMPLETE, text)
        except OSError:  # a full disk: overwriting the small marker in place still fits
            try:
                (out / INCOMPLETE).write_bytes(text.encode('utf-8', 'backslashreplace'))
            except OSError as failure:  # the marker written first stays
                log.error('%s not updated: %s', display(out / INCOMPLETE), _reason(failure))
    else:
        for name in RESULT_FILES:
            if name not in written:
                (out / name).unlink(missing_ok=True)
        if MAP_FOLDER not in written:
            map_store.remove_map(out / MAP_FOLDER)
        (out / INCOMPLETE).unlink()
    return problems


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

"""What a person sees while a long command runs: a progress bar on a terminal, a line every few
seconds elsewhere (logs and CI stay readable), and warnings that repeat shown a few times per
cause, with a count of the rest at the end.

The library logs as usual (`logging.getLogger(__name__)`); the command line installs
`configure_logging()`, whose handler writes through tqdm so that messages appear above the bar.
tqdm is imported only when a bar is drawn (a terminal): the import is 35 ms of the start of
every run otherwise.
"""
from __future__ import annotations

import logging
import sys
import time
from collections import Counter
from dataclasses import dataclass
from typing import IO, Iterable, Iterator, TypeVar

from kinect_slam.errors import quiet_libraries

DEFAULT_INTERVAL_S = 10.0  # seconds between progress lines when stderr is not a terminal
SHOWN_PER_CAUSE = 3  # warnings of one cause shown in full before they are held back
HELD_BACK_REPORT_S = 30.0  # a held-back cause is shown again, with its count, this often

Item = TypeVar('Item')


class Progress:
    """Progress of `total` units of work (None: unknown) on `stream` (default stderr).

    On a terminal: a tqdm bar (count, rate, time left) with `fields` (e.g. lost=2 keyframes=14)
    after it. Elsewhere: one line every `interval_s` seconds and a last one at close(), so a log
    file gets a readable record instead of carriage returns. enabled=False shows nothing (-q).
    """

    def __init__(self, total: int | None, description: str, unit: str = 'frame',
                 interval_s: float = DEFAULT_INTERVAL_S, stream: IO[str] | None = None,
                 enabled: bool = True):
        self.total, self.description, self.unit = total, description, unit
        self.stream = stream if stream is not None else sys.stderr
        self.interval_s = interval_s
        self.enabled = enabled
        self.count = 0
        self.fields: dict[str, object] = {}
        self.start = self._last_line = self._last_update = time.perf_counter()
        self._bar = None
        self._closed = False
        if enabled and _is_terminal(self.stream):
            from tqdm import tqdm
            self._bar = tqdm(total=total, desc=description, unit=unit, file=self.stream,
                             dynamic_ncols=True, leave=True, smoothing=0.1)

    @property
    def terminal(self) -> bool:
        """Whether progress is a bar (True) or periodic lines (False)."""
        return self._bar is not None

    def update(self, n: int = 1, **fields) -> None:
        """n more units done; `fields` replace the counters shown after the rate."""
        self.count += n
        self._last_update = time.perf_counter()
        if fields:
            self.fields = fields
        if self._bar is not None:
            if fields:
                self._bar.set_postfix(fields, refresh=False)
            self._bar.update(n)
            if self.total is not None and self.count >= self.total:
                self._bar.refresh()  # the last unit shows now, not after what follows it
        elif self.enabled and time.perf_counter() - self._last_line >= self.interval_s:
            self._write_line()

    def close(self, failed: bool = False) -> None:
        """End the bar, or write the last line (also when nothing was done, unless the work
        failed before its first unit: then the error's one line says it all)."""
        if self._closed:
            return
        self._closed = True
        if self._bar is not None:
            if failed and self.count == 0:
                self._bar.leave = False  # tqdm clears its line
            self._bar.close()
        elif self.enabled and not (failed and self.count == 0):
            self._write_line(final=True)

    def _write_line(self, final: bool = False) -> None:
        now = time.perf_counter()
        self._last_line = now
        elapsed = now - self.start
        # the rate up to the last unit done: what follows it (writing results) is not work
        working = self._last_update - self.start
        rate = self.count / working if working > 0 else 0.0
        done = f'{self.count}' if self.total is None else f'{self.count}/{self.total}'
        done += f' {self.unit}s'
        if self.total and not final:
            done += f' ({100.0 * self.count / self.total:.0f} %)'
        parts = [done, f'{rate:.1f} {self.unit}s/s']
        parts += [f'{name} {value}' for name, value in self.fields.items()]
        parts.append(f'{elapsed:.0f} s' + (' in all' if final else ' elapsed'))
        if not final and self.total and rate > 0 and self.count < self.total:
            parts.append(f'about {(self.total - self.count) / rate:.0f} s left')
        write_line(f'{self.description}: ' + ', '.join(parts), self.stream)

    def __enter__(self) -> 'Progress':
        return self

    def __exit__(self, kind, value, traceback) -> None:
        self.close(failed=kind is not None)


def track(items: Iterable[Item], description: str, total: int | None = None,
          unit: str = 'item', interval_s: float = DEFAULT_INTERVAL_S,
          enabled: bool = True) -> Iterator[Item]:
    """Yield `items` while Progress counts them (total: len(items) when it has one)."""
    if total is None and hasattr(items, '__len__'):
        total = len(items)
    with Progress(total, description, unit, interval_s, enabled=enabled) as progress:
        for item in items:
            yield item
            progress.update(1)


class RunProgress:
    """A pipeline.RunObserver: Progress over a run's frames with the counts a SLAM user watches
    (lost, keyframes, loop closures; weak and skipped frames when there are any)."""

    def __init__(self, total: int | None, name: str, interval_s: float = DEFAULT_INTERVAL_S,
                 enabled: bool = True):
        self.progress = Progress(total, name or 'frames', 'frame', interval_s, enabled=enabled)
        self.statuses: Counter[str] = Counter()

    def on_frame(self, frame, result, slam) -> None:
        self.statuses['skipped' if result is None else str(result.status)] += 1
        counters = slam.counters
        fields = {'lost': counters.lost, 'keyframes': len(slam.keyframes),
                  'loops': counters.loop_closures}
        if self.statuses['weak']:
            fields['weak'] = self.statuses['weak']
        # a source's frame index counts the frames its reader skipped before this one too
        read = frame.index + 1 if isinstance(frame.index, int) else 0
        if self.progress.total:  # a source of our readers numbers its frames from 0
            read = min(read, self.progress.total)
        read = max(read, self.progress.count + 1)
        skipped = counters.skipped + max(0, read - sum(self.statuses.values()))
        if skipped:
            fields['skipped'] = skipped
        self.progress.update(read - self.progress.count, **fields)

    def on_finish(self, result) -> None:
        """The last line; a run that read its source to the end counts every frame of it,
        those the reader skipped after the last one tracked too."""
        if (result is not None and not result.interrupted and not result.error
                and self.progress.total and self.progress.count < self.progress.total):
            self.progress.update(self.progress.total - self.progress.count,
                                 **dict(self.progress.fields,
                                        skipped=result.metrics.get('skipped_frames', 0)))
        self.progress.close(failed=result is None)  # None: the run failed before a frame


def _is_terminal(stream) -> bool:
    try:
        return stream.isatty()
    except (AttributeError, ValueError):  # no isatty, or a closed stream
        return False


@dataclass
class _Cause:
    count: int = 0
    shown: int = 0
    held_since_shown: int = 0
    last_shown: float = 0.0
    example: str = ''


class WarningThrottle(logging.Filter):
    """Shows the first `shown_per_cause` warnings of each cause, then one every `report_s`
    seconds with the number held back since; counts all of them for summary().

    A cause is the logger and the message's format string (`'frame %d: tracking lost (%s)'`),
    so a warning repeated for every frame of a bad stretch is one cause. Other levels pass.
    A record with an `occurrences` attribute (logging's `extra`) says how many times its cause
    has happened, logged or not: the library samples some warnings itself (errors.worth_logging)
    and the summary counts them all.
    """

    def __init__(self, shown_per_cause: int = SHOWN_PER_CAUSE,
                 report_s: float = HELD_BACK_REPORT_S):
        super().__init__()
        self.shown_per_cause, self.report_s = shown_per_cause, report_s
        self.causes: dict[tuple[str, str], _Cause] = {}

    def filter(self, record: logging.LogRecord) -> bool:
        if record.levelno != logging.WARNING:
            return True
        cause = self.causes.setdefault((record.name, str(record.msg)), _Cause())
        cause.count = max(cause.count + 1, getattr(record, 'occurrences', 0))
        cause.example = record.getMessage()
        now = time.monotonic()
        if cause.shown < self.shown_per_cause or now - cause.last_shown >= self.report_s:
            if cause.held_since_shown:
                record.msg = (f'{cause.example} [{cause.held_since_shown} more like this '
                              f'held back]')
                record.args = None
            cause.shown += 1
            cause.held_since_shown = 0
            cause.last_shown = now
            return True
        cause.held_since_shown += 1
        return False

    def summary(self) -> list[str]:
        """One line per cause that was held back: its count and its latest message."""
        return [f'{cause.count} warnings like "{cause.example}" ({cause.count - cause.shown} '
                f'not shown)' for cause in self.causes.values() if cause.count > cause.shown]


def write_line(text: str, stream: IO[str]) -> None:
    """text and a newline on stream: through tqdm.write once tqdm is loaded, which clears a
    bar there and draws it again below; before that no bar exists to clear."""
    loaded = sys.modules.get('tqdm')
    if loaded is not None:
        loaded.tqdm.write(text, file=stream)
    else:
        stream.write(text + '\n')


class _TqdmHandler(logging.Handler):
    """Writes through write_line (tqdm.write once a bar was drawn: it clears and redraws the bar
    on the same stream); without a stream, to sys.stderr as it is at the time (so a replaced
    stderr is followed)."""

    def __init__(self, stream: IO[str] | None = None):
        super().__init__()
        self.stream = stream

    def emit(self, record: logging.LogRecord) -> None:
        try:
            write_line(self.format(record), self.stream or sys.stderr)
        except Exception:  # as logging.StreamHandler does: a failed write must not end a run
            self.handleError(record)


def log_level(quiet: int = 0, verbose: int = 0) -> int:
    """-q: errors only; default: warnings; -v: information; -vv: debug."""
    if quiet:
        return logging.ERROR
    return (logging.WARNING, logging.INFO)[verbose] if verbose < 2 else logging.DEBUG


def configure_logging(quiet: int = 0, verbose: int = 0,
                      stream: IO[str] | None = None) -> WarningThrottle | None:
    """Root logging for a command: level from log_level(), messages `LEVEL: text` on stderr
    above any progress bar, warnings throttled per cause (not at -vv, which shows everything).
    Returns the throttle (its summary() is for the end of the command), or None at -vv."""
    handler = _TqdmHandler(stream)
    handler.setFormatter(logging.Formatter('%(levelname)s: %(message)s'))
    throttle = None if verbose >= 2 else WarningThrottle()
    if throttle is not None:
        handler.addFilter(throttle)
    root = logging.getLogger()
    for old in [h for h in root.handlers if isinstance(h, _TqdmHandler)]:
        root.removeHandler(old)  # main() may run more than once in a process (the tests)
    root.addHandler(handler)
    root.setLevel(log_level(quiet, verbose))
    quiet_libraries(root.level)
    return throttle

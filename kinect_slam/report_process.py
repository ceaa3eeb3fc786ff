"""report.html and trajectory.png drawn by two more Python processes while a run writes its
other results.

The figures cost about two seconds of matplotlib at the end of every run (its import, 0.3-0.6 s,
and seven figures to draw, 0.1-0.4 s each): as long as all the other results together. The
command line starts these processes when a run starts (`ReportProcess.start`). They import
matplotlib and the report's modules while the run imports its own and tracks the frames, then
draw in two steps as the files they read appear, each its share of the figures (SHARES), side
by side on the two cores the run leaves idle at its end:

* `begin(folder, map_document)`, once the text files are written: trajectory.png and the
  figures of the trajectory, the errors, the stage times and the loop closures, while the run
  writes map/ (whose map.json the parent hands over as `map_document`, so the children need
  not wait for it), the octree, the grid and cloud.ply;
* `finish()`, after those: the grid and 3D-map figures; then the first process writes the page
  with the second's figures (their titles and captions come through the parent); it waits for
  the answers.

Whatever goes wrong on that side (a process cannot start, dies, a figure raises, no answer
within `ANSWER_TIMEOUT_S`) is reported by `finish()` as a ReportProcessError, and the run draws
in its own process what was not confirmed: a report is never lost to this.

Protocol: one JSON object per line on a child's stdin, one JSON answer line each on its
stdout: {"ok": true, "written": [...], "entries": [...], "log": [[level, message], ...]} or
{"error": "...", "log": ...}; the log records are the child's, logged again by the parent (its
handlers, its throttle). Paths travel as os.fsdecode text (JSON escapes the surrogates of
non-UTF-8 bytes). A child runs in a session of its own, so a terminal's Ctrl-C and hang-up,
which reach the run's whole process group, are for the run alone: the run decides what is
still written. A child ends when its stdin closes, and is killed when the process that started
it ends (Linux; start it from a thread that lives as long as the run, as the command line does).
"""
from __future__ import annotations

import ctypes
import json
import logging
import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable

from kinect_slam.errors import KinectSlamError

log = logging.getLogger(__name__)

# the child's program: this module's main(), imported as the run imported it (`-m` would put
# the working directory first on sys.path, where another checkout could shadow the package)
CHILD = ('import sys; del sys.path[0]; from kinect_slam.report_process import main; '
         'main(sys.argv[1:])')
ANSWER_TIMEOUT_S = 120.0  # a report of a long run draws in seconds; beyond this it is stuck


# the two processes' shares of the figures (FIGURE_ORDER), about equal in drawing time: the
# first draws trajectory.png with its figures and writes the page
SHARES = (('trajectory_top', 'trajectory_side', 'map_3d'),
          ('errors', 'stage_times', 'loop_closures', 'grid'))


class ReportProcessError(KinectSlamError):
    """The report process did not confirm its work (the run then draws it itself)."""


class _Child:
    """One report process: its commands sent, answers read (JSON lines)."""

    def __init__(self, process: subprocess.Popen):
        self.process = process
        self.pending = 0  # commands sent whose answer was not read yet
        self.buffer = b''

    def send(self, command: dict) -> None:
        try:
            self.process.stdin.write(json.dumps(command).encode('ascii') + b'\n')
            self.process.stdin.flush()
        except (OSError, ValueError) as failure:  # it died (or was closed)
            raise ReportProcessError(f'report process gone ({failure})') from None
        self.pending += 1

    def answer(self, deadline: float, stop: Callable[[], bool]) -> dict | None:
        """The next answer; None when stop() said so first (what is there already is read
        before stop() or the deadline can end the wait)."""
        stream = self.process.stdout
        while b'\n' not in self.buffer:
            remaining = deadline - time.monotonic()
            ready, _, _ = select.select([stream], [], [], 0.0)
            if not ready and stop():
                return None
            if not ready and remaining <= 0:
                raise ReportProcessError(f'report process: no answer in {ANSWER_TIMEOUT_S:.0f} s')
            if not ready:
                ready, _, _ = select.select([stream], [], [], min(max(remaining, 0.0), 0.1))
            if ready:
                chunk = os.read(stream.fileno(), 65536)
                if not chunk:
                    code = self.process.wait()
                    raise ReportProcessError(f'report process ended (exit status {code})')
                self.buffer += chunk
        line, self.buffer = self.buffer.split(b'\n', 1)
        self.pending -= 1
        try:
            answer = json.loads(line)
        except ValueError:
            raise ReportProcessError(f'report process: unreadable answer {line[:80]!r}') from None
        if not isinstance(answer, dict):
            raise ReportProcessError(f'report process: unreadable answer {line[:80]!r}')
        return answer

    def end(self) -> None:
        """Stop it mid-work: SIGTERM first, on which it removes the file it is writing
        (atomic_output), then SIGKILL."""
        process = self.process
        if process.poll() is None:
            process.terminate()
            try:
                process.wait(timeout=2.0)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
        self.pending = 0

    def close(self) -> None:
        """At once when it owes nothing (idle or still importing), else after the work it was
        given, and in any case within a few seconds."""
        process = self.process
        if process.poll() is None:
            if not self.pending:
                process.kill()
            else:
                try:
                    process.stdin.close()  # it ends after the command it is on
                except OSError:
                    pass
            try:
                process.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                self.end()
        for stream in (process.stdin, process.stdout):
            try:
                stream.close()
            except OSError:
                pass


class ReportProcess:
    """The parent's end: start(), begin(folder), finish(), close() (also as a context). It
    drives up to two report processes, which share the figures (SHARES)."""

    def __init__(self, processes: list[subprocess.Popen]):
        self._children = [_Child(process) for process in processes]
        self.written: list[str] = []  # files the children confirmed (names within the folder)
        self._entries: list[dict] = []  # the second one's figures, for the page

    @property
    def pids(self) -> list[int]:
        return [child.process.pid for child in self._children]

    @classmethod
    def start(cls, processes: int = 2) -> 'ReportProcess | None':
        """The children started (they import while the caller goes on); None when none can
        be. processes: 1 or 2 (two draw the figures side by side: half the wait at the end of
        a run, for a second interpreter's imports while the frames are tracked)."""
        started = []
        for _ in range(processes):
            try:
                started.append(subprocess.Popen(
                    [sys.executable, '-c', CHILD, str(logging.getLogger().getEffectiveLevel()),
                     str(os.getpid())],
                    stdin=subprocess.PIPE, stdout=subprocess.PIPE, close_fds=True,
                    start_new_session=True))  # a terminal's Ctrl-C or hang-up is for the run
            except OSError as failure:
                log.info('no%s report process (%s)%s', ' second' if started else '', failure,
                         '' if started else ': the report is drawn at the end')
                break
        return cls(started) if started else None

    def __enter__(self) -> 'ReportProcess':
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def begin(self, folder: str | Path, trajectory_png: bool,
              map_document: dict | None = None) -> None:
        """Draw trajectory.png (when asked) and the figures that need no map files.
        map_document: what map/map.json will hold, for a run that writes it while the report
        is drawn (None: the children read the folder's)."""
        folder = os.fsdecode(os.path.abspath(folder))
        shares = [None] if len(self._children) == 1 else SHARES
        for index, (child, share) in enumerate(zip(self._children, shares)):
            child.send({'begin': folder, 'trajectory_png': trajectory_png and index == 0,
                        'figures': None if share is None else list(share),
                        'map_document': map_document})

    def finish(self, stop: Callable[[], bool] = lambda: False) -> list[str]:
        """Draw the rest and write report.html; returns the files written. ReportProcessError
        when a child fails, dies or stalls, or when stop() says so while waiting (the children
        are then ended; what they confirmed before counts)."""
        first, others = self._children[0], self._children[1:]
        try:
            if not stop():
                for child in self._children:
                    child.send({'finish': True, 'page': not others})
            deadline = time.monotonic() + ANSWER_TIMEOUT_S
            for child in others:  # the page needs their figures
                while child.pending:
                    self._take(child.answer(deadline, stop))
            if others and not stop():
                first.send({'page': self._entries})
            while first.pending:
                self._take(first.answer(deadline, stop))
        except ReportProcessError:
            self._take_ready()
            self._end()
            raise
        return self.written

    def close(self) -> None:
        """End the children: at once those that owe nothing, else after their work, and in
        any case within a few seconds."""
        for child in self._children:
            child.close()

    # ------------------------------------------------------------------------------ helpers
    def _take(self, answer: dict | None) -> None:
        if answer is None:  # stop() said so
            raise ReportProcessError('report process stopped (interrupted)')
        for level, message in answer.get('log', []):
            log.log(int(level), '%s', message)
        self.written += answer.get('written', [])
        self._entries += answer.get('entries', [])
        if 'error' in answer:
            raise ReportProcessError(f'report process: {answer["error"]}')

    def _take_ready(self) -> None:
        """What the children have answered already counts (a stop, another child's error)."""
        for child in self._children:
            while child.pending:
                try:
                    answer = child.answer(time.monotonic(), lambda: True)
                except ReportProcessError:
                    break
                if answer is None:
                    break
                self.written += answer.get('written', [])

    def _end(self) -> None:
        for child in self._children:
            child.end()


# ------------------------------------------------------------------------------- the child

class _Collect(logging.Handler):
    """Keeps the log records of one command, to be sent with its answer."""

    def __init__(self):
        super().__init__()
        self.records: list[list] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append([record.levelno, record.getMessage()])


def serve(commands, answers, level: int = logging.WARNING) -> None:
    """The child's loop: commands (binary lines) in, answers out, until the input ends."""
    collect = _Collect()
    root = logging.getLogger()
    root.handlers[:] = [collect]
    root.setLevel(level)
    from kinect_slam.report import ReportDrawing, plot_run_trajectory, warm_up
    warm_up()
    drawing = None
    for line in commands:
        collect.records = []
        answer: dict = {'ok': True, 'written': []}
        try:
            command = json.loads(line)
            if 'begin' in command:  # the folder, read once
                drawing = ReportDrawing(Path(command['begin']), command.get('figures'),
                                        command.get('map_document'))
                if command.get('trajectory_png'):
                    answer['written'].append(plot_run_trajectory(drawing.run).name)
                drawing.draw_run_figures()
            elif 'finish' in command:
                if drawing is None:
                    raise KinectSlamError('finish before begin')
                drawing.draw_map_figures()
                if command.get('page', True):
                    answer['written'].append(drawing.write_page().name)
                    drawing = None
                else:  # another process writes the page with these
                    answer['entries'] = drawing.entries()
            elif 'page' in command:  # with the other process's figures
                if drawing is None:
                    raise KinectSlamError('page before begin')
                answer['written'].append(drawing.write_page(command['page']).name)
                drawing = None
        except Exception as failure:  # said to the parent, which draws what is missing
            answer = {'error': f'{type(failure).__name__}: {failure}'.splitlines()[0],
                      'written': answer['written']}
            drawing = None
        answer['log'] = collect.records
        answers.write(json.dumps(answer).encode('ascii') + b'\n')
        answers.flush()


def _end_with_parent(parent: int) -> None:
    """Be killed when the run's process ends (Linux's PR_SET_PDEATHSIG), so that a run killed
    while writing gets no report drawn into its folder afterwards."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):  # not Linux: the closed stdin ends it, after its work
        return
    if os.getppid() != parent:  # it ended before the request
        os._exit(0)


def _terminated(number: int, frame) -> None:
    raise SystemExit(1)  # unwinds: the file being written is removed, not left half-written


def main(argv: list[str]) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _terminated)
    level = int(argv[0]) if argv else logging.WARNING
    if len(argv) > 1:
        _end_with_parent(int(argv[1]))
    answers = os.fdopen(os.dup(1), 'wb')
    os.dup2(2, 1)  # what a library prints goes to stderr, not into the answers
    try:
        serve(sys.stdin.buffer, answers, level)
    except (BrokenPipeError, KeyboardInterrupt):  # the parent is gone
        pass
    except SystemExit:  # SIGTERM: the run ended it
        os._exit(1)
    # every answer is flushed and every file written atomically: nothing is left to tear down
    # (the interpreter's own teardown of matplotlib and scipy would keep the run waiting 0.2 s)
    os._exit(0)


if __name__ == '__main__':
    main(sys.argv[1:])

"""report.html and trajectory.png drawn by two more Python processes while a run writes its
other results.

The figures cost about two seconds of matplotlib at the end of every run (its import, 0.3-0.6 s,
and seven figures to draw, 0.1-0.4 s each): as long as all the other results together. The
command line starts the first process when a run starts (`ReportProcess.start`). It imports
matplotlib and the report's modules while the run imports its own and tracks the frames, then
forks the second (the imports, about a second of CPU, are paid once: the run's frames compete
with them for the same two cores). The two draw in two steps as the files they read appear,
each its share of the figures (SHARES), side by side on the two cores the run leaves idle at its
end:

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

Protocol: a child's first line, once it has imported, is {"ready": its pid}; then one JSON
object per line on a child's stdin, one JSON answer line each on its stdout: {"ok": true,
"written": [...], "entries": [...], "log": [[level, message], ...]} or {"error": "...",
"log": ...}; the log records are the child's, logged again by the parent (its handlers, its
throttle). The second child's pipes are two more the parent makes and the first passes on.
Paths travel as os.fsdecode text (JSON escapes the surrogates of non-UTF-8 bytes). A child
runs in a session of its own, so a terminal's Ctrl-C and hang-up, which reach the run's whole
process group, are for the run alone: the run decides what is still written. A child ends when
its stdin closes, and is killed when the process that started it ends (Linux; start it from a
thread that lives as long as the run, as the command line does): the second when the first
ends, so the parent ends the second first.
"""
from __future__ import annotations

import atexit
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

from kinect_slam.errors import KinectSlamError, quiet_libraries
from kinect_slam.files import remove_partial_files

log = logging.getLogger(__name__)

# the child's program: this module's main(), imported as the run imported it (`-m` would put
# the working directory first on sys.path, where another checkout could shadow the package)
CHILD = ('import sys; del sys.path[0]; from kinect_slam.report_process import main; '
         'main(sys.argv[1:])')
ANSWER_TIMEOUT_S = 120.0  # a report of a long run draws in seconds; beyond this it is stuck


# the two processes' shares of the figures (FIGURE_ORDER), about equal in drawing time: the
# first draws trajectory.png with its figures and writes the page. Each ends on a map figure,
# the dearer (the grid, 0.1-0.25 s) in the one that is done first with the others: with the
# grid in the second, which also has the errors figure (the dearest, 0.15-0.25 s), teddy's
# runs ended 0.11 s later (median of 4 alternations, 2026-12-24, load 1)
SHARES = (('trajectory_top', 'trajectory_side', 'grid'),
          ('errors', 'stage_times', 'loop_closures', 'map_3d'))


_EARLY: list['ReportProcess'] = []  # started by start_early, not yet taken by start()


def start_early() -> None:
    """Start the report processes now, for the next ReportProcess.start() to take: the
    console script does this for `run` and `demo` before it imports the command line (0.2 s of
    one core while the other is idle), so that less of the children's imports overlaps the
    frames. Processes no command took are closed when the program ends."""
    if not _EARLY:
        report = ReportProcess.start()
        if report is not None:
            _EARLY.append(report)
            atexit.register(_close_unclaimed)


def _close_unclaimed() -> None:
    while _EARLY:
        _EARLY.pop().close()


class ReportProcessError(KinectSlamError):
    """The report process did not confirm its work (the run then draws it itself)."""


class _Child:
    """One report process: its commands sent, answers read (JSON lines)."""

    def __init__(self, process: 'subprocess.Popen | _Forked'):
        self.process = process
        self.pending = 0  # commands sent whose answer was not read yet
        self.buffer = b''
        self.ready = False  # its first line, {"ready": pid}, was read

    def send(self, command: dict) -> None:
        try:
            self.process.stdin.write(json.dumps(command).encode('ascii') + b'\n')
            self.process.stdin.flush()
        except (OSError, ValueError) as failure:  # it died (or was closed)
            raise ReportProcessError(f'report process gone ({failure})') from None
        self.pending += 1

    def wait_ready(self, deadline: float) -> None:
        """Until its first line came (it has imported; the second child exists then)."""
        while not self.ready:
            self._take_ready_line(self._line(deadline, lambda: False))

    def answer(self, deadline: float, stop: Callable[[], bool]) -> dict | None:
        """The next answer; None when stop() said so first (what is there already is read
        before stop() or the deadline can end the wait)."""
        line = self._line(deadline, stop)
        while line is not None and not self.ready:
            self._take_ready_line(line)
            line = self._line(deadline, stop)
        if line is None:
            return None
        self.pending -= 1
        try:
            answer = json.loads(line)
        except ValueError:
            raise ReportProcessError(f'report process: unreadable answer {line[:80]!r}') from None
        if not isinstance(answer, dict):
            raise ReportProcessError(f'report process: unreadable answer {line[:80]!r}')
        return answer

    def _take_ready_line(self, line: bytes) -> None:
        try:
            pid = int(json.loads(line)['ready'])
        except (ValueError, KeyError, TypeError):
            raise ReportProcessError(
                f'report process: unreadable first line {line[:80]!r}') from None
        if isinstance(self.process, _Forked):
            self.process.pid = pid
        self.ready = True

    def _line(self, deadline: float, stop: Callable[[], bool]) -> bytes | None:
        """Its next line; None when stop() said so first."""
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
                    raise ReportProcessError('report process ended' + (
                        '' if code is None else f' (exit status {code})'))
                self.buffer += chunk
        line, self.buffer = self.buffer.split(b'\n', 1)
        return line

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
        self.release()
        self.reap()

    def release(self) -> None:
        """close()'s first half: killed when it owes nothing, else told to end after its work."""
        process = self.process
        if process.poll() is None:
            if not self.pending:
                process.kill()
            else:
                try:
                    process.stdin.close()  # it ends after the command it is on
                except OSError:
                    pass
                if not self.ready:  # the second's pid: it is waited for, not left to the first
                    try:
                        self.wait_ready(time.monotonic() + 5.0)
                    except ReportProcessError:
                        pass

    def reap(self) -> None:
        """close()'s second half: waited for (ended after a few seconds), its pipes closed."""
        process = self.process
        if process.poll() is None:
            try:
                process.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                self.end()
        for stream in (process.stdin, process.stdout):
            try:
                stream.close()
            except OSError:
                pass


class _Forked:
    """The second report process as the parent sees it, where a Popen would be: the first
    forked it, so it is not this process's child. Its pipes are this process's; its pid is
    known from its ready line (before that, it lives as long as the first may still fork it)."""

    def __init__(self, first: subprocess.Popen, stdin, stdout):
        self.first, self.stdin, self.stdout = first, stdin, stdout
        self.pid: int | None = None

    def poll(self) -> int | None:
        """None while it runs (its exit status is the first's to collect: -1 once ended)."""
        if self.pid is None:
            return self.first.poll() and -1
        try:
            with open(f'/proc/{self.pid}/stat') as stat:  # ended: a zombie, or another's pid
                fields = stat.read().rsplit(')', 1)[1].split()
            running = fields[0] != 'Z' and int(fields[1]) == self.first.pid
        except FileNotFoundError:
            running = False
        except OSError:  # no /proc: it answers signal 0 while it exists
            try:
                os.kill(self.pid, 0)
                running = True
            except OSError:
                running = False
        return None if running else -1

    def wait(self, timeout: float | None = None) -> int | None:
        """Until it has ended; at once when its pid is not known (it never said it was up:
        it then owes nothing, and ends with the first)."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while self.pid is not None and self.poll() is None:
            if deadline is not None and time.monotonic() > deadline:
                raise subprocess.TimeoutExpired('report process', timeout)
            time.sleep(0.01)
        return None

    def terminate(self) -> None:
        self._signal(signal.SIGTERM)

    def kill(self) -> None:
        self._signal(signal.SIGKILL)

    def _signal(self, number: int) -> None:
        if self.pid is not None and self.poll() is None:
            try:
                os.kill(self.pid, number)
            except OSError:  # it has just ended
                pass


class ReportProcess:
    """The parent's end: start(), begin(folder), finish(), close() (also as a context). It
    drives up to two report processes, which share the figures (SHARES)."""

    def __init__(self, processes: 'list[subprocess.Popen | _Forked]'):
        self._children = [_Child(process) for process in processes]
        self.written: list[str] = []  # files the children confirmed (names within the folder)
        self._entries: list[dict] = []  # the second one's figures, for the page

    @property
    def pids(self) -> list[int]:
        """The children's pids, once they are up (it waits for their imports)."""
        deadline = time.monotonic() + ANSWER_TIMEOUT_S
        for child in self._children:
            child.wait_ready(deadline)
        return [child.process.pid for child in self._children]

    @classmethod
    def start(cls, processes: int = 2) -> 'ReportProcess | None':
        """The children started (they import while the caller goes on); None when none can
        be. processes: 1 or 2 (two draw the figures side by side: half the wait at the end of
        a run; the second is forked by the first once it has imported, where there is fork).
        Those of start_early, when there are (two of them), are taken instead."""
        if _EARLY:  # one of a different count is not kept waiting beside these
            early = _EARLY.pop()
            if processes == len(early._children):
                return early
            early.close()
        pipes = []  # the second's commands and answers
        if processes >= 2 and hasattr(os, 'fork'):
            try:
                pipes = [os.pipe()]
                pipes.append(os.pipe())
            except OSError as failure:  # out of file descriptors: one process draws it all
                log.info('no second report process (%s)', failure)
                for read, write in pipes:
                    os.close(read)
                    os.close(write)
                pipes = []
        second = bool(pipes)
        # the second's ends: the first gets them and gives them on
        passed = (pipes[0][0], pipes[1][1]) if second else ()
        try:
            first = subprocess.Popen(
                [sys.executable, '-c', CHILD, str(logging.getLogger().getEffectiveLevel()),
                 str(os.getpid()), ','.join(map(str, passed))],
                stdin=subprocess.PIPE, stdout=subprocess.PIPE, close_fds=True, pass_fds=passed,
                start_new_session=True)  # a terminal's Ctrl-C or hang-up is for the run
        except OSError as failure:
            for read, write in pipes:
                os.close(read)
                os.close(write)
            log.info('no report process (%s): the report is drawn at the end', failure)
            return None
        children = [first]
        if second:
            for end in passed:
                os.close(end)
            children.append(_Forked(first, os.fdopen(pipes[0][1], 'wb'),
                                    os.fdopen(pipes[1][0], 'rb')))
        return cls(children)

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
                        'map_document': map_document,
                        'level': logging.getLogger().getEffectiveLevel()})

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
        any case within a few seconds (the second first: it ends with the first). When
        neither owes anything (a run's end), both are killed before either is waited for: two
        processes of matplotlib's size take 20-40 ms each to end, side by side on two cores."""
        if any(child.pending for child in self._children):
            for child in reversed(self._children):
                child.close()
            return
        for child in reversed(self._children):
            child.release()
        for child in reversed(self._children):
            child.reap()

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
        for child in reversed(self._children):  # the second first: it ends with the first
            child.end()


# ------------------------------------------------------------------------------- the child

class _Collect(logging.Handler):
    """Keeps the log records of one command, to be sent with its answer."""

    def __init__(self):
        super().__init__()
        self.records: list[list] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append([record.levelno, record.getMessage()])


def serve(commands, answers, level: int = logging.WARNING,
          second: tuple[int, int] | None = None) -> None:
    """The child's loop: commands (binary lines) in, answers out, until the input ends.
    second: the file descriptors of another child's commands and answers, forked here once
    the imports are done (it then serves those)."""
    collect = _Collect()
    root = logging.getLogger()
    root.handlers[:] = [collect]
    root.setLevel(level)
    quiet_libraries(level)
    from kinect_slam.report import ReportDrawing, plot_run_trajectory, warm_up
    warm_up()
    if second is not None:
        commands, answers = _fork(commands, answers, *second)
    answers.write(json.dumps({'ready': os.getpid()}).encode('ascii') + b'\n')
    answers.flush()
    drawing = None
    for line in commands:
        collect.records = []
        answer: dict = {'ok': True, 'written': []}
        try:
            command = json.loads(line)
            if 'begin' in command:  # the folder, read once
                if 'level' in command:  # the run's (started early, the child had the default)
                    root.setLevel(int(command['level']))
                    quiet_libraries(int(command['level']))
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


def _fork(commands, answers, their_commands: int, their_answers: int):
    """The second child, forked from this one (single-threaded, imports done): it serves
    their_commands and their_answers, this one its own; each closes the other's ends, so that
    either one's end shows as the end of its pipes."""
    first = os.getpid()
    try:
        child = os.fork()
    except OSError:  # its pipes end: the parent draws its share
        child = -1
    if child:  # the first
        os.close(their_commands)
        os.close(their_answers)
        signal.signal(signal.SIGCHLD, signal.SIG_IGN)  # it is reaped when it ends
        return commands, answers
    answers.close()
    null = os.open(os.devnull, os.O_RDONLY)  # the first's commands are not for this one
    os.dup2(null, 0)
    os.close(null)
    _end_with_parent(first)  # PR_SET_PDEATHSIG is not inherited
    return os.fdopen(their_commands, 'rb'), os.fdopen(their_answers, 'wb')


def _terminated(number: int, frame) -> None:
    """SIGTERM (the run ends the child): the file being written is removed, then the process
    ends at once. Not by raising SystemExit to unwind: landing in a weakref callback or a
    __del__ (matplotlib's transforms have them), the exception was printed as 'Exception
    ignored ... Traceback' onto the run's stderr, and the child drew on."""
    remove_partial_files()
    os._exit(1)


def main(argv: list[str]) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _terminated)
    level = int(argv[0]) if argv else logging.WARNING
    if len(argv) > 1:
        _end_with_parent(int(argv[1]))
    second = tuple(map(int, argv[2].split(','))) if len(argv) > 2 and argv[2] else None
    answers = os.fdopen(os.dup(1), 'wb')
    os.dup2(2, 1)  # what a library prints goes to stderr, not into the answers
    try:
        serve(sys.stdin.buffer, answers, level, second)
    except (BrokenPipeError, KeyboardInterrupt):  # the parent is gone
        pass
    # every answer is flushed and every file written atomically: nothing is left to tear down
    # (the interpreter's own teardown of matplotlib and scipy would keep the run waiting 0.2 s)
    os._exit(0)


if __name__ == '__main__':
    main(sys.argv[1:])

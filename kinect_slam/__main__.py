"""`python -m kinect_slam` and the `kinect-slam` console script: the signal handlers first
(kinect_slam/interrupts.py), for `run` and `demo` the report processes (they import matplotlib
on the other core meanwhile), then the command line, whose imports take a while."""
import atexit
import ctypes
import os
import sys
import threading

from kinect_slam import interrupts


def main() -> int:
    interrupts.install()
    command = next((word for word in sys.argv[1:] if not word.startswith('-')), None)
    if command in ('run', 'demo') and not {'-h', '--help'} & set(sys.argv):
        from kinect_slam import report_process  # its processes import beside ours
        report_process.start_early()
    from kinect_slam.cli import main as cli_main
    return cli_main()


def program() -> None:
    """The program: main(), then the process ends (leave)."""
    leave(main())


def leave(code: int) -> None:
    """End the process with `code` without the interpreter's teardown: by then every result is
    written and closed, and freeing what a run holds (GTSAM's graphs, OpenCV, the modules one
    by one) kept the shell waiting 0.19-0.36 s after a teddy run (2026-12-25). What of that
    exit matters is done here: the atexit functions (logging's flush, temporary folders, a
    viewer's recording, dask's clean-up), stdout / stderr flushed, and the C library's
    buffers. The interpreter's own exit is taken instead while a thread of the command is still
    running (not one of the daemons: it is waited for), under a profiler or a debugger
    (cProfile, pyinstrument, pdb: they report after the program returns) and for a code that
    is not a number."""
    others = [thread for thread in threading.enumerate()
              if thread is not threading.main_thread() and not thread.daemon]
    if others or sys.getprofile() or sys.gettrace() or not isinstance(code, int):
        sys.exit(code)
    try:
        atexit._run_exitfuncs()
    finally:
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (OSError, ValueError):  # a closed pipe or terminal: nothing more to say
                pass
        try:  # what native code printed (printf, std::cout) into a pipe's buffer
            ctypes.CDLL(None).fflush(None)
        except (OSError, AttributeError):  # no C library to ask (not POSIX)
            pass
        os._exit(code)


if __name__ == '__main__':
    program()

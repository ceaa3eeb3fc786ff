"""Calling native libraries (OpenCV, libpng, OctoMap, open3d) safely.

Paths: their Python bindings encode a path as UTF-8 and fail (or crash) on one that is not
valid UTF-8, although the OS accepts it. `native_path` gives them an alias they can take.

Helpers: the project's own C++ libraries (the octree's and GICP's), built by setup.py as
optional extensions and loaded with ctypes: `load_helper` finds, loads and checks one,
`loaded_once` makes its module's `helper()` (None, said once, when it cannot be used).

Noise: they print warnings and errors straight to file descriptor 2 (`[ WARN:0@1.2] global
loadsave.cpp ...`, `libpng error: ...`, OctoMap's `ERROR: ...`, `RPly: ...`), around the one
line the command prints. `captured_stderr` collects what they print during a call; the caller
turns it into its message or a debug log, and anything else written meanwhile (another
thread's log lines) is passed on to the real stderr afterwards.
"""
from __future__ import annotations

import contextlib
import ctypes
import importlib.machinery
import logging
import os
import re
import shutil
import sys
import tempfile
import threading
from pathlib import Path
from typing import Callable, Iterator, TypeVar

# Lines native libraries print on their own; other captured lines are passed on.
NOISE = re.compile(r'^\s*(\[ ?(WARN|ERROR|INFO|DEBUG)|\[Open3D|libpng|ERROR:|WARNING:|Warning:|'
                   r'RPly:|Read PLY failed|OpenCV\(|terminate called)')

_capture_lock = threading.RLock()
_capture_state = threading.local()
_capture_file = None  # one reusable scratch file, so a capture costs a few system calls


def encodable(path: str | os.PathLike) -> bool:
    """Whether native bindings can take `path` as it is (its text is valid UTF-8)."""
    try:
        os.fspath(path).encode('utf-8')
    except UnicodeEncodeError:
        return False
    return True


def display(path: str | os.PathLike) -> str:
    """`path` as printable text: bytes that are not UTF-8 are shown as \\x escapes (for
    messages, plot titles and file contents)."""
    return os.fsencode(path).decode('utf-8', 'backslashreplace')


@contextlib.contextmanager
def native_path(path: str | os.PathLike) -> Iterator[str]:
    """A str naming the same file (or folder) that native libraries can open: `path` itself
    when its text is valid UTF-8, else a symbolic link to it with an ASCII name (and the same
    suffix, by which libraries pick the format) in a private temporary folder, removed after.
    The file need not exist yet (a writer creates it through the link's folder)."""
    text = os.fspath(path)
    if encodable(text):
        yield text
        return
    target = Path(os.path.abspath(text))
    suffix = target.suffix if encodable(target.suffix) else ''
    alias_dir = tempfile.mkdtemp(prefix='kinect_slam-path-')
    try:
        folder = os.path.join(alias_dir, 'folder')
        os.symlink(os.fsencode(target.parent), folder)
        if encodable(target.name):
            yield os.path.join(folder, target.name)
        else:  # a file name that is not UTF-8 either: link the file itself
            link = os.path.join(alias_dir, 'file' + suffix)
            os.symlink(os.fsencode(target), link)
            yield link
    finally:
        shutil.rmtree(alias_dir, ignore_errors=True)


@contextlib.contextmanager
def captured_stderr() -> Iterator[list[str]]:
    """Run the block with file descriptor 2 redirected; yields a list that receives, after the
    block, the lines native code printed (NOISE). Other lines written meanwhile are written to
    the real stderr then. Captures serialize on a lock (fd 2 is the whole process's); a capture
    nested in one on the same thread shares the outer one's list."""
    with _capture_lock:
        if getattr(_capture_state, 'lines', None) is not None:  # nested: the outer one captures
            yield _capture_state.lines
            return
        lines: list[str] = []
        try:
            scratch = _scratch_file()
            _flush_stderr()
            saved = os.dup(2)
        except OSError:  # no stderr to redirect (a daemon), or no temporary folder: run as is
            yield lines
            return
        _capture_state.lines = lines
        try:
            os.dup2(scratch.fileno(), 2)
            try:
                yield lines
            finally:
                _flush_stderr()
                os.dup2(saved, 2)
        finally:
            os.close(saved)
            _capture_state.lines = None
            scratch.seek(0)
            text = scratch.read().decode('utf-8', 'backslashreplace')
            scratch.seek(0)
            scratch.truncate()
            passed_on = []
            for line in text.splitlines():
                (lines if NOISE.match(line) else passed_on).append(line.strip())
            if passed_on:
                sys.stderr.write(''.join(line + '\n' for line in passed_on))
                _flush_stderr()


def _scratch_file():
    global _capture_file
    if _capture_file is None or _capture_file.closed:
        _capture_file = tempfile.TemporaryFile(prefix='kinect_slam-stderr-')
    return _capture_file


def _flush_stderr() -> None:
    try:
        if sys.stderr is not None:
            sys.stderr.flush()
    except (OSError, ValueError):  # a closed terminal (SIGHUP) or a closed stream
        pass


def noise_text(lines: list[str]) -> str:
    """The captured lines as one parenthesised clause for a message ('' when there are none),
    the library's prefixes kept so the reader knows who spoke."""
    text = '; '.join(dict.fromkeys(line for line in lines if line))
    return f' ({text[:300]})' if text else ''


# ------------------------------------------------------------------------ native helpers

class HelperUnavailable(Exception):
    """Why a native helper cannot be used (its message says so to the user)."""


def helper_path(folder: Path, name: str) -> Path | None:
    """The built helper `name` (an extension's file name) in `folder`, or None."""
    for suffix in importlib.machinery.EXTENSION_SUFFIXES:
        if (folder / (name + suffix)).is_file():
            return folder / (name + suffix)
    return None


def load_helper(folder: Path, name: str, abi_function: str, abi: int,
                supported: tuple[str, str] | None = None) -> ctypes.CDLL:
    """The helper library, when it is built and its `abi_function()` returns `abi` (built from
    the source this code expects); HelperUnavailable saying why otherwise. supported: (the name
    of a function of the library that returns 1 when it can work here, the reason it cannot).
    Its calls release the GIL (ctypes.CDLL)."""
    path = helper_path(folder, name)
    if path is None:
        raise HelperUnavailable(f'{name} is not built (setup.py builds it with a C++ compiler)')
    try:
        library = ctypes.CDLL(str(path))
        function = getattr(library, abi_function)
    except (OSError, AttributeError) as failure:
        raise HelperUnavailable(f'{path.name}: {failure}') from None
    function.restype = ctypes.c_int
    found = function()
    if found != abi:
        raise HelperUnavailable(f'{path.name} was built from another version of its source '
                                f'(interface {found}, expected {abi}); rebuild it: '
                                f'./run.sh setup')
    if supported is not None:
        works = getattr(library, supported[0])
        works.restype = ctypes.c_int
        if not works():
            raise HelperUnavailable(supported[1])
    return library


T = TypeVar('T')


def loaded_once(load: Callable[[], T], warning: str) -> Callable[[], T | None]:
    """A function that calls load() once (thread-safe) and returns its result ever after, or
    None when it raised HelperUnavailable, whose reason is then logged once with `warning`
    ('... (%s) ...')."""
    lock, loaded = threading.Lock(), []

    def helper() -> T | None:
        with lock:
            if not loaded:
                try:
                    loaded.append(load())
                except HelperUnavailable as why:
                    logging.getLogger(load.__module__).warning(warning, why)
                    loaded.append(None)
            return loaded[0]
    helper.__doc__ = f'The helper, loaded and checked on first call (see {load.__module__}).'
    return helper

"""Result files written atomically, and output folders checked before a run starts.

Every result file is written under a temporary name beside its final one and renamed over it
(os.replace) only when complete, so a reader, a crash or a signal never leaves half a file: the
file is the new one whole or the previous one. Temporary names start with `.` and carry the
final suffix (libraries choose the format by it); they never outlive the write.
"""
from __future__ import annotations

import contextlib
import os
import stat
import uuid
from pathlib import Path
from typing import Iterable, Iterator

from kinect_slam.errors import DataError
from kinect_slam.native import display, native_path


def require_regular_file(path: str | os.PathLike, error: type[DataError] = DataError) -> None:
    """`error` naming `path` when it exists and is not a regular file: reading a FIFO or a
    device blocks (or never ends), and neither Ctrl-C nor SIGTERM would end that read. A
    missing path is left to the read that follows, which says so."""
    try:
        mode = os.stat(path).st_mode
    except OSError:
        return
    if not stat.S_ISREG(mode):
        raise error(f'{display(path)}: not a regular file')


def temporary_name(path: Path) -> Path:
    """A hidden, unique name beside `path` with its suffix."""
    return path.with_name(f'.{uuid.uuid4().hex[:12]}.partial{path.suffix}')


def probe_write(path: Path) -> None:
    """Write and remove an empty temporary beside `path` (OSError when the folder takes no
    new file: read-only, permissions, a full table of names)."""
    probe = temporary_name(path)
    probe.write_bytes(b'')
    probe.unlink()


_writing: set[str] = set()  # the temporaries of this process's atomic_output blocks


def remove_partial_files() -> None:
    """Remove the temporaries of the writes in progress: for a process about to end at once
    (os._exit, which unwinds nothing)."""
    for name in list(_writing):
        with contextlib.suppress(OSError):
            os.unlink(name)


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike, native: bool = False) -> Iterator[str]:
    """Yield a temporary path to write `path`'s new content to; when the block ends normally
    it replaces `path`, when it raises (or is interrupted) it is removed and `path` keeps its
    previous content. native: the yielded path is one native libraries can take (see
    native_path), for writers such as OpenCV, open3d and OctoMap."""
    final = Path(path)
    temporary = temporary_name(final)
    _writing.add(str(temporary))
    yielded = str(temporary)
    try:
        try:
            if native:
                with native_path(temporary) as yielded:
                    yield yielded
            else:
                yield yielded
        except OSError as error:  # the temporary cannot be made: name the file, not it
            if error.filename is None or os.fsdecode(error.filename) not in (
                    os.fsdecode(yielded), str(temporary)):
                raise
            raise OSError(error.errno, error.strerror, os.fspath(final)) from None
        try:
            os.replace(temporary, final)
        except OSError as error:  # e.g. a folder where the file goes: name the file, not the
            raise OSError(error.errno, error.strerror, os.fspath(final)) from None  # temporary
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(temporary)
        _writing.discard(str(temporary))


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> Path:
    """Write `data` as the whole content of `path` (atomically); returns the path."""
    with atomic_output(path) as temporary, open(temporary, 'wb') as handle:
        handle.write(data)
    return Path(path)


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    """Write `text` as UTF-8 (atomically). Characters that stand for bytes of a file name that
    is not UTF-8 are written as \\x escapes, so the file stays valid UTF-8."""
    return write_bytes_atomic(path, text.encode('utf-8', 'backslashreplace'))


def check_output_file(path: str | os.PathLike, flag: str) -> Path:
    """Make sure `path` can be written (its folder exists and takes a new file; it is not a
    folder) before the work whose result it holds: DataError in one line naming it after
    `flag` otherwise. Nothing is left behind."""
    target = Path(path)
    name = f'{flag} {display(target)}'
    if target.is_dir():
        raise DataError(f'{name}: is a folder')
    folder = target.parent
    if not folder.is_dir():
        raise DataError(f'{name}: no folder {display(folder)}')
    try:
        probe_write(target)
    except OSError as error:
        raise DataError(f'{name}: cannot be written ({error.strerror or error})') from None
    return target


def prepare_output_folder(folder: str | os.PathLike, files: Iterable[str] = (),
                          folders: Iterable[str] = (), flag: str = '--out') -> Path:
    """Create `folder` if needed and make sure results can be written into it, before any work
    is done: DataError in one line when it is a file, cannot be created or written (read-only
    mount, permissions), or holds a folder where one of `files` goes or a non-folder where one
    of `folders` goes."""
    out = Path(folder)
    name = f'{flag} {display(out)}' if flag else display(out)
    if out.exists() and not out.is_dir():
        raise DataError(f'{name}: exists and is not a folder')
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe_write(out / 'probe')
    except OSError as error:
        raise DataError(f'{name}: cannot write results there '
                        f'({error.strerror or error})') from None
    for entry in files:
        if (out / entry).is_dir():
            raise DataError(f'{name}: holds a folder {entry!r} where the result file '
                            f'{entry} goes')
    for entry in folders:
        target = out / entry
        if target.exists() and not target.is_dir():
            raise DataError(f'{name}: holds a file {entry!r} where the folder {entry}/ '
                            f'goes')
        if target.is_dir() and not os.access(target, os.W_OK):
            raise DataError(f'{name}: the folder {entry}/ is not writable')
    return out

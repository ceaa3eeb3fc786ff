"""Signals for the `kinect-slam` command: SIGINT (Ctrl-C), SIGTERM and SIGHUP end it the same way.

The console script (kinect_slam/__main__.py) installs the handlers before anything heavy is
imported.
Until a command starts work worth keeping, a signal ends the process at once with one line and
exit code 128 + the signal number (130 SIGINT, 143 SIGTERM, 129 SIGHUP); nothing has been
written then. Inside `saving_on_signal()` (a run), the first signal asks the work to stop: the
pipeline ends after the frame at hand and writes its results (stop_requested()); a second
signal, while they are written, makes the writer stop after the file at hand
(abandon_requested()): every file written is whole, the others keep their previous content, and
the folder is marked INCOMPLETE. Handlers only record the signal, so no library call is ever
cut in the middle. Inside `raising_on_signal()` (a batch, which cancels its tasks and writes
its tables on Ctrl-C) the first signal raises KeyboardInterrupt instead.

Library users who never call install() keep Python's default: Ctrl-C raises
KeyboardInterrupt, which pipeline.run also answers by writing what it has.
"""
from __future__ import annotations

import contextlib
import os
import signal
from typing import Iterator

SIGNALS = tuple(getattr(signal, name) for name in ('SIGINT', 'SIGTERM', 'SIGHUP')
                if hasattr(signal, name))

_received: list[int] = []
_saving = False
_raising = False


def install() -> None:
    """Handle SIGINT, SIGTERM and SIGHUP (main thread only, as Python requires)."""
    for number in SIGNALS:
        signal.signal(number, _on_signal)


def _on_signal(number: int, frame) -> None:
    if _raising:  # a command that answers Ctrl-C itself (batch: cancel, tables, clean-up)
        _received.append(number)
        if len(_received) == 1:
            raise KeyboardInterrupt
        return
    if not _saving:  # start-up or a command that keeps nothing: leave now, quietly
        with contextlib.suppress(OSError):  # a closed terminal (SIGHUP)
            os.write(2, f'kinect-slam: interrupted ({signal.Signals(number).name})\n'.encode())
        os._exit(exit_code(number))
    _received.append(number)


def exit_code(number: int) -> int:
    """The shell's code for a process ended by signal `number`."""
    return 128 + number


@contextlib.contextmanager
def saving_on_signal() -> Iterator[None]:
    """Within the block a signal is recorded instead of ending the process (see the module)."""
    global _saving
    _received.clear()
    _saving = True
    try:
        yield
    finally:
        _saving = False


@contextlib.contextmanager
def raising_on_signal() -> Iterator[None]:
    """Within the block the first SIGINT, SIGTERM or SIGHUP raises KeyboardInterrupt (as
    Python's own SIGINT handler does), later ones are recorded only; received() tells which."""
    global _raising
    _received.clear()
    _raising = True
    try:
        yield
    finally:
        _raising = False


def stop_requested() -> bool:
    """A signal arrived inside saving_on_signal(): stop working and write the results."""
    return bool(_received)


def abandon_requested() -> bool:
    """A second signal arrived: stop writing after the file at hand."""
    return len(_received) >= 2


def received() -> int | None:
    """The first signal received inside saving_on_signal() or raising_on_signal(), or None."""
    return _received[0] if _received else None

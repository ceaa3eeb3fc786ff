"""Work handed to a thread of its own, its outcome as a concurrent.futures.Future."""
from __future__ import annotations

import threading
from concurrent.futures import Future
from typing import Callable


def on_thread(call: Callable[[], object], name: str) -> Future:
    """call() on a new daemon thread named `name`; the Future gets its result, or the
    exception it raised (result() raises it again). For work that spends its time where the GIL
    is released (native helpers, numpy, zlib, file writes), beside the caller's."""
    future: Future = Future()

    def work() -> None:
        try:
            outcome = call()
        except BaseException as failure:  # noqa: BLE001 - handed to whoever waits for it
            future.set_exception(failure)
        else:
            future.set_result(outcome)
    threading.Thread(target=work, name=name, daemon=True).start()
    return future

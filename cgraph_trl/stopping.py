"""The stop signals (SIGINT and SIGTERM: Ctrl-C, ``kill``, a time limit, a scheduler's preemption) routed to one
handler while a block runs, for the trainer (stop at a batch boundary) and the runner (stop every run it started)."""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Callable, Iterator
from typing import Any

__all__ = ["STOP_SIGNALS", "on_stop_signals"]

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


@contextlib.contextmanager
def on_stop_signals(handler: Callable[[int, Any], None]) -> Iterator[None]:
    """While the block runs, SIGINT and SIGTERM call ``handler(signum, frame)``, also where SIGINT was ignored (a
    process started with ``nohup ... &`` still stops on ``kill -INT``); the previous handlers come back after it.
    Outside the main thread nothing is installed (Python delivers signals to the main thread only)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {signum: signal.signal(signum, handler) for signum in STOP_SIGNALS}
    try:
        yield
    finally:
        for signum, old in previous.items():
            signal.signal(signum, old)

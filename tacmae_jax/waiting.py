"""Waiting on worker threads and processes without deafening the main thread to signals.

CPython runs a Python signal handler only in the main thread, and only when that thread
runs Python code, and the kernel hands a SIGTERM or SIGINT sent to the process to any one of
its threads that does not block it (the C-level handler then runs on that thread and only
flags the signal for the main thread). A main thread blocked in a plain
`future.result()` is then not woken: the handler, and with it a preemption's save or a
Ctrl-C, waits until the future is done, which may be a whole training run later. The waits
here wake every `POLL_S` seconds, so a signal is handled within that time wherever it lands.
"""

from __future__ import annotations

import concurrent.futures
from collections.abc import Iterable
from concurrent.futures import Future
from typing import Any

POLL_S = 0.05


def wait(futures: Iterable[Future]) -> None:
    """Return once every future is done (finished, failed or cancelled)."""
    pending = set(futures)
    while pending:
        _, pending = concurrent.futures.wait(pending, timeout=POLL_S)


def result(future: Future) -> Any:
    """`future.result()`, waited for as `wait` does."""
    wait([future])
    return future.result()

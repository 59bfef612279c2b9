"""SIGINT and SIGTERM for every process (serve, learn, run, actor): one way to turn them into
a stop event, and one way to wait on it.

Python runs a signal handler in the main thread only, and only when that thread executes
bytecode. The kernel may hand a process-directed signal to any thread that does not block it
(grpcio's, torch's); that thread only flags it, and a main thread asleep in an untimed
`Event.wait()` never looks. `tadpole serve` hung after SIGTERM that way in about 1 run in 12
on a loaded box. So `wait_stopped` wakes every `POLL_S`, and every entry point waits with it.
"""

from __future__ import annotations

import signal
import threading
import time
from collections.abc import Callable

POLL_S = 0.25
"""The longest a waiting main thread sleeps before it looks for a flagged signal."""

SIGNALS = (signal.SIGINT, signal.SIGTERM)


def stop_on_signals(
    stop: threading.Event,
    *,
    on_signal: Callable[[signal.Signals], None] | None = None,
    second_quits: bool = False,
) -> Callable[[], None]:
    """SIGINT and SIGTERM set `stop` (after `on_signal(sig)`, if given); with `second_quits` a
    second one ends the process at once. Returns a function that puts the previous handlers
    back. Off the main thread (a process embedded in a test, say) it installs nothing."""
    if threading.current_thread() is not threading.main_thread():
        return lambda: None

    def handler(signum: int, _frame: object) -> None:
        if on_signal is not None:
            on_signal(signal.Signals(signum))
        stop.set()
        if second_quits:
            for sig in SIGNALS:
                signal.signal(sig, signal.SIG_DFL)

    previous = {sig: signal.signal(sig, handler) for sig in SIGNALS}

    def restore() -> None:
        for sig, old in previous.items():
            signal.signal(sig, old)

    return restore


def wait_stopped(stop: threading.Event, timeout: float | None = None) -> bool:
    """`stop.wait(timeout)` that wakes every POLL_S, so a signal another thread caught still
    runs its handler in the main thread. True once `stop` is set, False on timeout."""
    deadline = None if timeout is None else time.monotonic() + timeout
    while True:
        left = POLL_S if deadline is None else min(POLL_S, deadline - time.monotonic())
        if left <= 0:
            return stop.is_set()
        if stop.wait(left):
            return True

"""The garbage collector in long-running servers: what start-up made is frozen out of it.

Once `tadpole serve` has loaded its models, or `tadpole learn` its agent and replay, the
objects made so far (imports, the model, the app) live as long as the process, yet each full
collection walked them all: with the reward server at its defaults, a 200-250 ms pause of
every thread (the HTTP event loop's, gRPC's handlers) about every 1.5 s under load, and so
the p99 of every call and every 429. After `freeze_startup_objects` only objects made since
are walked (a few ms). Nothing is collected first: that would be one such pause, and what
garbage start-up left is small and made once.
"""

from __future__ import annotations

import gc
import threading

_lock = threading.Lock()
_frozen = False


def freeze_startup_objects() -> bool:
    """`gc.freeze()`, once per process; True the first time."""
    global _frozen
    with _lock:
        if _frozen:
            return False
        _frozen = True
    gc.freeze()
    return True

"""Helpers shared by the benchmarks: a `tadpole serve` subprocess and a closed-loop load."""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path


@contextmanager
def served(
    *args: str, ready_timeout: float = 120.0, env: dict[str, str] | None = None
) -> Iterator[str]:
    """Run `tadpole serve --port 0 ARGS` in a subprocess; yield its address once SERVING.

    `env` adds to the environment (e.g. OMP_NUM_THREADS=1, so the mock scorer's torch
    threads do not spin against the clients on a small CPU)."""
    from tadpole.client import RewardClient

    with tempfile.TemporaryDirectory() as tmp:
        port_file = Path(tmp) / "port"
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "tadpole",
                "serve",
                "--port",
                "0",
                "--port-file",
                str(port_file),
                *args,
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
            env={**os.environ, **(env or {})},
        )
        try:
            until = time.monotonic() + ready_timeout
            while not port_file.exists():
                if proc.poll() is not None or time.monotonic() > until:
                    raise RuntimeError(
                        f"tadpole serve failed: {proc.stderr.read() if proc.stderr else ''}"
                    )
                time.sleep(0.05)
            address = f"127.0.0.1:{int(port_file.read_text())}"
            with RewardClient(address) as client:
                client.wait_ready(ready_timeout)
            yield address
        finally:
            proc.terminate()
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()


def closed_loop(workers: int, seconds: float, call: Callable[[int], int]) -> float:
    """`workers` threads call `call(worker)` back to back for `seconds`; return units/s."""
    done = [0] * workers
    stop = time.monotonic() + seconds

    def loop(i: int) -> None:
        while time.monotonic() < stop:
            done[i] += call(i)

    threads = [threading.Thread(target=loop, args=(i,)) for i in range(workers)]
    started = time.monotonic()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return sum(done) / (time.monotonic() - started)

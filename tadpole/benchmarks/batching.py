"""Batching gain: C concurrent clients sending single frames to a mock server with a simulated
per-batch latency (a GPU forward pass stand-in), with dynamic batching against --max-batch 1.

    tadpole bench batching [--clients 16] [--latency-ms 20] [--seconds 5] [--size 64]
        [--max-delay-ms 5] [--settle-ms MS]
"""

from __future__ import annotations

import argparse

import numpy as np

from tadpole.benchmarks.common import closed_loop, served


def measure(
    max_batch: int,
    clients: int,
    latency_ms: float,
    seconds: float,
    size: int,
    delay_ms: float,
    single_thread: bool = True,
    settle_ms: float | None = None,
) -> float:
    """Frames/s for `clients` closed-loop clients against one server."""
    from tadpole.client import RewardClient

    frame = np.random.default_rng(0).integers(0, 256, (size, size, 3), dtype=np.uint8)
    args = [
        "--scorer",
        "mock",
        "--mock-latency-ms",
        str(latency_ms),
        "--max-batch",
        str(max_batch),
        "--max-delay-ms",
        str(delay_ms),
        *(["--settle-ms", str(settle_ms)] if settle_ms is not None else []),
    ]
    # One torch thread in the server: the mock's tiny tensors gain nothing from more, and
    # spinning intra-op threads steal the 2 cores from the clients' gRPC calls.
    with served(*args, env={"OMP_NUM_THREADS": "1"} if single_thread else None) as address:
        pool = [RewardClient(address) for _ in range(clients)]
        try:
            for c in pool:  # connect and warm every channel
                c.score(frame, "a person standing", [0])
            return closed_loop(
                clients, seconds, lambda i: len(pool[i].score(frame, "a person standing").rewards)
            )
        finally:
            for c in pool:
                c.close()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="tadpole bench batching",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--clients",
        type=int,
        default=16,
        help="concurrent clients, one frame per call (default: %(default)s)",
    )
    p.add_argument(
        "--latency-ms",
        type=float,
        default=20.0,
        help="mock model time per batch (default: %(default)s)",
    )
    p.add_argument(
        "--seconds",
        type=float,
        default=5.0,
        help="length of each measurement (default: %(default)s)",
    )
    p.add_argument("--size", type=int, default=64, help="frame side in pixels")
    p.add_argument(
        "--max-batch",
        type=int,
        default=32,
        help="the batched server's --max-batch (vs 1) (default: %(default)s)",
    )
    p.add_argument(
        "--max-delay-ms",
        type=float,
        default=5.0,
        help="the server's --max-delay-ms (default: %(default)s)",
    )
    p.add_argument(
        "--settle-ms",
        type=float,
        default=None,
        help="the server's --settle-ms (unset: its default, 3 ms)",
    )
    p.add_argument(
        "--server-threads",
        choices=["one", "default"],
        default="one",
        help="torch threads in the server: one (OMP_NUM_THREADS=1) or torch's default",
    )
    a = p.parse_args(argv)
    one = a.server_threads == "one"
    rest = (a.seconds, a.size, a.max_delay_ms, one, a.settle_ms)
    unbatched = measure(1, a.clients, a.latency_ms, *rest)
    batched = measure(a.max_batch, a.clients, a.latency_ms, *rest)
    settle = "default" if a.settle_ms is None else f"{a.settle_ms:g} ms"
    print(
        f"batching: {a.clients} clients, single {a.size}x{a.size} frames, mock scorer "
        f"{a.latency_ms:g} ms/batch, max delay {a.max_delay_ms:g} ms, settle {settle}, "
        f"server torch threads: {a.server_threads}"
    )
    print(f"  --max-batch 1:  {unbatched:8.1f} frames/s")
    print(f"  --max-batch {a.max_batch}: {batched:8.1f} frames/s")
    print(f"  batching gain:  {batched / unbatched:8.1f}x (target >= 10x)")
    ceiling = measure(a.max_batch, a.clients, 0.0, *rest)
    print(f"  call ceiling (same load, 0 ms model): {ceiling:8.1f} frames/s; the gain can't pass")
    print(f"  ceiling / unbatched = {ceiling / unbatched:.1f}x on this machine")
    return 0

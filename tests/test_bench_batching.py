"""`tadpole bench batching` run small against real `tadpole serve` subprocesses: it prints the
gain, grpcio's own floor (a bare echo server, measured beside it), the bare server through the
batcher, and the batch histogram."""

from __future__ import annotations

import re

import pytest

from tadpole.benchmarks import batching


@pytest.mark.slow
def test_the_batching_bench_runs_small_and_reports_the_grpcio_floor(capsys):
    argv = ["--clients", "2", "--seconds", "0.5", "--rounds", "1", "--lone-calls", "5"]
    assert batching.main([*argv, "--latency-ms", "2"]) == 0
    out = capsys.readouterr().out
    assert re.search(r"batching gain: +\d+\.\d", out), out
    floor = re.search(r"bare echo server \(no tadpole code\): +(\d+\.\d)", out)
    assert floor and float(floor[1]) > 0, out
    bound = re.search(r"allow at most +(\d+\.\d) .* a gain of +(\d+\.\d)", out)
    assert bound and float(bound[1]) > 0, out
    batcher = re.search(r"through the batcher \(2 ms sleep, no other .*\): +(\d+\.\d)", out)
    assert batcher and float(batcher[1]) > 0, out
    assert "frames per model call" in out and "lone client, --max-batch 32" in out


def test_the_floor_is_the_models_time_plus_every_clients_call():
    """16 clients, a 20 ms batch, 2000 echo calls/s: a cycle of 28 ms, 571 frames/s."""
    assert batching.floor_fps(16, 20.0, 2000.0) == pytest.approx(16 / 0.028)

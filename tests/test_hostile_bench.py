"""`tadpole bench hostile`'s HTTP probes (issue #22: 1, 5, 7b, 7c), run small against a real
`tadpole serve` subprocess at its defaults: every probe runs and prints its figure, and the
outcomes that do not depend on the machine's speed hold."""

from __future__ import annotations

import re

from tadpole.benchmarks import hostile


def test_the_http_probes_run_small_and_report(capsys):
    argv = ["--phases", ",".join(hostile.HTTP_PHASES), "--trickle-s", "3", "--clients", "80"]
    argv += ["--overload-s", "2", "--lorises", "40", "--loris-s", "3", "--model-ms", "200"]
    assert hostile.main(argv) == 0
    out = capsys.readouterr().out
    trickle = re.search(r"served gRPC (\d+)% of (\d+), HTTP (\d+)% of (\d+)", out)
    assert trickle, out
    assert int(trickle[2]) > 0 and int(trickle[4]) > 0
    assert (trickle[1], trickle[3]) == ("100", "100")  # trickled bytes hold no budget
    overload = re.search(r"first 429 at (\d+) ms", out)  # 80 clients > the 64 slots
    assert overload, out
    assert re.search(r"slowloris: 40 reconnecting sockets .* good requests served \d+%", out)
    assert "a 100 KB request header: 431" in out
    assert "GET /metrics the moment gRPC health says SERVING: 200" in out

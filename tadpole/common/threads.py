"""CPU thread budgets: how many threads each process's math libraries may use.

Several processes on one machine (reward servers, a learner, actors) each run torch, OpenMP
and BLAS, whose pools default to one thread per core. Side by side, those pools spin against
each other: on a 2-core box the reward server's CPU cost per frame tripled while the learner
trained (issue 18). A budget gives every role a thread count chosen from the cores this
process may use (`os.sched_getaffinity`) and the processes that share them.

`tadpole run` computes one (`budget_for`, or `--threads server=1,learner=1,actor=1`) and
passes it to each child through the environment (`env_for`): `OMP_NUM_THREADS`,
`MKL_NUM_THREADS` and `OPENBLAS_NUM_THREADS` (which torch's intra-op pool also follows). An
entry point that imports torch calls `configure_torch()` once, which sets torch's intra-op and
inter-op threads from those variables, or, run alone, from the cores available.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Literal

Role = Literal["server", "learner", "actor"]
ROLES: tuple[Role, ...] = ("server", "learner", "actor")
THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")
"""The variables a budget sets (read by OpenMP, MKL, OpenBLAS and torch's intra-op pool)."""


def available_cores() -> int:
    """The cores this process may run on (its CPU affinity), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # not Linux
        return max(1, os.cpu_count() or 1)


@dataclass(frozen=True)
class ThreadBudget:
    """Threads per process of each role."""

    server: int
    learner: int
    actor: int
    cores: int  # the cores the budget was made for
    source: str  # how it was chosen, for the banner: "auto (...)" or "--threads ..."

    def of(self, role: Role) -> int:
        return int(getattr(self, role))

    def describe(self) -> str:
        return (
            f"server {self.server}, learner {self.learner}, actor {self.actor} thread(s) "
            f"per process on {self.cores} core(s); {self.source}"
        )


def budget_for(servers: int, actors: int, cores: int | None = None) -> ThreadBudget:
    """The default budget: an actor needs one thread (it steps MuJoCo and waits on the
    network); the cores left are split between the learner and the reward servers, at least
    one thread each. No process gets more threads than there are cores to run them."""
    if servers < 0 or actors < 0:
        raise ValueError("servers and actors must be >= 0")
    cores = available_cores() if cores is None else cores
    left = max(cores - actors, servers + 1)
    learner = max(1, left // (servers + 1))
    server = max(1, (left - learner) // max(servers, 1))
    return ThreadBudget(
        server=min(server, cores),
        learner=min(learner, cores),
        actor=1,
        cores=cores,
        source=f"auto: {servers} server(s), 1 learner and {actors} actor(s) share the cores",
    )


def parse_budget(spec: str, default: ThreadBudget) -> ThreadBudget:
    """`"server=1,learner=1,actor=1"` (any subset) over `default`; ValueError saying why not."""
    values: dict[str, int] = {}
    for item in spec.split(","):
        role, sep, raw = item.strip().partition("=")
        if not sep or role not in ROLES:
            raise ValueError(
                f"bad --threads item {item.strip()!r}: expected ROLE=N, ROLE one of "
                f"{', '.join(ROLES)}"
            )
        if not raw.isdigit() or int(raw) < 1:
            raise ValueError(f"bad --threads item {item.strip()!r}: N must be a whole number >= 1")
        values[role] = int(raw)
    return ThreadBudget(
        server=values.get("server", default.server),
        learner=values.get("learner", default.learner),
        actor=values.get("actor", default.actor),
        cores=default.cores,
        source=f"--threads {spec}",
    )


def env_for(threads: int) -> dict[str, str]:
    """Environment variables that hold a process's math libraries to `threads` threads."""
    if threads < 1:
        raise ValueError(f"threads must be >= 1, got {threads}")
    return {name: str(threads) for name in THREAD_VARS}


def threads_from_env() -> int | None:
    """The budget given to this process through OMP_NUM_THREADS (None: none given)."""
    raw = os.environ.get("OMP_NUM_THREADS", "").strip()
    if not raw:
        return None
    if not raw.isdigit() or int(raw) < 1:
        raise ValueError(f"OMP_NUM_THREADS must be a whole number >= 1, got {raw!r}")
    return int(raw)


def configure_torch(threads: int | None = None) -> tuple[int, int, str]:
    """Set torch's intra-op and inter-op threads once, at an entry point, before any work.

    `threads` (a flag) wins; else OMP_NUM_THREADS (a budget from `tadpole run`); else the
    cores available. Returns (intra-op, inter-op, where the number came from).
    """
    import torch

    if threads is not None and threads > 0:
        n, source = threads, "flag"
    else:
        given = threads_from_env()
        n, source = (given, "OMP_NUM_THREADS") if given else (available_cores(), "cores")
    torch.set_num_threads(n)
    try:
        torch.set_num_interop_threads(n)
    except RuntimeError:  # already set, or parallel work already ran: keep torch's
        pass
    return torch.get_num_threads(), torch.get_num_interop_threads(), source

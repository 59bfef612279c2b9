"""The Ray actors of a job on Ray: the Registry and one Process per process of the job.

A Process runs exactly the command line the local backend runs, as its child on the node Ray
placed it; the Registry is where the processes find each other (role -> host:port) and where
their starts are counted. `tadpole.job.ray_backend` starts them and watches them.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import ray

from tadpole.common import lifeline
from tadpole.job.resources import _order

REWARD, LEARNER = "<tadpole:reward>", "<tadpole:learner>"
"""Whole-argument placeholders that a Process resolves through the Registry at each start."""
HOST, PORT, PORT_FILE = "<tadpole:host>", "<tadpole:port>", "<tadpole:port-file>"
"""Placeholders for a server's node address, its port (the previous one after a restart on the
same node) and its port file."""
REGISTRY = "registry"
"""The Registry's actor name in the job's Ray namespace."""
ACTOR_ID = "<tadpole:actor-id>"
"""Placeholder for an actor's id: NAME on the first start, NAME~k after the k-th restart."""


PORT_WAIT_S = 30.0
"""How long a restarted server waits for its predecessor's port: the predecessor gets SIGTERM
through its lifeline when its worker dies and holds the port while it drains (`tadpole serve`:
its grace and stop bound, a few seconds; longer on a loaded node)."""


def wait_free(host: str, port: int, timeout_s: float) -> bool:
    """Whether (host, port) could be bound within `timeout_s`, asked every 50 ms: a restart on
    the same node reuses its predecessor's port, so its clients reconnect to the same address."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    until = time.monotonic() + timeout_s
    while True:
        with socket.socket(family, socket.SOCK_STREAM) as probe:
            probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as gRPC binds
            try:
                probe.bind((host, port))
                return True
            except OSError:
                pass
        if time.monotonic() >= until:
            return False
        time.sleep(0.05)


# --- the Ray actors ------------------------------------------------------------------------


@dataclass(frozen=True)
class Spec:
    """One process of the job: its name, command line (with placeholders) and log path."""

    name: str
    argv: list[str]
    log: str
    server: bool = False  # listens on PORT and writes PORT_FILE; registered once it does
    actor_id: str | None = None  # the base id behind ACTOR_ID
    env: dict[str, str] = field(default_factory=dict)
    finite: bool = False  # runs to its own end (the evaluation actor): its exit is no fault


@ray.remote(num_cpus=0)
class Registry:
    """Where each process of the job listens, and how often it was started.

    The driver pins it to its own node and lets Ray restart it without limit: it dies only
    with the driver's node. Its state is a file in the run folder (`state`), rewritten at each
    change and read back at each start, so a restarted Registry forgets nothing: a restarted
    process still gets a new actor id and its old port.
    """

    def __init__(self, state: str | None = None) -> None:
        self.state = Path(state) if state else None
        saved: dict[str, Any] = {}
        if self.state is not None and self.state.exists():
            saved = json.loads(self.state.read_text())
        self.addresses: dict[str, tuple[str, int]] = {
            name: (host, int(port)) for name, (host, port) in saved.get("addresses", {}).items()
        }
        self.starts: dict[str, int] = dict(saved.get("starts", {}))
        self.pids: dict[str, dict[str, Any]] = dict(saved.get("pids", {}))
        self.failures: dict[str, str] = dict(saved.get("failures", {}))

    def _save(self) -> None:
        if self.state is None:
            return
        doc = {"addresses": self.addresses, "starts": self.starts, "pids": self.pids,
               "failures": self.failures}  # fmt: skip
        tmp = self.state.with_suffix(".tmp")
        tmp.write_text(json.dumps(doc, sort_keys=True) + "\n")
        os.replace(tmp, self.state)

    def started(self, name: str) -> int:
        """Count a start of `name`; returns how many came before it."""
        n = self.starts.get(name, 0)
        self.starts[name] = n + 1
        self._save()
        return n

    def register(self, name: str, host: str, port: int) -> None:
        self.addresses[name] = (host, port)
        self._save()

    def previous(self, name: str) -> tuple[str, int] | None:
        return self.addresses.get(name)

    def lookup(self, prefix: str) -> list[str]:
        """host:port of every registered process whose name starts with `prefix`, in order."""
        names = sorted((n for n in self.addresses if n.startswith(prefix)), key=_order)
        return [f"{self.addresses[n][0]}:{self.addresses[n][1]}" for n in names]

    def report(self, name: str, where: dict[str, Any]) -> None:
        self.pids[name] = where
        self._save()

    def fail(self, name: str, why: str) -> None:
        """Why `name`'s last start failed (the driver says it once Ray gives up on it)."""
        self.failures[name] = why
        self._save()

    def failure(self, name: str) -> tuple[int, str | None]:
        """(starts so far, why the last one failed) of `name`."""
        return self.starts.get(name, 0), self.failures.get(name)

    def placement(self) -> dict[str, dict[str, Any]]:
        return dict(self.pids)


def _get(ref: Any) -> Any:
    """ray.get of one reference (its stubs type every result as a list)."""
    return ray.get(ref)


@ray.remote(num_cpus=0)
class Process:
    """One process of the job, run as this Ray actor's child on the node Ray chose.

    If the child exits unexpectedly, this actor exits too and Ray restarts it (max_restarts).
    """

    def __init__(self, spec: Spec) -> None:
        self.spec = spec
        self.registry = registry = ray.get_actor(REGISTRY)
        self.stopping = spec.finite
        self.host: str = ray.util.get_node_ip_address()
        self.start_no: int = _get(registry.started.remote(spec.name))
        self.tmp: str = tempfile.mkdtemp(prefix=f"tadpole-{spec.name}-")
        argv = [self._resolve(a) for a in spec.argv]
        log_path = Path(spec.log)
        log_path.parent.mkdir(parents=True, exist_ok=True)
        with open(log_path, "ab") as log:
            env = {**os.environ, "PYTHONUNBUFFERED": "1", "HF_HUB_OFFLINE": "1", **spec.env}
            self.proc: subprocess.Popen[bytes] = subprocess.Popen(
                lifeline.wrap(argv),  # SIGTERM when this worker dies, even by SIGKILL
                stdout=log, stderr=subprocess.STDOUT, env=env, process_group=0,
            )  # fmt: skip
        self.port: int = self._wait_port() if spec.server else 0
        if spec.server:
            ray.get(registry.register.remote(spec.name, self.host, self.port))
        ray.get(registry.report.remote(spec.name, self.where()))
        threading.Thread(target=self._watch, name="watch", daemon=True).start()

    def _resolve(self, arg: str) -> str:
        if arg == REWARD:
            return ",".join(ray.get(self.registry.lookup.remote("reward-")))
        if arg == LEARNER:
            found: list[str] = ray.get(self.registry.lookup.remote("learner"))
            return found[0] if found else "none"
        if arg == HOST:
            return self.host
        if arg == PORT:
            previous: tuple[str, int] | None = _get(self.registry.previous.remote(self.spec.name))
            if not previous or previous[0] != self.host:
                return "0"
            wait_free(self.host, previous[1], PORT_WAIT_S)  # else the child says it is taken
            return str(previous[1])
        if arg == PORT_FILE:
            return os.path.join(self.tmp, "port")
        if arg == ACTOR_ID:
            assert self.spec.actor_id is not None
            return self.spec.actor_id + (f"~{self.start_no}" if self.start_no else "")
        return arg

    def _wait_port(self) -> int:
        """The child's port once it listens. A child that exits first is a fault like a later
        exit: this actor exits, and Ray restarts it (the Registry keeps why, for the driver)."""
        path = Path(self.tmp) / "port"
        while not path.exists():
            if self.proc.poll() is not None:
                why = (f"{self.spec.name} exited with code {self.proc.returncode} before it "
                       f"listened; see {self.spec.log}")  # fmt: skip
                ray.get(self.registry.fail.remote(self.spec.name, why))
                with open(self.spec.log, "a") as log:
                    print(f"tadpole ray: {why}", file=log)
                os._exit(1)
            time.sleep(0.05)
        return int(path.read_text())

    def _watch(self) -> None:
        code = self.proc.wait()
        if not self.stopping:  # an unexpected exit: let Ray restart this actor
            with open(self.spec.log, "a") as log:
                print(f"tadpole ray: {self.spec.name} exited with code {code}", file=log)
            os._exit(1)

    def where(self) -> dict[str, Any]:
        """Node, pids and port of this process (for placement.json and the tests)."""
        ctx = ray.get_runtime_context()
        return {
            "node_id": ctx.get_node_id(),
            "host": self.host,
            "hostname": socket.gethostname(),
            "worker_pid": os.getpid(),
            "pid": self.proc.pid,
            "port": self.port,
            "start": self.start_no,
        }

    def poll(self) -> int | None:
        """The child's exit code, None while it runs (the driver polls an evaluation actor,
        so that a `stop` call is never queued behind a wait)."""
        return self.proc.poll()

    def stop(self, timeout_s: float = 60.0) -> int:
        """SIGTERM the child, wait for it (SIGKILL after `timeout_s`); its exit code."""
        self.stopping = True
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                return self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        return self.proc.wait()

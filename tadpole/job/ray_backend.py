"""The Ray backend (`tadpole run --ray ADDRESS`): the same job on a Ray cluster.

Every process of the local run (the reward servers, the learner, the actors) becomes a Ray
actor with resource requests. Each one runs exactly the command that `tadpole run` runs
locally, as its child on whatever node Ray placed it, so the wire (gRPC, its batching, the
episode protocol) is unchanged and other projects keep calling a reward server directly.

    driver (`tadpole run --ray`)        Ray cluster
    ┌──────────────────────────┐        ┌──────────────────────────────────────────────┐
    │ plan, run folder,        │ spawns │ Registry (named): role -> host:port, starts  │
    │ progress, placement.json │ ─────▶ │ Process "reward-i"  {GPU or custom resource} │
    │ scale target (scale.json)│        │ Process "learner"   {GPU or custom resource} │
    └──────────────────────────┘        │ Process "actor-i"   {CPU}                    │
                                        └──────────────────────────────────────────────┘

Addresses are discovered through Ray: a server's Process registers its node's host:port in
the named Registry once the server listens, and an actor's Process resolves the reward
replicas (a comma list, balanced round-robin by the client) and the learner from it. No host
list is written by hand.

It implements the backend protocol of `tadpole.job.backend` (start, poll, stop_actors,
evaluate, stop); the argv of every process comes from `tadpole.job.argv`, as locally.

Faults use Ray's own restart mechanism (`max_restarts`), not our supervisor loop: a Process
whose child exits unexpectedly (during start-up too) exits as well, and Ray starts it again
with the same arguments. A
restarted server binds the port it had when it comes back on the same node, so clients
reconnect transparently; a restarted actor comes back under a new actor id (`actor-0~1`),
since its unacknowledged episodes died with it; the learner resumes from its checkpoint and
episode log in the run folder. Nothing acknowledged is lost and nothing is duplicated.

The run folder must be reachable at the same path from the driver and the learner's node (a
shared file system, or pin the learner to the driver's node with a custom resource).
"""

from __future__ import annotations

import json
import os
import secrets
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
from tadpole.job.argv import JobArgv
from tadpole.job.backend import Interrupted, RunFailed
from tadpole.job.plan import MAX_RESTARTS, Plan
from tadpole.job.resources import _order, describe, ray_options, scale_target

REWARD, LEARNER = "<tadpole:reward>", "<tadpole:learner>"
"""Whole-argument placeholders that a Process resolves through the Registry at each start."""
HOST, PORT, PORT_FILE = "<tadpole:host>", "<tadpole:port>", "<tadpole:port-file>"
"""Placeholders for a server's node address, its port (the previous one after a restart on the
same node) and its port file."""
REGISTRY = "registry"
"""The Registry's actor name in the job's Ray namespace."""
ACTOR_ID = "<tadpole:actor-id>"
"""Placeholder for an actor's id: NAME on the first start, NAME~k after the k-th restart."""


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
    """Where each process of the job listens, and how often it was started."""

    def __init__(self) -> None:
        self.addresses: dict[str, tuple[str, int]] = {}
        self.starts: dict[str, int] = {}
        self.pids: dict[str, dict[str, Any]] = {}
        self.failures: dict[str, str] = {}

    def started(self, name: str) -> int:
        """Count a start of `name`; returns how many came before it."""
        n = self.starts.get(name, 0)
        self.starts[name] = n + 1
        return n

    def register(self, name: str, host: str, port: int) -> None:
        self.addresses[name] = (host, port)

    def previous(self, name: str) -> tuple[str, int] | None:
        return self.addresses.get(name)

    def lookup(self, prefix: str) -> list[str]:
        """host:port of every registered process whose name starts with `prefix`, in order."""
        names = sorted((n for n in self.addresses if n.startswith(prefix)), key=_order)
        return [f"{self.addresses[n][0]}:{self.addresses[n][1]}" for n in names]

    def report(self, name: str, where: dict[str, Any]) -> None:
        self.pids[name] = where

    def fail(self, name: str, why: str) -> None:
        """Why `name`'s last start failed (the driver says it once Ray gives up on it)."""
        self.failures[name] = why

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
            return str(previous[1]) if previous and previous[0] == self.host else "0"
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


def connect(address: str) -> dict[str, float]:
    """Join the Ray cluster at `address` (or `auto`); its total resources."""
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    ray.init(address=address, log_to_driver=False, namespace=f"tadpole-{os.getpid()}")
    return {k: float(v) for k, v in ray.cluster_resources().items()}


# --- the backend ---------------------------------------------------------------------------


class RayBackend:
    """The job's processes as Ray actors, placed and restarted by Ray (see the module text).

    The plan, the run folder, the argv of every process, the progress and the learner's
    "done" are the driver's, as for the local backend; this only starts, watches and stops.
    """

    def __init__(self, plan: Plan, run_dir: Path, resources: dict[str, dict[str, float]]):
        # servers listen beyond loopback on a cluster: never without a token
        token = os.environ.setdefault("TADPOLE_TOKEN", secrets.token_urlsafe(24))
        self.argv = JobArgv(plan, run_dir)
        self.cfg = self.argv.cfg
        self.run_dir = run_dir
        self.resources = resources
        self.env = {"TADPOLE_TOKEN": token}  # for every process
        self.registry: Any = None
        self.handles: dict[str, Any] = {}
        self.restarts: dict[str, int] = {}  # each process's restart limit
        self.target = self.cfg.actors
        self.training = True
        self.placement_path = run_dir / "placement.json"
        self._announced: dict[str, int] = {}
        self.reward_address = self.learner_address = ""

    def describe(self) -> list[str]:
        return [f"on Ray; resources per process {self.resources}"]

    # -- specs ------------------------------------------------------------------------------

    def spec(self, name: str, argv: list[str], **kw: Any) -> Spec:
        log = str(self.run_dir / "logs" / f"{name}.log")
        return Spec(name=name, argv=argv, log=log, env=self.env, **kw)

    def server_spec(self, name: str, argv: list[str]) -> Spec:
        # the last occurrence of a flag wins: listen on this node's address, on a port that
        # survives restarts, and say which through a port file of the Process's own
        argv = [*argv, "--host", HOST, "--port", PORT, "--port-file", PORT_FILE]
        return self.spec(name, argv, server=True)

    def actor_spec(self, i: int) -> Spec:
        base = self.argv.actor_id(i)
        argv = [*self.argv.actor(i, REWARD, LEARNER), "--actor-id", ACTOR_ID]
        return self.spec(base, argv, actor_id=base)

    def launch(self, role: str, spec: Spec, restarts: int = MAX_RESTARTS) -> Any:
        options = ray_options(self.resources[role])
        handle = Process.options(  # type: ignore[attr-defined]
            name=f"{spec.name}", max_restarts=restarts, max_task_retries=0, **options
        ).remote(spec)
        self.handles[spec.name] = handle
        self.restarts[spec.name] = restarts
        return handle

    # -- the protocol -----------------------------------------------------------------------

    def start(self, stop: threading.Event) -> None:
        self.registry = Registry.options(name=REGISTRY).remote()  # type: ignore[attr-defined]
        names = [f"reward-{i}" for i in range(self.cfg.reward_replicas)]
        for i, name in enumerate(names):
            self.launch("reward", self.server_spec(name, self.argv.server(i, 0, "-")))
        self.launch("learner", self.server_spec("learner", self.argv.learner(0, "-")))
        self._started([*names, "learner"], stop)
        self.reward_address = ",".join(ray.get(self.registry.lookup.remote("reward-")))
        self.learner_address = ray.get(self.registry.lookup.remote("learner"))[0]
        self.scale(self.target)
        self._write_placement()

    def _dead_for_good(self, name: str) -> str | None:
        """Why `name` cannot come back (Ray's restarts are used up), else None."""
        starts, why = ray.get(self.registry.failure.remote(name))
        if starts <= self.restarts.get(name, MAX_RESTARTS):
            return None  # Ray restarts it
        return why or f"it died {starts} times"

    def _started(self, names: list[str], stop: threading.Event) -> None:
        """Wait until each process runs (a server: listens); a start-up death is restarted by
        Ray like a later one; RunFailed once one is out of restarts; Interrupted on a signal."""
        from ray.exceptions import RayActorError

        until = time.monotonic() + self.cfg.start_timeout_s
        pending = {self.handles[n].where.remote(): n for n in names}
        while pending:
            if stop.is_set():
                raise Interrupted("interrupted while the processes started")
            if time.monotonic() > until:
                late = ", ".join(sorted(pending.values()))
                raise TimeoutError(f"{late} not running within {self.cfg.start_timeout_s:.0f} s")
            done, _ = ray.wait(list(pending), num_returns=1, timeout=0.5)
            for ref in done:
                name = pending.pop(ref)
                try:
                    ray.get(ref)
                except RayActorError as e:
                    why = self._dead_for_good(name)
                    if why is not None:
                        raise RunFailed(f"{name} could not start: {why}") from e
                    pending[self.handles[name].where.remote()] = name  # ask it again

    def actor_names(self) -> list[str]:
        return sorted((n for n in self.handles if n.startswith("actor-")), key=_order)

    def scale(self, actors: int) -> None:
        """Start or stop actors until `actors` run (stopped ones flush to the learner first)."""
        names = self.actor_names()
        for i in range(len(names), actors):
            self.launch("actor", self.actor_spec(i))
        for name in names[actors:][::-1]:
            ray.get(self.handles.pop(name).stop.remote())

    def placement(self) -> dict[str, dict[str, Any]]:
        return dict(ray.get(self.registry.placement.remote()))

    def _write_placement(self) -> None:
        placement = self.placement()
        current = {n: placement[n] for n in self.handles if n in placement}
        tmp = self.placement_path.with_suffix(".tmp")
        tmp.write_text(json.dumps(current, indent=2, sort_keys=True) + "\n")
        os.replace(tmp, self.placement_path)
        fresh = {  # each process once per start, as it comes up
            n: w for n, w in current.items() if self._announced.get(n) != w["start"]
        }
        if fresh:
            for line in describe(fresh, ray.nodes()):
                print(f"tadpole run: {line}", flush=True)
            self._announced |= {n: w["start"] for n, w in fresh.items()}

    def _check(self) -> None:
        """Raise if a process is dead for good (Ray's restarts are used up)."""
        from ray.exceptions import ActorDiedError, ActorUnavailableError

        pings = {name: h.where.remote() for name, h in self.handles.items()}
        for name, ref in pings.items():
            try:
                ray.get(ref, timeout=30.0)
            except (ActorUnavailableError, ray.exceptions.GetTimeoutError):
                continue  # restarting
            except ActorDiedError as e:
                if self._dead_for_good(name) is None:
                    continue  # it died with this ping in flight; Ray restarts it
                raise RunFailed(
                    f"{name} died after {MAX_RESTARTS} restarts; see its log in "
                    f"{self.run_dir / 'logs'}: {str(e).splitlines()[0]}"
                ) from None

    def poll(self) -> None:
        self._check()
        target = scale_target(self.run_dir)
        if self.training and target is not None and target != self.target:
            print(f"tadpole run: scaling to {target} actors (was {self.target})", flush=True)
            self.target = target
            self.scale(target)
        self._write_placement()

    def stop_actors(self) -> None:
        self.training = False  # poll() no longer follows scale.json
        self.scale(0)

    def evaluate(self, stop: threading.Event) -> int:
        """The final evaluation (`JobArgv.evaluation`: the plan's episode count) on an actor
        node, run to its end; a signal stops it (Interrupted)."""
        name = self.argv.eval_id()
        argv = [*self.argv.evaluation(REWARD, LEARNER, name), "--actor-id", ACTOR_ID]
        handle = self.launch("actor", self.spec(name, argv, actor_id=name, finite=True), 0)
        self._started([name], stop)
        while (code := ray.get(handle.poll.remote(), timeout=60.0)) is None:
            if stop.wait(0.5):
                raise Interrupted("interrupted during the final evaluation")  # stop() ends it
        self.handles.pop(name)
        ray.kill(handle, no_restart=True)
        if code != 0:
            raise RunFailed(f"the evaluation actor exited with code {code}; see its log in "
                            f"{self.run_dir / 'logs' / (name + '.log')}")  # fmt: skip
        return int(code)

    def stop(self) -> dict[str, int | None]:
        """Actors first (they flush to the learner), then the learner, then the servers."""
        codes: dict[str, int | None] = {}
        groups = (
            [n for n in self.handles if n.startswith(("actor-", "eval."))],
            [n for n in self.handles if n == "learner"],
            [n for n in self.handles if n.startswith("reward-")],
        )
        try:
            for group in groups:
                refs = {name: self.handles[name].stop.remote() for name in group}
                for name, ref in refs.items():
                    try:
                        codes[name] = int(ray.get(ref, timeout=90.0))
                    except Exception:  # noqa: BLE001 - dead or unreachable: nothing to stop
                        codes[name] = None
            for handle in self.handles.values():
                ray.kill(handle, no_restart=True)
            self.handles.clear()
        finally:
            ray.shutdown()
        return codes

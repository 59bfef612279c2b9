"""`tadpole run --ray ADDRESS`: the same job on a Ray cluster.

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

Faults use Ray's own restart mechanism (`max_restarts`), not our supervisor loop: a Process
whose child exits unexpectedly exits too, and Ray starts it again with the same arguments. A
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
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import ray

from tadpole.common import lifeline
from tadpole.runner import Plan, Run, RunFailed

ROLES = ("reward", "learner", "actor")
REWARD, LEARNER = "<tadpole:reward>", "<tadpole:learner>"
"""Whole-argument placeholders that a Process resolves through the Registry at each start."""
HOST, PORT, PORT_FILE = "<tadpole:host>", "<tadpole:port>", "<tadpole:port-file>"
"""Placeholders for a server's node address, its port (the previous one after a restart on the
same node) and its port file."""
REGISTRY = "registry"
"""The Registry's actor name in the job's Ray namespace."""
ACTOR_ID = "<tadpole:actor-id>"
"""Placeholder for an actor's id: NAME on the first start, NAME~k after the k-th restart."""
MAX_RESTARTS = 3
"""Restarts Ray grants each process before the run fails (as the local run's limit)."""


# --- resource requests ---------------------------------------------------------------------


def parse_resources(specs: Iterable[str]) -> dict[str, dict[str, float]]:
    """`ROLE:KEY=VALUE[,KEY=VALUE...]` -> {role: {key: value}}; keys CPU, GPU, memory, custom.

    >>> parse_resources(["reward:GPU=1,gpu_node=1", "actor:CPU=2"])
    {'reward': {'GPU': 1.0, 'gpu_node': 1.0}, 'actor': {'CPU': 2.0}}
    """
    out: dict[str, dict[str, float]] = {}
    for spec in specs:
        role, sep, rest = spec.partition(":")
        if not sep or role not in ROLES or not rest:
            raise ValueError(
                f"bad resource request {spec!r}: expected ROLE:KEY=VALUE[,KEY=VALUE] with ROLE "
                f"one of {', '.join(ROLES)} (e.g. reward:GPU=1 or actor:CPU=1,cpu_node=1)"
            )
        for item in rest.split(","):
            key, eq, value = item.partition("=")
            try:
                amount = float(value)
            except ValueError:
                amount = -1.0
            if not eq or not key or amount < 0:
                raise ValueError(f"bad resource {item!r} in {spec!r}: expected KEY=NUMBER >= 0")
            out.setdefault(role, {})[key] = amount
    return out


def default_resources(cluster: dict[str, float]) -> dict[str, dict[str, float]]:
    """One GPU each for the reward replicas and the learner where the cluster has GPUs."""
    accel = {"GPU": 1.0} if cluster.get("GPU", 0.0) >= 1.0 else {"CPU": 1.0}
    return {"reward": dict(accel), "learner": dict(accel), "actor": {"CPU": 1.0}}


def ray_options(request: dict[str, float]) -> dict[str, Any]:
    """A resource request as `ActorClass.options(...)` keywords."""
    custom = {k: v for k, v in request.items() if k not in ("CPU", "GPU", "memory")}
    options: dict[str, Any] = {
        "num_cpus": request.get("CPU", 0.0),
        "num_gpus": request.get("GPU", 0.0),
    }
    if "memory" in request:
        options["memory"] = request["memory"]
    if custom:
        options["resources"] = custom
    return options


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


@ray.remote(num_cpus=0)
class Registry:
    """Where each process of the job listens, and how often it was started."""

    def __init__(self) -> None:
        self.addresses: dict[str, tuple[str, int]] = {}
        self.starts: dict[str, int] = {}
        self.pids: dict[str, dict[str, Any]] = {}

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

    def placement(self) -> dict[str, dict[str, Any]]:
        return dict(self.pids)


def _get(ref: Any) -> Any:
    """ray.get of one reference (its stubs type every result as a list)."""
    return ray.get(ref)


def _order(name: str) -> tuple[str, int]:
    base, _, num = name.rpartition("-")
    return (base, int(num)) if num.isdigit() else (name, -1)


@ray.remote(num_cpus=0)
class Process:
    """One process of the job, run as this Ray actor's child on the node Ray chose.

    If the child exits unexpectedly, this actor exits too and Ray restarts it (max_restarts).
    """

    def __init__(self, spec: Spec) -> None:
        self.spec = spec
        self.registry = registry = ray.get_actor(REGISTRY)
        self.stopping = False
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
        path = Path(self.tmp) / "port"
        while not path.exists():
            if self.proc.poll() is not None:
                raise RuntimeError(
                    f"{self.spec.name} exited with code {self.proc.returncode} before it "
                    f"listened; see {self.spec.log}"
                )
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

    def wait(self) -> int:
        """Wait for the child to exit by itself (an evaluation actor); its exit code."""
        self.stopping = True
        return self.proc.wait()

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


# --- the job -------------------------------------------------------------------------------


@dataclass
class RayJob:
    """The processes of one run on a Ray cluster, started, watched and stopped by the driver."""

    run: Any  # tadpole.runner.Run: the argv builders and the run folder
    resources: dict[str, dict[str, float]]
    registry: Any = None
    handles: dict[str, Any] = field(default_factory=dict)
    env: dict[str, str] = field(default_factory=dict)  # for every process (the token)

    def spec(self, name: str, argv: list[str], **kw: Any) -> Spec:
        log = str(self.run.run_dir / "logs" / f"{name}.log")
        return Spec(name=name, argv=argv, log=log, env=self.env, **kw)

    def launch(self, role: str, spec: Spec, restarts: int = MAX_RESTARTS) -> Any:
        options = ray_options(self.resources[role])
        handle = Process.options(  # type: ignore[attr-defined]
            name=f"{spec.name}", max_restarts=restarts, max_task_retries=0, **options
        ).remote(spec)
        self.handles[spec.name] = handle
        return handle

    def server_spec(self, name: str, argv: list[str]) -> Spec:
        # the last occurrence of a flag wins: listen on this node's address, on a port that
        # survives restarts, and say which through a port file of the Process's own
        argv = [*argv, "--host", HOST, "--port", PORT, "--port-file", PORT_FILE]
        return self.spec(name, argv, server=True)

    def actor_spec(self, i: int, extra: list[str] | None = None, name: str | None = None) -> Spec:
        run = self.run
        base = name or run.actor_id(i)
        argv = [*run.actor_argv(i, REWARD, LEARNER), "--actor-id", ACTOR_ID, *(extra or [])]
        return self.spec(base, argv, actor_id=base)

    def start(self, actors: int) -> None:
        run = self.run
        self.registry = Registry.options(name=REGISTRY).remote()  # type: ignore[attr-defined]
        servers = [
            self.launch("reward", self.server_spec(f"reward-{i}", run.server_argv(i)))
            for i in range(run.cfg.reward_replicas)
        ]
        learner = self.launch("learner", self.server_spec("learner", run.learner_argv()))
        self.started([*servers, learner])
        run.reward_address = ",".join(ray.get(self.registry.lookup.remote("reward-")))
        run.learner_address = ray.get(self.registry.lookup.remote("learner"))[0]
        self.scale(actors)

    def started(self, handles: list[Any]) -> None:
        """Wait until each process runs (a server: listens); RunFailed if one cannot start."""
        from ray.exceptions import RayActorError

        for handle in handles:
            name = next(n for n, h in self.handles.items() if h is handle)
            try:
                ray.get(handle.where.remote())
            except RayActorError as e:
                cause = [ln for ln in str(e).splitlines() if ln.startswith("RuntimeError: ")]
                why = cause[-1].removeprefix("RuntimeError: ") if cause else str(e).splitlines()[0]
                raise RunFailed(f"{name} could not start: {why}") from None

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

    def check(self) -> None:
        """Raise if a process is dead for good (Ray's restarts are used up)."""
        from ray.exceptions import ActorDiedError, ActorUnavailableError

        pings = {name: h.where.remote() for name, h in self.handles.items()}
        for name, ref in pings.items():
            try:
                ray.get(ref, timeout=30.0)
            except (ActorUnavailableError, ray.exceptions.GetTimeoutError):
                continue  # restarting
            except ActorDiedError as e:
                raise RunFailed(
                    f"{name} died after {MAX_RESTARTS} restarts; see its log in "
                    f"{self.run.run_dir / 'logs'}: {str(e).splitlines()[0]}"
                ) from None

    def eval_episode(self) -> int:
        """One final evaluation episode on an actor node, run to its end; its exit code."""
        p = self.run.plan
        name = f"eval.r{p.incarnation}"
        spec = self.actor_spec(len(self.actor_names()), ["--eval-only", "--episodes", "1"], name)
        handle = self.launch("actor", spec, restarts=0)
        code = int(ray.get(handle.wait.remote()))
        self.handles.pop(name)
        ray.kill(handle, no_restart=True)
        return code

    def stop(self) -> dict[str, int | None]:
        """Actors first (they flush to the learner), then the learner, then the servers."""
        codes: dict[str, int | None] = {}
        groups = (
            self.actor_names(),
            [n for n in self.handles if n == "learner"],
            [n for n in self.handles if n.startswith("reward-")],
        )
        for group in groups:
            refs = {name: self.handles[name].stop.remote() for name in group}
            for name, ref in refs.items():
                try:
                    codes[name] = int(ray.get(ref, timeout=90.0))
                except Exception:  # noqa: BLE001 - dead or unreachable: nothing left to stop
                    codes[name] = None
        for handle in self.handles.values():
            ray.kill(handle, no_restart=True)
        self.handles.clear()
        return codes


def scale_target(run_dir: Path) -> int | None:
    """The actor count `tadpole scale RUN --actors N` asked for, if any."""
    path = run_dir / "scale.json"
    if not path.exists():
        return None
    try:
        return int(json.loads(path.read_text())["actors"])
    except (ValueError, KeyError, TypeError):
        return None


def connect(address: str) -> dict[str, float]:
    """Join the Ray cluster at `address` (or `auto`); its total resources."""
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    ray.init(address=address, log_to_driver=False, namespace=f"tadpole-{os.getpid()}")
    return {k: float(v) for k, v in ray.cluster_resources().items()}


def describe(placement: dict[str, dict[str, Any]], nodes: list[dict[str, Any]]) -> list[str]:
    """One line per process: where it runs and what the node offers."""
    by_id = {n["NodeID"]: n for n in nodes}
    lines = []
    for name in sorted(placement, key=_order):
        where = placement[name]
        node = by_id.get(where["node_id"], {})
        custom = sorted(
            k
            for k in node.get("Resources", {})
            if k not in ("CPU", "GPU", "memory", "object_store_memory")
            and not k.startswith("node:")
            and not k.startswith("accelerator_type")
        )
        port = f" port {where['port']}" if where.get("port") else ""
        port += f", restart {where['start']}" if where.get("start") else ""
        lines.append(
            f"{name} on node {where['node_id'][:8]} ({where['host']}){port}"
            + (f" [{', '.join(custom)}]" if custom else "")
        )
    return lines


# --- the driver's side of `tadpole run --ray` ----------------------------------------------


class RayRun(Run):
    """`tadpole run`'s Run with Ray placing and restarting the processes.

    The plan, the run folder, the argv of every process and the progress display are the
    local run's; only starting, watching and stopping differ.
    """

    def __init__(self, plan: Plan, run_dir: Path, resources: dict[str, dict[str, float]]):
        # servers listen beyond loopback on a cluster: never without a token
        token = os.environ.setdefault("TADPOLE_TOKEN", secrets.token_urlsafe(24))
        super().__init__(plan, run_dir)
        self.job = RayJob(run=self, resources=resources, env={"TADPOLE_TOKEN": token})
        self.target = self.cfg.actors
        self.placement_path = run_dir / "placement.json"
        self._announced: dict[str, int] = {}

    def start(self) -> None:
        print(f"tadpole run: on Ray; resources per process {self.job.resources}", flush=True)
        self.job.start(self.target)
        self._write_placement()

    def _write_placement(self) -> None:
        placement = self.job.placement()
        current = {n: placement[n] for n in self.job.handles if n in placement}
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

    def check(self) -> None:
        self.job.check()
        target = scale_target(self.run_dir)
        if target is not None and target != self.target:
            print(f"tadpole run: scaling to {target} actors (was {self.target})", flush=True)
            self.target = target
            self.job.scale(target)
        self._write_placement()

    def stop_actors(self) -> None:
        self.job.scale(0)

    def eval_episode(self) -> int:
        code = self.job.eval_episode()
        if code != 0:
            raise RunFailed(f"the evaluation actor exited with code {code}")
        return code

    def stop(self) -> dict[str, int | None]:
        try:
            codes = self.job.stop()
        finally:
            if self._learner_channel is not None:
                self._learner_channel.close()
            ray.shutdown()
        return codes

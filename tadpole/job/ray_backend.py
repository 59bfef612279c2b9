"""The Ray backend (`tadpole run --ray ADDRESS`): the same job on a Ray cluster.

Every process of the local run (the reward servers, the learner, the actors) becomes a Ray
actor with resource requests (tadpole.job.ray_actors.Process). Each one runs exactly the
command that `tadpole run` runs locally, as its child on whatever node Ray placed it, so the
wire (gRPC, its batching, the episode protocol) is unchanged and other projects keep calling a
reward server directly.

    driver (`tadpole run --ray`)        Ray cluster
    ┌──────────────────────────┐        ┌──────────────────────────────────────────────┐
    │ plan, run folder,        │ spawns │ Registry (named, on the driver's node)       │
    │ progress, placement.json │ ─────▶ │ Process "reward-i"  {GPU or custom resource} │
    │ scale target (scale.json)│        │ Process "learner"   {GPU or custom resource} │
    └──────────────────────────┘        │ Process "actor-i"   {CPU}                    │
                                        └──────────────────────────────────────────────┘

Addresses are discovered through Ray: a server's Process registers its node's host:port in
the named Registry once the server listens, and an actor's Process resolves the reward
replicas (a comma list, balanced round-robin by the client) and the learner from it. No host
list is written by hand. It implements the backend protocol of `tadpole.job.backend`.

Placement is checked before anything starts: the job's requests must fit the live nodes
(tadpole.job.ray_fit, one line naming the resource otherwise), and Ray must reserve them at
once (a placement group, given up after PLACEMENT_WAIT_S). A request the cluster cannot
satisfy fails in seconds instead of leaving Ray actors pending.

Faults use Ray's own restarts (`max_restarts`): a Process whose child exits unexpectedly
exits too, and Ray starts it again with the same arguments. A restarted server binds the port
it had when it comes back on the same node; a restarted actor comes back under a new actor id
(`actor-0~1`), since its unacknowledged episodes died with it; the learner resumes from its
checkpoint and episode log in the run folder. Nothing acknowledged is lost or duplicated.

The job's state survives any node but the driver's: the Registry is pinned to the driver's
node, restarted without limit, and keeps its state in the run folder. When a node is lost,
Ray restarts its processes where the nodes left have room; where they have none, the driver
says in one line what is missing and waits for a node to join (`--on-node-loss wait`) or ends
the run for a later `--resume` (`--on-node-loss stop`). Every wait of the driver is short, so
Ctrl-C and SIGTERM stop the job within seconds; a process that does not stop in time is
killed (its child gets SIGTERM through its lifeline).

The run folder must be reachable at the same path from the driver and every node that writes
to it (a shared file system), or pin the learner to the driver's node with a custom resource.
"""

from __future__ import annotations

import json
import os
import secrets
import threading
import time
from pathlib import Path
from typing import Any

import ray

from tadpole.job.argv import JobArgv
from tadpole.job.backend import Interrupted, RunFailed
from tadpole.job.plan import MAX_RESTARTS, Plan
from tadpole.job.ray_actors import (
    ACTOR_ID,
    HOST,
    LEARNER,
    PORT,
    PORT_FILE,
    REGISTRY,
    REWARD,
    Process,
    Registry,
    Spec,
)
from tadpole.job.ray_fit import fmt, live_nodes, shortfall
from tadpole.job.resources import _order, describe, ray_options, scale_target

PLACEMENT_WAIT_S = 30.0
"""How long Ray may take to reserve the job's resources at start, when they fit the cluster."""
PING_S = 1.5
"""How long one health pass waits for the processes' answers."""
STOP_S = 6.0
"""The whole stop after Ctrl-C, SIGTERM or a failure; a clean end gives each group 90 s."""


def connect(address: str) -> dict[str, float]:
    """Join the Ray cluster at `address` (or `auto`); its total resources."""
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    ray.init(address=address, log_to_driver=False, namespace=f"tadpole-{os.getpid()}")
    return {k: float(v) for k, v in ray.cluster_resources().items()}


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
        self.roles: dict[str, str] = {}  # process name -> role (its resource request)
        self.restarts: dict[str, int] = {}  # each process's restart limit
        self.target = self.cfg.actors
        self.training = True
        self.placement_path = run_dir / "placement.json"
        self.state_path = run_dir / "ray-registry.json"
        self._announced: dict[str, int] = {}
        self._pings: dict[str, Any] = {}  # name -> its outstanding `where` call
        self.silent: dict[str, float] = {}  # name -> since when it has not answered
        self._said: set[str] = set()  # what the driver already said about waiting processes
        self._stop: threading.Event | None = None
        self._deadline: float | None = None  # set once a signal or a failure hurries the stop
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
        self.roles[spec.name] = role
        self.restarts[spec.name] = restarts
        return handle

    # -- placement, checked up front ----------------------------------------------------------

    def job_requests(self, actors: int) -> dict[str, dict[str, float]]:
        """Process name -> its resource request, for the servers, the learner and `actors`."""
        out = {f"reward-{i}": self.resources["reward"] for i in range(self.cfg.reward_replicas)}
        out["learner"] = self.resources["learner"]
        return out | {self.argv.actor_id(i): self.resources["actor"] for i in range(actors)}

    def check_placement(self, stop: threading.Event) -> None:
        """RunFailed (one line, the resource named) unless the job fits the live nodes and Ray
        reserves it within PLACEMENT_WAIT_S; Interrupted on a signal."""
        from ray.util.placement_group import placement_group, remove_placement_group

        requests = self.job_requests(self.target)
        why = shortfall(requests, live_nodes(ray.nodes()))
        if why is not None:
            raise RunFailed(f"the Ray cluster cannot hold this job: {why}")
        bundles = [{k: v for k, v in r.items() if v} for r in requests.values()]
        pg = placement_group([b for b in bundles if b], strategy="PACK")
        try:
            until = time.monotonic() + PLACEMENT_WAIT_S
            while not ray.wait([pg.ready()], timeout=0.5)[0]:
                if stop.is_set():
                    raise Interrupted("interrupted while Ray reserved the job's resources")
                if time.monotonic() > until:
                    free = {k: float(v) for k, v in ray.available_resources().items()}
                    raise RunFailed(
                        f"Ray did not reserve this job's resources in {PLACEMENT_WAIT_S:.0f} s: "
                        f"the cluster has them, but other work holds them (free now: "
                        f"{fmt({k: v for k, v in free.items() if k in _keys(requests)})})"
                    )
        finally:
            remove_placement_group(pg)

    # -- the protocol -----------------------------------------------------------------------

    def start(self, stop: threading.Event) -> None:
        self._stop = stop
        for stale in (self.run_dir / "scale.json", self.state_path):  # a previous run's
            stale.unlink(missing_ok=True)
        self.check_placement(stop)
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

        here = NodeAffinitySchedulingStrategy(ray.get_runtime_context().get_node_id(), soft=False)
        self.registry = Registry.options(  # type: ignore[attr-defined]
            name=REGISTRY, max_restarts=-1, max_task_retries=-1, scheduling_strategy=here
        ).remote(str(self.state_path))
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
        if 0 < starts <= self.restarts.get(name, MAX_RESTARTS):  # 0: its class never loaded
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
        if names[actors:]:
            self._stop_group(names[actors:][::-1], 90.0)

    def placement(self) -> dict[str, dict[str, Any]]:
        return dict(ray.get(self.registry.placement.remote(), timeout=30.0))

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

    # -- health: restarts, lost nodes ---------------------------------------------------------

    def _check(self) -> None:
        """One health pass (at most PING_S): RunFailed for a process out of restarts; the
        processes that do not answer are watched by `_waiting`."""
        from ray.exceptions import ActorDiedError, RayActorError

        for name, handle in self.handles.items():
            if name not in self._pings:
                self._pings[name] = handle.where.remote()
        refs = {ref: name for name, ref in self._pings.items() if name in self.handles}
        done, _ = ray.wait(list(refs), num_returns=len(refs), timeout=PING_S)
        now = time.monotonic()
        for ref in done:
            name = refs[ref]
            del self._pings[name]
            try:
                ray.get(ref)
                self.silent.pop(name, None)
            except ActorDiedError as e:
                if self._dead_for_good(name) is not None:
                    raise RunFailed(
                        f"{name} died after {MAX_RESTARTS} restarts; see its log in "
                        f"{self.run_dir / 'logs'}: {str(e).splitlines()[0]}"
                    ) from None
                self.silent.setdefault(name, now)  # Ray restarts it
            except RayActorError:  # unavailable: restarting
                self.silent.setdefault(name, now)
        for ref, name in refs.items():
            if ref not in done:
                self.silent.setdefault(name, now)
        self._waiting()

    def _waiting(self) -> None:
        """Say once what the silent processes wait for: a node that is gone, or resources. A
        lost node's processes with no room left end the run under --on-node-loss stop."""
        if not self.silent:
            self._said.clear()
            return
        placement = self.placement()
        alive = live_nodes(ray.nodes())
        lost = sorted((n for n in self.silent if placement.get(n, {}).get("node_id") not in alive
                       and n in placement), key=_order)  # fmt: skip
        stuck = [n for n, t in self.silent.items() if time.monotonic() - t > 30.0]
        names = sorted(set(lost) | set(stuck), key=_order)
        if not names:
            return
        free = {node: dict(r) for node, r in alive.items()}
        for name, where in placement.items():  # what the answering processes hold
            if name in self.handles and name not in self.silent and where["node_id"] in free:
                for k, v in self.resources[self.roles[name]].items():
                    free[where["node_id"]][k] = free[where["node_id"]].get(k, 0.0) - v
        why = shortfall({n: self.resources[self.roles[n]] for n in names}, free, "they ask")
        gone = sorted({placement[n]["node_id"][:8] for n in lost})
        head = f"node {', '.join(gone)} is gone: " if gone else ""
        if why is None and not lost:
            return  # room enough: a slow start, not a missing resource
        if why is None:
            line = f"{head}Ray restarts {', '.join(names)} on the nodes left"
        else:
            line = f"{head}{', '.join(names)} wait for resources: {why}"
        if line not in self._said:
            self._said.add(line)
            print(f"tadpole run: {line}", flush=True)
        if lost and why is not None and self.cfg.on_node_loss == "stop":
            raise RunFailed(
                f"{line}; stopped (--on-node-loss stop): once the cluster has room, continue "
                f"with `tadpole run --resume {self.run_dir}`"
            )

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
        from ray.exceptions import RayActorError

        code = None
        while code is None:
            ref = handle.poll.remote()
            while not ray.wait([ref], timeout=0.5)[0]:
                if stop.is_set():
                    raise Interrupted("interrupted during the final evaluation")  # stop() ends it
            try:
                code = ray.get(ref)
            except RayActorError as e:
                raise RunFailed(f"the evaluation actor died ({str(e).splitlines()[0]}); the "
                                f"training is kept: `tadpole run --resume {self.run_dir}` "
                                "evaluates again") from None  # fmt: skip
            if code is None and stop.wait(0.5):
                raise Interrupted("interrupted during the final evaluation")
        self.handles.pop(name)
        ray.kill(handle, no_restart=True)
        if code != 0:
            raise RunFailed(f"the evaluation actor exited with code {code}; see its log in "
                            f"{self.run_dir / 'logs' / (name + '.log')}")  # fmt: skip
        return int(code)

    def _until(self, normal: float) -> float:
        """The deadline of a wait: `normal`, or STOP_S after a signal arrived."""
        if self._stop is not None and self._stop.is_set() and self._deadline is None:
            self._deadline = time.monotonic() + STOP_S
        return normal if self._deadline is None else min(normal, self._deadline)

    def _stop_group(self, names: list[str], timeout_s: float) -> dict[str, int | None]:
        """Stop these processes together within `timeout_s` (or what a signal leaves); kill
        the rest. Their exit codes (None: killed, or unreachable)."""
        codes: dict[str, int | None] = dict.fromkeys(names)
        pending = {self.handles[n].stop.remote(): n for n in names if n not in self.silent}
        normal = time.monotonic() + timeout_s
        while pending and (left := self._until(normal) - time.monotonic()) > 0:
            done, _ = ray.wait(list(pending), num_returns=len(pending), timeout=min(0.5, left))
            for ref in done:
                name = pending.pop(ref)
                try:
                    codes[name] = int(ray.get(ref))
                except Exception:  # noqa: BLE001 - it died meanwhile: nothing left to stop
                    codes[name] = None
        for name in names:
            ray.kill(self.handles.pop(name), no_restart=True)
            self.silent.pop(name, None)
            self._pings.pop(name, None)
        return codes

    def stop(self) -> dict[str, int | None]:
        """Actors first (they flush to the learner), then the learner, then the servers; in
        STOP_S in all after a signal or a failure, else 90 s a group."""
        if self._stop is None or self._stop.is_set() or self.silent:  # not a clean end
            self._deadline = self._deadline or time.monotonic() + STOP_S
        codes: dict[str, int | None] = {}
        groups = (
            [n for n in self.handles if n.startswith(("actor-", "eval."))],
            [n for n in self.handles if n == "learner"],
            [n for n in self.handles if n.startswith("reward-")],
        )
        try:
            for group in groups:
                codes |= self._stop_group(group, 90.0)
            for handle in self.handles.values():
                ray.kill(handle, no_restart=True)
            self.handles.clear()
            if self.registry is not None:
                ray.kill(self.registry, no_restart=True)
        finally:
            for done in (self.run_dir / "scale.json", self.state_path):
                done.unlink(missing_ok=True)
            ray.shutdown()
        return codes


def _keys(requests: dict[str, dict[str, float]]) -> set[str]:
    return {k for r in requests.values() for k, v in r.items() if v}

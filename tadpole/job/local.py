"""The local backend: every process of the job as a child of `tadpole run`, on loopback.

Each child runs in its own process group (a terminal's Ctrl-C reaches the driver only; it
stops the children in order), started with no Python between fork and exec (gRPC threads live
in the driver), through `tadpole.common.lifeline`, which gives it SIGTERM if the driver dies.
A child that exits unexpectedly, during start-up or later, is restarted (a server on the port
it had, an actor under a new id) up to `MAX_RESTARTS` times.
"""

from __future__ import annotations

import os
import signal
import subprocess
import threading
import time
from collections.abc import Callable
from pathlib import Path

from tadpole.common import lifeline
from tadpole.common.threads import ThreadBudget, env_for
from tadpole.job.argv import JobArgv
from tadpole.job.backend import Interrupted, RunFailed
from tadpole.job.plan import MAX_RESTARTS, Plan


class Child:
    """One supervised process with its log file and (optional) port file.

    Its argv is built by `build(child)` at every start, so a restart gets the same port it
    had (`bound_port`) or, for an actor, a new id (`restarts`).
    """

    def __init__(
        self,
        name: str,
        build: Callable[[Child], list[str]],
        run_dir: Path,
        port_file: Path | None = None,
        env: dict[str, str] | None = None,
    ):
        self.name = name
        self.build = build
        self.argv: list[str] = []
        self.env = dict(env or {})
        self.log_path = run_dir / "logs" / f"{name}.log"
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        self.port_file = port_file
        self.proc: subprocess.Popen[bytes] | None = None
        self.restarts = 0
        self.bound_port = 0
        self.terminated = False

    def start(self) -> None:
        self.terminated = False
        if self.port_file is not None:
            self.port_file.unlink(missing_ok=True)
        self.argv = self.build(self)
        log = open(self.log_path, "ab")  # noqa: SIM115 - the child holds it
        env = {**os.environ, "PYTHONUNBUFFERED": "1", "HF_HUB_OFFLINE": "1", **self.env}
        self.proc = subprocess.Popen(
            lifeline.wrap(self.argv), stdout=log, stderr=subprocess.STDOUT, env=env,
            process_group=0, close_fds=True,
        )  # fmt: skip
        log.close()
        (self.log_path.parent / f"{self.name}.pid").write_text(f"{self.proc.pid}\n")

    def restart(self) -> None:
        """Start again after an unexpected exit: on the same port, or as a new actor id."""
        self.restarts += 1
        self.start()

    def exit_code(self) -> int | None:
        return None if self.proc is None else self.proc.poll()

    def read_port(self) -> int | None:
        """The port from the child's port file (written once it listens), if there yet."""
        if self.port_file is not None and self.port_file.exists():
            self.bound_port = int(self.port_file.read_text())
            return self.bound_port
        return None

    def terminate(self) -> None:
        """SIGTERM, once: a second one tells our processes to quit at once, unflushed."""
        if self.proc is not None and self.proc.poll() is None and not self.terminated:
            self.terminated = True
            self.proc.send_signal(signal.SIGTERM)

    def stop(self, timeout_s: float = 30.0) -> int | None:
        """SIGTERM (unless sent already), wait, then SIGKILL. Returns the exit code."""
        if self.proc is None or self.proc.poll() is not None:
            return None if self.proc is None else self.proc.returncode
        self.terminate()
        try:
            return self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return self.proc.wait()

    def tail(self, lines: int = 15) -> str:
        try:
            text = self.log_path.read_text(errors="replace").splitlines()[-lines:]
        except OSError:
            text = []
        return "\n".join(text) or "(it printed nothing)"


class ChildFailed(RunFailed):
    def __init__(self, child: Child, code: int):
        super().__init__(
            f"{child.name} exited with code {code}; last lines of {child.log_path}:\n{child.tail()}"
        )
        self.child = child


class LocalBackend:
    """Starts, watches and stops the processes of one run as local children."""

    def __init__(self, plan: Plan, run_dir: Path):
        self.argv = JobArgv(plan, run_dir)
        self.cfg = self.argv.cfg
        self.run_dir = run_dir
        self.ports = run_dir / "ports"
        self.ports.mkdir(parents=True, exist_ok=True)
        self.servers: list[Child] = []
        self.learner: Child | None = None
        self.actors: list[Child] = []
        self.retired: list[Child] = []  # stopped actors (stop_actors): no longer restarted
        self.evaluator: Child | None = None
        self.reward_address = self.learner_address = ""
        self.threads: ThreadBudget = self.argv.threads

    def describe(self) -> list[str]:
        return [f"threads {self.threads.describe()}"]

    # -- start ------------------------------------------------------------------------------

    def server_builder(self, i: int) -> Callable[[Child], list[str]]:
        def build(child: Child) -> list[str]:  # a restart keeps its port
            return self.argv.server(i, child.bound_port, str(self.ports / f"reward-{i}"))

        return build

    def learner_builder(self) -> Callable[[Child], list[str]]:
        def build(child: Child) -> list[str]:
            port_file = str(self.ports / "learner")
            return self.argv.learner(child.bound_port, port_file)

        return build

    def actor_builder(self, i: int) -> Callable[[Child], list[str]]:
        def build(child: Child) -> list[str]:
            # A restarted actor runs under a new id: its unsent episodes died with it.
            name = self.argv.actor_id(i) + (f"~{child.restarts}" if child.restarts else "")
            return self.argv.actor(i, self.reward_address, self.learner_address, name)

        return build

    def start(self, stop: threading.Event) -> None:
        import grpc

        from tadpole.health import wait_serving

        budget = self.threads
        for i in range(self.cfg.reward_replicas):
            child = Child(f"reward-{i}", self.server_builder(i), self.run_dir,
                          self.ports / f"reward-{i}", env_for(budget.server))  # fmt: skip
            child.start()
            self.servers.append(child)
        self.learner = Child("learner", self.learner_builder(), self.run_dir,
                             self.ports / "learner", env_for(budget.learner))  # fmt: skip
        self.learner.start()
        until = time.monotonic() + self.cfg.start_timeout_s
        for child in [*self.servers, self.learner]:
            while child.read_port() is None:
                self._wait(child, until, stop, "listen")
        for s in self.servers:
            with grpc.insecure_channel(f"127.0.0.1:{s.bound_port}") as channel:
                while True:
                    try:
                        wait_serving(channel, "tadpole.v1.RewardService", 1.0)
                        break
                    except TimeoutError:
                        self._wait(s, until, stop, "serve")
        self.reward_address = ",".join(f"127.0.0.1:{s.bound_port}" for s in self.servers)
        self.learner_address = f"127.0.0.1:{self.learner.bound_port}"
        for i in range(self.cfg.actors):
            child = Child(self.argv.actor_id(i), self.actor_builder(i), self.run_dir,
                          env=env_for(budget.actor))  # fmt: skip
            child.start()
            self.actors.append(child)

    def _wait(self, child: Child, until: float, stop: threading.Event, what: str) -> None:
        """One short wait in start-up: Interrupted on a signal, a restart if `child` died,
        TimeoutError past `until`."""
        if stop.wait(0.05):
            raise Interrupted(f"interrupted while waiting for {child.name} to {what}")
        self._revive(child)
        if time.monotonic() > until:
            raise TimeoutError(
                f"{child.name} did not {what} within {self.cfg.start_timeout_s:.0f} s; "
                f"see {child.log_path}"
            )

    def _revive(self, child: Child) -> None:
        """Restart `child` if it exited (up to MAX_RESTARTS; then ChildFailed)."""
        code = child.exit_code()
        if code is None:
            return
        if child.restarts >= MAX_RESTARTS:
            raise ChildFailed(child, code)
        print(
            f"tadpole run: {child.name} exited with code {code}; restarting it "
            f"({child.restarts + 1} of {MAX_RESTARTS})",
            flush=True,
        )
        child.restart()

    # -- watch ------------------------------------------------------------------------------

    def poll(self) -> None:
        """Restart a child that died (same port; an actor under a new id), up to a limit."""
        for child in [*self.servers, *([self.learner] if self.learner else []), *self.actors]:
            self._revive(child)

    def stop_actors(self) -> None:
        """Stop the training actors (each flushes its acknowledged episodes first)."""
        for actor in self.actors:
            actor.terminate()
        for actor in self.actors:
            actor.stop(60.0)
        self.retired += self.actors
        self.actors = []

    def evaluate(self, stop: threading.Event) -> int:
        """The final evaluation actor (`JobArgv.evaluation`), run to its end while the servers
        and the learner are kept alive; a signal stops it (Interrupted)."""
        name = self.argv.eval_id()

        def build(child: Child) -> list[str]:
            return self.argv.evaluation(self.reward_address, self.learner_address, name)

        child = self.evaluator = Child(name, build, self.run_dir, env=env_for(self.threads.actor))
        child.start()
        while (code := child.exit_code()) is None:
            if stop.wait(0.5):
                child.stop(30.0)
                raise Interrupted("interrupted during the final evaluation")
            for other in [*self.servers, *([self.learner] if self.learner else [])]:
                self._revive(other)
        if code != 0:
            raise ChildFailed(child, code)
        return code

    # -- stop -------------------------------------------------------------------------------

    def stop(self) -> dict[str, int | None]:
        """Actors first (they flush to the learner), then the learner, then the servers."""
        codes: dict[str, int | None] = {}
        actors = [*self.retired, *self.actors, *([self.evaluator] if self.evaluator else [])]
        for group in (actors, [self.learner] if self.learner else [], self.servers):
            for child in group:
                child.terminate()
            for child in group:
                codes[child.name] = child.stop(60.0)
        return codes

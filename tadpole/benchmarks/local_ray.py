"""A Ray cluster of its own on this machine, for `tadpole bench ray` and the Ray tests.

Everything about it is private, so it can run beside a user's own Ray (or another test's):

- its own temp dir (`--temp-dir`: sessions, sockets, logs);
- its own ports: each node's GCS, raylet, object manager, agents and metrics on ports the OS
  just handed out, and workers on random ports (`--min-worker-port 0`);
- its own token (Ray >= 2.61 authenticates every connection): `RAY_AUTH_TOKEN` in `env`, which
  the drivers it serves must use;
- it stops only what it started: each node runs as `ray start --block`, our child, and a
  SIGTERM to it stops that node's processes. Any process left behind is found by a marker in
  its environment (Ray workers rename themselves, but keep their environment), never by name:
  never `ray stop`, which stops every Ray on the machine.

    with LocalRay() as ray_cluster:
        ray_cluster.start_node(cpus=2, resources={"gpu_node": 2}, head=True)
        ray_cluster.start_node(cpus=3, resources={"cpu_node": 3})
        subprocess.run([..., "--ray", ray_cluster.address], env=ray_cluster.env)
"""

from __future__ import annotations

import json
import os
import re
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

RAY = str(Path(sys.executable).with_name("ray"))
NODE_IP = "127.0.0.2"
"""A loopback address that Ray does not rewrite to the host's interface address (it does so for
127.0.0.1 and localhost), so that every connection stays on loopback."""
MARKER = "TADPOLE_LOCAL_RAY"
"""Environment variable every process of one LocalRay carries: its temp dir."""


class RayStartError(RuntimeError):
    """A node did not start; the message holds the reason from `ray start`'s own output."""


def free_ports(n: int, host: str = NODE_IP) -> list[int]:
    """`n` distinct ports the OS just handed out on `host` (all held until all are chosen)."""
    socks = []
    try:
        for _ in range(n):
            s = socket.socket()
            s.bind((host, 0))
            socks.append(s)
        return [int(s.getsockname()[1]) for s in socks]
    finally:
        for s in socks:
            s.close()


@dataclass
class Node:
    """One `ray start --block` of ours and where it logs."""

    proc: subprocess.Popen[bytes]
    log: Path
    head: bool
    ports: dict[str, int]


@dataclass
class LocalRay:
    node_ip: str = NODE_IP
    object_store_bytes: int = 80 * 2**20
    base_env: dict[str, str] = field(default_factory=lambda: dict(os.environ))
    temp_dir: str = ""
    env: dict[str, str] = field(default_factory=dict)
    nodes: list[Node] = field(default_factory=list)
    address: str = ""
    dashboard_url: str = ""

    def __post_init__(self) -> None:
        # short: Ray's unix sockets live under it, and a socket path has at most 107 bytes
        self.temp_dir = tempfile.mkdtemp(prefix="tdpray-", dir="/tmp")
        self.env = {
            **self.base_env,
            "RAY_USAGE_STATS_ENABLED": "0",
            "RAY_AUTH_MODE": "token",
            "RAY_AUTH_TOKEN": secrets.token_hex(16),
            "RAY_GRACEFUL_SHUTDOWN_DRAIN_TIMEOUT_S": "0",  # a stop stops now
            MARKER: self.temp_dir,
        }
        self.env.pop("RAY_ADDRESS", None)  # never a cluster that is not ours

    def __enter__(self) -> LocalRay:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start_node(
        self,
        cpus: float,
        resources: dict[str, float] | None = None,
        head: bool = False,
        timeout_s: float = 240.0,
        dashboard: bool = False,
    ) -> Node:
        """Start a node (the head first) and wait until it runs; RayStartError if it cannot.
        `dashboard`: the head serves Ray's dashboard and job server (`ray job submit`) at
        `dashboard_url`. Ray gives its raylet a fixed 30 s to register, which a heavily loaded
        machine can miss: that one failure is tried once more, on fresh ports."""
        try:
            return self._start_node(cpus, resources, head, timeout_s, dashboard)
        except RayStartError as e:
            if "timed out during startup" not in str(e):
                raise
            self.stop_node(self.nodes.pop())
            return self._start_node(cpus, resources, head, timeout_s, dashboard)

    def _start_node(
        self,
        cpus: float,
        resources: dict[str, float] | None,
        head: bool,
        timeout_s: float,
        dashboard: bool,
    ) -> Node:
        if head == bool(self.nodes):
            raise ValueError("the head is the first node, and there is one")
        names = [
            "node-manager",
            "object-manager",
            "agent-listen",
            "agent-grpc",
            "metrics",
            "runtime-env-agent",
        ] + (["gcs", "client-server", "dashboard"] if head else [])
        ports = dict(zip(names, free_ports(len(names), self.node_ip), strict=True))
        argv = [
            RAY,
            "start",
            "--block",
            "--node-ip-address",
            self.node_ip,
            "--num-cpus",
            str(cpus),
            "--object-store-memory",
            str(self.object_store_bytes),
            "--node-manager-port",
            str(ports["node-manager"]),
            "--object-manager-port",
            str(ports["object-manager"]),
            "--dashboard-agent-listen-port",
            str(ports["agent-listen"]),
            "--dashboard-agent-grpc-port",
            str(ports["agent-grpc"]),
            "--metrics-export-port",
            str(ports["metrics"]),
            "--runtime-env-agent-port",
            str(ports["runtime-env-agent"]),
            "--min-worker-port",
            "0",
            "--max-worker-port",
            "0",
            "--disable-usage-stats",
        ]
        if resources:
            argv += ["--resources", json.dumps(resources)]
        if head:
            argv += [
                "--head",
                "--port",
                str(ports["gcs"]),
                "--temp-dir",
                self.temp_dir,
                "--ray-client-server-port",
                str(ports["client-server"]),
                "--dashboard-port",
                str(ports["dashboard"]),
                "--dashboard-host",
                self.node_ip,
                f"--include-dashboard={str(dashboard).lower()}",
            ]
            self.dashboard_url = f"http://{self.node_ip}:{ports['dashboard']}"
        else:
            argv += ["--address", self.address]
        fd, name = tempfile.mkstemp(prefix="start-", suffix=".log", dir=self.temp_dir)
        os.close(fd)
        log = Path(name)
        with open(log, "wb") as out:
            proc = subprocess.Popen(
                argv, stdout=out, stderr=subprocess.STDOUT, env=self.env, start_new_session=True
            )
        node = Node(proc=proc, log=log, head=head, ports=ports)
        self.nodes.append(node)
        if head:
            self.address = f"{self.node_ip}:{ports['gcs']}"
        self._wait_started(node, timeout_s)
        return node

    def _wait_started(self, node: Node, timeout_s: float) -> None:
        """Until `ray start` says the node runs; its own reason if it exits or never does."""
        until = time.monotonic() + timeout_s
        while time.monotonic() < until:
            if "Ray runtime started" in node.log.read_text(errors="replace"):
                return
            if node.proc.poll() is not None:
                raise RayStartError(
                    f"`ray start` exited with code {node.proc.returncode}: {reason(node.log)}"
                )
            time.sleep(0.2)
        raise RayStartError(f"`ray start` did not finish in {timeout_s:.0f} s: {reason(node.log)}")

    def stop_node(self, node: Node, timeout_s: float = 60.0) -> None:
        """SIGTERM to that node's `ray start --block`, which stops its processes."""
        if node.proc.poll() is None:
            node.proc.send_signal(signal.SIGTERM)
            try:
                node.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                os.killpg(node.proc.pid, signal.SIGKILL)
                node.proc.wait()

    def raylet_pid(self, node: Node) -> int:
        """The pid of that node's raylet (the process a lost node loses first)."""
        flag = f"--node_manager_port={node.ports['node-manager']}".encode()
        for pid in self.pids():
            try:
                argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
            except OSError:
                continue
            if argv[0].endswith(b"/raylet") and flag in argv:
                return pid
        raise LookupError(f"no raylet with {flag.decode()} among this cluster's processes")

    def pids(self) -> list[int]:
        """Every live process of this cluster (and of the jobs it ran), by its marker."""
        marker = f"{MARKER}={self.temp_dir}".encode()
        found = []
        for entry in Path("/proc").iterdir():
            if not entry.name.isdigit() or int(entry.name) == os.getpid():
                continue
            try:
                environ = (entry / "environ").read_bytes()
            except OSError:  # gone, or not ours to read
                continue
            if marker in environ.split(b"\0"):
                found.append(int(entry.name))
        return found

    def stop(self) -> None:
        """Stop every node (workers first) and anything of ours left; remove the temp dir."""
        for node in reversed(self.nodes):
            self.stop_node(node)
        until = time.monotonic() + 30.0
        while (left := self.pids()) and time.monotonic() < until:
            time.sleep(0.5)  # workers leave once their raylet is gone
        for pid in left:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        self.nodes.clear()
        shutil.rmtree(self.temp_dir, ignore_errors=True)


def reason(log: Path, lines: int = 4) -> str:
    """The lines of `ray start`'s output that say why it failed (`...Error: ...` first)."""
    text = [ln.strip() for ln in log.read_text(errors="replace").splitlines() if ln.strip()]
    said = [ln for ln in text if re.search(r"\w(Error|Exception): |^(error|ERROR)\b|panic", ln)]
    return " | ".join((said or text)[-lines:]) or "no output"


def cpu_seconds(pids: list[int]) -> float:
    """User + system CPU seconds the live processes `pids` have used so far."""
    tick = os.sysconf("SC_CLK_TCK")
    total = 0
    for pid in pids:
        try:
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        total += int(fields[11]) + int(fields[12])  # utime, stime
    return total / tick


def ray_daemon_pids(cluster: LocalRay) -> list[int]:
    """The cluster's own daemons (GCS, raylets, agents, monitors), not workers or jobs."""
    out = []
    for pid in cluster.pids():
        try:
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        agent = cmd.startswith(("ray::DashboardAgent", "ray::RuntimeEnvAgent"))
        if (cmd.startswith("ray::") and not agent) or "tadpole" in cmd or " start --block" in cmd:
            continue  # a worker (it renames itself), a job's process, or our `ray start`
        out.append(pid)
    return out

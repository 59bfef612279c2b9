"""Every gRPC service the project starts, through the one builder (`tadpole.common.grpc_server`),
gets the same guards (issue 21 "done when", issue 22 items 2 and 6):

- garbage bytes get INVALID_ARGUMENT, cost no memory and log no traceback;
- binding beyond loopback without a token is refused;
- open health-watch and reflection streams do not shut out the service's work or health checks;
- SIGTERM of a real process exits 0 within its grace + 2 s, with clients calling.

The services come from the proto package itself (`SERVICES`): a service added to a .proto
without a starter here fails `test_every_service_has_a_starter`, so none can skip the tests.
"""

from __future__ import annotations

import importlib
import logging
import os
import pkgutil
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from concurrent import futures
from dataclasses import dataclass
from pathlib import Path

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

import tadpole.protos
from tadpole.common.grpc_server import REFLECTION_SERVICES, GrpcServer, pool_of
from tadpole.protos import learner_pb2, reward_pb2, video_pb2

TADPOLE = [sys.executable, "-m", "tadpole"]
PROMPT = "a person standing"
LEARNER_TASK = "cartpole-swingup"  # 5-d states, 1-d actions
LEARNER_SMALL = ["seed_steps=40", "batch_size=16", "num_samples=32", "num_elites=4"]
GRACE_S = 2.0  # `tadpole serve` (SHUTDOWN_GRACE_S) and LearnerServer.stop, both


def clean_env() -> dict[str, str]:
    drop = ("TADPOLE_TOKEN", "TADPOLE_ALLOW_NO_TOKEN")
    return {k: v for k, v in os.environ.items() if k not in drop}


def proto_services() -> set[str]:
    """Every service the package's .proto files define (the registry the tests cover)."""
    names = set()
    for module in pkgutil.iter_modules(tadpole.protos.__path__):
        if module.name.endswith("_pb2"):
            pb2 = importlib.import_module(f"tadpole.protos.{module.name}")
            names |= {s.full_name for s in pb2.DESCRIPTOR.services_by_name.values()}
    return names


@dataclass
class Running:
    """A started server, seen from a client."""

    address: str
    server: GrpcServer
    garbage_method: str
    """A unary method of the service, for garbage bytes."""
    work: Callable[[grpc.Channel], object]
    """One good call of the service's work (raises grpc.RpcError if refused)."""
    stop: Callable[[], object]


def _frames(n: int = 1) -> np.ndarray:
    return np.random.default_rng(0).integers(0, 256, (n, 16, 16, 3), dtype=np.uint8)


def score(channel: grpc.Channel) -> object:
    from tadpole.protos import reward_pb2_grpc

    f = _frames()
    request = reward_pb2.ScoreRequest(prompt=PROMPT, frames=f.tobytes(), shape=list(f.shape))
    return reward_pb2_grpc.RewardServiceStub(channel).Score(request, timeout=60)


def score_clip(channel: grpc.Channel) -> object:
    from tadpole.protos import video_pb2_grpc

    f = _frames(2)
    request = video_pb2.ScoreClipRequest(
        prompt=PROMPT, frames=f.tobytes(), shape=list(f.shape), window=1, stride=1
    )
    return video_pb2_grpc.VideoRewardServiceStub(channel).ScoreClip(request, timeout=60)


def act(channel: grpc.Channel) -> object:
    from tadpole.protos import learner_pb2_grpc

    request = learner_pb2.ActRequest(
        actor_id="good", states=np.zeros((1, 5), "<f4").tobytes(), shape=[1, 5], env_ids=[0]
    )
    return learner_pb2_grpc.LearnerServiceStub(channel).Act(request, timeout=60)


def _reward_server(method: str, work: Callable, **overrides) -> Running:
    """`tadpole serve` in-process (mock scorers), seen through one of its services."""
    from tadpole.server.service import RewardServer, ServeConfig

    rs = RewardServer(ServeConfig(**{"port": 0, "warmup": False, **overrides}))
    rs.start()
    rs.wait_ready(60)
    return Running(f"127.0.0.1:{rs.port}", rs.server, method, work, rs.stop)


def start_reward(tmp_path: Path, **overrides) -> Running:
    return _reward_server("/tadpole.v1.RewardService/Score", score, **overrides)


def start_video(tmp_path: Path, **overrides) -> Running:
    overrides = {"video_scorer": "mock", **overrides}
    return _reward_server("/tadpole.v1.VideoRewardService/ScoreClip", score_clip, **overrides)


def start_learner(tmp_path: Path, **overrides) -> Running:
    from tadpole.learner.config import LearnConfig
    from tadpole.learner.process import LearnerServer

    values = {
        "task": LEARNER_TASK,
        "run_dir": str(tmp_path / "run"),
        "port": 0,
        "set": LEARNER_SMALL,
        "preset": "cpu-small",
        "tensorboard": False,
        "train": False,
        "checkpoint_every": 10**9,
    }
    ls = LearnerServer(LearnConfig(**{**values, **overrides}))
    port = ls.start()
    method = "/tadpole.v1.LearnerService/PutEpisode"
    return Running(f"127.0.0.1:{port}", ls.server, method, act, ls.stop)


STARTERS: dict[str, Callable[..., Running]] = {
    "tadpole.v1.RewardService": start_reward,
    "tadpole.v1.VideoRewardService": start_video,
    "tadpole.v1.LearnerService": start_learner,
}
"""Each service of `proto_services()`, and how the project starts it."""

STARTER_WORK = {
    "tadpole.v1.RewardService": score,
    "tadpole.v1.VideoRewardService": score_clip,
    "tadpole.v1.LearnerService": act,
}


def test_every_service_has_a_starter():
    assert proto_services() == set(STARTERS)


def test_reflection_and_health_watch_take_the_watch_pool():
    assert f"/{reflection.SERVICE_NAME}/ServerReflectionInfo".split("/")[1] in REFLECTION_SERVICES
    assert pool_of(f"/{reflection.SERVICE_NAME}/ServerReflectionInfo") == "watch"
    assert pool_of("/grpc.health.v1.Health/Watch") == "watch"
    assert pool_of("/grpc.health.v1.Health/Check") == "quick"
    assert (
        pool_of("/tadpole.v1.RewardService/GetInfo", ["/tadpole.v1.RewardService/GetInfo"])
        == "quick"
    )
    assert pool_of("/tadpole.v1.RewardService/Score") == "work"


def test_every_grpc_server_in_the_package_is_built_by_the_builder():
    """No `grpc.server(` outside the builder: a new server cannot skip its guards. The one
    other is `tadpole bench batching`'s bare echo server, which measures grpcio itself without
    the project's code (so it must not have it); it binds to the loopback only."""
    package = Path(tadpole.protos.__file__).parents[1]
    builders = sorted(
        p.relative_to(package).as_posix()
        for p in package.rglob("*.py")
        if "grpc.server(" in p.read_text() and "protos" not in p.parts
    )
    assert builders == ["benchmarks/batching.py", "common/grpc_server.py"]
    bench = (package / "benchmarks" / "batching.py").read_text()
    assert bench.count("grpc.server(") == 1
    assert re.findall(r"add_insecure_port\((.*)\)", bench) == ['"127.0.0.1:0"']


@pytest.fixture(params=sorted(STARTERS))
def service(request, tmp_path) -> Iterator[Running]:
    running = STARTERS[request.param](tmp_path)
    yield running
    running.stop()


# -- garbage bytes ----------------------------------------------------------------------------


def rss_kb() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") // 1024


def test_garbage_bytes_are_invalid_argument_and_cost_no_memory(service, caplog):
    """Before: the learner answered INTERNAL, leaked about 16 KB and logged ~6 lines per call."""
    with grpc.insecure_channel(service.address) as channel:
        raw = channel.unary_unary(service.garbage_method)  # bytes in, bytes out

        def calls(n: int) -> None:
            for i in range(n):
                with pytest.raises(grpc.RpcError) as e:
                    raw(b"\xff\xff\xff" + i.to_bytes(4, "little"), timeout=30)
                assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT, e.value.details()
                assert "not a valid protobuf message" in e.value.details()

        calls(300)  # warm-up: grpcio's pools and caches
        with caplog.at_level(logging.INFO):
            before = rss_kb()
            n = 1500
            calls(n)
            per_call = (rss_kb() - before) / n
        service.work(channel)  # still serving
    print(f"{service.garbage_method}: {per_call:.3f} KB of RSS per garbage call")
    assert per_call < 4.0  # before: 16-19 KB
    noisy = [r for r in caplog.records if r.exc_info or r.levelno >= logging.WARNING]
    assert not noisy, [r.getMessage() for r in noisy[:3]]


def test_an_unparseable_video_stream_message_is_invalid_argument(tmp_path):
    running = start_video(tmp_path)
    try:
        with grpc.insecure_channel(running.address) as channel:
            raw = channel.stream_stream("/tadpole.v1.VideoRewardService/ScoreVideo")
            with pytest.raises(grpc.RpcError) as e:
                list(raw(iter([b"\xff\xff"]), timeout=60))
    finally:
        running.stop()
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT


# -- bind policy ------------------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(STARTERS))
def test_binding_beyond_loopback_without_a_token_is_refused(name, tmp_path):
    with pytest.raises(ValueError, match="refusing to listen on 0.0.0.0 without a token"):
        STARTERS[name](tmp_path, host="0.0.0.0")
    assert not (tmp_path / "run").exists()  # refused before the learner loaded anything


@pytest.mark.parametrize("command", ["serve", "learn"])
def test_serve_and_learn_refuse_an_open_address_in_one_line(command, tmp_path):
    argv = {
        "serve": ["serve", "--scorer", "mock"],
        "learn": ["learn", "--task", LEARNER_TASK, "--run-dir", str(tmp_path / "run")],
    }[command]
    env = clean_env()
    out = subprocess.run(
        [*TADPOLE, *argv, "--host", "0.0.0.0", "--port", "0"],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert out.returncode == 2, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "refusing to listen on 0.0.0.0 without a token" in lines[0]
    assert "--insecure-no-token" in lines[0]


# -- open streams do not shut out the work ----------------------------------------------------


def _silent(release: threading.Event) -> Iterator[bytes]:
    release.wait(120)
    yield from ()


def test_open_watch_and_reflection_streams_do_not_shut_out_work(service):
    """Before: 64 Health/Watch or 64 reflection streams (no token needed) filled the 64
    concurrent RPCs, and 0 of 298 Score and health Check calls succeeded."""
    release = threading.Event()
    watch_slots = service.server.slots["watch"]
    with (
        grpc.insecure_channel(service.address) as hostile,
        grpc.insecure_channel(service.address) as good,
    ):
        health = health_pb2_grpc.HealthStub(hostile)
        watches = [
            health.Watch(health_pb2.HealthCheckRequest(service=""), timeout=120) for _ in range(64)
        ]
        reflection_method = f"/{reflection.SERVICE_NAME}/ServerReflectionInfo"
        reflect = hostile.stream_stream(reflection_method)
        reflections = [reflect(_silent(release), timeout=120) for _ in range(64)]
        try:
            for w in watches:  # each answers its first status, or is refused at once
                try:
                    next(w)
                except grpc.RpcError as e:
                    assert e.code() == grpc.StatusCode.RESOURCE_EXHAUSTED, e.details()
            until = time.monotonic() + 60
            while watch_slots.in_use + watch_slots.refused < 128:  # every stream answered
                assert time.monotonic() < until, "the streams were not all answered"
                time.sleep(0.05)
            assert (watch_slots.in_use, watch_slots.refused) == (
                watch_slots.limit,
                128 - watch_slots.limit,
            )
            check = health_pb2_grpc.HealthStub(good).Check

            def good_call(i: int) -> bool:
                try:
                    if i % 3 == 0:
                        check(health_pb2.HealthCheckRequest(service=""), timeout=30)
                    else:
                        service.work(good)
                    return True
                except grpc.RpcError:
                    return False

            with futures.ThreadPoolExecutor(8) as pool:
                served = list(pool.map(good_call, range(90)))
        finally:
            release.set()
            for w in watches:
                w.cancel()
            for r in reflections:
                r.cancel()
    fraction = sum(served) / len(served)
    print({k: (v.limit, v.in_use, v.refused) for k, v in service.server.slots.items()})
    print(f"served {fraction:.0%} of good calls beside 64 watch and 64 reflection streams")
    assert fraction >= 0.9


# -- SIGTERM of a real process, under load ----------------------------------------------------


def _argv(name: str, tmp_path: Path, port_file: Path) -> list[str]:
    common = ["--port", "0", "--port-file", str(port_file)]
    if name == "tadpole.v1.LearnerService":
        return [*TADPOLE, "learn", "--task", LEARNER_TASK, "--run-dir", str(tmp_path / "run")] + [
            "--preset", "cpu-small", "--no-tensorboard", "--no-train", *common,
        ]  # fmt: skip
    video = ["--video-scorer", "mock"] if name == "tadpole.v1.VideoRewardService" else []
    return [*TADPOLE, "serve", "--scorer", "mock", "--no-warmup", *video, *common]


def _bound_address(proc: subprocess.Popen[str], port_file: Path) -> str:
    """The server's address once its port file is there (the port file is its "listening");
    fails if the process exits first."""
    until = time.monotonic() + 300
    while not port_file.exists():  # a poll of a file the child writes: no event to wait on
        assert proc.poll() is None, proc.stdout.read() if proc.stdout else ""
        assert time.monotonic() < until, "the server did not start"
        time.sleep(0.05)
    return f"127.0.0.1:{int(port_file.read_text())}"


def _load(channel: grpc.Channel, work: Callable[[grpc.Channel], object], stop: threading.Event):
    while not stop.is_set():
        try:
            work(channel)
        except grpc.RpcError:
            if stop.is_set():
                return


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(STARTERS))
def test_sigterm_under_load_exits_0_within_grace_plus_2s(name, tmp_path):
    port_file = tmp_path / "port"
    env = clean_env()
    proc = subprocess.Popen(
        _argv(name, tmp_path, port_file),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
    )
    stop = threading.Event()
    try:
        address = _bound_address(proc, port_file)
        channel = grpc.insecure_channel(address)
        from tadpole.health import wait_serving

        wait_serving(channel, name, 300)
        work = STARTER_WORK[name]
        clients = [
            threading.Thread(target=_load, args=(channel, work, stop), daemon=True)
            for _ in range(8)
        ]
        for c in clients:
            c.start()
        work(channel)  # the load is on
        started = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(timeout=120)
        took = time.monotonic() - started
    finally:
        stop.set()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    out = proc.stdout.read() if proc.stdout else ""
    print(f"{name}: SIGTERM under load -> exit {code} in {took:.2f} s")
    assert code == 0, out[-2000:]
    assert took <= GRACE_S + 2.0, f"{took:.2f} s"
    assert "Traceback" not in out


# -- a signal caught by another thread still stops the process --------------------------------


def _tgkill(pid: int, tid: int, sig: int) -> None:
    """Send `sig` to one thread `tid` of process `pid` (Linux tgkill): the kernel's choice when
    it hands a process-directed signal to a thread other than the main one, made on purpose."""
    import ctypes

    libc = ctypes.CDLL(None, use_errno=True)
    if libc.syscall(234, pid, tid, sig) != 0:  # SYS_tgkill on x86-64
        raise OSError(ctypes.get_errno(), "tgkill")


def test_a_signal_another_thread_caught_still_ends_wait_stopped():
    """Python runs handlers in the main thread only; a signal delivered to another thread only
    flags it. An untimed Event.wait() in the main thread never looks at the flag."""
    from tadpole.common.signals import stop_on_signals, wait_stopped

    stop = threading.Event()
    restore = stop_on_signals(stop)
    ready = threading.Event()

    def other_thread() -> None:
        ready.wait()
        signal.pthread_kill(threading.get_ident(), signal.SIGTERM)

    try:
        thread = threading.Thread(target=other_thread)
        thread.start()
        ready.set()
        assert wait_stopped(stop, 60), "the SIGTERM caught by another thread was never handled"
        thread.join()
    finally:
        restore()


@pytest.mark.skipif(sys.platform != "linux" or os.uname().machine != "x86_64", reason="tgkill")
@pytest.mark.parametrize(
    "name",
    [
        pytest.param(n, marks=pytest.mark.slow) if n == "tadpole.v1.LearnerService" else n
        for n in sorted(STARTERS)
    ],
)
def test_sigterm_delivered_to_a_non_main_thread_still_exits_0(name, tmp_path):
    """Before: `tadpole serve` waited in an untimed Event.wait(); when the kernel handed SIGTERM
    to one of grpcio's threads, serve never stopped (CI killed it after 120 s; 1 run in about
    12 under load here). Here the signal goes to a non-main thread on purpose, every time."""
    port_file = tmp_path / "port"
    proc = subprocess.Popen(
        _argv(name, tmp_path, port_file),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=clean_env(),
    )
    try:
        with grpc.insecure_channel(_bound_address(proc, port_file)) as channel:
            from tadpole.health import wait_serving

            wait_serving(channel, name, 300)
        others = [int(t) for t in os.listdir(f"/proc/{proc.pid}/task") if int(t) != proc.pid]
        assert others, "the server runs no thread besides its main one"
        _tgkill(proc.pid, others[-1], signal.SIGTERM)
        code = proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    out = proc.stdout.read() if proc.stdout else ""
    assert code == 0, out[-2000:]
    assert "shutting down" in out and "Traceback" not in out


# -- what start-up made is frozen out of the collector ----------------------------------------

FREEZE_PROBE = """
import gc, os, sys, threading
import grpc
from pathlib import Path
from tadpole.cli import main
from tadpole.health import wait_serving
name, argv = sys.argv[1], sys.argv[2:]
port_file = Path(argv[argv.index("--port-file") + 1])
def probe():
    while not port_file.exists():
        threading.Event().wait(0.05)
    with grpc.insecure_channel(f"127.0.0.1:{int(port_file.read_text())}") as channel:
        wait_serving(channel, name, 300)
    print("frozen", gc.get_freeze_count(), flush=True)
    os._exit(0)
threading.Thread(target=probe, daemon=True).start()
main(argv)
"""


@pytest.mark.parametrize(
    "name",
    [
        pytest.param(n, marks=pytest.mark.slow) if n == "tadpole.v1.LearnerService" else n
        for n in sorted(STARTERS)
    ],
)
def test_a_serving_process_has_frozen_what_start_up_made(name, tmp_path):
    """Full collections walked every object of start-up (the model, the imports): a
    200-250 ms pause of every thread about every 1.5 s under load. Once serving, `tadpole
    serve` and `tadpole learn` have frozen them out of the collector."""
    argv = _argv(name, tmp_path, tmp_path / "port")[3:]  # after `python -m tadpole`
    out = subprocess.run(
        [sys.executable, "-c", FREEZE_PROBE, name, *argv],
        capture_output=True,
        text=True,
        env=clean_env(),
        timeout=300,
    )
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
    frozen = int(out.stdout.split("frozen", 1)[1].split()[0])
    assert frozen > 10_000, out.stdout  # the imports and the model, not a handful

"""Actor throughput: env steps/s of a real actor against a bare loop of the same work.

The actor steps K envs in lockstep and, per step, sends ONE Score request (K frames) to a
mock reward server on loopback (a `tadpole serve --scorer mock` subprocess) and ONE Act
request to a random learner (an in-process gRPC stand-in, `RandomLearner`). The bare loop
does the same env steps and renders with random actions and no service calls. Both run side
by side for each K and render quality, and the ratio is actor / bare (target >= 0.8 at K=8).

    tadpole bench actor [--env humanoid-stand] [--size 64] [--envs 1 4 8] [--rounds 3]

Software GL (Mesa llvmpipe) hands each frame to worker threads, and on a VM an idle vCPU
wakes slowly: any process that wakes every fraction of a millisecond (the actor's own gRPC
traffic does) made paper-quality renders up to 1.5x faster on the development machine. So a
ticker process that sleeps 0.2 ms at a time runs during both measurements (`--no-keep-awake`
turns it off), and neither side gets that speed-up alone.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np

_TICKER = "import time\nwhile True:\n    time.sleep(0.0002)"


def _random_learner_server(obs_dim: int, action_dim: int, task: str):
    """A gRPC LearnerService on a free loopback port that answers random actions."""
    from tadpole.protos import learner_pb2, learner_pb2_grpc

    SERVICE = learner_pb2.DESCRIPTOR.services_by_name["LearnerService"].full_name

    class RandomLearner(learner_pb2_grpc.LearnerServiceServicer):
        """A stand-in for the learner: uniform random actions, episodes acknowledged and
        dropped (nothing is stored: only the actor's side is being timed)."""

        def __init__(self) -> None:
            self._rng = np.random.default_rng(0)
            self._lock = threading.Lock()

        def GetInfo(self, request, context):
            return learner_pb2.LearnerInfo(
                version="bench", task=task, obs_dim=obs_dim, action_dim=action_dim
            )

        def Act(self, request, context):
            n = len(request.env_ids)
            with self._lock:
                actions = self._rng.uniform(-1, 1, (n, action_dim)).astype("<f4")
            return learner_pb2.ActResponse(
                actions=actions.tobytes(), shape=[n, action_dim], random=True
            )

        def PutEpisode(self, request, context):
            return learner_pb2.EpisodeAck(actor_id=request.actor_id, episode=request.episode)

    from tadpole.common.grpc_server import GrpcServer
    from tadpole.common.transport import Slots

    built = GrpcServer(
        host="127.0.0.1", port=0, guarded=(SERVICE,), work=Slots("learner calls", 4), quick=2
    )
    learner_pb2_grpc.add_LearnerServiceServicer_to_server(RandomLearner(), built.grpc)
    port = built.start()
    return built.grpc, f"127.0.0.1:{port}"


def _rate(marks: list[tuple[float, int]]) -> float:
    """Steps/s between the first and last (time, total steps) mark: whole lockstep steps."""
    (t0, s0), (t1, s1) = marks[0], marks[-1]
    return (s1 - s0) / (t1 - t0)


def _bare_rate(envs: list, seconds: float, min_steps: int, rng: np.random.Generator) -> float:
    """Env steps/s of `envs` stepped and rendered in lockstep, random actions, no calls.

    Each window starts fresh episodes, as the actor's do (render cost depends on the pose).
    """
    for env in envs:
        env.reset()
    marks = [(time.perf_counter(), 0)]
    while time.perf_counter() - marks[0][0] < seconds or len(marks) <= min_steps:
        for env in envs:
            _, _, terminated, truncated, _ = env.step(rng.uniform(-1, 1, env.action_space.shape))
            env.render_views()
            if terminated or truncated:
                env.reset()
        marks.append((time.perf_counter(), marks[-1][1] + len(envs)))
    return _rate(marks)


def _actor_rate(config, seconds: float, min_steps: int) -> float:
    """Env steps/s of a running Actor, from its first lockstep step on (connections warm)."""
    from tadpole.actor.process import Actor

    actor = Actor(config)
    stop = threading.Event()
    thread = threading.Thread(target=actor.run, args=(stop,), daemon=True)
    thread.start()
    try:
        until = time.monotonic() + 60
        while actor.stats.env_steps < config.num_envs:  # connected, GL contexts made
            if not thread.is_alive() or time.monotonic() > until:
                raise RuntimeError("the actor did not start stepping")
            time.sleep(0.001)
        marks = [(time.perf_counter(), actor.stats.env_steps)]
        while time.perf_counter() - marks[0][0] < seconds or len(marks) <= min_steps:
            steps = actor.stats.env_steps
            if steps != marks[-1][1]:
                marks.append((time.perf_counter(), steps))
            time.sleep(0.0005)
        return _rate(marks)
    finally:
        stop.set()
        thread.join(30)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="tadpole bench actor",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--env", default="humanoid-stand", help="task to step")
    p.add_argument("--size", type=int, default=64, help="frame side in pixels")
    p.add_argument("--envs", type=int, nargs="+", default=[1, 4, 8], help="values of K")
    p.add_argument(
        "--quality",
        nargs="+",
        default=["fast", "paper"],
        choices=["fast", "paper"],
        help="render qualities (default: %(default)s)",
    )
    p.add_argument("--seconds", type=float, default=0.75, help="seconds per timed window")
    p.add_argument("--min-steps", type=int, default=3, help="lockstep steps per window, at least")
    p.add_argument("--rounds", type=int, default=3, help="alternating windows of each")
    p.add_argument(
        "--keep-awake",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="run a 0.2 ms ticker process during both measurements (see the docstring)",
    )
    a = p.parse_args(argv)
    # The mock server stands in for a reward server on its own machine: one torch thread, so
    # its idle thread pool does not spin on the cores the actor and the bare loop are timed on.
    os.environ.setdefault("OMP_NUM_THREADS", "1")

    from tadpole.actor import rendering

    rendering.ensure_gl_backend()
    from tadpole.actor.config import ActorConfig
    from tadpole.actor.envs import make_env
    from tadpole.benchmarks.common import served

    probe = make_env(a.env, render_size=a.size)
    obs_shape, action_shape = probe.observation_space.shape, probe.action_space.shape
    assert obs_shape is not None and action_shape is not None  # Box spaces
    obs_dim, action_dim = obs_shape[0], action_shape[0]
    probe.close()
    learner, learner_address = _random_learner_server(obs_dim, action_dim, a.env)
    ticker = None
    if a.keep_awake:
        ticker = subprocess.Popen([sys.executable, "-c", _TICKER])
    rows = []
    rng = np.random.default_rng(0)
    try:
        with served("--scorer", "mock") as reward_address, tempfile.TemporaryDirectory() as tmp:
            for quality in a.quality:
                for k in a.envs:
                    config = ActorConfig(
                        env=a.env,
                        reward_server=reward_address,
                        learner=learner_address,
                        num_envs=k,
                        render_size=a.size,
                        render_quality=quality,  # type: ignore[arg-type]
                        eval_dir=tmp,
                        max_backlog=max(8, k),
                        log_every_s=0.0,
                    )
                    envs = [
                        make_env(a.env, seed=i, render_size=a.size, render_quality=quality)
                        for i in range(k)
                    ]
                    for env in envs:
                        env.reset()
                        env.render_views()  # GL contexts made before timing
                    bare_rates, actor_rates = [], []
                    for _ in range(a.rounds):  # A B A B ...: the machine's load drifts
                        bare_rates.append(_bare_rate(envs, a.seconds, a.min_steps, rng))
                        actor_rates.append(_actor_rate(config, a.seconds, a.min_steps))
                    for env in envs:
                        env.close()
                    rows.append(
                        (quality, k, statistics.median(bare_rates), statistics.median(actor_rates))
                    )
    finally:
        learner.stop(0)
        if ticker is not None:
            ticker.kill()
            ticker.wait()
    print(
        f"actor throughput: {a.env} at {a.size}x{a.size}, random actions, mock reward server "
        f"on loopback (OMP_NUM_THREADS={os.environ['OMP_NUM_THREADS']}), random learner over "
        f"gRPC; medians of {a.rounds} alternating windows of >= {a.seconds:g} s; "
        f"keep-awake ticker {'on' if a.keep_awake else 'off'}"
    )
    print(f"  {'quality':8} {'K':>3} {'bare loop':>12} {'actor':>12} {'ratio':>7}")
    for quality, k, bare, actor in rows:
        print(f"  {quality:8} {k:3d} {bare:8.1f} st/s {actor:8.1f} st/s {actor / bare:7.3f}")
    k8 = [r for r in rows if r[1] == 8]
    if k8:
        worst = min(actor / bare for _, _, bare, actor in k8)
        print(f"  worst ratio at K=8: {worst:.3f} (target >= 0.8)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

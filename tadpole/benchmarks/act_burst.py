"""Act latency while the learner trains: planning from a weights snapshot against planning
under the training lock (how the learner worked before issue 14), side by side in one run.

A real LearnerServer on loopback (cartpole-swingup, the cpu-small preset, one torch thread as
`tadpole run` gives it on a small CPU) receives random seed episodes; the moment the seed
phase ends, the training thread starts its catch-up burst (one update per env step so far).
One actor calls Act over gRPC throughout the burst; the latencies of those calls are the
figures. The baseline ("locked") is the same learner with each plan wrapped in the training
lock, so every Act waits for the update in progress, as before the fix. Rounds alternate.

    tadpole bench act-burst [--updates 150] [--rounds 2] [--threads 1]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import threading
import time
from typing import Any

TASK = "cartpole-swingup"  # 5-d states, 1-d actions
EPISODE = 50  # env steps per seed episode


def _percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(round(q / 100 * (len(ordered) - 1))))]


def burst(mode: str, updates: int, threads: int) -> tuple[list[float], float]:
    """Act latencies (s) during a catch-up burst of `updates` updates, and its updates/s."""
    import grpc
    import numpy as np

    from tadpole.common.episodes import Episode
    from tadpole.learner.process import LearnConfig, LearnerServer
    from tadpole.protos import learner_pb2, learner_pb2_grpc

    with tempfile.TemporaryDirectory() as run_dir:
        config = LearnConfig(
            task=TASK, run_dir=run_dir, port=0, preset="cpu-small", tensorboard=False,
            set=[f"seed_steps={updates}"], threads=threads, fsync=False,
            checkpoint_every=10**9,
        )  # fmt: skip
        server = LearnerServer(config)
        learner = server.learner
        if mode == "locked":  # the baseline: every plan waits for the update in progress
            plan = learner._plan

            def locked(items: Any, eval_mode: bool) -> Any:
                with learner._lock:
                    return plan(items, eval_mode)

            learner._plan = locked  # type: ignore[method-assign]
        port = server.start()
        channel = grpc.insecure_channel(f"127.0.0.1:{port}")
        stub = learner_pb2_grpc.LearnerServiceStub(channel)
        rng = np.random.default_rng(0)
        episodes = -(-updates // EPISODE)
        for i in range(episodes - 1):  # all but the last: still seeding
            learner.put_episode(_episode(Episode, rng, i))
        latencies: list[float] = []
        done = threading.Event()

        def actor() -> None:
            state = np.zeros((1, learner.obs_dim), "<f4")
            for i in range(10**9):
                if done.is_set():
                    return
                request = learner_pb2.ActRequest(
                    actor_id="bench", states=state.tobytes(), shape=[1, learner.obs_dim],
                    env_ids=[0], first=[i == 0], explore=True,
                )  # fmt: skip
                started = time.perf_counter()
                reply = stub.Act(request, timeout=600)
                if not reply.random:  # planned: the burst is on
                    latencies.append(time.perf_counter() - started)

        learner.put_episode(_episode(Episode, rng, episodes - 1))  # seeded: the burst starts
        started = time.perf_counter()
        thread = threading.Thread(target=actor)
        thread.start()
        target = learner.updates_due() + learner.updates
        while learner.updates < target:
            time.sleep(0.05)  # a benchmark's wait, not a test's
        elapsed = time.perf_counter() - started
        done.set()
        thread.join()
        channel.close()
        server.stop(0)
    return latencies, target / elapsed


def _episode(cls: Any, rng: Any, number: int) -> Any:
    import numpy as np

    return cls(
        actor_id="seed", episode=number, task=TASK, prompt="a pole pointing up",
        obs=rng.standard_normal((EPISODE + 1, 5)).astype(np.float32),
        action=rng.uniform(-1, 1, (EPISODE, 1)).astype(np.float32),
        reward=rng.random(EPISODE).astype(np.float32),
        text_reward=rng.random(EPISODE).astype(np.float32),
        gt_reward=rng.random(EPISODE).astype(np.float32),
        success=np.zeros(EPISODE, bool),
        view_rewards=rng.random((EPISODE, 1)).astype(np.float32),
    )  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="tadpole bench act-burst",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--updates", type=int, default=150, help="updates in each catch-up burst")
    p.add_argument("--rounds", type=int, default=2, help="alternating rounds of each mode")
    p.add_argument("--threads", type=int, default=1, help="the learner's torch threads")
    a = p.parse_args(argv)
    results: dict[str, list[float]] = {"locked": [], "snapshot": []}
    rates: dict[str, list[float]] = {"locked": [], "snapshot": []}
    for _ in range(a.rounds):
        for mode in ("locked", "snapshot"):
            latencies, rate = burst(mode, a.updates, a.threads)
            results[mode] += latencies
            rates[mode].append(rate)
    print(f"Act latency during a catch-up burst of {a.updates} updates (cartpole-swingup, "
          f"cpu-small, learner threads {a.threads}; {a.rounds} alternating rounds):")  # fmt: skip
    for mode, label in (("locked", "before: plan under the training lock"),
                        ("snapshot", "after: plan from a weights snapshot")):  # fmt: skip
        lat = results[mode]
        if not lat:
            print(f"  {label}: no planned Act calls during the burst")
            continue
        print(
            f"  {label}: {len(lat)} calls, p50 {statistics.median(lat) * 1e3:7.1f} ms, "
            f"p99 {_percentile(lat, 99) * 1e3:7.1f} ms, {statistics.median(rates[mode]):5.1f} "
            f"updates/s"
        )
    if results["locked"] and results["snapshot"]:
        print(
            f"  p99 ratio before/after: "
            f"{_percentile(results['locked'], 99) / _percentile(results['snapshot'], 99):.2f}x; "
            f"calls served during the burst: {len(results['snapshot'])} vs "
            f"{len(results['locked'])}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

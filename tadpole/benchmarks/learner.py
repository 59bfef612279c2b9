"""TD-MPC learner speed: gradient updates/s, and MPPI planning for 1 state against 8 states
batched, in the same run.

Random weights and random replay data at the paper's humanoid sizes (67 state values, 21
actions, 150-step episodes): speed does not depend on what the weights have learned. Runs
alternate (batch 1, batch 8, per-request loop, repeated) and medians are compared.

    tadpole bench learner [--preset humanoid] [--updates 5] [--rounds 3] [--batch 8]
                          [--device cpu] [--threads N]
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

HUMANOID_OBS, HUMANOID_ACT, HUMANOID_STEPS = 67, 21, 150  # dm_control humanoid, paper episodes
PLAN_STEP = 10**7  # past every schedule: the full horizon and the final std floor


def _timed(fn: Callable[[], object], sync: Callable[[], None]) -> float:
    started = time.perf_counter()
    fn()
    sync()
    return time.perf_counter() - started


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="tadpole bench learner",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--preset", default="humanoid", help="TD-MPC preset (default: humanoid)")
    p.add_argument("--updates", type=int, default=5, help="timed gradient updates")
    p.add_argument("--rounds", type=int, default=3, help="alternating planning rounds")
    p.add_argument("--batch", type=int, default=8, help="states planned together")
    p.add_argument("--device", default="cpu", help="torch device (cpu, cuda)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (unset: torch's)")
    p.add_argument(
        "--service-calls",
        type=int,
        default=4,
        help="Act calls per actor through a real LearnerService (0: skip that part)",
    )
    a = p.parse_args(argv)

    import numpy as np
    import torch

    from tadpole.learner.config import PRESETS
    from tadpole.learner.replay import ReplayBuffer
    from tadpole.learner.tdmpc import TDMPC

    if a.preset not in PRESETS:
        raise SystemExit(f"unknown preset {a.preset!r}; choose from {', '.join(PRESETS)}")
    cfg = PRESETS[a.preset]
    device = torch.device(a.device)
    if a.threads is not None:
        torch.set_num_threads(a.threads)

    def sync() -> None:
        if device.type == "cuda":
            torch.cuda.synchronize(device)

    agent = TDMPC(cfg, HUMANOID_OBS, HUMANOID_ACT, device=device, seed=0)
    rng = np.random.default_rng(0)
    replay = ReplayBuffer(
        cfg, HUMANOID_OBS, HUMANOID_ACT, episode_length=HUMANOID_STEPS, device=device
    )
    episodes = max(4, -(-cfg.batch_size // HUMANOID_STEPS) * 2)
    for _ in range(episodes):
        replay.add_episode(
            rng.standard_normal((HUMANOID_STEPS + 1, HUMANOID_OBS)).astype(np.float32),
            rng.uniform(-1, 1, (HUMANOID_STEPS, HUMANOID_ACT)).astype(np.float32),
            rng.standard_normal(HUMANOID_STEPS).astype(np.float32),
        )

    # Gradient updates.
    agent.update(replay, step=0)  # warm-up
    sync()
    elapsed = _timed(lambda: [agent.update(replay, step=i) for i in range(a.updates)], sync)
    updates_per_s = a.updates / elapsed

    # Planning: batch 1 (one request at a time) and batch N, alternating.
    obs = torch.randn(a.batch, HUMANOID_OBS, generator=torch.Generator().manual_seed(0))
    obs = obs.to(device)
    runs: dict[str, Callable[[], object]] = {
        "batch 1": lambda: agent.plan(obs[:1], step=PLAN_STEP, eval_mode=False),
        f"batch {a.batch}": lambda: agent.plan(obs, step=PLAN_STEP, eval_mode=False),
    }
    actions = {"batch 1": 1, f"batch {a.batch}": a.batch}
    for fn in runs.values():
        fn()  # warm-up
    sync()
    seconds: dict[str, list[float]] = {k: [] for k in runs}
    for _ in range(a.rounds):
        for name, fn in runs.items():
            seconds[name].append(_timed(fn, sync))
    med = {k: statistics.median(v) for k, v in seconds.items()}
    per_action = {k: med[k] / actions[k] for k in runs}
    batched = f"batch {a.batch}"

    print(
        f"TD-MPC learner: preset {a.preset} ({cfg.iterations} iterations, "
        f"{cfg.num_samples}+{cfg.num_pi_trajs} samples, horizon {cfg.horizon}, "
        f"mlp {cfg.mlp_dim}, latent {cfg.latent_dim}, batch {cfg.batch_size}) on "
        f"{device} ({torch.get_num_threads()} threads); humanoid sizes "
        f"{HUMANOID_OBS}/{HUMANOID_ACT}"
    )
    print(f"  updates:       {updates_per_s:8.2f} updates/s ({a.updates} timed)")
    for name in runs:
        print(
            f"  plan {name:<12} {med[name] * 1e3:8.1f} ms per call, "
            f"{1.0 / per_action[name]:7.2f} actions/s (median of {a.rounds})"
        )
    print(
        f"  batching gain: {per_action['batch 1'] / per_action[batched]:8.2f}x actions/s, "
        f"{batched} vs batch 1"
    )
    if a.service_calls:
        act_service(a.preset, a.device, a.batch, a.service_calls, a.threads or 0)
    return 0


def act_service(preset: str, device: str, actors: int, calls: int, threads: int) -> None:
    """`Act` over gRPC on loopback: one actor alone, then `actors` actors at once (batched by
    the learner's DynamicBatcher into shared MPPI calls). Latency per call and actions/s."""
    import tempfile
    import threading

    import grpc
    import numpy as np

    from tadpole.learner.process import LearnConfig, LearnerServer
    from tadpole.protos import learner_pb2, learner_pb2_grpc

    with tempfile.TemporaryDirectory() as run_dir:
        config = LearnConfig(
            task="humanoid-stand", run_dir=run_dir, port=0, preset=preset, device=device,
            set=["seed_steps=1"], train=False, tensorboard=False, threads=threads,
            act_delay_ms=5.0,
        )  # fmt: skip
        server = LearnerServer(config)
        port = server.start()
        channel = grpc.insecure_channel(f"127.0.0.1:{port}")
        stub = learner_pb2_grpc.LearnerServiceStub(channel)
        obs_dim = server.learner.obs_dim
        state = np.zeros((1, obs_dim), "<f4").tobytes()

        def actor(name: str, latencies: list[float]) -> None:
            for i in range(calls):
                request = learner_pb2.ActRequest(
                    actor_id=name, states=state, shape=[1, obs_dim], env_ids=[0],
                    first=[i == 0], explore=True,
                )  # fmt: skip
                started = time.perf_counter()
                stub.Act(request, timeout=600)
                latencies.append(time.perf_counter() - started)

        server.learner.env_steps = PLAN_STEP  # past seeding and every schedule (full horizon)
        actor("warm-up", [])
        results = {}
        for n in (1, actors):
            latencies: list[float] = []
            before = server.servicer.batcher.stats.batches
            threads_ = [
                threading.Thread(target=actor, args=(f"actor-{i}", latencies)) for i in range(n)
            ]
            started = time.perf_counter()
            for t in threads_:
                t.start()
            for t in threads_:
                t.join()
            elapsed = time.perf_counter() - started
            calls_made = server.servicer.batcher.stats.batches - before
            results[n] = (n * calls / elapsed, statistics.median(latencies), n * calls / calls_made)
        channel.close()
        server.stop(0)
    print(f"  Act over gRPC (humanoid-stand, preset {preset}, {calls} calls per actor):")
    for n, (rate, latency, per_call) in results.items():
        print(
            f"    {n} actor(s): {rate:7.2f} actions/s, median latency {latency * 1e3:8.1f} ms, "
            f"{per_call:4.1f} states per MPPI call"
        )
    print(f"    batching gain: {results[actors][0] / results[1][0]:.2f}x actions/s")


if __name__ == "__main__":
    raise SystemExit(main())

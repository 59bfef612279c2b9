"""The learner process (`tadpole learn`): TD-MPC behind the LearnerService protocol.

- `Act` plans for every actor at once: requests from many actors are queued in the same
  `DynamicBatcher` the reward server uses and planned in one batched MPPI call. Each
  (actor, env) keeps its own warm-start plan. Until `seed_steps` environment steps have been
  received, training actions are uniform random (the official TD-MPC seeding). Planning
  never waits for training: it uses a frozen copy of the model that the training thread
  swaps in after every update (at most one update behind), with its own generator.
- `PutEpisode` appends the episode to the on-disk episode log (fsynced) and only then
  acknowledges it; an (actor, episode) pair already in the log is acknowledged as a duplicate
  and not stored again. Evaluation episodes are logged and reported but not trained on.
- Every `eval_freq` env steps an evaluation round asks actors (through the acks) for
  `eval_episodes` evaluation episodes; each round's success rate and episode count go to
  `eval.csv` (see `Evaluations`). No updates are made past `train_steps`.
- A training thread does `updates_per_step` gradient updates per environment step received,
  once `seed_steps` are in (so the first update pass catches up on the seed data, as the
  official loop does). Checkpoints (model, optimisers, schedules, counters, replay
  priorities, RNG state) are written every `checkpoint_every` env steps and at shutdown, as
  versioned folders switched to by one atomic rename (a kill at any point leaves a whole
  one). On start, a run folder with a log is resumed: the replay buffer is rebuilt from the
  log and the agent from the newest checkpoint, so a killed learner loses nothing it
  acknowledged. If the training thread dies, health turns NOT_SERVING and the process exits
  with code 1, for its supervisor to restart it.
- `--token` (or `TADPOLE_TOKEN`) and `--tls-cert/--tls-key` guard LearnerService as they
  guard the reward server (`tadpole.common.auth`); health stays open.
- Metrics go to `metrics.csv` and TensorBoard in the run folder.

`python -m tadpole.learner.process --task cartpole-swingup --run-dir runs/x` or `tadpole learn`.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import sys
import threading
import time
from pathlib import Path

from tadpole.common.auth import TOKEN_ENV, read_tls_files, validate_token
from tadpole.common.collector import freeze_startup_objects
from tadpole.common.grpc_server import (
    GrpcServer,
    allow_open_from_env,
    check_bind,
    exit_now,
    write_port_file,
)
from tadpole.common.signals import stop_on_signals, wait_stopped
from tadpole.common.transport import Slots
from tadpole.config import parse
from tadpole.learner.config import LearnConfig
from tadpole.learner.core import Learner
from tadpole.learner.servicer import SERVICE_NAME, LearnerServicer
from tadpole.protos import learner_pb2_grpc

log = logging.getLogger(__name__)

LEARNER_WORK_CALLS = 28
"""Act and PutEpisode calls in progress at once; more are refused (RESOURCE_EXHAUSTED)."""
LEARNER_QUICK_CALLS = 4
"""Health checks and GetInfo calls in progress at once, apart from the work calls."""


class LearnerServer:
    """The learner, its gRPC server (with health) and its training thread."""

    def __init__(self, config: LearnConfig):
        self.config = config
        # the one server builder (bind policy first: nothing is loaded for a refused address)
        self.server = GrpcServer(
            host=config.host,
            port=config.port,
            guarded=(SERVICE_NAME,),
            work=Slots("learner calls", LEARNER_WORK_CALLS),
            quick=LEARNER_QUICK_CALLS,
            token=config.token,
            allow_open=config.insecure_no_token,
            tls_cert=config.tls_cert,
            tls_key=config.tls_key,
            max_message_bytes=int(config.max_message_mb * 2**20),
            quick_methods=(f"/{SERVICE_NAME}/GetInfo",),
            thread_prefix="tadpole-learn",
        )
        self.grpc, self.health = self.server.grpc, self.server.health
        self.learner = Learner(config)
        self.servicer = LearnerServicer(self.learner, config)
        learner_pb2_grpc.add_LearnerServiceServicer_to_server(self.servicer, self.grpc)
        self.server.enable_reflection()
        self._stop = threading.Event()
        self.failed = threading.Event()
        """Set when the training thread died: health is NOT_SERVING and `run` exits with 1."""
        self.failure: BaseException | None = None
        self._trainer = threading.Thread(target=self._train, name="tadpole-train", daemon=True)
        self.port = 0

    def start(self) -> int:
        self.port = self.server.start()
        self.server.set_health(True)
        self._trainer.start()
        return self.port

    def _train(self) -> None:
        try:
            while not self._stop.is_set():
                if self.learner.updates_due() > 0:
                    self.learner.train_step()
                else:
                    self.learner.wait_for_data(0.2)
                self.learner.maybe_checkpoint()
        except Exception as e:
            # A learner that no longer learns must say so and go: health turns NOT_SERVING
            # and `run` exits non-zero, so the supervisor (compose, Ray, the runner) restarts
            # it from its checkpoint and episode log.
            log.exception("the training thread failed; the learner stops")
            self.failure = e
            self.server.set_health(False)
            self.failed.set()

    def stop(self, grace: float = 2.0) -> bool:
        """Stop serving (bounded: `GrpcServer.stop`), finish the current update, write a final
        checkpoint. False if grpcio did not confirm its stop (leave with os._exit then)."""
        # past the grace, fail the plans Act calls still wait on, so their handlers return
        clean = self.server.stop(grace, after_grace=lambda: self.servicer.batcher.close(0.0))
        self.servicer.batcher.close()
        self._stop.set()
        self.learner.wake()
        self._trainer.join(60)
        if not self.failed.is_set():  # after a failed update the agent may be half-updated
            self.learner.checkpoint()
        self.learner.close()
        return clean


def run(config: LearnConfig, stop: threading.Event | None = None) -> int:
    server = LearnerServer(config)
    port = server.start()
    freeze_startup_objects()  # the agent and replay are loaded: they live as long as the process
    write_port_file(config.port_file, port)
    lr = server.learner
    print(
        f"tadpole learn: {config.task} on {config.host}:{port} ({lr.obs_dim}-d states, "
        f"{lr.action_dim}-d actions, {lr.episode_steps} steps/episode); run folder "
        f"{config.run_dir}; {lr.log_records} episodes and {lr.env_steps} env steps on record; "
        f"torch threads {lr.threads[0]} intra-op, {lr.threads[1]} inter-op ({lr.threads[2]})",
        flush=True,
    )
    stop = stop or threading.Event()
    stop_on_signals(stop)
    last = 0.0
    while not wait_stopped(stop, 1.0) and not server.failed.is_set():
        if config.exit_when_trained and lr.trained:
            break
        if time.monotonic() - last > 10:
            last = time.monotonic()
            s = lr.status()
            print(
                f"tadpole learn: {s['env_steps']:.0f} env steps, {s['episodes']:.0f} episodes, "
                f"{s['updates']:.0f} updates ({s['updates_per_s']:.1f}/s)",
                flush=True,
            )
    if server.failed.is_set():
        print(
            f"tadpole learn: the training thread failed ({server.failure!r}); exiting with "
            f"code 1 (restart me: I resume from the last checkpoint and the episode log)",
            file=sys.stderr,
            flush=True,
        )
        server.stop()
        return 1
    print("tadpole learn: shutting down (final checkpoint)", flush=True)
    server.stop()
    if config.exit_when_trained and not stop.is_set():
        _final_plot(Path(config.run_dir))
    return 0


def _final_plot(run_dir: Path) -> None:
    from tadpole.common.plot import plot

    out = plot(run_dir)
    print(f"tadpole learn: step budget done; plot {out}", flush=True)


def main(argv: list[str] | None = None) -> int:
    config = parse(LearnConfig, sys.argv[1:] if argv is None else argv, prog="tadpole learn")
    logging.basicConfig(level=config.log_level.upper())
    if config.token is None and os.environ.get(TOKEN_ENV):  # read once, here at the entry point
        config = dataclasses.replace(config, token=os.environ[TOKEN_ENV])
    if allow_open_from_env():
        config = dataclasses.replace(config, insecure_no_token=True)
    try:
        if config.token is not None:
            validate_token(config.token)
        read_tls_files(config.tls_cert, config.tls_key)
        check_bind(config.host, config.token, config.insecure_no_token, "drive the learner")
    except ValueError as e:
        print(f"tadpole learn: {e}", file=sys.stderr)
        return 2
    exit_now(run(config))  # stopped in order (checkpoint written): skip the slow teardown
    return 0  # not reached


if __name__ == "__main__":
    raise SystemExit(main())

"""`tadpole run`: the whole system from one config, with a backend to start the processes.

It starts `reward_replicas` reward servers, the learner and `actors` actor processes (as local
children on loopback, or as Ray actors with `--ray`), shows live progress, and leaves a run
folder:

    RUN_DIR/run.json          the resolved plan (what `--resume` reads back)
    RUN_DIR/metrics.csv       one row per episode (train and eval), written by the learner
    RUN_DIR/tensorboard/      TensorBoard events
    RUN_DIR/eval.csv          one row per evaluation round: success rate over its episodes
    RUN_DIR/checkpoint/       the learner's latest checkpoint (a link to checkpoint-N/);
                              episodes.log its episode log
    RUN_DIR/videos/           evaluation videos (mp4)
    RUN_DIR/plot.png          text reward and ground-truth return over env steps
    RUN_DIR/logs/*.log        each process's output

The learner owns "done": the run trains until the learner says its env steps are in and the
updates it owes for them are done, then stops the actors and runs the final evaluation
(`plan.eval_episodes` episodes) before it stops the learner and the servers. Ctrl-C (or
SIGTERM) is honoured in every wait (start-up, training, the final evaluation): the actors
stop first (each drops or finishes its in-flight episode and flushes what the learner has not
acknowledged), then the learner (final checkpoint), then the reward servers.
`tadpole run --resume RUN_DIR` continues a run where it stopped, with the flags given anew.
"""

from __future__ import annotations

import dataclasses
import json
import signal
import sys
import threading
import time
from pathlib import Path

from tadpole.common.extras import check_installed
from tadpole.common.signals import stop_on_signals, wait_stopped
from tadpole.config import parse
from tadpole.job import report
from tadpole.job.backend import Backend, Interrupted, LearnerWatch, RunFailed
from tadpole.job.checks import check_config
from tadpole.job.plan import (
    Plan,
    RunConfig,
    make_plan,
    resume_plan,
    saved_config,
    tdmpc_config,
)
from tadpole.job.progress import Progress
from tadpole.job.report import say


def execute(plan: Plan, run_dir: Path, backend: Backend | None = None) -> int:
    """Run the plan to its end with `backend` (default: local processes)."""
    from tadpole.job.local import LocalBackend

    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "run.json").write_text(json.dumps(dataclasses.asdict(plan), indent=2) + "\n")
    cfg = saved_config(plan)
    total = int(cfg.steps or 0)  # make_plan / resume_plan set it
    seed_steps = int(tdmpc_config(cfg, plan.preset).seed_steps)
    report.opening(plan, run_dir, seed_steps)
    backend = backend if backend is not None else LocalBackend(plan, run_dir)
    for line in backend.describe():
        say(line)
    stop = threading.Event()
    restore_signals = stop_on_signals(stop)
    code, watch, progress = 0, None, None
    try:
        backend.start(stop)
        watch = LearnerWatch(backend.learner_address)
        watch.poll()
        if plan.incarnation:  # what the resumed run holds, as its learner tells it
            if watch.steps >= total:
                say(f"note: the run holds {watch.steps} env steps already and --steps is "
                    f"{total}: no more are collected; the learner finishes the updates it "
                    f"owes")  # fmt: skip
            updates = int(watch.info.updates) if watch.info is not None else 0
            report.seeding_note(total, seed_steps, updates)
        views = len(cfg.cameras.split(",")) if cfg.cameras else 1
        progress = Progress(run_dir, total, watch.steps, views, cfg.progress)
        training = True
        while not watch.trained:
            if wait_stopped(stop, 1.0):
                raise Interrupted("interrupted")
            backend.poll()
            progress.update(watch.poll())
            if training and watch.steps >= total:  # the learner takes no more: stop acting
                training = False
                backend.stop_actors()
        progress.close()
        info = watch.info
        say(f"training done: {info.env_steps} env steps, {info.updates} updates (the "
            f"learner's count); final evaluation ({plan.eval_episodes} episode(s))")  # fmt: skip
        if training:
            backend.stop_actors()  # stop training first so evaluation sees the final model
        backend.evaluate(stop)
    except Interrupted:
        print("\ntadpole run: interrupted; stopping cleanly", flush=True)
        code = 130
    except (RunFailed, TimeoutError) as e:
        print(f"tadpole run: {e}", file=sys.stderr, flush=True)
        code = 1
    finally:
        if progress is not None:
            progress.close()
        if watch is not None:
            watch.close()
        codes = backend.stop()
        restore_signals()
    # -SIGTERM: our stop reached a child before it set its handler (an actor stopped as it
    # starts, on a resume that holds its steps already): it had done nothing to flush
    bad = {name: c for name, c in codes.items() if c not in (0, None, -signal.SIGTERM)}
    if bad and code == 0:
        print(f"tadpole run: processes exited uncleanly: {bad}", file=sys.stderr)
        code = 1
    report.closing(run_dir, cfg.task)
    return code


def main(argv: list[str] | None = None) -> int:
    argv = list(argv if argv is not None else sys.argv[1:])
    config = parse(RunConfig, argv, prog="tadpole run")
    check_installed(("matplotlib", "tqdm"), "tadpole run")  # the end's plot, the bar: say it now
    try:  # nothing has started and no run folder exists yet
        plan, run_dir, backend = prepare(config, argv)
    except (ValueError, FileNotFoundError) as e:  # FileNotFoundError: ModelNotFoundError
        print(f"tadpole run: {e}", file=sys.stderr)
        return 2
    return execute(plan, run_dir, backend)


def prepare(config: RunConfig, argv: list[str]) -> tuple[Plan, Path, Backend | None]:
    """The plan, the run folder and the backend (None: local), every value checked;
    ValueError (one line) for a bad one, before anything starts or is written."""
    plan: Plan | None = None
    if config.resume:
        run_dir = Path(config.resume)
        if not (run_dir / "run.json").exists():
            raise ValueError(f"{run_dir} has no run.json to resume")
        plan = resume_plan(run_dir, argv)
        config = saved_config(plan)
    else:
        check_config(config)
        tdmpc_config(config, config.preset or "")  # a bad --set item
        stamp = time.strftime("%Y%m%d-%H%M%S")
        run_dir = Path(config.run_dir or f"runs/{config.task}-{stamp}")
        if (run_dir / "run.json").exists():
            raise ValueError(f"{run_dir} holds a run; use --resume {run_dir}")
    if not config.ray:
        return plan or make_plan(config), run_dir, None
    # --ray ADDRESS: the same plan and run folder, with Ray placing the processes
    from tadpole.job.resources import default_resources, parse_resources

    requested = parse_resources(config.resources)
    try:
        from tadpole.job import ray_backend
    except ImportError:
        raise ValueError("--ray needs the 'ray' extra: pip install 'tadpole-rl[ray]'") from None
    resources = {**default_resources(ray_backend.connect(config.ray)), **requested}
    if plan is None:
        plan = make_plan(config, cuda=any(r.get("GPU", 0) > 0 for r in resources.values()))
    return plan, run_dir, ray_backend.RayBackend(plan, run_dir, resources)


if __name__ == "__main__":
    raise SystemExit(main())

"""Placement checked up front (tadpole.job.ray_fit) and the Ray flags' own checks, no Ray needed
(with issue 24's small defects: --resources without --ray, a progress line past its total).

The two-node tests in test_ray.py run the same checks against a real cluster.
"""

from __future__ import annotations

import io

import pytest

from tadpole.job.checks import check_counts
from tadpole.job.plan import RunConfig
from tadpole.job.progress import Progress
from tadpole.job.ray_fit import fmt, live_nodes, place, shortfall
from tadpole.protos import learner_pb2

HEAD = {"CPU": 2.0, "head_node": 1.0, "memory": 8e9}
WORKER = {"CPU": 3.0, "cpu_node": 3.0, "memory": 8e9}
NODES = {"head": HEAD, "worker": WORKER}


def job(replicas: int, reward: dict, learner: dict, actors: int, actor: dict) -> dict:
    out = {f"reward-{i}": reward for i in range(replicas)} | {"learner": learner}
    return out | {f"actor-{i}": actor for i in range(actors)}


def test_a_job_that_fits_places_every_process_and_says_nothing():
    requests = job(1, {"CPU": 0.5, "head_node": 0.5}, {"CPU": 1, "head_node": 0.5}, 3,
                   {"CPU": 1, "cpu_node": 1})  # fmt: skip
    assert shortfall(requests, NODES) is None
    where = place(requests, NODES)
    assert {where[n] for n in ("reward-0", "learner")} == {"head"}
    assert {where[f"actor-{i}"] for i in range(3)} == {"worker"}


@pytest.mark.parametrize(
    "requests, expected",
    [
        # the example: 2 replicas at head_node=0.6 on a head that has 1
        (job(2, {"CPU": 0.5, "head_node": 0.6}, {"CPU": 0.5}, 1, {"CPU": 1}),
         "the job asks for head_node=1.2 in all (reward 2 x 0.6); the cluster has head_node=1"),
        # a resource no node offers at all (the README's GPUs on a CPU cluster)
        (job(1, {"GPU": 1}, {"GPU": 1}, 1, {"CPU": 1}),
         "the job asks for GPU=2 in all (reward 1, learner 1); the cluster has GPU=0: no node "
         "offers GPU"),
        # enough in all, but more than any one node has
        (job(1, {"CPU": 0.5}, {"CPU": 4}, 0, {}),
         "learner asks for CPU=4 on one node; the most any node has is 3"),
        # enough in all and on each node, but not on the same nodes at once
        (job(1, {"CPU": 1.6}, {"CPU": 1.6}, 1, {"CPU": 1.6}),
         "reward-0 finds no node with CPU=1.6 free once actor-0, learner are placed (1 process "
         "without room)"),
    ],
    ids=["sum", "absent", "one-node", "packing"],
)  # fmt: skip
def test_an_unsatisfiable_job_is_named_in_one_line(requests, expected):
    assert shortfall(requests, NODES) == expected


def test_free_resources_and_live_nodes():
    nodes = [{"NodeID": "a", "Alive": True, "Resources": {"CPU": 2, "cpu_node": 2}},
             {"NodeID": "b", "Alive": False, "Resources": {"CPU": 8, "cpu_node": 8}}]  # fmt: skip
    assert live_nodes(nodes) == {"a": {"CPU": 2.0, "cpu_node": 2.0}}
    two = {"actor-0": {"CPU": 1, "cpu_node": 1}, "actor-1": {"CPU": 1, "cpu_node": 1}}
    assert shortfall(two, live_nodes(nodes)) is None
    three = two | {"actor-2": {"CPU": 1, "cpu_node": 1}}
    assert shortfall(three, live_nodes(nodes)) == (
        "the job asks for CPU=3, cpu_node=3 in all (actor-0, actor-1, actor-2); the cluster has "
        "CPU=2, cpu_node=2"
    )
    assert fmt({"cpu_node": 1, "CPU": 0.5, "GPU": 0}) == "CPU=0.5, cpu_node=1"


@pytest.mark.parametrize("ray", [None, "auto"])
def test_resources_without_ray_are_refused(ray):
    config = RunConfig(resources=["actor:CPU=2"], ray=ray)
    if ray:
        check_counts(config)
    else:
        with pytest.raises(ValueError, match="--resources .* needs --ray ADDRESS"):
            check_counts(config)


def test_the_progress_line_never_reads_past_the_total(tmp_path, capsys):
    """The learner counts the steps of every actor's last episode too (1599 of 1500): the
    line says 1500/1500."""
    progress = Progress(tmp_path, 1500, 0, stream=io.StringIO())  # no terminal: plain lines
    progress.update(learner_pb2.LearnerInfo(env_steps=1480, acted_steps=1599, seed_steps=80))
    (line,) = capsys.readouterr().out.splitlines()
    assert line.startswith("tadpole run: 1500/1500 env steps | "), line

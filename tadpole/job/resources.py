"""Resource requests per role and where the processes run: the Ray backend's plain parts
(no Ray needed to read or test them)."""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path
from typing import Any

ROLES = ("reward", "learner", "actor")


def parse_resources(specs: Iterable[str]) -> dict[str, dict[str, float]]:
    """`ROLE:KEY=VALUE[,KEY=VALUE...]` -> {role: {key: value}}; keys CPU, GPU, memory, custom.

    >>> parse_resources(["reward:GPU=1,gpu_node=1", "actor:CPU=2"])
    {'reward': {'GPU': 1.0, 'gpu_node': 1.0}, 'actor': {'CPU': 2.0}}
    """
    out: dict[str, dict[str, float]] = {}
    for spec in specs:
        role, sep, rest = spec.partition(":")
        if not sep or role not in ROLES or not rest:
            raise ValueError(
                f"bad resource request {spec!r}: expected ROLE:KEY=VALUE[,KEY=VALUE] with ROLE "
                f"one of {', '.join(ROLES)} (e.g. reward:GPU=1 or actor:CPU=1,cpu_node=1)"
            )
        for item in rest.split(","):
            key, eq, value = item.partition("=")
            try:
                amount = float(value)
            except ValueError:
                amount = -1.0
            if not eq or not key or amount < 0:
                raise ValueError(f"bad resource {item!r} in {spec!r}: expected KEY=NUMBER >= 0")
            out.setdefault(role, {})[key] = amount
    return out


def default_resources(cluster: dict[str, float]) -> dict[str, dict[str, float]]:
    """One GPU each for the reward replicas and the learner where the cluster has GPUs."""
    accel = {"GPU": 1.0} if cluster.get("GPU", 0.0) >= 1.0 else {"CPU": 1.0}
    return {"reward": dict(accel), "learner": dict(accel), "actor": {"CPU": 1.0}}


def ray_options(request: dict[str, float]) -> dict[str, Any]:
    """A resource request as `ActorClass.options(...)` keywords."""
    custom = {k: v for k, v in request.items() if k not in ("CPU", "GPU", "memory")}
    options: dict[str, Any] = {
        "num_cpus": request.get("CPU", 0.0),
        "num_gpus": request.get("GPU", 0.0),
    }
    if "memory" in request:
        options["memory"] = request["memory"]
    if custom:
        options["resources"] = custom
    return options


def _order(name: str) -> tuple[str, int]:
    base, _, num = name.rpartition("-")
    return (base, int(num)) if num.isdigit() else (name, -1)


def scale_target(run_dir: Path) -> int | None:
    """The actor count `tadpole scale RUN --actors N` asked for, if any."""
    path = run_dir / "scale.json"
    if not path.exists():
        return None
    try:
        return int(json.loads(path.read_text())["actors"])
    except (ValueError, KeyError, TypeError):
        return None


def describe(placement: dict[str, dict[str, Any]], nodes: list[dict[str, Any]]) -> list[str]:
    """One line per process: where it runs and what the node offers."""
    by_id = {n["NodeID"]: n for n in nodes}
    lines = []
    for name in sorted(placement, key=_order):
        where = placement[name]
        node = by_id.get(where["node_id"], {})
        custom = sorted(
            k
            for k in node.get("Resources", {})
            if k not in ("CPU", "GPU", "memory", "object_store_memory")
            and not k.startswith("node:")
            and not k.startswith("accelerator_type")
        )
        port = f" port {where['port']}" if where.get("port") else ""
        port += f", restart {where['start']}" if where.get("start") else ""
        lines.append(
            f"{name} on node {where['node_id'][:8]} ({where['host']}){port}"
            + (f" [{', '.join(custom)}]" if custom else "")
        )
    return lines

"""Whether the job's processes fit a Ray cluster, and what is missing when they do not.

Plain functions over resource maps (no Ray needed to call or test them): the Ray backend asks
them before it starts anything, against the live nodes' resources, so that a request the
cluster cannot satisfy fails at once with the resource named, instead of leaving Ray actors
pending without a word; and again for processes waiting on a lost node.

    requests  {process name: {resource: amount}}  e.g. {"reward-0": {"CPU": 0.5, "gpu_node": 0.6}}
    nodes     {node id: {resource: amount}}        a node's total (or free) resources
"""

from __future__ import annotations

from collections import defaultdict

from tadpole.job.resources import _order

Resources = dict[str, float]


def fmt(request: Resources) -> str:
    """`CPU=1, cpu_node=1` (the resources a request asks for, in a stable order)."""
    return ", ".join(f"{k}={v:g}" for k, v in sorted(request.items()) if v) or "nothing"


def role(name: str) -> str:
    """reward-1 -> reward, actor-0.r1 -> actor, learner -> learner."""
    return name.split("-", 1)[0]


def _fits(request: Resources, free: Resources) -> bool:
    return all(free.get(k, 0.0) + 1e-9 >= v for k, v in request.items() if v)


def place(requests: dict[str, Resources], nodes: dict[str, Resources]) -> dict[str, str | None]:
    """First fit, largest request first: process name -> node id, or None where none fits."""
    free = {n: dict(r) for n, r in nodes.items()}
    out: dict[str, str | None] = {}
    for name in sorted(requests, key=lambda n: (-sum(requests[n].values()), _order(n))):
        request = requests[name]
        out[name] = node = next((n for n, f in free.items() if _fits(request, f)), None)
        if node is not None:
            for k, v in request.items():
                free[node][k] = free[node].get(k, 0.0) - v
    return out


def shortfall(
    requests: dict[str, Resources], nodes: dict[str, Resources], who: str = "the job asks"
) -> str | None:
    """None if every process fits the nodes at once; else one line naming the resource(s)."""
    placed = place(requests, nodes)
    homeless = sorted((n for n, where in placed.items() if where is None), key=_order)
    if not homeless:
        return None
    # 1. more of a resource than the whole cluster has
    asked: dict[str, float] = defaultdict(float)
    by_role: dict[str, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    for name, request in requests.items():
        for k, v in request.items():
            if v:
                asked[k] += v
                by_role[k][role(name)].append(v)
    offered = {k: sum(r.get(k, 0.0) for r in nodes.values()) for k in asked}
    over = [k for k in sorted(asked) if asked[k] > offered[k] + 1e-9]
    if over:
        if len(over) == 1:
            parts = ", ".join(_sum_of(r, amounts) for r, amounts in by_role[over[0]].items())
        else:
            parts = _names(sorted((n for n in requests if any(requests[n].get(k) for k in over)),
                                  key=_order))  # fmt: skip
        absent = [k for k in over if not offered[k]]
        none = f": no node offers {', '.join(absent)}" if absent else ""
        want = ", ".join(f"{k}={asked[k]:g}" for k in over)
        have = ", ".join(f"{k}={offered[k]:g}" for k in over)
        return f"{who} for {want} in all ({parts}); the cluster has {have}{none}"
    # 2. one process bigger than any node
    name = homeless[0]
    request = requests[name]
    for key, v in sorted(request.items()):
        most = max((r.get(key, 0.0) for r in nodes.values()), default=0.0)
        if v > most + 1e-9:
            return f"{name} asks for {key}={v:g} on one node; the most any node has is {most:g}"
    # 3. enough in all, but not on the same nodes at once
    others = sorted((n for n, where in placed.items() if where is not None), key=_order)
    many = "es" if len(homeless) > 1 else ""
    return (f"{name} finds no node with {fmt(request)} free once {_names(others)} are placed "
            f"({len(homeless)} process{many} without room)")  # fmt: skip


def _sum_of(role_: str, amounts: list[float]) -> str:
    if len(set(amounts)) == 1 and len(amounts) > 1:
        return f"{role_} {len(amounts)} x {amounts[0]:g}"
    return f"{role_} {sum(amounts):g}"


def _names(names: list[str], most: int = 4) -> str:
    if len(names) <= most:
        return ", ".join(names) or "nothing"
    return ", ".join(names[:most]) + f" and {len(names) - most} more"


def live_nodes(nodes: list[dict]) -> dict[str, Resources]:
    """`ray.nodes()` -> {node id: total resources} of the nodes that are alive."""
    return {n["NodeID"]: {k: float(v) for k, v in n.get("Resources", {}).items()}
            for n in nodes if n.get("Alive")}  # fmt: skip

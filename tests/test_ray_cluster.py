"""The tests' Ray cluster itself: two real nodes on loopback, tasks on both, nothing bound beyond 127.0.0.1."""

from __future__ import annotations

import os
from typing import Any

from mpcu.cluster.local import group_pids, listening_beyond_loopback
from mpcu.cluster.ray import connect


def test_two_nodes_on_loopback_run_tasks_on_both(ray_cluster: Any) -> None:
    ray = connect(ray_cluster.address)
    assert {n["NodeManagerAddress"] for n in ray.nodes() if n["Alive"]} == {"127.0.0.1"}
    assert sum(n["Alive"] for n in ray.nodes()) == 2
    where = ray.remote(lambda: (os.getpid(), ray.get_runtime_context().get_node_id()))
    on_head = ray.get(where.options(resources={"head": 1}).remote())
    on_worker = ray.get(where.options(resources={"worker": 1}).remote())
    assert on_head[1] != on_worker[1]  # two raylets
    pids = group_pids([p.pid for p in ray_cluster.nodes.values()])
    assert on_head[0] in pids and on_worker[0] in pids
    assert listening_beyond_loopback(pids) == []

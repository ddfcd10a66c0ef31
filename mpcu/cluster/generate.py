"""Generation's chunks as Ray tasks: ``mpcu generate --ray`` (:func:`mpcu.data.generate` with a :class:`RayExecutor`).

The driver samples every chunk's layouts and actions and writes every chunk, in order, exactly as locally; a task
gets one chunk's layouts and actions, builds the scene by name on its node (once per worker process: the scene and
its MuJoCo thread pool are kept for the next chunk) and returns the chunk's float32 object states. At most
``window`` chunks are in flight (default: twice the tasks the cluster can run at once), so the driver's memory
stays bounded by a few chunks however large the dataset; results are taken in chunk order. Closing the stream early
(a stop, a failure) cancels every outstanding task with ``ray.cancel``.

The file is byte-identical to a local run of the same seed and chunk size: MuJoCo's rollout of a scenario does not
depend on the thread count or on what the thread simulated before, and every node here runs the same MuJoCo build
(nodes on other CPUs or builds may differ in the last bits of floating point).
"""

from __future__ import annotations

import collections
import math
import time
from collections.abc import Iterable, Iterator
from types import ModuleType
from typing import Any

import numpy as np

from mpcu.data import ChunkJob, ChunkResult, simulate_chunk
from mpcu.envs import make_env
from mpcu.envs.base import Env, Layout
from mpcu.sim import Simulator
from mpcu.state import FloatArray

_SIMULATORS: dict[tuple[str, int], tuple[Env, Simulator]] = {}
"""Per Ray worker process: the scenes it has built, with their thread pools (reused by the next chunk)."""


class RayGenerationError(RuntimeError):
    """A generation task failed on the cluster (one line: what Ray said)."""


def simulate_on_node(env_name: str, nthread: int, layout: Layout, action: FloatArray) -> tuple[Any, str, float]:
    """The task's body: ``(states float32, this node's ID, seconds)`` of one chunk."""
    import ray

    start = time.perf_counter()
    key = (env_name, nthread)
    if key not in _SIMULATORS:
        env = make_env(env_name)
        _SIMULATORS[key] = (env, Simulator(env, nthread=nthread))
    env, sim = _SIMULATORS[key]
    states = simulate_chunk(env, sim, layout, action)
    return states, ray.get_runtime_context().get_node_id(), time.perf_counter() - start


def echo_on_node(payload: Any) -> str:
    """An empty task (its argument back is ignored): the per-task round trip the bench measures."""
    import ray

    return str(ray.get_runtime_context().get_node_id())


class RayExecutor:
    """Simulates chunks as Ray tasks of ``num_cpus`` CPUs (that many MuJoCo threads) on a connected cluster.

    ``options`` go to every task's ``.options()`` as they are (``resources``, ``label_selector``,
    ``scheduling_strategy``: where chunks may run); ``window`` is how many chunks may be in flight.
    """

    def __init__(self, ray: ModuleType, *, num_cpus: float = 1, window: int | None = None,
                 options: dict[str, Any] | None = None) -> None:
        if num_cpus <= 0:
            raise ValueError(f"num_cpus must be positive, got {num_cpus}")
        if window is not None and window <= 0:
            raise ValueError(f"window must be positive, got {window}")
        from mpcu.cluster.ray import check_fits

        self.ray, self.num_cpus, self.options = ray, num_cpus, dict(options or {})
        check_fits(ray, num_cpus=num_cpus, num_gpus=self.options.get("num_gpus", 0),
                   resources=self.options.get("resources"))
        self.nthread = max(1, math.floor(num_cpus))
        cpus = float(ray.cluster_resources().get("CPU", 1.0))
        self.window = window or max(2, 2 * math.floor(cpus / num_cpus))
        self._task = ray.remote(simulate_on_node).options(num_cpus=num_cpus, **self.options)

    def map(self, env: Env, jobs: Iterable[ChunkJob]) -> Iterator[ChunkResult]:
        ray = self.ray
        pending: collections.deque[tuple[ChunkJob, Any]] = collections.deque()
        todo = iter(jobs)
        try:
            while True:
                while len(pending) < self.window:
                    job = next(todo, None)
                    if job is None:
                        break
                    pending.append((job, self._task.remote(env.name, self.nthread, job.layout, job.action)))
                if not pending:
                    return
                job, ref = pending.popleft()
                try:
                    states, node, seconds = ray.get(ref)
                except ray.exceptions.RayError as exc:
                    first = str(exc).strip().splitlines()
                    raise RayGenerationError(f"chunk {job.index} failed on the Ray cluster: "
                                             f"{first[0] if first else type(exc).__name__}") from exc
                yield ChunkResult(job=job, states=np.asarray(states), node=node, simulate_s=float(seconds))
        finally:
            for _, ref in pending:
                ray.cancel(ref)


def node_names(ray: ModuleType) -> dict[str, str]:
    """Each alive node's ID -> its custom resource names (``head``, ``worker``, ...; a loopback cluster's names),
    or its address where it has none."""
    plain = {"CPU", "GPU", "memory", "object_store_memory"}
    out = {}
    for node in ray.nodes():
        if node["Alive"]:
            names = sorted(k for k in node["Resources"] if k not in plain and not k.startswith("node:"))
            out[node["NodeID"]] = ",".join(names) or node["NodeManagerAddress"]
    return out

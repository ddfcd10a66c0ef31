"""``mpcu bench --section ray``: generation on Ray against generation in this process, and as nodes are added.

Every cluster is a real loopback one (:class:`mpcu.cluster.local.RayCluster`: separate ``ray start`` nodes on this
machine's cores), so "nodes" share this machine's cores with each other and with the driver.

* (a) overhead on one machine: ``generate`` of ``n`` scenarios locally (every core, MuJoCo's threads) and as Ray
  tasks of one CPU on a one-node cluster of as many CPUs, same seed and chunk size (target: Ray / local <= 1.15);
  both files are compared byte for byte.
* (b) throughput as nodes are added: the same generation on a cluster of one and of two one-core worker nodes,
  tasks kept off the head by a label selector (target: two nodes / one node >= 1.7x).
* (c) the measured per-task overhead (an empty task's round trip; a one-scenario chunk's) and a model of throughput
  at more nodes. With ``k`` scenarios a chunk, ``t_c`` the seconds a node simulates one chunk, ``t_o`` the per-task
  overhead (scheduling, arguments and result through the object store) and ``t_d`` the driver's seconds per chunk
  (sampling the layouts and actions, writing the chunk), the driver keeping ``n`` one-core nodes busy (the window
  holds 2 chunks per node)::

      throughput(n) = k / max(t_d, (t_c + t_o) / n)      scenarios/s

  The nodes scale it linearly until ``n* = (t_c + t_o) / t_d``, where the driver's serial sampling and writing
  becomes the limit (``k / t_d``). On a real network ``t_o`` also carries the chunk's transfer (its bytes over the
  link), and the driver's link must take ``throughput(n)`` times a scenario's bytes (printed beside the model); the
  model is printed with the measured values beside the measured 1- and 2-node figures.

Runs before the timed ones warm every cluster's workers up (their first task imports the scene and MuJoCo); the
timed runs exclude that start-up. The figures go to ``json_path`` as well (default ``bench-ray.json``).
"""

from __future__ import annotations

import contextlib
import os
import secrets
import statistics
import tempfile
import time
from collections.abc import Iterable, Iterator
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from mpcu.bench import Printer, _check, _table
from mpcu.cluster.generate import RayExecutor, echo_on_node, simulate_on_node
from mpcu.cluster.local import RayCluster, driver_env
from mpcu.cluster.ray import connect
from mpcu.data import ChunkJob, ChunkResult, ChunkStats, GenerateConfig, LocalExecutor, generate
from mpcu.envs import make_env
from mpcu.envs.base import Env
from mpcu.sim import default_threads, simulate
from mpcu.storage import write_json

_TOKEN = secrets.token_hex(16)
"""Every cluster of the bench shares one token: a process keeps the first auth token it connected with."""


@contextlib.contextmanager
def _cluster(*, workers: int, num_cpus: int) -> Iterator[ModuleType]:
    """A started loopback cluster with this process as its driver (its token in the environment); on exit the
    driver disconnects, the environment is restored and the cluster stopped."""
    cluster = RayCluster(workers=workers, num_cpus=num_cpus)
    cluster.token = _TOKEN
    saved = {k: os.environ.get(k) for k in driver_env(cluster.token)}
    try:
        try:
            cluster.start()
        except (RuntimeError, TimeoutError):  # a node timed out starting on a loaded machine: once more
            cluster.stop()
            cluster.start()
        os.environ.update(driver_env(cluster.token))
        ray = connect(cluster.address)
        try:
            yield ray
        finally:
            ray.shutdown()
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        cluster.stop()


class NullExecutor:
    """Zero states of the right shape at once: a generation with it times the driver's own work (``t_d``)."""

    def __init__(self, per_scenario: tuple[int, ...]) -> None:
        self.per_scenario = per_scenario

    def map(self, env: Env, jobs: Iterable[ChunkJob]) -> Iterator[ChunkResult]:
        for job in jobs:
            yield ChunkResult(job=job, states=np.zeros((len(job.action), *self.per_scenario), np.float32))


def _timed(config: GenerateConfig, path: Path, **kwargs: Any) -> tuple[float, list[ChunkStats]]:
    chunks: list[ChunkStats] = []
    start = time.perf_counter()
    generate(config, path, on_chunk=chunks.append, **kwargs)
    return time.perf_counter() - start, chunks


def _off_head(ray: ModuleType) -> dict[str, Any]:
    """Task options keeping tasks off the head node (the driver's), on the worker nodes only."""
    head = next(n["NodeID"] for n in ray.nodes() if n["Alive"] and "head" in n["Resources"])
    return {"label_selector": {"ray.io/node-id": f"!{head}"}}


def _round_trips(ray: ModuleType, env_name: str, options: dict[str, Any], repeats: int = 30) -> tuple[float, float]:
    """Median seconds of an empty task's round trip, and of a one-scenario chunk's (the scene already built)."""
    echo = ray.remote(echo_on_node).options(num_cpus=1, **options)
    one = ray.remote(simulate_on_node).options(num_cpus=1, **options)
    env = make_env(env_name)
    layout = env.sample_layouts(1, generator=np.random.default_rng(0))
    action = np.zeros((1, env.action_space.horizon, env.action_space.dim))
    ray.get(one.remote(env_name, 1, layout, action))
    empty, single = [], []
    for _ in range(repeats):
        t = time.perf_counter()
        ray.get(echo.remote(None))
        empty.append(time.perf_counter() - t)
        t = time.perf_counter()
        ray.get(one.remote(env_name, 1, layout, action))
        single.append(time.perf_counter() - t)
    return statistics.median(empty), statistics.median(single)


def model_throughput(n: float, *, k: int, t_c: float, t_o: float, t_d: float) -> float:
    """Scenarios/s of ``n`` one-core nodes (the module docstring's model)."""
    return k / max(t_d, (t_c + t_o) / n)


def bench_ray(out: Printer, *, env_name: str = "tower3d", n: int = 10_000, chunk: int = 500, scale_n: int = 3000,
              scale_chunk: int = 250, json_path: str | os.PathLike[str] | None = "bench-ray.json") -> dict[str, Any]:
    """Sections (a), (b) and (c) of the module docstring; prints the tables, returns (and writes) the figures."""
    cores = default_threads()
    figures: dict[str, Any] = {"env": env_name, "cores": cores}
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        # (a) one machine: local (every core's threads) vs Ray tasks of one CPU on a one-node cluster of as many.
        config = GenerateConfig(env=env_name, n=n, seed=0, chunk=chunk)
        warm = GenerateConfig(env=env_name, n=2 * cores * min(chunk, 50), seed=1, chunk=min(chunk, 50))
        generate(warm, d / "warm.npz", executor=LocalExecutor(nthread=cores))
        local_s, _ = _timed(config, d / "local.npz", executor=LocalExecutor(nthread=cores))
        with _cluster(workers=0, num_cpus=cores) as ray:
            executor = RayExecutor(ray)
            generate(warm, d / "warm.npz", executor=executor)
            ray_s, _ = _timed(config, d / "ray.npz", executor=executor)
        same = (d / "local.npz").read_bytes() == (d / "ray.npz").read_bytes()
        overhead = ray_s / local_s
        figures["overhead"] = {"n": n, "chunk": chunk, "local_s": local_s, "ray_s": ray_s, "ratio": overhead,
                               "byte_identical": same, "local_scen_s": n / local_s, "ray_scen_s": n / ray_s}
        out(f"\n## (a) generate {n} {env_name} scenarios on one machine ({cores} cores, chunk {chunk}): local "
            f"({cores} MuJoCo threads) vs Ray ({cores} one-CPU tasks on a one-node loopback cluster)")
        _table(out, ["local s", "Ray s", "local scen/s", "Ray scen/s", "Ray / local", "same bytes"],
               [[local_s, ray_s, n / local_s, n / ray_s, overhead, same]])
        out(f"Ray / local <= 1.15: {overhead:.3f} {_check(overhead <= 1.15)}; byte-identical: {_check(same)}")

        # (b) one vs two one-core worker nodes, tasks off the head.
        scale = GenerateConfig(env=env_name, n=scale_n, seed=0, chunk=scale_chunk)
        warm = GenerateConfig(env=env_name, n=4 * min(scale_chunk, 50), seed=1, chunk=min(scale_chunk, 50))
        runs: dict[int, dict[str, Any]] = {}
        t_o = t_one = float("nan")
        for workers in (1, 2):
            with _cluster(workers=workers, num_cpus=1) as ray:
                options = _off_head(ray)
                executor = RayExecutor(ray, options=options, window=2 * workers)
                generate(warm, d / "warm.npz", executor=executor)
                seconds, chunks = _timed(scale, d / f"scale{workers}.npz", executor=executor)
                if workers == 1:
                    t_o, t_one = _round_trips(ray, env_name, options)
                nodes = sorted({c.node for c in chunks})
            runs[workers] = {"seconds": seconds, "scen_s": scale_n / seconds, "nodes_used": len(nodes),
                             "t_c": statistics.median(c.simulate_s for c in chunks)}
        speedup = runs[2]["scen_s"] / runs[1]["scen_s"]
        figures["scaling"] = {"n": scale_n, "chunk": scale_chunk, "runs": runs, "speedup": speedup}
        out(f"\n## (b) generate {scale_n} {env_name} scenarios (chunk {scale_chunk}) on one-core worker nodes "
            "(tasks off the head)")
        _table(out, ["worker nodes", "nodes used", "s", "scen/s", "median chunk simulate s"],
               [[w, r["nodes_used"], r["seconds"], r["scen_s"], r["t_c"]] for w, r in runs.items()])
        out(f"2 nodes / 1 node >= 1.7x: {speedup:.2f}x {_check(speedup >= 1.7)}")
        slower = runs[2]["t_c"] / runs[1]["t_c"]
        figures["scaling"]["speedup_per_core_time"] = speedup * slower
        out(f"a chunk simulated {slower:.2f}x as long on two nodes as on one (> 1: the nodes did not get a core "
            f"each; they share this machine's cores); per core-second: {speedup * slower:.2f}x")

        # (c) per-task overhead, driver time per chunk, and the model.
        env = make_env(env_name)
        one = env.sample_layouts(1, generator=np.random.default_rng(0))
        q, v = env.initial_qpos_qvel(one)
        shape = simulate(env, q, v, np.zeros((1, env.action_space.horizon, env.action_space.dim)),
                         nthread=1).states.shape[1:]
        null = NullExecutor(tuple(int(s) for s in shape))
        _timed(scale, d / "null.npz", executor=null)
        driver_s, _ = _timed(scale, d / "null.npz", executor=null)
    k, t_c = scale_chunk, runs[1]["t_c"]
    t_d = driver_s / -(-scale_n // scale_chunk)
    model = {str(m): model_throughput(m, k=k, t_c=t_c, t_o=t_o, t_d=t_d) for m in (1, 2, 16, 64)}
    saturation = (t_c + t_o) / t_d
    per_scenario = 4 * int(np.prod(shape))  # float32 states coming back to the driver
    figures["model"] = {"k": k, "t_c": t_c, "t_o": t_o, "t_one_scenario_task": t_one, "t_d": t_d,
                        "formula": "throughput(n) = k / max(t_d, (t_c + t_o) / n)", "predicted_scen_s": model,
                        "driver_bound_scen_s": k / t_d, "saturating_nodes": saturation,
                        "result_bytes_per_scenario": per_scenario}
    out(f"\n## (c) per-task overhead and a model of throughput ({env_name}, chunk k = {k})")
    _table(out, ["empty task round trip ms", "1-scenario chunk round trip ms", "chunk simulate t_c s",
                 "driver per chunk t_d s"], [[1000 * t_o, 1000 * t_one, t_c, t_d]])
    out("model: throughput(n) = k / max(t_d, (t_c + t_o) / n) scenarios/s (n one-core nodes kept busy by the "
        f"window; linear until n* = (t_c + t_o) / t_d = {saturation:.0f} nodes, then the driver's k / t_d = "
        f"{k / t_d:.0f} scen/s)")
    out(f"each scenario's states are {per_scenario} bytes ({k * per_scenario / 1e6:.2f} MB a chunk): the driver's "
        "link must carry the last column (not in the model: loopback here)")
    _table(out, ["nodes", "model scen/s", "measured scen/s", "driver inbound MB/s"],
           [[m, model[str(m)], runs[m]["scen_s"] if m in runs else "-", model[str(m)] * per_scenario / 1e6]
            for m in (1, 2, 16, 64)])
    if json_path is not None:
        write_json(json_path, figures)
        out(f"figures: {json_path}")
    return figures

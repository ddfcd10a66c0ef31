"""Scenario generation: random layouts x random actions (the scene's sampler), simulated in MuJoCo batches."""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Callable, Iterable, Iterator
from typing import Any, Protocol

import numpy as np
import torch

from mpcu.checks import check_seed
from mpcu.envs import check_env_name, make_env
from mpcu.envs.base import Env, Layout
from mpcu.progress import Progress, ProgressFn, StopFn, never_stop
from mpcu.sim import Simulator, default_threads
from mpcu.state import FloatArray
from mpcu.storage import DATASET_FORMAT, LAYOUT_PREFIX, DatasetWriter


@dataclasses.dataclass(frozen=True, kw_only=True)
class GenerateConfig:
    """What ``mpcu generate`` simulates."""

    env: str = "tower2d"
    """Registered scene name."""
    n: int = 2000
    """Number of scenarios."""
    seed: int = 0
    """Seed of layouts and actions: the same seed gives the same file."""
    chunk: int = 2048
    """Scenarios simulated and written per chunk (bounds memory)."""

    def __post_init__(self) -> None:
        check_env_name(self.env)
        if self.n <= 0:
            raise ValueError(f"n must be positive, got {self.n}")
        if self.chunk <= 0:
            raise ValueError(f"chunk must be positive, got {self.chunk}")
        check_seed(self.seed)


def sample_actions(n: int, env: Env, *, generator: torch.Generator) -> FloatArray:
    """``n`` random actions ``[n, H, A]`` from the scene's sampler, float64."""
    return np.asarray(env.action_space.sample(n, generator=generator, dtype=torch.float64).numpy())


def dataset_meta(env: Env) -> dict[str, Any]:
    """What a dataset records about its scene (the contract's facts a reader needs)."""
    return {
        "format": DATASET_FORMAT,
        "env": env.name,
        "control_dt": env.control_dt,
        "horizon": env.horizon,
        "action_space": env.action_space.describe(),
        "layout_fields": dict(env.layout_fields),
        "rows": [dataclasses.asdict(r) for r in env.rows],
    }


@dataclasses.dataclass(frozen=True, kw_only=True)
class ChunkJob:
    """One chunk's inputs, sampled on the driver: scenarios ``start .. start + len(action)`` of the dataset."""

    index: int
    """Position of the chunk in the dataset (0, 1, ...)."""
    start: int
    """Index of its first scenario."""
    layout: Layout
    action: FloatArray
    """``[k, H, A]`` float64."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class ChunkStats:
    """Where and how long one chunk was simulated (``generate``'s ``on_chunk``; nothing of it enters the file)."""

    index: int
    scenarios: int
    node: str
    """``"local"``, or the Ray node ID (``ray.nodes()``'s ``NodeID``) that ran the chunk."""
    simulate_s: float
    """Seconds the simulation took where it ran (building the scene there, the first time, included)."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class ChunkResult:
    """A simulated chunk: its job and the object states the dataset stores (float32)."""

    job: ChunkJob
    states: np.ndarray[Any, np.dtype[np.float32]]
    """``[k, T + 1, N, F]``."""
    node: str = "local"
    simulate_s: float = 0.0


class ChunkExecutor(Protocol):
    """Simulates generation's chunks: in this process (:class:`LocalExecutor`) or elsewhere
    (:class:`mpcu.cluster.generate.RayExecutor`)."""

    def map(self, env: Env, jobs: Iterable[ChunkJob]) -> Iterator[ChunkResult]:
        """Each job's result, in the jobs' order; ``jobs`` is drawn lazily (at most a bounded window ahead).
        Closing the iterator early (or an exception out of ``jobs``) drops whatever is still outstanding."""
        ...


def simulate_chunk(env: Env, sim: Simulator, layout: Layout, action: FloatArray) -> np.ndarray[Any, Any]:
    """The object states of one chunk of scenarios, as the dataset stores them (float32)."""
    qpos, qvel = env.initial_qpos_qvel(layout)
    return sim.run(qpos, qvel, action).states.astype(np.float32)


class LocalExecutor:
    """Every chunk in this process, one after the other, on ``nthread`` MuJoCo threads (default: every core)."""

    def __init__(self, *, nthread: int | None = None) -> None:
        self.nthread = nthread

    def map(self, env: Env, jobs: Iterable[ChunkJob]) -> Iterator[ChunkResult]:
        with Simulator(env, nthread=self.nthread or default_threads()) as sim:
            for job in jobs:
                start = time.perf_counter()
                states = simulate_chunk(env, sim, job.layout, job.action)
                yield ChunkResult(job=job, states=states, simulate_s=time.perf_counter() - start)


def generate(
    config: GenerateConfig,
    out: str | os.PathLike[str],
    *,
    on_progress: ProgressFn | None = None,
    should_stop: StopFn = never_stop,
    nthread: int | None = None,
    executor: ChunkExecutor | None = None,
    on_chunk: Callable[[ChunkStats], None] | None = None,
) -> dict[str, Any]:
    """Simulate ``config.n`` scenarios and write them to ``out`` (format: :mod:`mpcu.storage`).

    Layouts and actions are sampled here, chunk by chunk in order, and written here in the same order; only the
    simulation of each chunk goes through ``executor`` (default :class:`LocalExecutor` on ``nthread`` threads), so
    every executor writes the same bytes for the same config. ``should_stop`` is asked between chunks; on a stop or
    any failure nothing is left at ``out`` (an existing file is kept as it was).

    Args:
        on_chunk: told where each chunk ran and how long it took, as it is written.

    Returns:
        The dataset's ``meta`` dictionary.
    """
    env = make_env(config.env)
    rng = np.random.default_rng(config.seed)
    actions = torch.Generator().manual_seed(config.seed)

    def jobs() -> Iterator[ChunkJob]:
        start = 0
        while start < config.n:
            if should_stop():
                raise InterruptedError("generation stopped")
            k = min(config.chunk, config.n - start)
            layout = env.sample_layouts(k, generator=rng)
            yield ChunkJob(index=start // config.chunk, start=start, layout=layout,
                           action=sample_actions(k, env, generator=actions))
            start += k

    writer = DatasetWriter(out)
    done = 0
    try:
        results = (executor or LocalExecutor(nthread=nthread)).map(env, jobs())
        try:
            for result in results:
                job = result.job
                writer.append("states", result.states)
                writer.append("action", job.action.astype(np.float32))
                for field in env.layout_fields:
                    writer.append(LAYOUT_PREFIX + field, job.layout[field])
                done += len(job.action)
                if on_chunk is not None:
                    on_chunk(ChunkStats(index=job.index, scenarios=len(job.action), node=result.node,
                                        simulate_s=result.simulate_s))
                if on_progress is not None:
                    on_progress(Progress(step=done, total=config.n, metrics={}, unit="scenarios"))
                if done < config.n and should_stop():
                    raise InterruptedError("generation stopped")
        finally:
            close = getattr(results, "close", None)
            if close is not None:
                close()
        meta = {**dataset_meta(env), "n": config.n, "seed": config.seed}
        writer.finish(meta)
    except BaseException:
        writer.abort()
        raise
    return meta

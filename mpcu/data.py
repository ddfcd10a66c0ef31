"""Scenario generation: random layouts x random actions (the scene's sampler), simulated in MuJoCo batches."""

from __future__ import annotations

import dataclasses
import os
from typing import Any

import numpy as np
import torch

from mpcu.checks import check_seed
from mpcu.envs import check_env_name, make_env
from mpcu.envs.base import Env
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


def generate(
    config: GenerateConfig,
    out: str | os.PathLike[str],
    *,
    on_progress: ProgressFn | None = None,
    should_stop: StopFn = never_stop,
    nthread: int | None = None,
) -> dict[str, Any]:
    """Simulate ``config.n`` scenarios and write them to ``out`` (format: :mod:`mpcu.storage`).

    Returns:
        The dataset's ``meta`` dictionary.
    """
    env = make_env(config.env)
    rng = np.random.default_rng(config.seed)
    actions = torch.Generator().manual_seed(config.seed)
    writer = DatasetWriter(out)
    done = 0
    try:
        with Simulator(env, nthread=nthread or default_threads()) as sim:
            while done < config.n:
                if should_stop():
                    raise InterruptedError("generation stopped")
                k = min(config.chunk, config.n - done)
                layout = env.sample_layouts(k, generator=rng)
                action = sample_actions(k, env, generator=actions)
                qpos, qvel = env.initial_qpos_qvel(layout)
                rollouts = sim.run(qpos, qvel, action)
                writer.append("states", rollouts.states.astype(np.float32))
                writer.append("action", action.astype(np.float32))
                for field in env.layout_fields:
                    writer.append(LAYOUT_PREFIX + field, layout[field])
                done += k
                if on_progress is not None:
                    on_progress(Progress(step=done, total=config.n, metrics={}, unit="scenarios"))
        meta = {**dataset_meta(env), "n": config.n, "seed": config.seed}
        writer.finish(meta)
    except BaseException:
        writer.abort()
        raise
    return meta


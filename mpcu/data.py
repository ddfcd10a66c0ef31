"""Scenario generation: random layouts x random forces, simulated in MuJoCo batches."""

from __future__ import annotations

import dataclasses
import os
from typing import Any

import numpy as np

from mpcu.checks import check_seed
from mpcu.envs import ENV_NAMES, make_env
from mpcu.envs.base import Env
from mpcu.progress import Progress, ProgressFn, StopFn, never_stop
from mpcu.sim import Simulator, default_threads
from mpcu.state import FloatArray
from mpcu.storage import DATASET_FORMAT, DatasetWriter


@dataclasses.dataclass(frozen=True, kw_only=True)
class GenerateConfig:
    """What ``mpcu generate`` simulates."""

    env: str = "tower2d"
    """Registered scene name."""
    n: int = 2000
    """Number of scenarios."""
    seed: int = 0
    """Seed of layouts and forces: the same seed gives the same file."""
    chunk: int = 2048
    """Scenarios simulated and written per chunk (bounds memory)."""

    def __post_init__(self) -> None:
        if self.env not in ENV_NAMES:
            raise ValueError(f"unknown scene {self.env!r}; choose one of {', '.join(ENV_NAMES)}")
        if self.n <= 0:
            raise ValueError(f"n must be positive, got {self.n}")
        if self.chunk <= 0:
            raise ValueError(f"chunk must be positive, got {self.chunk}")
        check_seed(self.seed)


def sample_forces(n: int, env: Env, *, generator: np.random.Generator) -> FloatArray:
    """Forces uniform in the ball ``|f| <= max_force``, ``[n, A]``."""
    direction = generator.normal(size=(n, env.action_dim))
    direction /= np.maximum(np.linalg.norm(direction, axis=-1, keepdims=True), 1e-12)
    radius = env.max_force * generator.random((n, 1)) ** (1.0 / env.action_dim)
    return np.asarray(direction * radius)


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
    writer = DatasetWriter(out)
    done = 0
    try:
        with Simulator(env, nthread=nthread or default_threads()) as sim:
            while done < config.n:
                if should_stop():
                    raise InterruptedError("generation stopped")
                k = min(config.chunk, config.n - done)
                layout = env.sample_layouts(k, generator=rng)
                action = sample_forces(k, env, generator=rng)
                qpos, qvel = env.initial_qpos_qvel(layout)
                rollouts = sim.run(qpos, qvel, action)
                writer.append("states", rollouts.states.astype(np.float32))
                writer.append("action", action.astype(np.float32))
                writer.append("ball", layout.ball)
                writer.append("tower", layout.tower)
                done += k
                if on_progress is not None:
                    on_progress(Progress(step=done, total=config.n, metrics={}))
        meta = {
            "format": DATASET_FORMAT,
            "env": config.env,
            "n": config.n,
            "seed": config.seed,
            "control_dt": env.control_dt,
            "push_steps": env.push_control_steps,
            "horizon": env.horizon,
            "max_force": env.max_force,
        }
        writer.finish(meta)
    except BaseException:
        writer.abort()
        raise
    return meta


"""Scene registry: ``make_env(name)`` builds a registered scene; ``ENV_NAMES`` lists them."""

from __future__ import annotations

from mpcu.envs.base import ACTION_SEMANTICS, Env, Layout, project_to_ball
from mpcu.envs.tower import TowerConfig, TowerEnv, make_tower_env

ENV_NAMES: tuple[str, ...] = ("tower2d", "tower3d")


def make_env(name: str) -> TowerEnv:
    """Build (or fetch the cached) scene ``name``.

    Raises:
        ValueError: the name is not registered; the message lists the registered ones.
    """
    if name not in ENV_NAMES:
        raise ValueError(f"unknown scene {name!r}; choose one of {', '.join(ENV_NAMES)}")
    return make_tower_env(name)


__all__ = [
    "ACTION_SEMANTICS",
    "ENV_NAMES",
    "Env",
    "Layout",
    "TowerConfig",
    "TowerEnv",
    "make_env",
    "project_to_ball",
]

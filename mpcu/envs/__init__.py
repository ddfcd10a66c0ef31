"""Scene registry: ``make_env(name)`` builds a registered scene; ``ENV_NAMES`` lists them.

A new scene is one module implementing :class:`mpcu.envs.base.Env` and one line in :data:`REGISTRY`.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

from mpcu.envs.actions import ActionSpace
from mpcu.envs.arm2d import make_arm2d
from mpcu.envs.arm3d import make_arm3d
from mpcu.envs.base import Env, Layout, Outcome, Row, ViewHints
from mpcu.envs.tower import TowerConfig, TowerEnv, make_tower2d, make_tower3d

REGISTRY: dict[str, Callable[[], Env]] = {
    "tower2d": make_tower2d,
    "tower3d": make_tower3d,
    "arm2d": make_arm2d,
    "arm3d": make_arm3d,
}
"""Scene name -> factory (called once per process; scenes are immutable and shared)."""

ENV_NAMES: tuple[str, ...] = tuple(REGISTRY)


def check_env_name(name: str) -> None:
    """Raise ``ValueError`` listing the registered scenes unless ``name`` is one."""
    if name not in REGISTRY:
        raise ValueError(f"unknown scene {name!r}; choose one of {', '.join(ENV_NAMES)}")


@functools.cache
def make_env(name: str) -> Env:
    """Build (or fetch the cached) scene ``name``.

    Raises:
        ValueError: the name is not registered; the message lists the registered ones.
    """
    check_env_name(name)
    return REGISTRY[name]()


__all__ = [
    "ENV_NAMES",
    "REGISTRY",
    "ActionSpace",
    "Env",
    "Layout",
    "Outcome",
    "Row",
    "TowerConfig",
    "TowerEnv",
    "ViewHints",
    "check_env_name",
    "make_env",
]

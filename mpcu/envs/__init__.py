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

REGISTRY: dict[str, Callable[[int | None], Env]] = {
    "tower2d": make_tower2d,
    "tower3d": make_tower3d,
    "arm2d": make_arm2d,
    "arm3d": make_arm3d,
}
"""Scene name -> factory of ``horizon`` (``None``: the scene's own; called once per process and
horizon; scenes are immutable and shared). A torque scene takes any horizon in ``[1, MAX_HORIZON]``;
a one-push scene only 1."""

MAX_HORIZON = 200
"""Most action steps a scene variant may have (10 s of arm control)."""

ENV_NAMES: tuple[str, ...] = tuple(REGISTRY)


def check_env_name(name: str) -> None:
    """Raise ``ValueError`` listing the registered scenes unless ``name`` is one."""
    if name not in REGISTRY:
        raise ValueError(f"unknown scene {name!r}; choose one of {', '.join(ENV_NAMES)}")


def make_env(name: str, horizon: int | None = None) -> Env:
    """Build (or fetch the cached) scene ``name``, with ``horizon`` action steps when given.

    A variant keeps the scene's name (a model trained on the scene plans in every variant of it).

    Raises:
        ValueError: the name is not registered (the message lists the registered ones), or the
            scene has no such horizon.
    """
    check_env_name(name)
    if horizon is not None and not 1 <= horizon <= MAX_HORIZON:
        raise ValueError(f"horizon must be in [1, {MAX_HORIZON}], got {horizon}")
    return _build(name, horizon)


@functools.cache
def _build(name: str, horizon: int | None) -> Env:
    return REGISTRY[name](horizon)


__all__ = [
    "ENV_NAMES",
    "MAX_HORIZON",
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

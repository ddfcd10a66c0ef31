"""Scene registry: ``make_env(name)`` builds a scene; ``ENV_NAMES`` lists the main ones, ``SCENE_NAMES`` all.

A new scene is one module implementing :class:`mpcu.envs.base.Env` and one line in :data:`REGISTRY`
(a main scene, which ships a trained model) or :data:`VARIANTS` (a research variant, which does not).
"""

from __future__ import annotations

import functools
from collections.abc import Callable

from mpcu.envs.actions import ActionSpace
from mpcu.envs.arm2d import make_arm2d
from mpcu.envs.arm3d import make_arm3d
from mpcu.envs.base import Env, Layout, Outcome, Row, ViewHints
from mpcu.envs.distractor import DistractorEnv, ShakeConfig, make_tower2d_noise
from mpcu.envs.tower import TowerEnv, make_tower2d, make_tower3d, tower_variant
from mpcu.envs.tower_config import TowerConfig

REGISTRY: dict[str, Callable[[int | None], Env]] = {
    "tower2d": make_tower2d,
    "tower3d": make_tower3d,
    "arm2d": make_arm2d,
    "arm3d": make_arm3d,
}
"""The main scenes, each with a shipped model in ``mpcu/presets/`` (the lab lists these): name -> factory
of ``horizon`` (``None``: the scene's own; called once per process and horizon; scenes are immutable and
shared). A torque scene takes any horizon in ``[1, MAX_HORIZON]``; a one-push scene only 1."""

VARIANTS: dict[str, Callable[[int | None], Env]] = {
    "tower2d-boxes4": tower_variant("tower2d-boxes4", TowerConfig(dims=2, n_boxes=4)),
    "tower2d-boxes5": tower_variant("tower2d-boxes5", TowerConfig(dims=2, n_boxes=5)),
    "tower3d-boxes4": tower_variant("tower3d-boxes4", TowerConfig(dims=3, n_boxes=4)),
    "tower3d-boxes5": tower_variant("tower3d-boxes5", TowerConfig(dims=3, n_boxes=5)),
    "tower2d-noise": make_tower2d_noise,
    "tower2d-lift": tower_variant("tower2d-lift", TowerConfig(dims=2, max_lift=0.3)),
    "tower2d-drop": tower_variant("tower2d-drop", TowerConfig(dims=2, max_lift=0.3, drop_speed=(0.25, 1.5))),
    "tower2d-topple": tower_variant("tower2d-topple", TowerConfig(dims=2, max_lift=0.3, drop_speed=(0.25, 1.5),
                                                                  max_tilt=0.8, max_spin=6.0)),
}
"""Research variants of the main scenes, without shipped models, each under its own name (checkpoints
and datasets record it): taller towers, ``tower2d`` with a randomly shaken distractor box (the
white-noise trap, :mod:`mpcu.envs.distractor`), and ``tower2d`` whose tower starts lifted in half the layouts
(:attr:`mpcu.envs.tower_config.TowerConfig.max_lift`: three-box data with boxes as fast as a taller tower's), at rest
(``tower2d-lift``), already falling (``tower2d-drop``: no box ever rests in the air), or falling, leaning and turning
as a taller tower's upper boxes do when it topples (``tower2d-topple``). Factories as in :data:`REGISTRY`."""

MAX_HORIZON = 200
"""Most action steps a scene may have at any horizon (10 s of arm control)."""

ENV_NAMES: tuple[str, ...] = tuple(REGISTRY)
VARIANT_NAMES: tuple[str, ...] = tuple(VARIANTS)
SCENE_NAMES: tuple[str, ...] = ENV_NAMES + VARIANT_NAMES
"""Every scene ``make_env`` builds: the main ones, then the variants."""

_FACTORIES: dict[str, Callable[[int | None], Env]] = {**REGISTRY, **VARIANTS}


def check_env_name(name: str) -> None:
    """Raise ``ValueError`` listing every scene (main and variant) unless ``name`` is one."""
    if name not in _FACTORIES:
        raise ValueError(f"unknown scene {name!r}; choose one of {', '.join(SCENE_NAMES)}")


def make_env(name: str, horizon: int | None = None) -> Env:
    """Build (or fetch the cached) scene ``name`` (main or variant), with ``horizon`` action steps when given.

    Another horizon keeps the scene's name (a model trained on the scene plans at every horizon of it);
    a variant of :data:`VARIANTS` is another scene, with its own name.

    Raises:
        ValueError: the name is no scene (the message lists every one), or the scene has no such horizon.
    """
    check_env_name(name)
    if horizon is not None and not 1 <= horizon <= MAX_HORIZON:
        raise ValueError(f"horizon must be in [1, {MAX_HORIZON}], got {horizon}")
    return _build(name, horizon)


@functools.cache
def _build(name: str, horizon: int | None) -> Env:
    return _FACTORIES[name](horizon)


__all__ = [
    "ENV_NAMES",
    "MAX_HORIZON",
    "REGISTRY",
    "SCENE_NAMES",
    "VARIANTS",
    "VARIANT_NAMES",
    "ActionSpace",
    "DistractorEnv",
    "Env",
    "Layout",
    "Outcome",
    "Row",
    "ShakeConfig",
    "TowerConfig",
    "TowerEnv",
    "ViewHints",
    "check_env_name",
    "make_env",
]

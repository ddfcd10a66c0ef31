"""``mpcu bench --section privileged``: the privileged heuristic's interaction rates, the yardstick for planners.

The scripted controller of :mod:`mpcu.plan.privileged` (true geometry, IK, closed-loop PD in MuJoCo;
towers: a full push straight at the tower) on the same held-out layouts the other sections use
(``held_out_cases(env, episodes, seed=1)``), at each arm horizon ``H``; beside it, the scene's random
actions on those layouts (the held-out cases' own initial actions). Each row: the scene's rates
(:meth:`mpcu.envs.base.Outcome.rates`), random's interaction rate, and the heuristic's wall-clock per
decision (median over layouts, one layout per call, including its own MuJoCo simulation).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from mpcu.bench import _check, _table
from mpcu.envs import make_env
from mpcu.evaluate import held_out_cases, measure
from mpcu.plan.privileged import aim_actions
from mpcu.sim import Simulator

Printer = Callable[[str], None]
HORIZONS = (5, 10, 20, 40)
TOWER_TARGET = 0.99
"""A one-push scene's heuristic interacts at least this often (a full push at the tower does every time)."""
ARM_TARGET = 0.95
"""An arm's heuristic interacts at least this often once it has a second or more (``H >= 20``)."""
ARM_TARGET_SECONDS = 1.0
"""Scenario length, seconds, from which :data:`ARM_TARGET` holds."""
RANDOM_FACTOR = 3.0
"""At every horizon the heuristic interacts at least this many times as often as random actions."""


def bench_privileged(env_name: str, episodes: int, out: Printer,
                     horizons: Sequence[int] = HORIZONS) -> list[dict[str, Any]]:
    """The privileged heuristic on ``episodes`` held-out layouts of ``env_name`` at each horizon.

    Args:
        env_name: a registered scene.
        episodes: held-out layouts per horizon (seed 1, as the other sections).
        out: where the table and its checks go, one line per call.
        horizons: arm action steps to measure; a one-push scene has only its own ``H = 1``.

    Returns:
        One row per horizon: ``env``, ``horizon``, the heuristic's rates, ``random_interaction_rate``,
        ``decision_ms_median``, ``action_fraction_mean``.
    """
    one_push = make_env(env_name).action_space.horizon == 1
    rows: list[dict[str, Any]] = []
    for horizon in (None,) if one_push else tuple(horizons):
        env = make_env(env_name, horizon)
        space = env.action_space
        cases = held_out_cases(env, episodes, seed=1)
        actions = np.zeros((episodes, space.horizon, space.dim))
        times = []
        for i in range(episodes):
            start = time.perf_counter()
            actions[i] = aim_actions(env, cases.layout.take(i))[0]
            times.append(time.perf_counter() - start)
        qpos, qvel = env.initial_qpos_qvel(cases.layout)
        with Simulator(env) as sim:
            rates = measure(env, sim, qpos, qvel, actions).rates()
            random = measure(env, sim, qpos, qvel, cases.action).rates()
        rows.append({"env": env_name, "horizon": space.horizon, **rates,
                     "random_interaction_rate": random["interaction_rate"],
                     "decision_ms_median": float(np.median(times) * 1e3),
                     "action_fraction_mean": float(np.mean(space.fraction(actions)))})
    out(f"\n## privileged heuristic on {episodes} held-out {env_name} layouts (true geometry; "
        f"{'a full push at the tower' if one_push else 'IK + closed-loop PD torques'}) vs random actions")
    keys = [k for k in rows[0] if k != "env"]
    _table(out, keys, [[r[k] for k in keys] for r in rows])
    for r in rows:
        rate, floor = r["interaction_rate"], RANDOM_FACTOR * r["random_interaction_rate"]
        line = f"H = {r['horizon']}: interaction {rate:.3f} >= {RANDOM_FACTOR:g}x random ({floor:.3f}): "
        line += _check(rate >= min(1.0, floor))
        if one_push:
            line += f"; >= {TOWER_TARGET}: {_check(rate >= TOWER_TARGET)}"
        elif r["horizon"] * env.control_dt >= ARM_TARGET_SECONDS - 1e-9:
            line += f"; >= {ARM_TARGET} (H >= {ARM_TARGET_SECONDS:g} s): {_check(rate >= ARM_TARGET)}"
        out(line)
    return rows


__all__ = ["bench_privileged"]

"""The robot-arm scenes (``arm2d``, ``arm3d``); ``python -m mpcu.envs.arm`` reports their random-torque rates."""

from __future__ import annotations

import time

import numpy as np
import torch

from mpcu.envs._arm import ArmConfig, ArmEnv
from mpcu.envs.arm2d import Arm2dConfig, Arm2dEnv, make_arm2d
from mpcu.envs.arm3d import Arm3dConfig, Arm3dEnv, make_arm3d


def random_torque_report(env: ArmEnv, n: int = 2000, seed: int = 0) -> dict[str, float]:
    """Rates of ``n`` random-torque scenarios (layouts and actions from ``seed``) and simulation speed.

    Returns the :meth:`~mpcu.envs.base.Outcome.rates` plus ``scenarios_per_s`` (all cores) and
    ``engine_scenarios_per_s`` (one thread, :func:`mpcu.sim.engine_scenario_rate` on 200 scenarios).
    """
    from mpcu.sim import Simulator, engine_scenario_rate  # not at import: mpcu.sim imports the scene package

    layout = env.sample_layouts(n, generator=np.random.default_rng(seed))
    qpos, qvel = env.initial_qpos_qvel(layout)
    action = env.action_space.sample(n, generator=torch.Generator().manual_seed(seed)).double().numpy()
    with Simulator(env) as sim:
        start = time.perf_counter()
        rollouts = sim.run(qpos, qvel, action)
        rate = n / (time.perf_counter() - start)
    out = env.measure(rollouts.states, rollouts.qpos).rates()
    k = min(n, 200)
    out["scenarios_per_s"] = rate
    out["engine_scenarios_per_s"] = engine_scenario_rate(env, qpos[:k], qvel[:k], action[:k])
    return out


def main() -> None:
    """Print :func:`random_torque_report` for both arms (2000 scenarios, seed 0)."""
    from mpcu.sim import default_threads

    for env in (make_arm2d(), make_arm3d()):
        report = random_torque_report(env)
        print(f"{env.name}: dim {env.action_space.size}, " + ", ".join(
            f"{k} {v:.4g}" for k, v in report.items()) + f" ({default_threads()} threads)")


__all__ = ["Arm2dConfig", "Arm2dEnv", "Arm3dConfig", "Arm3dEnv", "ArmConfig", "ArmEnv", "make_arm2d", "make_arm3d",
           "random_torque_report"]

if __name__ == "__main__":
    main()

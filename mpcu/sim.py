"""Batched ground-truth simulation: MuJoCo's multi-threaded rollout over all cores."""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Sequence

import mujoco
import mujoco.rollout
import numpy as np

from mpcu.envs.base import Env
from mpcu.state import FloatArray

_FULL = int(mujoco.mjtState.mjSTATE_FULLPHYSICS)
_BATCH = 512
"""Scenarios per rollout call: bounds the per-step state buffer to ~50 MB."""


def default_threads() -> int:
    """Threads for batch simulation: every core this process may run on."""
    return max(1, len(os.sched_getaffinity(0)))


@dataclasses.dataclass(frozen=True, kw_only=True)
class Rollouts:
    """Simulated scenarios, recorded at the control rate."""

    states: FloatArray
    """``[B, T + 1, N, F]`` object states at t = 0, control_dt, ..., horizon."""
    qpos: FloatArray
    """``[B, T + 1, nq]`` MuJoCo positions at the same instants."""
    qvel: FloatArray
    """``[B, T + 1, nv]`` MuJoCo velocities at the same instants."""


class Simulator:
    """Simulates batches of (initial qpos/qvel, action) with a persistent thread pool."""

    def __init__(self, env: Env, *, nthread: int | None = None) -> None:
        self.env = env
        self.nthread = nthread or default_threads()
        self._datas = [mujoco.MjData(env.model) for _ in range(self.nthread)]
        self._pool = mujoco.rollout.Rollout(nthread=self.nthread)
        m = env.model
        self._nstate = mujoco.mj_stateSize(m, _FULL)
        self._off_qpos = mujoco.mj_stateSize(m, int(mujoco.mjtState.mjSTATE_TIME))
        self._off_qvel = self._off_qpos + m.nq

    def close(self) -> None:
        self._pool.close()

    def __enter__(self) -> Simulator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def run(self, qpos: FloatArray, qvel: FloatArray, action: FloatArray, *,
            models: Sequence[mujoco.MjModel] | None = None) -> Rollouts:
        """Simulate every scenario to the horizon.

        Args:
            qpos: ``[B, nq]`` initial positions.
            qvel: ``[B, nv]`` initial velocities.
            action: ``[B, H, A]`` actions (the scene's :class:`~mpcu.envs.base.ActionSpace`); the scene's
                ``to_ctrl`` turns them into MuJoCo's controls over the whole scenario, and its
                ``disturbance`` of ``qpos`` (a shaken distractor; none in the main scenes) is added to them.
            models: one MuJoCo model per scenario, each the scene's with other parameters (a box's mass, say: the
                same sizes, which ``mujoco.rollout`` requires); ``None``: the scene's own for all.

        Raises:
            ValueError: ``models`` is not one per scenario.

        Returns:
            :class:`Rollouts` with the action space's ``T`` transitions.
        """
        env, m = self.env, self.env.model
        b = qpos.shape[0]
        if models is not None and len(models) != b:
            raise ValueError(f"models must give one model per scenario, got {len(models)} for {b}")
        n_t, steps = env.action_space.steps, env.steps_per_control
        qpos_t = np.empty((b, n_t + 1, m.nq))
        qvel_t = np.empty((b, n_t + 1, m.nv))
        qpos_t[:, 0], qvel_t[:, 0] = qpos, qvel
        ctrl = np.zeros((min(b, _BATCH), n_t * steps, m.nu))
        out = np.empty((min(b, _BATCH), n_t * steps, self._nstate))
        # One rollout call per batch over the whole horizon: the threads never wait on
        # Python between control steps; states are subsampled at the control rate after.
        for lo in range(0, b, _BATCH):
            hi = min(b, lo + _BATCH)
            k = hi - lo
            state = np.zeros((k, self._nstate))
            state[:, self._off_qpos : self._off_qpos + m.nq] = qpos[lo:hi]
            state[:, self._off_qvel : self._off_qvel + m.nv] = qvel[lo:hi]
            ctrl[:k] = env.to_ctrl(action[lo:hi])
            shaking = env.disturbance(qpos[lo:hi])
            if shaking is not None:
                ctrl[:k] += shaking
            model = m if models is None else list(models[lo:hi])
            self._pool.rollout(model, self._datas, state, ctrl[:k], state=out[:k], chunk_size=4)
            sampled = out[:k, steps - 1 :: steps]
            qpos_t[lo:hi, 1:] = sampled[..., self._off_qpos : self._off_qpos + m.nq]
            qvel_t[lo:hi, 1:] = sampled[..., self._off_qvel : self._off_qvel + m.nv]
        flat_q = qpos_t.reshape(b * (n_t + 1), m.nq)
        flat_v = qvel_t.reshape(b * (n_t + 1), m.nv)
        states = env.object_states(flat_q, flat_v).reshape(b, n_t + 1, env.n_objects, -1)
        return Rollouts(states=states, qpos=qpos_t, qvel=qvel_t)


def simulate(
    env: Env, qpos: FloatArray, qvel: FloatArray, action: FloatArray, *, nthread: int | None = None
) -> Rollouts:
    """One-shot :meth:`Simulator.run` (builds and frees a thread pool)."""
    with Simulator(env, nthread=nthread) as sim:
        return sim.run(qpos, qvel, action)


def engine_scenario_rate(env: Env, qpos: FloatArray, qvel: FloatArray, action: FloatArray) -> float:
    """Scenarios per second of one thread stepping these scenarios in C (MuJoCo's rollout).

    Times the same model, steps and scenarios that generation runs; the engine's limit for
    generation is ``cores * this``.
    """
    start = time.perf_counter()
    with Simulator(env, nthread=1) as sim:
        sim.run(qpos, qvel, action)
    return float(qpos.shape[0] / (time.perf_counter() - start))


def random_action_rates(env: Env, n: int = 2000, seed: int = 0) -> dict[str, float]:
    """What ``n`` random scenarios of ``env`` do (layouts and actions drawn from ``seed``: the scene's own sampler),
    and how fast they simulate (``mpcu env rates``).

    Returns the :meth:`~mpcu.envs.base.Outcome.rates` plus ``scenarios_per_s`` (every core) and
    ``engine_scenarios_per_s`` (one thread, :func:`engine_scenario_rate` on at most 200 of them).
    """
    import torch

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

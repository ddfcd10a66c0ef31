"""The self-supervised loop: choose actions with a strategy, simulate them, retrain, measure (``mpcu explore``).

Round 0 trains the first models on ``initial`` random scenarios. Each round ``r = 1..R`` then samples
``per_round`` new layouts (the same layouts for every strategy of a seed), lets the strategy choose one
action per layout with the current models (:mod:`mpcu.explore.strategies`), simulates them in MuJoCo,
adds them to the data and retrains both models from scratch (or, with ``warm_start``, from the current
ones) with the same step budget for every strategy (the disagreement strategies also train their ensemble's
other members, their own machinery: :func:`_train_members`). Every scenario keeps the split it got when it
arrived (dynamics training, curiosity training or held out), so the curiosity model always learns on
errors of data the dynamics model never trained on, whichever round trained it.

After every round the models are scored on the scene's two fixed test sets
(:func:`mpcu.learn.testsets.fixed_cases`, simulated once): one-step and rollout errors, overall and on
hits and misses apart (:mod:`mpcu.learn.errors`); the curiosity's calibration on them (Spearman, bias);
the interaction rate of the collected actions (and, in a scene with a distractor, the share that touched
or was aimed at it); wall times. The run directory is resumable: a killed run continues from its last
finished round and gives the same curves (every random draw derives from ``(seed, round)``).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mpcu.envs import make_env
from mpcu.envs.base import Env, Layout
from mpcu.explore.config import ExploreConfig
from mpcu.explore.store import RunState, load_state, save_state
from mpcu.explore.strategies import Context, choose
from mpcu.learn.ensemble import train_ensemble
from mpcu.learn.errors import SimulatedCases, score_errors, simulate_cases
from mpcu.learn.models import CuriosityModel, Dynamics, TrainedModels, make_dynamics, to_model_state
from mpcu.learn.targets import calibration, curiosity_errors, transitions
from mpcu.learn.testsets import TESTSET_KINDS, fixed_cases
from mpcu.learn.train import TrainConfig, model_config_for, train
from mpcu.plan.objectives import predicted_log_error
from mpcu.progress import Progress, ProgressFn, StopFn, never_stop
from mpcu.sim import Simulator
from mpcu.storage import Dataset

HOLDOUT, CURIOSITY = 0.1, 0.2
"""Shares of every round's new scenarios held out, and kept for the curiosity model (the rest train dynamics)."""


def derived_seed(*parts: int) -> int:
    """A 32-bit seed that is a function of ``parts`` (the run's seed, the round, the use)."""
    return int(np.random.SeedSequence(list(parts)).generate_state(1)[0])


@dataclasses.dataclass(frozen=True, kw_only=True)
class ExploreResult:
    rows: list[dict[str, Any]]
    """One row of metrics per round, round 0 first (:func:`explore`'s module docstring)."""
    models: TrainedModels


def _split(n: int, seed: int) -> np.ndarray[Any, np.dtype[np.int8]]:
    """``[n]`` each new scenario's split: 0 dynamics, 1 curiosity, 2 held out."""
    u = np.random.default_rng(seed).random(n)
    return np.where(u < HOLDOUT, 2, np.where(u < HOLDOUT + CURIOSITY, 1, 0)).astype(np.int8)


def _simulate(env: Env, sim: Simulator, layout: Layout, action: np.ndarray[Any, Any]) -> tuple[Any, Any]:
    qpos, qvel = env.initial_qpos_qvel(layout)
    rollouts = sim.run(qpos, qvel, action)
    return rollouts.states.astype(np.float32), env.measure(rollouts.states, rollouts.qpos)


def _dataset(env: Env, state: RunState) -> Dataset:
    from mpcu.data import dataset_meta

    return Dataset(states=state.states, action=state.action, layout=state.layout,
                   meta={**dataset_meta(env), "n": len(state.action), "seed": 0})


def _train_round(config: ExploreConfig, env: Env, state: RunState, r: int, init: TrainedModels | None) -> TrainedModels:
    cfg = TrainConfig(steps=config.round_steps, curiosity_steps=config.curiosity_steps,
                      curiosity_target=config.curiosity_target, curiosity_inputs=config.curiosity_inputs,
                      joint_places=config.joint_places, batch_size=config.batch_size,
                      hidden=config.dynamics_hidden, layers=config.dynamics_layers,
                      lr=config.lr if init is None else config.warm_lr,
                      seed=derived_seed(config.seed, r, 10), eval_every=config.round_steps,
                      model=config.model)
    index = np.arange(len(state.split))
    split = (torch.from_numpy(index[state.split == 2]), torch.from_numpy(index[state.split == 1]),
             torch.from_numpy(index[state.split == 0]))
    return train(_dataset(env, state), cfg, init=init, split=split).models


def _train_members(config: ExploreConfig, env: Env, state: RunState, r: int,
                   init: tuple[TrainedModels, ...]) -> tuple[TrainedModels, ...]:
    """The disagreement ensemble's other ``ensemble - 1`` members after round ``r``, all trained at once as one
    stacked network (:func:`mpcu.learn.ensemble.train_ensemble`; one batched call a step, none of
    :func:`mpcu.learn.train.train`'s curiosity work). They are the strategies' own machinery, so they train
    for a quarter of the scored model's ``steps``, warm-started every round from ``init`` (the last round's
    members; from scratch in round 0) at ``warm_lr``: the scored model's dynamics training otherwise (its data,
    batch size, schedule) and the draws :func:`mpcu.learn.train.train` would make with each member's seed.
    Dynamics only: their curiosity models are untrained placeholders the strategies never read."""
    space = env.action_space
    model_cfg = model_config_for(env, TrainConfig(hidden=config.dynamics_hidden, layers=config.dynamics_layers,
                                                  model=config.model, curiosity_target=config.curiosity_target,
                                                  curiosity_inputs=config.curiosity_inputs,
                                                  joint_places=config.joint_places))
    states = to_model_state(torch.from_numpy(np.asarray(state.states, dtype=np.float32)))
    per_step = space.per_step(torch.from_numpy(np.asarray(state.action, dtype=np.float32)))
    train_idx = torch.from_numpy(np.flatnonzero(state.split == 0))
    data = transitions(states[train_idx], per_step[train_idx])
    members: list[Dynamics] = []
    generators: list[torch.Generator] = []
    for i in range(config.ensemble - 1):
        seed = derived_seed(config.seed, r, 11 + i)
        generators.append(torch.Generator().manual_seed(seed))
        torch.randperm(len(state.split), generator=generators[-1])  # train()'s split shuffle, drawn before batches
        if init:
            members.append(init[i].dynamics)
            continue
        torch.manual_seed(seed)  # layer initialisation, as train() does
        member = make_dynamics(model_cfg)
        member.fit_normalisers(data.state, data.next_state)
        members.append(member)
    trained = train_ensemble(members, data, generators=generators, steps=max(1, config.round_steps // 4),
                             batch_size=config.batch_size, lr=config.warm_lr if init else config.lr)
    return tuple(TrainedModels(dynamics=m, curiosity=CuriosityModel(model_cfg), env=env.name,
                               meta={"ensemble_member": i + 1, "round": r}) for i, m in enumerate(trained))


def _test_metrics(models: TrainedModels, env: Env, tests: Mapping[str, SimulatedCases]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    predicted, actual, hits = [], [], []
    for kind, cases in tests.items():
        summary = score_errors(models, env, cases).summary()
        out.update({f"{kind}_{k}": v for k, v in summary.items()})
        with torch.no_grad():
            predicted.append(predicted_log_error(models, env.action_space, cases.true[:, 0], cases.action))
            actual.append(torch.log(curiosity_errors(models, env.action_space, cases.true, cases.action)))
        hits.append(torch.from_numpy(cases.hit))
    out.update(calibration(torch.cat(predicted), torch.cat(actual), torch.cat(hits)))
    return out


def explore(
    config: ExploreConfig,
    out: str | Path,
    *,
    on_progress: ProgressFn | None = None,
    should_stop: StopFn = never_stop,
) -> ExploreResult:
    """Run (or resume) the loop of ``config`` in run directory ``out`` (the module docstring).

    Returns:
        :class:`ExploreResult`; each round's metrics also leave through ``on_progress`` as it ends.

    Raises:
        ValueError: ``out`` holds a run of another config.
    """
    env = make_env(config.env)
    out = Path(out)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # small models: one thread is fastest, and the curves do not depend on the core count
    try:
        return _explore(config, env, out, on_progress, should_stop)
    finally:
        torch.set_num_threads(threads)


def _explore(config: ExploreConfig, env: Env, out: Path, on_progress: ProgressFn | None,
             should_stop: StopFn) -> ExploreResult:
    total = config.rounds + 1
    state = load_state(out, config, env)
    tests: dict[str, SimulatedCases] = {kind: simulate_cases(env, fixed_cases(env, kind, config.test_n))
                                        for kind in TESTSET_KINDS}
    disagreement = config.strategy.startswith("disagreement")

    def report(r: int, phase: str, metrics: dict[str, Any] | None = None) -> None:
        if on_progress is not None:
            numbers = {k: float(v) for k, v in (metrics or {}).items() if isinstance(v, (int, float))}
            on_progress(Progress(step=r, total=total, metrics=numbers, phase=phase))

    with Simulator(env) as sim:
        while len(state.rows) < total:
            r = len(state.rows)
            if should_stop():
                raise InterruptedError("exploration stopped")
            t0 = time.perf_counter()
            rng = np.random.default_rng([config.seed, r, 2])
            k = config.initial if r == 0 else config.per_round
            layout = env.sample_layouts(k, generator=rng)
            gen = torch.Generator().manual_seed(derived_seed(config.seed, r, 1))
            report(r, f"round {r}: choose")
            if r == 0 or state.models is None:
                action = env.action_space.sample(k, generator=gen, dtype=torch.float64).numpy()
                evaluations, curious = 0.0, np.zeros(k, dtype=bool)
            else:
                ctx = Context(env=env, models=state.models, previous=state.previous,
                              ensemble=(state.models.dynamics, *(m.dynamics for m in state.ensemble))
                              if state.ensemble else (),
                              budget=config.budget, temperature=config.temperature, mix=config.mix,
                              radius=config.radius)
                choice = choose(config.strategy, ctx, layout, generator=gen)
                action, evaluations, curious = choice.action, choice.evaluations, choice.curious
            t_choose = time.perf_counter()
            report(r, f"round {r}: simulate")
            states, outcome = _simulate(env, sim, layout, action)
            state = state.extended(states=states, action=action.astype(np.float32), layout=layout,
                                   split=_split(k, derived_seed(config.seed, r, 3)), round_=r)
            t_sim = time.perf_counter()
            report(r, f"round {r}: train")
            models = _train_round(config, env, state, r, state.models if config.warm_start else None)
            # The last round's members would choose nothing (a longer run is another config): not trained.
            last = r == config.rounds
            ensemble = _train_members(config, env, state, r, state.ensemble) if disagreement and not last else ()
            t_train = time.perf_counter()
            row: dict[str, Any] = {
                "round": r, "scenarios": len(state.action), "added": k,
                **{f"collected_{key}": v for key, v in outcome.rates().items()},
                "collected_curious": float(curious.mean()),
                "decision_evaluations": evaluations,
                "choose_s": t_choose - t0, "simulate_s": t_sim - t_choose, "train_s": t_train - t_sim,
            }
            aimed = getattr(env, "aimed_at_distractor", None)
            if aimed is not None:
                row["collected_aimed_at_distractor"] = float(np.mean(aimed(layout, action)))
            row.update(_test_metrics(models, env, tests))
            row["metrics_s"] = time.perf_counter() - t_train
            row["elapsed_s"] = (state.rows[-1]["elapsed_s"] if state.rows else 0.0) + time.perf_counter() - t0
            previous = state.models
            state = dataclasses.replace(state, models=models, previous=previous, ensemble=ensemble,
                                        rows=[*state.rows, row])
            save_state(out, config, state)
            report(r + 1, f"round {r}: done", row)
    assert state.models is not None
    return ExploreResult(rows=state.rows, models=state.models)

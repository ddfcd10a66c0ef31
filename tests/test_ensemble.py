"""The disagreement strategies' batched machinery: a stacked ensemble computes and trains what its members would
alone, and a batch of iCEM plans is the per-decision plans."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from mpcu.envs import make_env
from mpcu.explore.config import ExploreConfig
from mpcu.explore.loop import _dataset, _train_members, derived_seed, explore
from mpcu.explore.store import load_state
from mpcu.learn.ensemble import MemberLoop, StackedMLP, stack, train_ensemble
from mpcu.learn.models import DynamicsModel, make_dynamics
from mpcu.learn.targets import Transitions
from mpcu.learn.train import TrainConfig, model_config_for, train
from mpcu.plan.peers import ICEMPlanner


def _members(e: int, kind: str = "mlp") -> tuple[list[DynamicsModel], Transitions]:
    env = make_env("tower2d")
    config = model_config_for(env, TrainConfig(hidden=16, layers=2, model=kind))
    g = torch.Generator().manual_seed(0)
    n = config.n_objects
    data = Transitions(state=torch.randn(64, n, 15, generator=g), action=10 * torch.randn(64, 2, generator=g),
                       next_state=torch.randn(64, n, 15, generator=g))
    members = []
    for i in range(e):
        torch.manual_seed(i)
        m = make_dynamics(config)
        m.fit_normalisers(data.state, data.next_state)
        members.append(m)
    return members, data  # type: ignore[return-value]


def test_a_stacked_mlp_rolls_out_what_each_member_rolls_out() -> None:
    members, data = _members(3)
    ensemble = stack(members)
    assert isinstance(ensemble, StackedMLP) and len(ensemble) == 3
    actions = torch.randn(5, 4, 2, generator=torch.Generator().manual_seed(1)) * 10
    with torch.no_grad():
        got = ensemble.rollout(data.state[:5], actions)
        want = torch.stack([m.rollout(data.state[:5], actions) for m in members])
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    for member, back in zip(members, ensemble.members(), strict=True):
        for a, b in zip(member.state_dict().values(), back.state_dict().values(), strict=True):
            torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_training_members_stacked_is_training_each_alone() -> None:
    members, data = _members(3)
    seeds = [11, 12, 13]
    together = train_ensemble(members, data, generators=[torch.Generator().manual_seed(s) for s in seeds],
                              steps=30, batch_size=16, lr=2e-3)
    alone = [train_ensemble([m], data, generators=[torch.Generator().manual_seed(s)], steps=30, batch_size=16,
                            lr=2e-3)[0] for m, s in zip(members, seeds, strict=True)]
    for a, b, start in zip(together, alone, members, strict=True):
        for (name, x), y, x0 in zip(a.state_dict().items(), b.state_dict().values(), start.state_dict().values(),
                                    strict=True):
            torch.testing.assert_close(x, y, rtol=1e-4, atol=1e-5, msg=name)
            if name.startswith("net."):
                assert not torch.equal(x, x0), name  # trained, and the caller's members left as they were


def test_a_transformer_ensemble_runs_member_by_member() -> None:
    members, data = _members(2, kind="transformer")
    ensemble = stack(members)
    assert isinstance(ensemble, MemberLoop)
    actions = torch.randn(3, 2, 2, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        got = ensemble.rollout(data.state[:3], actions)
        want = torch.stack([m.rollout(data.state[:3], actions) for m in members])
    torch.testing.assert_close(got, want)
    trained = train_ensemble(members, data, generators=[torch.Generator().manual_seed(s) for s in (1, 2)], steps=3,
                             batch_size=8, lr=1e-3)
    assert [type(m) for m in trained] == [type(m) for m in members]


@pytest.mark.parametrize("env_name", ["tower2d", "arm2d"])  # a ball of one step; a box of coloured-noise torques
def test_a_batch_of_icem_plans_is_the_plans_one_by_one(env_name: str) -> None:
    space = make_env(env_name).action_space
    k, candidates = 4, 40
    targets = space.sample(k, generator=torch.Generator().manual_seed(5))
    starts = space.sample(k, generator=torch.Generator().manual_seed(6))
    seeds = [int(torch.randint(0, 2**62, (1,), generator=torch.Generator().manual_seed(100 + i))) for i in range(k)]

    def score(action: torch.Tensor) -> torch.Tensor:  # decision-major: each decision its own target
        target = targets.repeat_interleave(action.shape[0] // k, 0)
        return -((action - target) ** 2).sum((1, 2))

    planner = ICEMPlanner()
    chosen, scored = planner.plan_batch(score, starts, space=space, candidates=candidates, seeds=seeds)
    for i in range(k):
        def alone(action: torch.Tensor, i: int = i) -> torch.Tensor:
            return -((action - targets[i]) ** 2).sum((1, 2))

        plan = planner.plan(alone, starts[i], space=space, budget=candidates,
                            generator=torch.Generator().manual_seed(100 + i))
        torch.testing.assert_close(chosen[i], plan.action, rtol=0, atol=0)
        assert plan.evaluations == scored
    assert scored <= candidates


def test_the_loops_members_train_as_train_would_with_their_seeds_and_a_killed_run_resumes(tmp_path: Path) -> None:
    config = ExploreConfig(env="tower2d", strategy="disagreement", rounds=2, per_round=8, initial=30, steps=40,
                           curiosity_steps=2, batch_size=32, hidden=16, test_n=10, budget=400, ensemble=3)
    calls = {"n": 0}

    def stop_in_round_two() -> bool:
        calls["n"] += 1
        return calls["n"] > 2

    with pytest.raises(InterruptedError):
        explore(config, tmp_path / "part", should_stop=stop_in_round_two)
    env = make_env("tower2d")
    state = load_state(tmp_path / "part", config, env)
    assert len(state.rows) == 2 and len(state.ensemble) == 2  # round 1's members, read back
    index = np.arange(len(state.split))
    held, curious, trained = (torch.from_numpy(index[state.split == s]) for s in (2, 1, 0))
    split = (held, curious, trained)
    for init in ((), state.ensemble):
        got = _train_members(config, env, state, 2, init)
        for i, member in enumerate(got):
            cfg = TrainConfig(steps=10, curiosity_steps=1, batch_size=32, hidden=16, eval_every=40,
                              lr=config.warm_lr if init else config.lr, seed=derived_seed(0, 2, 11 + i))
            want = train(_dataset(env, state), cfg, init=init[i] if init else None, split=split).models.dynamics
            for (name, x), y in zip(member.dynamics.state_dict().items(), want.state_dict().values(), strict=True):
                torch.testing.assert_close(x, y, rtol=1e-4, atol=1e-5, msg=name)
    times = ("choose_s", "simulate_s", "train_s", "metrics_s", "elapsed_s")
    resumed = explore(config, tmp_path / "part").rows
    whole = explore(config, tmp_path / "whole").rows
    assert [{k: v for k, v in r.items() if k not in times} for r in resumed] == \
        [{k: v for k, v in r.items() if k not in times} for r in whole]
    assert not list((tmp_path / "whole" / "round-2").glob("ensemble-*"))  # the last round's would choose nothing


@pytest.mark.parametrize("strategy", ["disagreement", "disagreement-icem"])
def test_the_disagreement_strategies_give_the_same_curves_for_the_same_seed(strategy: str, tmp_path: Path) -> None:
    config = ExploreConfig(env="tower2d", strategy=strategy, rounds=2, per_round=8, initial=30, steps=20,
                           curiosity_steps=10, batch_size=64, hidden=32, test_n=20, budget=400, ensemble=3)
    a, b = (explore(config, tmp_path / name).rows for name in ("a", "b"))
    times = ("choose_s", "simulate_s", "train_s", "metrics_s", "elapsed_s")
    assert [{k: v for k, v in r.items() if k not in times} for r in a] == \
        [{k: v for k, v in r.items() if k not in times} for r in b]
    with np.load(tmp_path / "a" / "data.npz") as da, np.load(tmp_path / "b" / "data.npz") as db:
        np.testing.assert_array_equal(da["action"], db["action"])

"""Evaluation: plan a force per case, simulate it in MuJoCo, measure interaction with the tower.

Ground truth is MuJoCo's simulation of the chosen force. A box has *moved* when its centre
moved more than 10% of the box edge; the tower has *toppled* when the top box's centre ends
below half its starting height.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mpcu.checks import NonFiniteError, check_seed
from mpcu.data import sample_forces
from mpcu.envs import ENV_NAMES, Layout, make_env
from mpcu.envs.base import Env
from mpcu.models import TrainedModels, to_model_state
from mpcu.objectives import curiosity_objective
from mpcu.planners import PLANNERS, make_planner
from mpcu.progress import Progress, ProgressFn
from mpcu.sim import Rollouts, Simulator
from mpcu.state import FloatArray

MOVED_FRACTION = 0.1
"""A box moved when its centre travelled more than this fraction of the box edge."""


class CasesError(ValueError):
    """A cases file is malformed; the message names the problem."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class Cases:
    """Layouts plus the pre-MPCu initial force of each."""

    layout: Layout
    force: FloatArray
    """``[B, A]`` initial forces (where ``gradient`` starts)."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class EvalConfig:
    """What ``mpcu evaluate`` measures."""

    env: str = "tower2d"
    """Registered scene name."""
    planner: str = "gradient"
    """Registered planner name."""
    budget: int = 256
    """Model evaluations per decision."""
    episodes: int = 200
    """Random held-out cases, when no cases file is given."""
    seed: int = 0
    """Seed of the held-out cases and of the planner."""

    def __post_init__(self) -> None:
        if self.env not in ENV_NAMES:
            raise ValueError(f"unknown scene {self.env!r}; choose one of {', '.join(ENV_NAMES)}")
        if self.planner not in PLANNERS:
            raise ValueError(f"unknown planner {self.planner!r}; choose one of {', '.join(PLANNERS)}")
        if self.budget <= 0:
            raise ValueError(f"budget must be positive, got {self.budget}")
        if self.episodes <= 0:
            raise ValueError(f"episodes must be positive, got {self.episodes}")
        check_seed(self.seed)


@dataclasses.dataclass(frozen=True, kw_only=True)
class EvalJobConfig(EvalConfig):
    """An evaluation request as the lab takes it: :class:`EvalConfig` plus which model."""

    run: str | None = None
    """Model id (the lab's ``/api/models``) or run directory; ``None``: the shipped model."""


def held_out_cases(env: Env, n: int, *, seed: int) -> Cases:
    """Random layouts and initial forces from a stream no ``generate`` seed produces."""
    rng = np.random.default_rng([seed, 0x4E1D])
    layout = env.sample_layouts(n, generator=rng)
    return Cases(layout=layout, force=sample_forces(n, env, generator=rng))


def parse_cases(obj: Any, env: Env) -> Cases:
    """Validate a cases document (see ``mpcu evaluate --help``) for ``env``.

    Raises:
        CasesError: naming the first bad field.
    """
    if not isinstance(obj, dict):
        raise CasesError("cases file must hold a JSON object")
    if obj.get("env") != env.name:
        raise CasesError(f"cases file is for env {obj.get('env')!r}, not {env.name!r}")
    cases = obj.get("cases")
    if not isinstance(cases, list) or not cases:
        raise CasesError("cases must be a non-empty list")
    d = 1 if env.action_dim == 2 else 2
    cols: dict[str, list[list[float]]] = {"ball": [], "tower": [], "force": []}
    sizes = {"ball": d, "tower": d, "force": env.action_dim}
    for i, case in enumerate(cases):
        if not isinstance(case, dict):
            raise CasesError(f"cases[{i}] must be an object")
        unknown = set(case) - set(sizes)
        if unknown:
            raise CasesError(f"cases[{i}] has unknown field {sorted(unknown)[0]!r}")
        for key, size in sizes.items():
            value = case.get(key)
            if (not isinstance(value, list) or len(value) != size
                    or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in value)):
                raise CasesError(f"cases[{i}].{key} must be a list of {size} numbers")
            if not all(math.isfinite(v) for v in value):
                raise CasesError(f"cases[{i}].{key} has a non-finite number")
            cols[key].append([float(v) for v in value])
    force = np.array(cols["force"])
    norms = np.linalg.norm(force, axis=-1)
    over = np.nonzero(norms > env.max_force * (1 + 1e-9))[0]
    if over.size:
        i = int(over[0])
        raise CasesError(f"cases[{i}].force has norm {norms[i]:.4g} N, past max_force {env.max_force:g} N")
    layout = Layout(ball=np.array(cols["ball"]), tower=np.array(cols["tower"]))
    try:
        env.validate_layout(layout)
    except ValueError as exc:
        raise CasesError(str(exc)) from exc
    return Cases(layout=layout, force=force)


def load_cases(path: str | os.PathLike[str], env: Env) -> Cases:
    """Read and validate a cases file."""
    try:
        obj = json.loads(Path(path).read_text())
    except FileNotFoundError as exc:
        raise CasesError(f"cases file {path} does not exist") from exc
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CasesError(f"cases file {path} is not valid JSON: {exc}") from exc
    return parse_cases(obj, env)


@dataclasses.dataclass(frozen=True, kw_only=True)
class Outcome:
    """Ground-truth interaction of simulated forces, per case."""

    displacement: FloatArray
    """``[B, n_boxes]`` how far each box centre moved, metres."""
    moved: np.ndarray[Any, np.dtype[np.bool_]]
    """``[B, n_boxes]`` displacement > 10% of the box edge."""
    toppled: np.ndarray[Any, np.dtype[np.bool_]]
    """``[B]`` the top box ended below half its starting height."""


def measure(env: Env, sim: Simulator, qpos: FloatArray, qvel: FloatArray, action: FloatArray) -> Outcome:
    """Simulate ``action [B, A]`` from ``qpos, qvel`` and measure the boxes."""
    return outcome_of(env, sim.run(qpos, qvel, action))


def outcome_of(env: Env, rollouts: Rollouts) -> Outcome:
    """Measure the boxes of simulated scenarios (first against last state)."""
    start, end = env.box_positions(rollouts.qpos[:, 0]), env.box_positions(rollouts.qpos[:, -1])
    disp = np.linalg.norm(end - start, axis=-1)
    return Outcome(displacement=disp, moved=disp > MOVED_FRACTION * env.box_edge,
                   toppled=end[:, -1, 2] < 0.5 * start[:, -1, 2])


def rates(outcome: Outcome, prefix: str = "") -> dict[str, float]:
    """Interaction, multi-interaction and topple rates of an :class:`Outcome`."""
    n_moved = outcome.moved.sum(-1)
    return {
        f"{prefix}interaction_rate": float((n_moved >= 1).mean()),
        f"{prefix}multi_interaction_rate": float((n_moved >= 2).mean()),
        f"{prefix}topple_rate": float(outcome.toppled.mean()),
    }


@dataclasses.dataclass(frozen=True, kw_only=True)
class EvalResult:
    """Summary figures plus everything needed to re-check each case."""

    summary: dict[str, Any]
    qpos: FloatArray
    qvel: FloatArray
    initial_force: FloatArray
    """``[B, A]`` pre-MPCu forces."""
    action: FloatArray
    """``[B, A]`` the planner's forces."""
    outcome: Outcome
    scores: FloatArray
    """``[B]`` the objective value the planner reported (NaN for ``random``)."""


def evaluate(
    config: EvalConfig,
    models: TrainedModels,
    cases: Cases | None = None,
    *,
    on_progress: ProgressFn | None = None,
) -> EvalResult:
    """Plan one force per case with ``config.planner`` and measure both it and the initial force."""
    env = make_env(config.env)
    if models.env != env.name:
        raise ValueError(f"model was trained on {models.env}, not {env.name}")
    planner = make_planner(config.planner)
    cases = cases or held_out_cases(env, config.episodes, seed=config.seed)
    qpos, qvel = env.initial_qpos_qvel(cases.layout)
    model_states = to_model_state(torch.from_numpy(env.object_states(qpos, qvel)).float())
    gen = torch.Generator().manual_seed(config.seed)
    n = len(cases.layout)
    actions = np.zeros((n, env.action_dim))
    scores = np.zeros(n)
    times, evals = [], []
    # A decision is ~100 tiny tensor ops: one thread beats a pool's synchronisation by ~10x.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        for i in range(n):
            start = time.perf_counter()
            objective = curiosity_objective(models, model_states[i])
            initial = torch.from_numpy(cases.force[i : i + 1]).float()
            plan = planner.plan(objective, initial, max_norm=env.max_force, budget=config.budget, generator=gen)
            times.append(time.perf_counter() - start)
            actions[i] = plan.action[0].detach().numpy()
            scores[i] = plan.score
            if plan.evaluations > 0 and not (np.isfinite(scores[i]) and np.all(np.isfinite(actions[i]))):
                # A diverged model scores every force NaN: its "choice" would be measured as a real result.
                raise NonFiniteError(f"the model's curiosity score is {scores[i]} on case {i}: it cannot be evaluated")
            evals.append(plan.evaluations)
            if on_progress is not None:
                on_progress(Progress(step=i + 1, total=n, metrics={}, phase="plan"))
    finally:
        torch.set_num_threads(threads)
    # Float32 planning can overshoot the ball by an ulp; the simulator gets exactly |f| <= max.
    norms = np.linalg.norm(actions, axis=-1, keepdims=True)
    actions = actions * np.minimum(1.0, env.max_force / np.maximum(norms, 1e-12))
    with Simulator(env) as sim:
        post = measure(env, sim, qpos, qvel, actions)
        pre = measure(env, sim, qpos, qvel, cases.force)
    summary: dict[str, Any] = {
        "env": env.name,
        "planner": planner.name,
        "cases": n,
        "budget": config.budget,
        **rates(post),
        **rates(pre, "pre_"),
        "model_evaluations": float(np.mean(evals)),
        "decision_ms_median": float(np.median(times) * 1e3),
        "force_fraction_mean": float(np.mean(np.linalg.norm(actions, axis=-1)) / env.max_force),
    }
    return EvalResult(summary=summary, qpos=qpos, qvel=qvel, initial_force=cases.force, action=actions,
                      outcome=post, scores=scores)


def export_records(result: EvalResult, env: Env) -> dict[str, Any]:
    """Per-case records for ``--export``: replayable with plain MuJoCo from ``mpcu env export``."""
    world = env.world_force(result.action)
    records = [
        {
            "qpos": result.qpos[i].tolist(),
            "qvel": result.qvel[i].tolist(),
            "action": result.action[i].tolist(),
            "force": world[i].tolist(),
            "initial_force": env.world_force(result.initial_force[i : i + 1])[0].tolist(),
            "box_displacement": result.outcome.displacement[i].tolist(),
            "interaction": bool(result.outcome.moved[i].any()),
            "toppled": bool(result.outcome.toppled[i]),
        }
        for i in range(len(result.action))
    ]
    return {"env": env.name, "summary": result.summary, "moved_threshold": MOVED_FRACTION * env.box_edge,
            "cases": records}

"""Evaluation: plan an action per case, simulate it in MuJoCo, measure what it did with the scene's objects.

Ground truth is MuJoCo's simulation of the chosen action; what counts as interaction is the
scene's own measurement (:meth:`mpcu.envs.base.Env.measure`): an object has moved when its
centre travelled more than 10% of its size.

Cases file (``mpcu evaluate --cases FILE``): ``{"env": NAME, "cases": [CASE, ...]}`` where each
case gives the scene's layout arrays by name plus the initial action ``[H, A]``::

    tower2d: {"ball": [x], "tower": [x], "action": [[fx, fz]]}
    tower3d: {"ball": [x, y], "tower": [x, y], "action": [[fx, fy, fz]]}
    arm2d:   {"joints": [q0, q1], "sphere": [x, y], "action": [[t0, t1], ... 20 steps]}
    arm3d:   {"joints": [5 angles], "sphere": [x, y], "tower": [x, y], "cylinder": [x, y],
              "action": [[5 torques], ... 20 steps]}

A one-step scene also takes ``"force": [..]`` for ``"action": [[..]]`` (the first cases format).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from pathlib import Path
from typing import Any, TypeGuard

import numpy as np
import torch

from mpcu.checks import NonFiniteError, check_seed
from mpcu.data import sample_actions
from mpcu.envs import Layout, check_env_name, make_env
from mpcu.envs.base import MOVED_FRACTION, Env, Outcome
from mpcu.learn.models import TrainedModels, to_model_state
from mpcu.plan.objectives import curiosity_cost, curiosity_objective
from mpcu.plan.planners import PLANNERS, default_budget, make_planner
from mpcu.progress import Progress, ProgressFn
from mpcu.sim import Simulator
from mpcu.state import FloatArray


class CasesError(ValueError):
    """A cases file is malformed; the message names the problem."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class Cases:
    """Layouts plus the pre-MPCu initial action of each."""

    layout: Layout
    action: FloatArray
    """``[B, H, A]`` initial actions (where ``gradient`` starts)."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class EvalConfig:
    """What ``mpcu evaluate`` measures."""

    env: str = "tower2d"
    """Registered scene name."""
    planner: str = "gradient"
    """Registered planner name."""
    budget: int | None = None
    """Model transitions per decision (:mod:`mpcu.plan.planners`' convention); ``None``: the default,
    1024 candidates' worth (1024 on the towers, 20,480 on the arms)."""
    episodes: int = 200
    """Random held-out cases, when no cases file is given."""
    seed: int = 0
    """Seed of the held-out cases and of the planner."""
    horizon: int | None = None
    """Action steps of the scene variant to plan in (torque scenes); ``None``: the scene's own."""

    def __post_init__(self) -> None:
        check_env_name(self.env)
        if self.planner not in PLANNERS:
            raise ValueError(f"unknown planner {self.planner!r}; choose one of {', '.join(PLANNERS)}")
        space = make_env(self.env, self.horizon).action_space
        cost = curiosity_cost(space)
        if self.budget is not None and self.budget < cost:
            raise ValueError(f"budget must be at least one candidate's cost ({cost} model transitions in "
                             f"{self.env} with H = {space.horizon}), got {self.budget}")
        if self.episodes <= 0:
            raise ValueError(f"episodes must be positive, got {self.episodes}")
        check_seed(self.seed)


@dataclasses.dataclass(frozen=True, kw_only=True)
class EvalJobConfig(EvalConfig):
    """An evaluation request as the lab takes it: :class:`EvalConfig` plus which model."""

    run: str | None = None
    """Model id (the lab's ``/api/models``) or run directory; ``None``: the shipped model."""


def held_out_cases(env: Env, n: int, *, seed: int) -> Cases:
    """Random layouts and initial actions from a stream no ``generate`` seed produces."""
    rng = np.random.default_rng([seed, 0x4E1D])
    layout = env.sample_layouts(n, generator=rng)
    actions = torch.Generator().manual_seed(int(rng.integers(1 << 62)))
    return Cases(layout=layout, action=sample_actions(n, env, generator=actions))


def _numbers(value: Any, size: int) -> TypeGuard[list[float]]:
    return (isinstance(value, list) and len(value) == size
            and all(isinstance(v, int | float) and not isinstance(v, bool) for v in value))


def parse_cases(obj: Any, env: Env) -> Cases:
    """Validate a cases document (the module docstring's format) for ``env``.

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
    space = env.action_space
    fields = dict(env.layout_fields)
    cols: dict[str, list[list[float]]] = {k: [] for k in fields}
    actions: list[list[list[float]]] = []
    for i, case in enumerate(cases):
        if not isinstance(case, dict):
            raise CasesError(f"cases[{i}] must be an object")
        case = dict(case)
        key_name = "action"
        if "force" in case and "action" not in case and space.horizon == 1:
            case["action"], key_name = [case.pop("force")], "force"
        unknown = set(case) - set(fields) - {"action"}
        if unknown:
            raise CasesError(f"cases[{i}] has unknown field {sorted(unknown)[0]!r}")
        for key, width in fields.items():
            value = case.get(key)
            if not _numbers(value, width):
                raise CasesError(f"cases[{i}].{key} must be a list of {width} numbers")
            if not all(math.isfinite(v) for v in value):
                raise CasesError(f"cases[{i}].{key} has a non-finite number")
            cols[key].append([float(v) for v in value])
        action = case.get("action")
        if key_name == "force" and not (isinstance(action, list) and _numbers(action[0], space.dim)):
            raise CasesError(f"cases[{i}].force must be a list of {space.dim} numbers")
        if not (isinstance(action, list) and len(action) == space.horizon
                and all(_numbers(step, space.dim) for step in action)):
            raise CasesError(f"cases[{i}].action must be [H, A] = {space.horizon} lists of {space.dim} numbers")
        try:
            space.check(np.asarray([action], dtype=float), field=f"cases[{i}].{key_name}")
        except ValueError as exc:
            raise CasesError(str(exc)) from exc
        actions.append(action)
    layout = Layout({k: np.array(v) for k, v in cols.items()})
    try:
        env.validate_layout(layout)
    except ValueError as exc:
        raise CasesError(str(exc)) from exc
    return Cases(layout=layout, action=np.asarray(actions, dtype=float))


def load_cases(path: str | os.PathLike[str], env: Env) -> Cases:
    """Read and validate a cases file."""
    try:
        obj = json.loads(Path(path).read_text())
    except FileNotFoundError as exc:
        raise CasesError(f"cases file {path} does not exist") from exc
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CasesError(f"cases file {path} is not valid JSON: {exc}") from exc
    return parse_cases(obj, env)


def measure(env: Env, sim: Simulator, qpos: FloatArray, qvel: FloatArray, action: FloatArray) -> Outcome:
    """Simulate ``action [B, H, A]`` from ``qpos, qvel`` and measure it (the scene's :meth:`~Env.measure`)."""
    rollouts = sim.run(qpos, qvel, action)
    return env.measure(rollouts.states, rollouts.qpos)


@dataclasses.dataclass(frozen=True, kw_only=True)
class EvalResult:
    """Summary figures plus everything needed to re-check each case."""

    summary: dict[str, Any]
    qpos: FloatArray
    qvel: FloatArray
    initial_action: FloatArray
    """``[B, H, A]`` pre-MPCu actions."""
    action: FloatArray
    """``[B, H, A]`` the planner's actions."""
    outcome: Outcome
    pre_outcome: Outcome
    scores: FloatArray
    """``[B]`` the objective value of each chosen action, on the model."""


def evaluate(
    config: EvalConfig,
    models: TrainedModels,
    cases: Cases | None = None,
    *,
    on_progress: ProgressFn | None = None,
) -> EvalResult:
    """Plan one action per case with ``config.planner`` and measure both it and the initial action."""
    env = make_env(config.env, config.horizon)
    if models.env != env.name:
        raise ValueError(f"model was trained on {models.env}, not {env.name}")
    space = env.action_space
    budget = config.budget or default_budget(curiosity_cost(space))
    planner = make_planner(config.planner)
    cases = cases or held_out_cases(env, config.episodes, seed=config.seed)
    qpos, qvel = env.initial_qpos_qvel(cases.layout)
    model_states = to_model_state(torch.from_numpy(env.object_states(qpos, qvel)).float())
    gen = torch.Generator().manual_seed(config.seed)
    n = len(cases.layout)
    actions = np.zeros((n, space.horizon, space.dim))
    scores, pre_scores = np.zeros(n), np.zeros(n)
    times, evals = [], []
    # A decision is ~100 tiny tensor ops: one thread beats a pool's synchronisation by ~10x.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        for i in range(n):
            start = time.perf_counter()
            objective = curiosity_objective(models, space, model_states[i])
            initial = torch.from_numpy(cases.action[i]).float()
            plan = planner.plan(objective, initial, space=space, budget=budget, generator=gen)
            times.append(time.perf_counter() - start)
            actions[i] = plan.action.detach().double().numpy()
            with torch.no_grad():  # the objective reached, for every planner alike (not counted as evaluations)
                pair = objective(torch.stack([plan.action.float(), initial]))
            scores[i], pre_scores[i] = float(pair[0]), float(pair[1])
            if plan.evaluations > 0 and not (np.isfinite(scores[i]) and np.all(np.isfinite(actions[i]))):
                # A diverged model scores every action NaN: its "choice" would be measured as a real result.
                raise NonFiniteError(f"the model's curiosity score is {scores[i]} on case {i}: it cannot be evaluated")
            evals.append(plan.evaluations)
            if on_progress is not None:
                on_progress(Progress(step=i + 1, total=n, metrics={}, phase="plan", unit="episodes"))
    finally:
        torch.set_num_threads(threads)
    # Float32 planning can overshoot a bound by an ulp; the simulator gets exactly feasible actions.
    actions = space.project(torch.from_numpy(actions)).numpy()
    with Simulator(env) as sim:
        post = measure(env, sim, qpos, qvel, actions)
        pre = measure(env, sim, qpos, qvel, cases.action)
    lo, hi = mean_ci(scores)
    summary: dict[str, Any] = {
        "env": env.name,
        "planner": planner.name,
        "cases": n,
        "budget": budget,
        "horizon": space.horizon,
        **post.rates(),
        **pre.rates("pre_"),
        "objective_mean": float(np.mean(scores)),
        "objective_ci95": [lo, hi],
        "pre_objective_mean": float(np.mean(pre_scores)),
        "model_evaluations": float(np.mean(evals)),
        "decision_ms_median": float(np.median(times) * 1e3),
        "action_fraction_mean": float(np.mean(space.fraction(actions))),
        "action_dim": space.size,
    }
    return EvalResult(summary=summary, qpos=qpos, qvel=qvel, initial_action=cases.action, action=actions,
                      outcome=post, pre_outcome=pre, scores=scores)


def mean_ci(values: FloatArray, z: float = 1.96) -> tuple[float, float]:
    """The normal-approximation 95% confidence interval of the mean of ``values``."""
    v = np.asarray(values, dtype=float)
    half = z * float(v.std(ddof=1)) / math.sqrt(len(v)) if len(v) > 1 else math.nan
    return float(v.mean()) - half, float(v.mean()) + half


def world_force(env: Env, action: FloatArray) -> FloatArray | None:
    """The world-frame force ``[B, 3]`` of one-step force actions ``[B, 1, A]`` (the view's ``action_axes``)."""
    axes = env.view.action_axes
    if axes is None or env.action_space.horizon != 1:
        return None
    return np.asarray(np.asarray(action)[:, 0] @ np.asarray(axes))


def export_records(result: EvalResult, env: Env) -> dict[str, Any]:
    """Per-case records for ``--export``: replayable with plain MuJoCo from ``mpcu env export``."""
    world, world_pre = world_force(env, result.action), world_force(env, result.initial_action)
    records = []
    for i in range(len(result.action)):
        record: dict[str, Any] = {
            "qpos": result.qpos[i].tolist(),
            "qvel": result.qvel[i].tolist(),
            "action": result.action[i].tolist(),
            "initial_action": result.initial_action[i].tolist(),
            "objective": float(result.scores[i]),
            "displacement": dict(zip(result.outcome.targets, result.outcome.displacement[i].tolist(), strict=True)),
            "interaction": bool(result.outcome.moved[i].any()),
            "objects_moved": int(result.outcome.moved[i].sum()),
            **{name: bool(flag[i]) for name, flag in result.outcome.events.items()},
        }
        if world is not None and world_pre is not None:
            record["force"], record["initial_force"] = world[i].tolist(), world_pre[i].tolist()
        records.append(record)
    sizes = {env.rows[i].name: env.rows[i].size for i in env.targets}
    return {"env": env.name, "summary": result.summary,
            "moved_threshold": {k: MOVED_FRACTION * v for k, v in sizes.items()}, "cases": records}

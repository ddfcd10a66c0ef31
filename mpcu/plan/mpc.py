"""Goal-reaching MPC in closed loop (the paper's Fig. 3b use of the dynamics model): plan, act ``k`` steps, re-plan.

Per episode a layout, a target object and a goal position (:mod:`mpcu.plan.goals`: random
reachable goals, goals files, where goals may lie): from MuJoCo's *true* current state the
planner searches ``[H, A]`` actions on :func:`~mpcu.plan.objectives.goal_objective` (the negated
squared distance of the object's predicted position ``T`` control steps ahead, minus a small
control cost), MuJoCo executes the plan's first ``replan_every`` control steps
(:meth:`~mpcu.sim.Simulator.run` from the current ``qpos, qvel``, keeping the state at step ``k``),
and the next plan starts from the last one shifted by what was executed (zeros appended), until
``time_limit`` control steps have passed.

**Success**: the object's centre ends within its row size (:attr:`~mpcu.envs.base.Row.size`: a
sphere's diameter, a box's edge; the towers' ball counts in box edges, 0.1 m) of the goal, measured
in the object's plane of motion (:func:`~mpcu.plan.goals.plane_axes`): the table's ``(x, y)`` for the
arms and ``tower3d``'s floor, the scene's ``x-z`` plane for ``tower2d``.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Any

import numpy as np
import torch

from mpcu.checks import NonFiniteError, check_seed
from mpcu.envs import check_env_name, make_env
from mpcu.envs.base import Env
from mpcu.learn.models import TrainedModels, to_model_state
from mpcu.plan.goals import Goals, goal_objects, plane_axes, sample_goals
from mpcu.plan.objectives import goal_objective
from mpcu.plan.planners import PLANNERS, Planner, default_budget, make_planner
from mpcu.progress import Progress, ProgressFn
from mpcu.sim import Simulator
from mpcu.state import POS, FloatArray

ARM_REPLAN_EVERY = 5
"""Control steps executed per plan on a torque scene (0.25 s): 4 re-plans per 20-step plan."""
DEFAULT_TIME_LIMIT = 60
"""Control steps per episode (3 s): 12 re-plans on an arm, 3 pushes on a tower."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class MPCConfig:
    """What ``mpcu mpc`` runs."""

    env: str = "arm2d"
    """Registered scene name."""
    planner: str = "gradient"
    """Registered planner name (``gradient``: descent on the goal distance through the dynamics model)."""
    episodes: int = 100
    """Random goals (:func:`sample_goals`), when no goals file is given."""
    seed: int = 0
    """Seed of the goals and of the planner."""
    budget: int | None = None
    """Model transitions per re-plan (:mod:`mpcu.plan.planners`' convention; one candidate costs ``T``);
    ``None``: the default, 1024 candidates' worth (20,480: ``T = 20`` in every scene)."""
    replan_every: int | None = None
    """``k``: control steps executed per plan; ``None``: 5 on the arms (0.25 s), the whole scenario
    (``T = 20``: one push, then the ball runs freely) on the towers."""
    time_limit: int = DEFAULT_TIME_LIMIT
    """Control steps per episode (60: 3 s); the last chunk is cut at the limit."""
    object: str | None = None
    """Row to bring to the goal (:func:`goal_objects`); ``None``: the scene's first (the sphere, the ball)."""
    running: float = 0.0
    """Weight of the mean squared distance along the predicted rollout, added to the final one
    (:func:`~mpcu.plan.objectives.goal_objective`'s ``running``; 0: the final distance only)."""
    effort: float = 0.01
    """Weight of the mean squared action in units of its bound (goal_objective's ``effort``): a control
    cost, as classic MPC's. Small against a distance still to cover (``0.01 * 0.25`` m^2 for random
    torques), it makes doing nothing the best plan once the object is there; without it the arm
    often knocks a sphere it has delivered away again (arm2d, tuning goals: 0.825 -> 0.925)."""

    def __post_init__(self) -> None:
        check_env_name(self.env)
        if self.planner not in PLANNERS:
            raise ValueError(f"unknown planner {self.planner!r}; choose one of {', '.join(PLANNERS)}")
        if self.episodes <= 0:
            raise ValueError(f"episodes must be positive, got {self.episodes}")
        check_seed(self.seed)
        env = make_env(self.env)
        steps = env.action_space.steps
        if self.budget is not None and self.budget < steps:
            raise ValueError(f"budget must be at least one candidate's cost ({steps} model transitions in "
                             f"{self.env}), got {self.budget}")
        if self.replan_every is not None and not 1 <= self.replan_every <= steps:
            raise ValueError(f"replan_every must be in [1, {steps}] control steps (a plan's length), "
                             f"got {self.replan_every}")
        if self.time_limit <= 0:
            raise ValueError(f"time_limit must be a positive number of control steps, got {self.time_limit}")
        for name in ("running", "effort"):
            weight = getattr(self, name)
            if not (math.isfinite(weight) and weight >= 0):
                raise ValueError(f"{name} must be a finite weight >= 0, got {weight}")
        objects = goal_objects(env)
        if self.object is not None and self.object not in objects:
            raise ValueError(f"{self.env} has no goal object {self.object!r}; choose one of {', '.join(objects)}")

    def chunk(self, env: Env) -> int:
        """``k``: control steps executed per plan (:attr:`replan_every` or the scene's default)."""
        if self.replan_every is not None:
            return self.replan_every
        return env.action_space.steps if env.view.initial_action == "force" else ARM_REPLAN_EVERY

    def row(self, env: Env) -> int:
        """Index of the goal object's row."""
        name = self.object or goal_objects(env)[0]
        return next(i for i, r in enumerate(env.rows) if r.name == name)


# -- the closed loop ----------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True, kw_only=True)
class Chunk:
    """One plan and the part of it MuJoCo executed."""

    plan: FloatArray
    """``[H, A]`` the planner's action."""
    controls: FloatArray
    """``[k, nu]`` MuJoCo's ``ctrl`` at each executed control step (the scene's ``to_ctrl``)."""
    qpos: FloatArray
    """``[nq]`` MuJoCo's positions after the chunk."""
    qvel: FloatArray
    """``[nv]`` MuJoCo's velocities after the chunk."""
    plan_ms: float
    """Wall-clock milliseconds of the plan."""
    evaluations: int
    """Model transitions the plan spent."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class Episode:
    """One closed-loop episode."""

    qpos: FloatArray
    """``[nq]`` initial MuJoCo positions."""
    qvel: FloatArray
    """``[nv]`` initial MuJoCo velocities."""
    goal: FloatArray
    """``[3]`` the goal, metres, world frame."""
    start: FloatArray
    """``[3]`` the object's centre at the start."""
    final: FloatArray
    """``[3]`` the object's centre at the time limit, in MuJoCo."""
    chunks: tuple[Chunk, ...]
    distance: float
    """Final distance to the goal in the plane of motion, metres."""
    initial_distance: float
    """The same at the start."""
    success: bool
    """``distance <=`` the object's size."""


def run_episode(config: MPCConfig, models: TrainedModels, sim: Simulator, planner: Planner, qpos: FloatArray,
                qvel: FloatArray, goal: FloatArray, *, budget: int, generator: torch.Generator) -> Episode:
    """Plan, execute ``k`` steps in MuJoCo and re-plan from MuJoCo's state until the time limit."""
    env = sim.env
    space, spc, row = env.action_space, env.steps_per_control, config.row(env)
    k, axes, size = config.chunk(env), list(plane_axes(env)), env.rows[row].size
    target = torch.from_numpy(goal).float()
    initial = torch.zeros(space.horizon, space.dim)
    q, v = np.asarray(qpos, dtype=float), np.asarray(qvel, dtype=float)
    chunks: list[Chunk] = []
    t = 0
    while t < config.time_limit:
        n = min(k, config.time_limit - t)
        state = to_model_state(torch.from_numpy(env.object_states(q[None], v[None])).float())[0]
        start = time.perf_counter()
        objective = goal_objective(models, space, state, target, row=row, running=config.running,
                                   effort=config.effort)
        plan = planner.plan(objective, initial, space=space, budget=budget, generator=generator)
        ms = (time.perf_counter() - start) * 1e3
        if plan.evaluations > 0 and not (math.isfinite(plan.score) and bool(torch.isfinite(plan.action).all())):
            raise NonFiniteError(f"the model's goal distance is {plan.score} at control step {t}: it cannot plan")
        # Float32 planning can overshoot a bound by an ulp; MuJoCo gets exactly feasible actions.
        action = space.project(plan.action.detach().double()[None]).numpy()
        rollout = sim.run(q[None], v[None], action)
        controls = env.to_ctrl(action)[0, : n * spc : spc]
        q, v = rollout.qpos[0, n].copy(), rollout.qvel[0, n].copy()
        chunks.append(Chunk(plan=action[0], controls=controls, qpos=q, qvel=v, plan_ms=ms,
                            evaluations=plan.evaluations))
        shift = min(n // space.hold, space.horizon)
        initial = torch.cat([plan.action.detach()[shift:], torch.zeros(shift, space.dim)])
        t += n
    first = np.asarray(env.object_states(np.asarray(qpos, dtype=float)[None], np.asarray(qvel, dtype=float)[None]))
    start_pos, final = first[0, row, POS], np.asarray(env.object_states(q[None], v[None])[0, row, POS])
    distance = float(np.linalg.norm((final - goal)[axes]))
    return Episode(qpos=np.asarray(qpos, dtype=float), qvel=np.asarray(qvel, dtype=float), goal=goal,
                   start=start_pos, final=final, chunks=tuple(chunks), distance=distance,
                   initial_distance=float(np.linalg.norm((start_pos - goal)[axes])), success=distance <= size)


@dataclasses.dataclass(frozen=True, kw_only=True)
class MPCResult:
    """Summary figures plus every episode."""

    summary: dict[str, Any]
    goals: Goals
    episodes: tuple[Episode, ...]


def run_mpc(config: MPCConfig, models: TrainedModels, goals: Goals | None = None, *,
            on_progress: ProgressFn | None = None) -> MPCResult:
    """Run ``config.planner`` in closed loop on every goal (random ones from ``config.seed`` unless given)."""
    env = make_env(config.env)
    if models.env != env.name:
        raise ValueError(f"model was trained on {models.env}, not {env.name}")
    row, space = config.row(env), env.action_space
    budget = config.budget or default_budget(space.steps)
    planner = make_planner(config.planner)
    if goals is None:
        goals = sample_goals(env, config.episodes, row=row, seed=config.seed)
    qpos, qvel = env.initial_qpos_qvel(goals.layout)
    gen = torch.Generator().manual_seed(config.seed)
    episodes: list[Episode] = []
    # A plan is ~100 tiny tensor ops: one thread beats a pool's synchronisation (as in evaluate).
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with Simulator(env, nthread=1) as sim:
            for i in range(len(goals)):
                episodes.append(run_episode(config, models, sim, planner, qpos[i], qvel[i], goals.goal[i],
                                            budget=budget, generator=gen))
                if on_progress is not None:
                    on_progress(Progress(step=i + 1, total=len(goals), metrics={}, phase="episode"))
    finally:
        torch.set_num_threads(threads)
    size = env.rows[row].size
    distance = np.asarray([e.distance for e in episodes])
    plan_ms = [c.plan_ms for e in episodes for c in e.chunks]
    summary: dict[str, Any] = {
        "env": env.name, "planner": planner.name, "object": env.rows[row].name, "episodes": len(episodes),
        "success_rate": float(np.mean([e.success for e in episodes])),
        "final_distance_median_m": float(np.median(distance)),
        "final_distance_median_sizes": float(np.median(distance) / size),
        "initial_distance_median_m": float(np.median([e.initial_distance for e in episodes])),
        "plan_ms_median": float(np.median(plan_ms)),
        "replans": len(plan_ms),
        "model_evaluations": float(np.mean([c.evaluations for e in episodes for c in e.chunks])),
        "budget": budget, "replan_every": config.chunk(env), "time_limit": config.time_limit,
        "running": config.running, "effort": config.effort, "object_size_m": size,
    }
    return MPCResult(summary=summary, goals=goals, episodes=tuple(episodes))


def export_episodes(result: MPCResult, config: MPCConfig) -> dict[str, Any]:
    """Per-episode records for ``--export``: replayable with plain MuJoCo from ``mpcu env export ENV --json``."""
    env = make_env(config.env)
    records = []
    for i, e in enumerate(result.episodes):
        records.append({
            "layout": {k: v[i].tolist() for k, v in result.goals.layout.items()},
            "qpos": e.qpos.tolist(), "qvel": e.qvel.tolist(), "goal": e.goal.tolist(), "start": e.start.tolist(),
            "chunks": [{"plan": c.plan.tolist(), "controls": c.controls.tolist(), "qpos": c.qpos.tolist(),
                        "qvel": c.qvel.tolist(), "plan_ms": c.plan_ms} for c in e.chunks],
            "final_position": e.final.tolist(), "final_distance": e.distance, "success": e.success,
        })
    row = config.row(env)
    return {
        "env": env.name, "summary": result.summary, "config": dataclasses.asdict(config),
        "object": env.rows[row].name, "object_body": env.rows[row].body, "plane_axes": list(plane_axes(env)),
        "success_radius": env.rows[row].size,
        "timestep": env.timestep, "control_dt": env.control_dt, "steps_per_control": env.steps_per_control,
        "scene": f"`mpcu env export {env.name} --json`: the MJCF and every constant of the scene",
        "replay": ("Load the scene's `mjcf`, set qpos/qvel from an episode, then for each chunk and each row of "
                   "its `controls` set data.ctrl to that row and call mj_step `steps_per_control` times; the "
                   "chunk's `qpos` is the state after its last row (each chunk was simulated from the previous "
                   "chunk's qpos/qvel). `final_position` is the object body's centre after the last chunk; "
                   "`final_distance` its distance to `goal` over the `plane_axes` coordinates; success: "
                   "final_distance <= success_radius."),
        "episodes": records,
    }

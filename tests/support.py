"""Helpers shared by the tests: tiny cached datasets and runs, cases documents and sampled starts of a scene,
plain-MuJoCo replay, CLI calls."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import numpy.typing as npt
import torch

from mpcu.data import GenerateConfig, generate, sample_actions
from mpcu.envs import Env, Layout, TowerEnv, make_env
from mpcu.learn.train import TrainConfig, TrainResult, train
from mpcu.storage import Dataset, load_dataset, save_run

Array = npt.NDArray[np.floating[Any]]
REPO_ROOT = Path(__file__).resolve().parent.parent

TINY_SCENARIOS = 600
"""Scenarios of the shared tiny dataset: enough that 1000 steps measurably learn in both scenes."""
TINY_TRAIN = TrainConfig(steps=1000, curiosity_steps=200, eval_every=10, hidden=64, seed=0)
"""The shared tiny run: ~4 s per scene on one core; eval_every=10 records the loss before learning."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class TinyRun:
    """A tiny generated dataset and the run trained on it, on disk and in memory."""

    env: str
    dataset_path: Path
    dataset: Dataset
    result: TrainResult
    run_dir: Path


class TinyRuns:
    """Builds each scene's tiny dataset and run once per session, on first use."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self._datasets: dict[str, Path] = {}
        self._runs: dict[str, TinyRun] = {}

    def dataset_path(self, env: str) -> Path:
        if env not in self._datasets:
            path = self.root / f"{env}.npz"
            generate(GenerateConfig(env=env, n=TINY_SCENARIOS, seed=0), path)
            self._datasets[env] = path
        return self._datasets[env]

    def run(self, env: str) -> TinyRun:
        if env not in self._runs:
            path = self.dataset_path(env)
            data = load_dataset(path)
            result = train(data, TINY_TRAIN)
            run_dir = self.root / f"run-{env}"
            save_run(run_dir, result.models, history=result.history, summary=result.summary)
            self._runs[env] = TinyRun(env=env, dataset_path=path, dataset=data, result=result, run_dir=run_dir)
        return self._runs[env]


TOWERS = ("tower2d", "tower3d")
"""The tower scenes: the ones whose cases files may give a one-step ``force`` (the first release's format)."""


def tower_env(name: str) -> TowerEnv:
    env = make_env(name)
    assert isinstance(env, TowerEnv)
    return env


def _touching(env: TowerEnv) -> float:
    return env.config.box_edge / 2 + env.config.ball_radius + env.config.min_gap


def cases_doc(env: Env, seed: int = 0) -> dict[str, Any]:
    """A well-formed cases document for any scene: two sampled layouts and sampled actions ``[H, A]``."""
    layout = env.sample_layouts(2, generator=np.random.default_rng(seed))
    action = sample_actions(2, env, generator=torch.Generator().manual_seed(seed))
    cases = [{**{k: layout[k][i].tolist() for k in env.layout_fields}, "action": action[i].tolist()}
             for i in range(2)]
    return {"env": env.name, "cases": cases}


def push_cases_doc(env: TowerEnv) -> dict[str, Any]:
    """A tower cases document in the first release's ``force`` format: a touching full push and a far ball."""
    t = _touching(env)
    if env.action_space.dim == 2:
        cases = [{"ball": [0.2 - t], "tower": [0.2], "force": [env.max_force, 0.0]},
                 {"ball": [0.9], "tower": [0.0], "force": [-3.0, 1.0]}]
    else:
        cases = [{"ball": [0.2 - t, 0.1], "tower": [0.2, 0.1], "force": [env.max_force, 0.0, 0.0]},
                 {"ball": [0.5, 0.6], "tower": [0.0, 0.0], "force": [-3.0, 1.0, 2.0]}]
    return {"env": env.name, "cases": cases}


def sample_start(env: Env, n: int, seed: int) -> tuple[Layout, Array, Array]:
    """``n`` layouts of ``env`` sampled from ``seed`` and their initial ``qpos [n, nq]``, ``qvel [n, nv]``."""
    layout = env.sample_layouts(n, generator=np.random.default_rng(seed))
    qpos, qvel = env.initial_qpos_qvel(layout)
    return layout, qpos, qvel


def plain_replay(export: dict[str, Any], qpos: Array, qvel: Array, action: Array) -> Array:
    """Re-simulate one scenario from ``mpcu env export`` JSON with nothing but MuJoCo.

    Follows the export's documented mapping: action step ``k`` of ``action [H, A]`` is the control
    over physics steps ``[k * hold * spc, (k + 1) * hold * spc)`` (``spc = control_dt / timestep``),
    zero after the last step, ``steps * spc`` ``mj_step`` calls in all.

    Returns:
        ``[T + 1, nq]`` qpos at t = 0 and after every ``control_dt`` (the last row is the horizon).
    """
    model = mujoco.MjModel.from_xml_string(export["mjcf"])
    data = mujoco.MjData(model)
    data.qpos[:] = qpos
    data.qvel[:] = qvel
    space = export["action_space"]
    every = round(export["control_dt"] / export["timestep"])
    per_action = space["hold"] * every
    out = [data.qpos.copy()]
    for k in range(space["steps"] * every):
        step = k // per_action
        data.ctrl[:] = action[step] if step < space["horizon"] else 0.0
        mujoco.mj_step(model, data)
        if (k + 1) % every == 0:
            out.append(data.qpos.copy())
    return np.asarray(out)


def body_positions(export: dict[str, Any], qpos: Array, bodies: list[str]) -> Array:
    """World positions ``[len(bodies), 3]`` of named bodies at ``qpos``, by MuJoCo's kinematics."""
    model = mujoco.MjModel.from_xml_string(export["mjcf"])
    data = mujoco.MjData(model)
    data.qpos[:] = qpos
    mujoco.mj_kinematics(model, data)
    return np.asarray([data.body(name).xpos.copy() for name in bodies])


def cli_env() -> dict[str, str]:
    """Environment for CLI subprocesses: one torch thread (see conftest: oversubscription stalls)."""
    return {**os.environ, "OMP_NUM_THREADS": "1"}


def run_cli(*args: str | Path, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    """Run ``python -m mpcu ARGS`` and capture its output."""
    return subprocess.run(
        [sys.executable, "-m", "mpcu", *map(str, args)],
        capture_output=True, text=True, cwd=cwd or REPO_ROOT, env=cli_env(), timeout=300, check=False,
    )


def state_dicts_equal(a: torch.nn.Module, b: torch.nn.Module) -> bool:
    """Whether two modules hold bitwise-identical parameters and buffers."""
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)

"""An explore run directory: the collected data, each round's models and the curves, written so a killed run resumes.

Layout of ``DIR``::

    curves.json          config + one metrics row per finished round (written last: the commit record)
    data.npz             every scenario collected so far, with its split and round
    round-R/models/      the models after round R (a run directory, :func:`mpcu.storage.save_run`)
    round-R/ensemble-I/  the disagreement ensemble's other members after round R (none after the last round)

A round counts once ``curves.json`` lists it; anything written after (a killed round's data) is ignored
on resume.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np

from mpcu.envs.base import Env, Layout
from mpcu.explore.config import ExploreConfig
from mpcu.learn.models import TrainedModels
from mpcu.storage import atomic_path, config_differences, config_json, load_run, save_run, write_json

EXPLORE_FORMAT = 1
CURVES = "curves.json"


@dataclasses.dataclass(frozen=True, kw_only=True)
class RunState:
    """Everything a round needs from the rounds before it."""

    states: np.ndarray[Any, Any]
    """``[S, T + 1, N, F]`` float32."""
    action: np.ndarray[Any, Any]
    """``[S, H, A]`` float32."""
    layout: Layout
    split: np.ndarray[Any, Any]
    """``[S]`` 0 dynamics training, 1 curiosity training, 2 held out."""
    origin: np.ndarray[Any, Any]
    """``[S]`` the round that collected each scenario."""
    rows: list[dict[str, Any]]
    models: TrainedModels | None = None
    previous: TrainedModels | None = None
    ensemble: tuple[TrainedModels, ...] = ()

    def extended(self, *, states: np.ndarray[Any, Any], action: np.ndarray[Any, Any], layout: Layout,
                 split: np.ndarray[Any, Any], round_: int) -> RunState:
        """This state with new scenarios appended."""
        merged = (Layout({k: np.concatenate([self.layout[k], layout[k]]) for k in layout}) if len(self.layout)
                  else layout)
        return dataclasses.replace(
            self, states=np.concatenate([self.states, states]) if len(self.states) else states,
            action=np.concatenate([self.action, action]) if len(self.action) else action, layout=merged,
            split=np.concatenate([self.split, split]),
            origin=np.concatenate([self.origin, np.full(len(action), round_, dtype=np.int16)]))


def empty_state(env: Env) -> RunState:
    """A run before round 0."""
    h, a = env.action_space.horizon, env.action_space.dim
    return RunState(states=np.zeros((0,)), action=np.zeros((0, h, a), dtype=np.float32),
                    layout=Layout({k: np.zeros((0, w)) for k, w in env.layout_fields.items()}),
                    split=np.zeros(0, dtype=np.int8), origin=np.zeros(0, dtype=np.int16), rows=[])


def read_curves(out: str | Path) -> dict[str, Any]:
    """``curves.json`` of a run directory: ``{"format", "config", "rows"}``.

    Raises:
        ValueError: no run there, or an unreadable one.
    """
    path = Path(out) / CURVES
    try:
        blob = json.loads(path.read_text())
    except FileNotFoundError as exc:
        raise ValueError(f"{out} is not an explore run directory (no {CURVES})") from exc
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path} is unreadable: {exc}") from exc
    if not isinstance(blob, dict) or blob.get("format") != EXPLORE_FORMAT or not isinstance(blob.get("rows"), list):
        raise ValueError(f"{path} is not an explore run of format {EXPLORE_FORMAT}")
    return blob


def load_state(out: Path, config: ExploreConfig, env: Env) -> RunState:
    """The state after the last finished round in ``out`` (an empty state when there is none).

    Raises:
        ValueError: ``out`` holds a run of another config.
    """
    if not (out / CURVES).exists():
        return empty_state(env)
    blob = read_curves(out)
    differ = config_differences(blob.get("config"), config)
    if differ:
        raise ValueError(f"{out} holds an explore run with another config ({', '.join(differ)} differ): "
                         "choose another --out or the same settings to resume it")
    rows: list[dict[str, Any]] = blob["rows"]
    if not rows:
        return empty_state(env)
    with np.load(out / "data.npz") as data:
        n = int(rows[-1]["scenarios"])
        arrays = {k: data[k][:n] for k in data.files}
    r = len(rows) - 1
    layout = Layout({k.removeprefix("layout."): v for k, v in arrays.items() if k.startswith("layout.")})
    return RunState(
        states=arrays["states"], action=arrays["action"], layout=layout, split=arrays["split"],
        origin=arrays["origin"], rows=rows, models=load_run(out / f"round-{r}" / "models"),
        previous=load_run(out / f"round-{r - 1}" / "models") if r > 0 else None,
        ensemble=tuple(load_run(p) for p in sorted((out / f"round-{r}").glob("ensemble-*"))),
    )


def save_state(out: Path, config: ExploreConfig, state: RunState) -> None:
    """Write the round just finished (its models, the data), then commit it in ``curves.json``."""
    assert state.models is not None
    r = len(state.rows) - 1
    out.mkdir(parents=True, exist_ok=True)
    save_run(out / f"round-{r}" / "models", state.models)
    for i, member in enumerate(state.ensemble):
        save_run(out / f"round-{r}" / f"ensemble-{i + 1}", member)
    with atomic_path(out / "data.npz") as tmp, open(tmp, "wb") as f:
        arrays: dict[str, Any] = {"states": state.states, "action": state.action, "split": state.split,
                                  "origin": state.origin, **{f"layout.{k}": v for k, v in state.layout.items()}}
        np.savez(f, **arrays)
    write_json(out / CURVES, {"format": EXPLORE_FORMAT, "config": config_json(config), "rows": state.rows})

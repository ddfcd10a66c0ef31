"""What a train job's recording looks like: the entity path of each metric, the default blueprint (each model's
losses by its own optimiser step, MPCu's choices, the calibration), its tabs, the legend and each choice's readout."""

from __future__ import annotations

import re
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt
import rerun.blueprint as rrb

from app import palette
from app.palette import LegendEntry
from mpcu.state import rpy_to_quat

if TYPE_CHECKING:
    from mpcu.envs import Env
    from mpcu.plan.probe import Trial


FloatArray = npt.NDArray[np.floating[Any]]

STEP_TIMELINE = "step"
"""Sequence timeline of the training metrics: each model's own optimiser step (see the module docstring)."""
ARROW_METRES = 0.5
"""Arrow length of the largest action (the 3-D scene's ``ARROW_LENGTH``)."""
DYNAMICS_LOSSES = ("+ /loss/**", "- /loss/curiosity", "- /loss/curiosity_val", "- /loss/heldout_curiosity")
"""The dynamics model's plot: every loss but the curiosity model's."""
CURIOSITY_LOSSES = ("+ /loss/curiosity", "+ /loss/curiosity_val", "+ /loss/heldout_curiosity")
TRAIN_LEGEND: tuple[LegendEntry, ...] = (
    LegendEntry("start action", palette.USER_RGB, "where MPCu's ascent started: the held-out case's random action"),
    LegendEntry("MPCu's choice", palette.CHOSEN_RGB, "the action the gradient ascent ended at"),
    LegendEntry("pre-MPCu", palette.PRE_RGB, "MuJoCo with the start action (grey, translucent)"),
    LegendEntry("post-MPCu", palette.POST_PATH_RGB, "MuJoCo with MPCu's choice: its paths (bodies in their own "
                "colours); in the calibration scatter, a held-out scenario where an object moved"),
    LegendEntry("model's ghost", palette.GHOST_RGB, "the dynamics model's prediction of MPCu's choice "
                "(magenta wireframe)"),
)
"""The train recording's legend: :data:`app.palette.LEGEND`'s colours, worded for what this recording draws."""

_ENTITY_PART = re.compile(r"[^A-Za-z0-9_.\-]+")


def entity_part(text: str) -> str:
    """``text`` as one part of an entity path: runs of other characters than letters, digits, ``_.-`` become ``_``."""
    return _ENTITY_PART.sub("_", text).strip("_") or "unnamed"


def metric_entity_path(key: str, *, phase: str | None = None) -> str:
    """Entity path of one progress metric.

    ``*_loss`` goes under ``loss/`` (``heldout_dynamics_loss`` -> ``loss/heldout_dynamics``), ``*_pose_error``
    under ``pose_error/``, ``lr`` is ``lr/<phase>`` (each model has its own schedule; ``lr`` without a phase) and
    any other key lands under ``metrics/`` so it is still recorded.
    """
    name = entity_part(key)
    for suffix, group in (("_loss", "loss"), ("_pose_error", "pose_error")):
        if name.endswith(suffix) and len(name) > len(suffix):
            return f"{group}/{name.removesuffix(suffix)}"
    if name == "lr":
        return "lr" if phase is None else f"lr/{entity_part(phase)}"
    return f"metrics/{name}"


EVERY_FEW_STEPS = frozenset({"dynamics_loss", "curiosity_loss", "lr"})
"""The figures of :func:`mpcu.learn.train.train`'s training reports (every few steps); the others are measured at
evaluations only and are drawn with markers too, so that one evaluation still shows."""


def measured_at_evaluations(key: str) -> bool:
    return key not in EVERY_FEW_STEPS


def rpy_to_quaternion(rpy: FloatArray) -> FloatArray:
    """Quaternions ``(x, y, z, w)`` (rerun's order) ``[..., 4]`` from roll, pitch, yaw ``[..., 3]``.

    The rotation is ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``, the layout of ``mpcu/state.py``.
    """
    return np.roll(rpy_to_quat(rpy), -1, axis=-1)


def blueprint(tabs: list[rrb.Container | rrb.View]) -> rrb.Blueprint:
    """Default layout: each model's losses (by its own optimiser step) and the learning rates on the left; on the
    right MPCu's chosen scenarios and the calibration (a tab each), the legend and the evaluation."""
    scenes: rrb.Container | rrb.View = (rrb.Tabs(*tabs, active_tab=0) if tabs else
                                        rrb.Spatial3DView(origin="choices", name="MPCu's choices (after training)"))
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.TimeSeriesView(origin="/", contents=list(DYNAMICS_LOSSES),
                                   name="dynamics model: loss by its optimiser step"),
                rrb.TimeSeriesView(origin="/", contents=list(CURIOSITY_LOSSES),
                                   name="curiosity model: loss by its optimiser step"),
                rrb.TimeSeriesView(origin="pose_error", name="dynamics model: pose error"),
                rrb.TimeSeriesView(origin="/", contents=["+ /lr/**", "+ /metrics/**"], name="learning rates"),
            ),
            rrb.Vertical(
                scenes,
                rrb.Horizontal(rrb.TextDocumentView(origin="legend", name="legend"),
                               rrb.TextDocumentView(origin="evaluation", name="evaluation")),
                row_shares=[5, 2],
            ),
            column_shares=[2, 3],
        ),
        # Open on `step` at its end: every curve drawn, MPCu's choices standing where MuJoCo left them; the
        # `time` timeline (the choices playing) is one click away in the time panel's timeline menu.
        rrb.TimePanel(timeline=STEP_TIMELINE, state="collapsed", play_state="following"),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
    )


def choice_tab(k: int, *, joints: bool) -> rrb.Container:
    view = rrb.Spatial3DView(origin=f"choices/{k}", name=f"choice {k}")
    parts: list[rrb.Container | rrb.View] = [view]
    shares = [3]
    if joints:
        parts.append(rrb.TimeSeriesView(origin=f"choices/{k}/post/joints", name="joint angles (rad; time)"))
        shares.append(1)
    parts.append(rrb.TextDocumentView(origin=f"choices/{k}/readout", name="readout"))
    shares.append(1)
    return rrb.Vertical(*parts, row_shares=shares, name=f"MPCu's choice {k}")


def scenario_tab(k: int, *, joints: bool) -> rrb.Container | rrb.View:
    view = rrb.Spatial3DView(origin=f"scenarios/{k}", name=f"scenario {k}")
    if not joints:
        return view
    return rrb.Vertical(view, rrb.TimeSeriesView(origin=f"scenarios/{k}/joints", name="joint angles (rad)"),
                        row_shares=[3, 1], name=f"scenario {k}")


def readout(pre: Trial, post: Trial, env: Env) -> str:
    """Markdown table of one choice: its start and chosen actions, as the curiosity model and MuJoCo saw them."""
    space = env.action_space

    def action(t: Trial) -> str:
        a = np.asarray(t.action)
        return np.array2string(a.reshape(-1) if space.horizon == 1 else a, precision=2)

    rows = [("action (" + ", ".join(space.names) + f"; {space.unit})", action),
            ("predicted curiosity (log error)", lambda t: f"{t.predicted_log_error:.3f}"),
            ("dynamics model's actual log error", lambda t: f"{t.actual_log_error:.3f}"),
            ("interaction in MuJoCo", lambda t: "yes" if t.interacted else "no"),
            ("objects moved", lambda t: f"{t.objects_moved} of {len(t.outcome.targets)}")]
    lines = ["| | start (pre-MPCu) | MPCu's choice (post) |", "|---|---|---|"]
    lines += [f"| {name} | {get(pre)} | {get(post)} |" for name, get in rows]
    return "\n".join(lines)

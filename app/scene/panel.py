"""A session's GUI panel: the hint, scene, model and planner settings, playback, readouts, the curiosity plot, an
arm's per-joint torque plots and the colour legend (:data:`app.palette.LEGEND`).

A client can send any value for any input, whatever the slider's range says: every value read here is checked
against :mod:`app.scene.inputs`, the one definition the sliders are built from, and a refused one reverts its input.
"""

from __future__ import annotations

import functools
import html
from collections.abc import Callable, Coroutine, Sequence
from typing import Any

import numpy as np
import viser
import viser.uplot

from app.palette import LEGEND, POST_PATH_RGB, RAMP_STOPS, USER_RGB, WINNER_RGB, LegendEntry, hex_colour
from app.scene.animation import Timing
from app.scene.inputs import (
    ITERATIONS,
    MAX_NAME_LENGTH,
    RESTARTS,
    STEP_SIZE,
    Bounds,
    InputError,
    checked_name,
    checked_scene,
    shown,
)
from app.scene.record import moved_text
from mpcu.envs import ENV_NAMES, ActionSpace
from mpcu.plan.planners import PLANNERS, GradientPlanner, Plan
from mpcu.plan.probe import ProbeConfig, Trial
from mpcu.state import FloatArray

PanelCallback = Callable[[str, Any], None]
"""``(event, value)``: events ``env model planner randomise reset refresh_models play time visibility error_map
download``."""

_DEFAULT = GradientPlanner()
_DEFAULT_RESTARTS = ProbeConfig().restarts
_DEFAULT_ITERATIONS = ProbeConfig().iterations
HINTS = {
    "force": ("**Drag the gizmo** at the arrow's tip to set the initial force on the ball. MPCu's gradient ascent "
              "starts at your force; its iterates run violet (least curious) to yellow (most), and its choice is "
              "played in MuJoCo beside yours."),
    "push": ("**Drag the gizmo** at the end effector to set the arm's initial push (it becomes joint torques, "
             "fading over the horizon). MPCu's ascent over the whole torque sequence starts there: each iterate is "
             "the end-effector path the model predicts, violet (least curious) to yellow (most)."),
}
"""The hint shown above the panel, per kind of drag; it stays while plans come and go."""


class Panel:
    """The GUI of one client; user changes reach ``on_event``, changes made here do not."""

    def __init__(self, client: viser.ClientHandle, *, envs: Sequence[str], on_event: PanelCallback) -> None:
        gui = client.gui
        self.client = client
        self._on_event = on_event
        gui.configure_theme(control_width="large")
        later = [e for e in ENV_NAMES if e not in envs]
        self.hint = gui.add_markdown(HINTS["force"])
        with gui.add_folder("Scene"):
            self.env = gui.add_dropdown(
                "Scene", tuple(envs), initial_value=envs[0],
                hint="The scenes whose drag the 3-D scene implements" + (
                    f"; {', '.join(later)} come here in a later release (train and evaluate them in the lab)"
                    if later else ""))
            self.model = gui.add_dropdown("Model", (f"default-{envs[0]}",), initial_value=f"default-{envs[0]}",
                                          hint="The shipped model, then every succeeded train job of this scene")
            self.refresh = gui.add_button("Refresh models", hint="List train jobs that finished since")
            with gui.add_folder("Layout", expand_by_default=True):
                self.randomise = gui.add_button("Randomise layout")
                self.reset = gui.add_button("Reset", hint="This layout again, with the starting action")
        with gui.add_folder("Planner"):
            self.planner = gui.add_dropdown("Planner", tuple(PLANNERS), initial_value="gradient")
            self.iterations = self._slider("Iterations", ITERATIONS, _DEFAULT_ITERATIONS,
                                           hint="Gradient steps per restart (rounds for CEM)")
            self.step_size = self._slider("Step size", STEP_SIZE, _DEFAULT.step_size,
                                          hint="First gradient step, as a fraction of the action set's radius")
            self.restarts = self._slider("Restarts", RESTARTS, _DEFAULT_RESTARTS,
                                         hint="1: MPCu's answer is the ascent from your action. More: ascents from "
                                              "random starts too, the best iterate of all wins, and the plot shows "
                                              "yours beside the winner's")
        with gui.add_folder("Playback"):
            self.play = gui.add_checkbox("Play", True)
            self.time = gui.add_slider("Time (s)", 0.0, 1.0, 0.05, 0.0)
            self.show_pre = gui.add_checkbox("Pre-MPCu (your action, grey)", True)
            self.show_post = gui.add_checkbox("Post-MPCu (planner's action)", True)
            self.show_ghosts = gui.add_checkbox("Model prediction (magenta ghosts)", True)
        with gui.add_folder("Readout"):
            self.status = gui.add_markdown("Planning from the starting action...")
            self.readout = gui.add_markdown("")
            self.curiosity = gui.add_uplot(
                (np.zeros(1), np.zeros(1)), curiosity_series(None), title="Predicted curiosity along the ascent",
                scales={"x": viser.uplot.Scale(time=False, auto=True)}, axes=plot_axes("ascent step",
                                                                                        "predicted log loss"),
                aspect=1.6)
        self.torques_folder = gui.add_folder("Torques (pre vs post)", visible=False)
        self.torque_plots: list[viser.GuiUplotHandle] = []
        self.error_map_folder = gui.add_folder("Error map")
        """Where :class:`app.scene.errormap.ErrorMapView` draws, under its checkbox."""
        with self.error_map_folder:
            self.show_error_map = gui.add_checkbox(
                "Error map", False, hint="For this layout, predicted curiosity beside the model's actual error in "
                                         "MuJoCo over a 2-D slice of the actions (towers: every direction; arms: a "
                                         "plane through your torques), computed on its own thread")
        with gui.add_folder("Legend"):
            self.legend = gui.add_html(legend_html())
        self.download = gui.add_button("Download session (.rrd)", icon=viser.Icon.DOWNLOAD)
        self._torque_times = np.zeros(1)

        self._envs = tuple(envs)
        self._horizon = 1.0
        # The last accepted value of each checked input: what a refused value reverts to.
        self._accepted: dict[str, Any] = {
            "env": envs[0], "model": f"default-{envs[0]}", "planner": "gradient", ITERATIONS.label: _DEFAULT_ITERATIONS,
            RESTARTS.label: _DEFAULT_RESTARTS, STEP_SIZE.label: _DEFAULT.step_size, "time": 0.0}
        self._bind(self.env, "env", self._checked_env)
        self._bind(self.model, "model", self._checked_model)
        self._bind(self.planner, "planner", lambda h: self._checked_choice(h, "planner", "planner", tuple(PLANNERS)))
        for slider, bounds in ((self.iterations, ITERATIONS), (self.step_size, STEP_SIZE),
                               (self.restarts, RESTARTS)):
            self._bind(slider, "planner", functools.partial(self._checked_number, bounds=bounds))
        self._bind(self.play, "play", lambda h: bool(h.value))
        self._bind(self.time, "time", self._checked_time)
        for box in (self.show_pre, self.show_post, self.show_ghosts):
            self._bind(box, "visibility", lambda h: bool(h.value))
        self._bind(self.show_error_map, "error_map", lambda h: bool(h.value))
        for button, event in ((self.randomise, "randomise"), (self.reset, "reset"), (self.refresh, "refresh_models"),
                              (self.download, "download")):
            button.on_click(self._clicked(event))

    # Async handlers: viser awaits them on its event loop in arrival order (sync ones run on a thread pool, out
    # of order, so a fast scrub could end on an older frame). They only post work to the session.
    def _clicked(self, event: str) -> Callable[[Any], Coroutine[Any, Any, None]]:
        async def handler(e: Any) -> None:
            self._user(e, event, None)

        return handler

    def _bind(self, handle: Any, event: str, value: Callable[[Any], Any]) -> None:
        async def handler(e: Any) -> None:
            if e.client is None:  # a change made by this server (client None) is not the user's
                return
            try:
                checked = value(e.target)
            except InputError as exc:  # refused: the input shows its last accepted value again
                self.error(str(exc))
                return
            self._on_event(event, checked)

        handle.on_update(handler)

    def _user(self, e: Any, event: str, value: Any) -> None:
        if e.client is not None:  # a change made by this server (client None) is not the user's
            self._on_event(event, value)

    def _slider(self, label: str, bounds: Bounds, initial: float, *, hint: str) -> Any:
        return self.client.gui.add_slider(label, bounds.low, bounds.high, bounds.step, initial, hint=hint)

    # -- check what the client sent (on viser's event loop, before the session sees it) ------------------
    def _revert(self, handle: Any, key: str) -> None:
        handle.value = self._accepted[key]

    def _checked_choice(self, handle: Any, key: str, label: str, allowed: Sequence[str]) -> str:
        try:
            value = checked_name(label, handle.value, allowed)
        except InputError:
            self._revert(handle, key)
            raise
        self._accepted[key] = value
        return value

    def _checked_env(self, handle: Any) -> str:
        try:
            value = checked_scene(handle.value)
        except InputError:
            self._revert(handle, "env")
            raise
        self._accepted["env"] = value
        return value

    def _checked_model(self, handle: Any) -> str:
        """Only the form is checked here; whether the catalog has the model is the session's to say."""
        value = handle.value
        if not isinstance(value, str) or not value or len(value) > MAX_NAME_LENGTH:
            self._revert(handle, "model")
            raise InputError(f"unknown model {shown(value)}")
        return value

    def _checked_number(self, handle: Any, *, bounds: Bounds) -> float:
        raw = handle.value
        try:
            value = bounds.clamp(raw)
        except InputError:
            self._revert(handle, bounds.label)
            raise
        self._accepted[bounds.label] = int(value) if bounds.integer else value
        if value != raw:
            handle.value = self._accepted[bounds.label]
            self.error(f"{bounds.label} {shown(raw)} is outside [{bounds.low:g}, {bounds.high:g}]: using {value:g}")
        return value

    def _checked_time(self, handle: Any) -> float:
        raw = handle.value
        try:
            value = Bounds("time", 0.0, self._horizon, self.time.step).clamp(raw)
        except InputError:
            self._revert(handle, "time")
            raise
        self._accepted["time"] = value
        return value

    # -- read ----------------------------------------------------------------------------------------
    def probe_config(self) -> ProbeConfig:
        """The planner settings, each within its bounds whatever the client sent (read on the session's thread:
        a value that arrived a moment ago and is not yet checked is clamped here too)."""
        def number(handle: Any, bounds: Bounds) -> float:
            try:
                return bounds.clamp(handle.value)
            except InputError:
                return float(self._accepted[bounds.label])

        planner = self.planner.value
        if planner not in PLANNERS:
            planner = self._accepted["planner"]
        return ProbeConfig(planner=str(planner), iterations=int(number(self.iterations, ITERATIONS)),
                           restarts=int(number(self.restarts, RESTARTS)),
                           step_size=number(self.step_size, STEP_SIZE))

    def visibility(self) -> dict[str, bool]:
        return {"pre": bool(self.show_pre.value), "post": bool(self.show_post.value),
                "ghosts": bool(self.show_ghosts.value)}

    # -- write ---------------------------------------------------------------------------------------
    def set_env(self, env: str, *, horizon: float, step: float) -> None:
        self.env.value = env  # type: ignore[misc]  # mypy misses the inherited setter
        self._accepted["env"] = env
        self._horizon = horizon
        self.time.max = horizon
        self.time.step = step

    def set_models(self, options: Sequence[str], current: str) -> None:
        self.model.options = tuple(options) if options else (current,)
        self.model.value = current  # type: ignore[misc]  # mypy misses the inherited setter
        self._accepted["model"] = current

    def set_time(self, t: float) -> None:
        self.time.value = round(t, 6)  # type: ignore[misc]  # mypy misses the inherited setter

    def set_playing(self, playing: bool) -> None:
        self.play.value = playing  # type: ignore[misc]  # mypy misses the inherited setter

    def error(self, message: str) -> None:
        self.status.content = f"**Error:** {message}"
        self.client.add_notification("MPCu scene", message, color="red", auto_close_seconds=8.0)

    def set_interaction(self, *, push: bool, space: ActionSpace, control_dt: float) -> None:
        """The scene's kind of drag: its hint, and for a push one torque plot per joint (pre vs post)."""
        self.hint.content = HINTS["push" if push else "force"]
        for plot in self.torque_plots:
            plot.remove()
        self.torque_plots = []
        self.torques_folder.visible = push
        if not push:
            return
        self._torque_times = np.arange(space.horizon, dtype=np.float64) * control_dt
        zeros = np.zeros(space.horizon)
        with self.torques_folder:
            for name in space.names:
                self.torque_plots.append(self.client.gui.add_uplot(
                    (self._torque_times, zeros, zeros),
                    (viser.uplot.Series(label="time (s)"),
                     viser.uplot.Series(label="pre-MPCu (your push)", stroke=hex_colour(USER_RGB), width=2),
                     viser.uplot.Series(label="post-MPCu", stroke=hex_colour(POST_PATH_RGB), width=2)),
                    title=f"{name} torque ({space.unit})", scales={"x": viser.uplot.Scale(time=False, auto=True)},
                    axes=plot_axes("time (s)", f"torque ({space.unit})", integer_x=False), aspect=2.2))

    def show_torques(self, pre: FloatArray, post: FloatArray) -> None:
        """Each joint's torque over the horizon, ``pre [H, A]`` (your push) beside ``post [H, A]`` (MPCu's)."""
        for j, plot in enumerate(self.torque_plots):
            plot.data = (self._torque_times, np.asarray(pre[:, j], dtype=np.float64),
                         np.asarray(post[:, j], dtype=np.float64))

    def show_curiosity(self, scores: FloatArray, *, winner: tuple[FloatArray, int] | None = None) -> None:
        """The predicted curiosity of each iterate of your ascent, and of the winning restart's when that is
        another (restarts on)."""
        steps = np.arange(len(scores), dtype=np.float64)
        data: tuple[np.ndarray[Any, np.dtype[np.float64]], ...] = (steps, np.asarray(scores, dtype=np.float64))
        if winner is not None:
            data = (*data, np.asarray(winner[0], dtype=np.float64))
        with self.client.atomic():  # series and data change together
            self.curiosity.series = curiosity_series(None if winner is None else winner[1])
            self.curiosity.data = data

    def show_readout(self, *, plan: Plan, config: ProbeConfig, pre: Trial, post: Trial, timing: Timing,
                     restart: int, space: ActionSpace) -> None:
        """The pre- and post-MPCu trials side by side: action, curiosity, loss, interaction, the objects moved
        (of the scene's targets) and every event the scene measures."""
        def row(name: str, a: str, b: str) -> str:
            return f"| {name} | {a} | {b} |"

        def yes(v: bool | None) -> str:
            return "—" if v is None else "yes" if v else "no"

        rows = [
            "| | pre-MPCu | post-MPCu |", "|---|---|---|",
            row("action", action_text(pre.action, space), action_text(post.action, space)),
            row("predicted curiosity", f"{pre.predicted_log_error:.2f}", f"{post.predicted_log_error:.2f}"),
            row("model's actual loss", f"{pre.actual_log_error:.2f}", f"{post.actual_log_error:.2f}"),
            row("interaction", yes(pre.interacted), yes(post.interacted)),
            row("objects moved", moved_text(pre), moved_text(post)),
            *(row(event, yes(pre.event(event)), yes(post.event(event))) for event in pre.outcome.events),
        ]
        if config.planner == "gradient":
            source = "the ascent from your action" if restart == 0 else \
                f"restart {restart} of {config.restarts} (not yours: restart 0)"
            note = f"MPCu's choice: the best iterate of {source}; {plan.evaluations} model transitions."
        else:
            note = f"{config.planner}: {plan.evaluations} model transitions."
        self.status.content = (f"{note} Curiosity and loss are log mean one-step pose errors. Plan "
                               f"{timing.plan_s * 1e3:.0f} ms, trajectories shown {timing.trajectories_s * 1e3:.0f} ms "
                               "after release.")
        self.readout.content = "\n".join(rows)


def action_text(action: FloatArray, space: ActionSpace) -> str:
    """One action for the readout: ``fx -14.0, fz 6.0 (15.2 N)`` for one step, else its size and bound use."""
    a = np.asarray(action, dtype=float).reshape(space.horizon, space.dim)
    used = float(space.fraction(a[None])[0])
    if space.horizon == 1:
        values = ", ".join(f"{n} {x:.1f}" for n, x in zip(space.names, a[0], strict=True))
        size = f"{np.linalg.norm(a[0]):.1f} {space.unit}" if space.shape == "ball" else f"{used:.0%} of the limits"
        return f"{values} ({size})"
    return f"{space.horizon} x {space.dim} ({space.unit}), {used:.0%} of the limits"


def plot_axes(x: str, y: str, *, integer_x: bool = True) -> tuple[viser.uplot.Axis, viser.uplot.Axis]:
    """Labelled axes with room for their tick values (a y value such as ``-3.25`` is never clipped)."""
    x_axis = viser.uplot.Axis(label=x, size=36, labelSize=18)
    if integer_x:
        x_axis["incrs"] = (1, 2, 5, 10, 20, 50)
    return x_axis, viser.uplot.Axis(label=y, size=58, labelSize=18, gap=4)


def curiosity_series(winner: int | None) -> tuple[viser.uplot.Series, ...]:
    """The curiosity plot's series: the ascent step, your ascent, and the winning restart's when it is another."""
    series = (viser.uplot.Series(label="ascent step"),
              viser.uplot.Series(label="your ascent", stroke=hex_colour(RAMP_STOPS[2]), width=2))
    if winner is None:
        return series
    return (*series, viser.uplot.Series(label=f"winner (restart {winner})", stroke=hex_colour(WINNER_RGB), width=2,
                                        dash=(6.0, 3.0)))


def _swatch(entry: LegendEntry) -> str:
    if entry.label == "iterates":  # the curiosity ramp
        return "linear-gradient(90deg, " + ", ".join(hex_colour(c) for c in RAMP_STOPS) + ")"
    return hex_colour(entry.rgb)


def legend_html() -> str:
    """The colour legend (:data:`app.palette.LEGEND`), one swatch and line per entry, plus the gizmo's handles."""
    rows = [(f"background:{_swatch(e)}", e.label, e.meaning) for e in LEGEND]
    rows.append(("background:linear-gradient(90deg, #e53935 33%, #43a047 33% 66%, #1e88e5 66%)", "gizmo",
                 "its red, green and blue handles drag along x, y and z"))
    return "".join(
        f'<div class="mpcu-legend" style="display:flex;gap:6px;align-items:flex-start;margin:3px 0;font-size:0.85em">'
        f'<span style="flex:none;width:14px;height:14px;margin-top:2px;border-radius:3px;{style}"></span>'
        f"<span><b>{html.escape(label, quote=False)}</b>: {html.escape(meaning, quote=False)}</span></div>"
        for style, label, meaning in rows)

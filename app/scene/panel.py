"""A session's GUI panel: scene, model and planner settings, playback, readouts and the curiosity plot.

A client can send any value for any input, whatever the slider's range says: viser applies it before our
callbacks run. The bounds below are the one definition the sliders are built from and every value read is
checked against.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable, Coroutine, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import viser
import viser.uplot

from app.scene.draw import draggable, scene_envs
from app.scene.record import moved_text
from mpcu.envs import ENV_NAMES, ActionSpace, make_env
from mpcu.plan.planners import PLANNERS, GradientPlanner, Plan
from mpcu.plan.probe import ProbeConfig, Trial
from mpcu.state import FloatArray

if TYPE_CHECKING:
    from app.scene.session import Timing

PanelCallback = Callable[[str, Any], None]
"""``(event, value)``: events ``env model planner randomise reset refresh_models play time visibility download``."""

_DEFAULT = GradientPlanner()


class InputError(ValueError):
    """A value from the client's GUI that the server refuses; the message names the input."""


@dataclasses.dataclass(frozen=True)
class Bounds:
    """The inclusive range of one numeric input, used for its slider and enforced on every value read."""

    label: str
    low: float
    high: float
    step: float
    integer: bool = False

    def clamp(self, value: object) -> float:
        """``value`` as a number in ``[low, high]`` (an ``int`` for integer inputs).

        Raises:
            InputError: not a finite number.
        """
        try:
            number = float(value)  # type: ignore[arg-type]
        except (TypeError, ValueError, OverflowError):
            raise InputError(f"{self.label} must be a number in [{self.low:g}, {self.high:g}], "
                             f"got {shown(value)}") from None
        if not math.isfinite(number):
            raise InputError(f"{self.label} is not finite ({shown(value)}): it must be in "
                             f"[{self.low:g}, {self.high:g}]")
        number = min(max(number, self.low), self.high)
        return float(round(number)) if self.integer else number


ITERATIONS = Bounds("iterations", 1, 64, 1, integer=True)
"""Gradient steps per restart (CEM rounds): the server never plans more."""
RESTARTS = Bounds("restarts", 1, 64, 1, integer=True)
"""Gradient restarts (samples of the sampling planners follow the budget, iterations x restarts)."""
STEP_SIZE = Bounds("step size", 0.02, 1.0, 0.02)
"""The first gradient step, as a fraction of the largest force."""
MAX_NAME_LENGTH = 200
"""Longest scene, planner or model name read from the GUI; a longer one is refused unread."""
_DEFAULT_RESTARTS = _DEFAULT.max_restarts
_DEFAULT_ITERATIONS = _DEFAULT.min_iterations


def shown(value: object, limit: int = 40) -> str:
    """``repr(value)``, cut to ``limit`` characters: a hostile value must not fill the GUI."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def checked_name(label: str, value: object, allowed: Sequence[str]) -> str:
    """``value`` if it is one of ``allowed``.

    Raises:
        InputError: anything else (the message names the input and lists the choices).
    """
    if isinstance(value, str) and len(value) <= MAX_NAME_LENGTH and value in allowed:
        return value
    raise InputError(f"unknown {label} {shown(value)}; choose one of {', '.join(allowed)}")


def checked_scene(value: object) -> str:
    """``value`` if the 3-D scene shows that scene (:func:`app.scene.draw.scene_envs`).

    Raises:
        InputError: not a registered scene, or one the 3-D scene cannot show yet (the message says why).
    """
    allowed = scene_envs()
    if isinstance(value, str) and len(value) <= MAX_NAME_LENGTH and value in ENV_NAMES and value not in allowed:
        raise InputError(f"{draggable(make_env(value))}; the 3-D scene shows {', '.join(allowed)}")
    return checked_name("scene", value, allowed)


class Panel:
    """The GUI of one client; user changes reach ``on_event``, changes made here do not."""

    def __init__(self, client: viser.ClientHandle, *, envs: Sequence[str], on_event: PanelCallback) -> None:
        gui = client.gui
        self.client = client
        self._on_event = on_event
        gui.configure_theme(control_width="large")
        later = [e for e in ENV_NAMES if e not in envs]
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
                self.reset = gui.add_button("Reset", hint="This layout again, with the starting force")
        with gui.add_folder("Planner"):
            self.planner = gui.add_dropdown("Planner", tuple(PLANNERS), initial_value="gradient")
            self.iterations = self._slider("Iterations", ITERATIONS, _DEFAULT_ITERATIONS,
                                           hint="Gradient steps per restart (rounds for CEM)")
            self.step_size = self._slider("Step size", STEP_SIZE, _DEFAULT.step_size,
                                          hint="First gradient step, as a fraction of the largest force")
            self.restarts = self._slider("Restarts", RESTARTS, _DEFAULT_RESTARTS,
                                         hint="Restart 0 ascends from your force; the best iterate of all wins")
        with gui.add_folder("Playback"):
            self.play = gui.add_checkbox("Play", True)
            self.time = gui.add_slider("Time (s)", 0.0, 1.0, 0.05, 0.0)
            self.show_pre = gui.add_checkbox("Pre-MPCu (your force)", True)
            self.show_post = gui.add_checkbox("Post-MPCu (planner's force)", True)
            self.show_ghosts = gui.add_checkbox("Model prediction (ghosts)", True)
        with gui.add_folder("Readout"):
            self.status = gui.add_markdown("Drag the gizmo at the arrow's tip to set the initial force.")
            self.readout = gui.add_markdown("")
            self.curiosity = gui.add_uplot(
                (np.zeros(1), np.zeros(1)),
                (viser.uplot.Series(label="iterate"),
                 viser.uplot.Series(label="predicted curiosity", stroke="#e0522a", width=2)),
                title="Predicted curiosity per iterate", scales={"x": viser.uplot.Scale(time=False, auto=True)},
                aspect=2.0)
        self.download = gui.add_button("Download session (.rrd)", icon=viser.Icon.DOWNLOAD)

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

    def show_curiosity(self, scores: FloatArray) -> None:
        k = np.arange(len(scores), dtype=np.float64)
        self.curiosity.data = (k, np.asarray(scores, dtype=np.float64))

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
            source = "your force (restart 0)" if restart == 0 else f"restart {restart} of {config.restarts}"
            note = f"Best iterate from {source}; {plan.evaluations} model transitions."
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

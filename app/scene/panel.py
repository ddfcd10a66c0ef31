"""A session's GUI panel: scene, model and planner settings, playback, readouts and the curiosity plot."""

from __future__ import annotations

from collections.abc import Callable, Coroutine, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import viser
import viser.uplot

from mpcu.planners import PLANNERS, GradientPlanner, Plan
from mpcu.probe import ProbeConfig, Trial
from mpcu.state import FloatArray

if TYPE_CHECKING:
    from app.scene.session import Timing

PanelCallback = Callable[[str, Any], None]
"""``(event, value)``: events ``env model planner randomise reset refresh_models play time visibility download``."""

_DEFAULT = GradientPlanner()
_DEFAULT_RESTARTS = _DEFAULT.max_restarts
_DEFAULT_ITERATIONS = _DEFAULT.min_iterations


class Panel:
    """The GUI of one client; user changes reach ``on_event``, changes made here do not."""

    def __init__(self, client: viser.ClientHandle, *, envs: Sequence[str], on_event: PanelCallback) -> None:
        gui = client.gui
        self.client = client
        self._on_event = on_event
        gui.configure_theme(control_width="large")
        with gui.add_folder("Scene"):
            self.env = gui.add_dropdown("Scene", tuple(envs), initial_value=envs[0])
            self.model = gui.add_dropdown("Model", (f"default-{envs[0]}",), initial_value=f"default-{envs[0]}",
                                          hint="The shipped model, then every succeeded train job of this scene")
            self.refresh = gui.add_button("Refresh models", hint="List train jobs that finished since")
            with gui.add_folder("Layout", expand_by_default=True):
                self.randomise = gui.add_button("Randomise layout")
                self.reset = gui.add_button("Reset", hint="This layout again, with the starting force")
        with gui.add_folder("Planner"):
            self.planner = gui.add_dropdown("Planner", tuple(PLANNERS), initial_value="gradient")
            self.iterations = gui.add_slider("Iterations", 1, 64, 1, _DEFAULT_ITERATIONS,
                                             hint="Gradient steps per restart (rounds for CEM)")
            self.step_size = gui.add_slider("Step size", 0.02, 1.0, 0.02, _DEFAULT.step_size,
                                            hint="First gradient step, as a fraction of the largest force")
            self.restarts = gui.add_slider("Restarts", 1, 64, 1, _DEFAULT_RESTARTS,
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

        self._bind(self.env, "env", lambda h: h.value)
        self._bind(self.model, "model", lambda h: h.value)
        self._bind(self.planner, "planner", lambda h: h.value)
        for slider in (self.iterations, self.step_size, self.restarts):
            self._bind(slider, "planner", lambda h: h.value)
        self._bind(self.play, "play", lambda h: h.value)
        self._bind(self.time, "time", lambda h: h.value)
        for box in (self.show_pre, self.show_post, self.show_ghosts):
            self._bind(box, "visibility", lambda h: h.value)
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
            self._user(e, event, value(e.target))

        handle.on_update(handler)

    def _user(self, e: Any, event: str, value: Any) -> None:
        if e.client is not None:  # a change made by this server (client None) is not the user's
            self._on_event(event, value)

    # -- read ----------------------------------------------------------------------------------------
    def probe_config(self) -> ProbeConfig:
        return ProbeConfig(planner=str(self.planner.value), iterations=int(self.iterations.value),
                           restarts=int(self.restarts.value), step_size=float(self.step_size.value))

    def visibility(self) -> dict[str, bool]:
        return {"pre": bool(self.show_pre.value), "post": bool(self.show_post.value),
                "ghosts": bool(self.show_ghosts.value)}

    # -- write ---------------------------------------------------------------------------------------
    def set_env(self, env: str, *, horizon: float, step: float) -> None:
        self.env.value = env  # type: ignore[misc]  # mypy misses the inherited setter
        self.time.max = horizon
        self.time.step = step

    def set_models(self, options: Sequence[str], current: str) -> None:
        self.model.options = tuple(options) if options else (current,)
        self.model.value = current  # type: ignore[misc]  # mypy misses the inherited setter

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
                     restart: int) -> None:
        def row(name: str, a: str, b: str) -> str:
            return f"| {name} | {a} | {b} |"

        def yes(v: bool) -> str:
            return "yes" if v else "no"

        rows = [
            "| | pre-MPCu | post-MPCu |", "|---|---|---|",
            row("force", _vector(pre.force), _vector(post.force)),
            row("predicted curiosity", f"{pre.predicted_log_error:.2f}", f"{post.predicted_log_error:.2f}"),
            row("model's actual loss", f"{pre.actual_log_error:.2f}", f"{post.actual_log_error:.2f}"),
            row("interaction", yes(pre.interacted), yes(post.interacted)),
            row("boxes moved", str(pre.boxes_moved), str(post.boxes_moved)),
            row("toppled", yes(pre.toppled), yes(post.toppled)),
        ]
        if config.planner == "gradient":
            source = "your force (restart 0)" if restart == 0 else f"restart {restart} of {config.restarts}"
            note = f"Best iterate from {source}; {plan.evaluations} model evaluations."
        else:
            note = f"{config.planner}: {plan.evaluations} model evaluations."
        self.status.content = (f"{note} Curiosity and loss are log mean one-step pose errors. Plan "
                               f"{timing.plan_s * 1e3:.0f} ms, trajectories shown {timing.trajectories_s * 1e3:.0f} ms "
                               "after release.")
        self.readout.content = "\n".join(rows)


def _vector(v: FloatArray) -> str:
    return "(" + ", ".join(f"{x:.1f}" for x in np.asarray(v).reshape(-1)) + f"), {np.linalg.norm(v):.1f} N"

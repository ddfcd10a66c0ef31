"""One browser tab's scene: its GUI, its dragged force or push, its plans, played back on its own worker thread.

Every client gets its own :class:`Session` (own scene nodes, GUI, layout, model and recording), so two
browsers never fight over one scene. Viser delivers events on its event loop; they only post work to the
session's :class:`~app.scene.inbox.Inbox` (latest-wins plan requests, ordered GUI changes, bounded). Every value a
client sends is checked before it costs anything (:mod:`app.scene.inputs` holds the bounds): one client cannot
make the server do unbounded work.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import viser

from app.recording.trajectories import scene_shapes
from app.scene.animation import (
    ANIMATION_BUDGET_S,
    MIN_ANIMATION_S,
    MIN_FRAME_GAP_S,
    PREVIEW_INTERVAL_S,
    PREVIEW_PLAN_S,
    Timing,
    animated_path,
    animation_counts,
    winning_ascent,
)
from app.scene.archive import SessionArchive
from app.scene.catalog import ModelCatalog, ModelLoadError
from app.scene.drag import DragFrame, default_drag, make_frame, scene_envs
from app.scene.draw import SceneDrawing
from app.scene.errormap import ErrorMapView
from app.scene.inbox import ClientGone, Inbox
from app.scene.inputs import MAX_NAME_LENGTH, InputError, checked_scene, shown
from app.scene.panel import Panel
from app.scene.record import PlanRecord, SceneRecorder
from app.scene.streams import release_streams
from mpcu.envs import make_env
from mpcu.plan.planners import Plan
from mpcu.plan.probe import NonFiniteError, Probe, Trial
from mpcu.state import FloatArray


class Session:
    """The scene of one connected client."""

    def __init__(self, client: viser.ClientHandle, *, catalog: ModelCatalog, live_url: str | None,
                 archive: SessionArchive | None, on_retired: Callable[[], None] = release_streams,
                 env: str | None = None, model: str | None = None, seed: int | None = None) -> None:
        """Args:
            client: the browser's viser handle.
            catalog: the models offered.
            live_url: the lab's rerun gRPC proxy (``None``: no live stream).
            archive: where the session's ``.rrd`` is saved when it closes (``None``: nowhere).
            on_retired: called when a rerun stream of this session is done with (see :class:`SceneRecorder`).
            env: the scene shown first (default: the first of :func:`~app.scene.draw.scene_envs`); one the scene
                cannot show is reported and the default shown instead (a link's ``?env=``).
            model: the model shown first (default: the scene's shipped one); an unknown one is reported and the
                shipped one shown instead (a link's ``?model=``).
            seed: the layouts' seed (default: the client id).
        """
        self.client = client
        self.catalog = catalog
        self.archive = archive
        self.id = f"{int(time.time())}-{client.client_id}"
        refused = None
        if env is not None and env not in scene_envs():
            refused, env = f"the link's scene {shown(env)} is not one the 3-D scene shows", None
        env = env if env is not None else scene_envs()[0]
        self.recorder = SceneRecorder(self.id, live_url=live_url, on_retired=on_retired)
        self.plans_done = 0
        self._rng = np.random.default_rng(seed if seed is not None else client.client_id)
        self._inbox = Inbox(on_full=lambda message: self.panel.error(message))
        self._drag_refused = False
        self._last_preview = 0.0
        self._plan_s = 0.0
        """Seconds the last plan took."""
        self._probe: Probe | None = None
        self._frame_of: DragFrame | None = None
        self._env_name = env
        self._model_id = f"default-{env}"
        self._layout_seed = int(self._rng.integers(1 << 31))
        self._dragged: FloatArray | None = None
        """The dragged world vector ``[3]``, a force or an end-effector push (``None`` until a scene is loaded)."""
        self._result: tuple[Plan, Trial, Trial] | None = None
        self._frame = 0
        self._playing = True
        self._next_frame_at = 0.0
        self.panel = Panel(client, envs=scene_envs(), on_event=self._on_panel)
        self.drawing = SceneDrawing(client, on_drag=self._on_drag)
        self.error_maps = ErrorMapView(client, self.panel.error_map_folder, recorder=self.recorder)
        self._thread = threading.Thread(target=self._loop, name=f"scene-session-{client.client_id}", daemon=True)
        self._thread.start()
        if refused is not None:
            self.panel.error(f"{refused}; showing {env}")
        first_model = model if model is not None and len(model) <= MAX_NAME_LENGTH else self._model_id
        self.post(lambda: self._open(env=env, model_id=first_model))

    # -- called from viser's threads --------------------------------------------------------------
    def post(self, job: Callable[[], None], *, key: str | None = None, replace: bool = False) -> bool:
        """Queue a GUI-driven change (run in order on the session's thread); returns whether it was queued
        (:meth:`Inbox.post <app.scene.inbox.Inbox.post>`: duplicates by ``key``, ``replace``, the bound)."""
        return self._inbox.post(job, key=key, replace=replace)

    def request_plan(self, kind: str, world: FloatArray, received: float) -> None:
        """Ask for a plan from the dragged ``world [3]`` vector: ``preview`` (while dragging) or ``full`` (on
        release)."""
        self._inbox.request_plan(kind, world, received)

    def _on_drag(self, phase: str, world: FloatArray) -> None:
        now = time.perf_counter()
        if not np.all(np.isfinite(world)):
            # Refused at the input: no plan runs, the gizmo goes back to the last force (said once per drag).
            if not self._drag_refused or phase == "start":
                self._drag_refused = True
                self.post(self._refuse_drag, key="refuse-drag")
            return
        self._drag_refused = False
        if phase == "end":
            self.request_plan("full", world, now)
        elif phase == "update" and now - self._last_preview >= PREVIEW_INTERVAL_S:
            self._last_preview = now
            self.request_plan("preview", world, now)

    def _on_panel(self, event: str, value: Any) -> None:
        """A user change, its value already checked by the panel (the model's existence is checked here)."""
        if event == "env":
            self.post(lambda: self._load(env=str(value), model_id=f"default-{value}", new_layout=False))
        elif event == "model":
            self.post(lambda: self._load(env=self._env_name, model_id=str(value), new_layout=False))
        elif event == "randomise":
            self.post(lambda: self._load(env=self._env_name, model_id=self._model_id, new_layout=True),
                      key="randomise")
        elif event == "reset":
            self.post(lambda: self._load(env=self._env_name, model_id=self._model_id, new_layout=False, reset=True),
                      key="reset")
        elif event == "refresh_models":
            self.post(self._refresh_models, key="refresh_models")
        elif event == "planner":
            self.post(self._replan, key="planner")
        elif event == "play":
            self.post(lambda: self._set_playing(bool(value)))
        elif event == "time":
            self.post(lambda: self._scrub(float(value)), key="time", replace=True)
        elif event == "visibility":
            self.post(self._apply_visibility, key="visibility")
        elif event == "download":
            self.post(self._download, key="download")
        elif event == "error_map":
            self.error_maps.set_enabled(bool(value))  # computed on the map's own thread, never this session's

    def close(self) -> None:
        """Stop the worker and save the session's recording (called when the client disconnects)."""
        self._inbox.close()
        if threading.current_thread() is not self._thread:
            self._thread.join(timeout=10)
        self.error_maps.close()
        if self._probe is not None:
            self._probe.close()
        if self.archive is not None and self.archive.enabled and self.recorder.plans:
            try:
                self.archive.save(self.id, self.recorder.export())
            except Exception as exc:  # a full disk must not take the server down
                print(f"mpcu scene: could not save session {self.id}: {exc}")
        self.recorder.close()

    # -- the session's thread ----------------------------------------------------------------------
    def _loop(self) -> None:
        while True:
            try:
                control, latest = self._inbox.take(self._next_timer)
            except ClientGone:
                return
            try:
                if control is not None:
                    control()
                elif latest is not None:
                    self._plan(*latest)
                else:
                    self.recorder.send_due_layout()
                    if self._animating() and time.perf_counter() >= self._next_frame_at:
                        self._advance()
            except ClientGone:
                return
            except (ModelLoadError, NonFiniteError, ValueError) as exc:  # InputError is a ValueError
                self.panel.error(str(exc))
            except Exception as exc:  # one session's bug must not stop the others or the server
                self.panel.error(f"{type(exc).__name__}: {exc}")

    def _animating(self) -> bool:
        return self._playing and self._result is not None

    def _next_timer(self) -> float | None:
        """The next time (``perf_counter``) the thread has work without being asked: a frame, or the live layout."""
        times = [t for t in (self._next_frame_at if self._animating() else None, self.recorder.layout_due_at())
                 if t is not None]
        return min(times) if times else None

    def _replan(self) -> None:
        if self._dragged is not None:
            self.request_plan("full", self._dragged, time.perf_counter())

    def _refuse_drag(self) -> None:
        if self._dragged is not None:
            self.drawing.set_dragged(self._dragged)  # the gizmo goes back to the last force
        raise InputError(f"the dragged {self._drag_noun()} is not finite: the gizmo went back to the last one")

    def _drag_noun(self) -> str:
        return "push" if self._frame_of is not None and self._frame_of.prefix == "/push" else "force"

    # -- scene, model and layout -----------------------------------------------------------------------
    def _refresh_models(self) -> None:
        options = [m for m, _ in self.catalog.models(self._env_name)]
        self.panel.set_models(options, self._model_id)

    def _open(self, *, env: str, model_id: str) -> None:
        """The first scene: ``model_id`` when it loads (a link's), else the scene's shipped model, said so."""
        try:
            self._load(env=env, model_id=model_id, new_layout=False)
        except (ModelLoadError, ValueError) as exc:
            if model_id == f"default-{env}":
                raise
            self._load(env=env, model_id=f"default-{env}", new_layout=False)
            self.panel.error(f"{exc}; showing the shipped model default-{env}")

    def _load(self, *, env: str, model_id: str, new_layout: bool, reset: bool = False) -> None:
        checked_scene(env)
        try:
            known = [m for m, _ in self.catalog.models(env)] if len(model_id) <= MAX_NAME_LENGTH else []
            if model_id not in known:
                raise ModelLoadError(f"unknown model {shown(model_id)} for {env}")
            models = self.catalog.load(model_id, env)
        except ModelLoadError:
            # The old scene, model and plan stay; the dropdowns go back to saying so.
            if self._probe is not None:
                self.panel.set_env(self._env_name, horizon=self._probe.env.horizon, step=self._probe.env.control_dt)
                self._refresh_models()
            raise
        env_changed = env != self._env_name or self._probe is None
        if new_layout:
            self._layout_seed = int(self._rng.integers(1 << 31))
        scene = make_env(env)
        layout = scene.sample_layouts(1, generator=np.random.default_rng(self._layout_seed))
        probe = Probe(scene, models, layout)
        frame = make_frame(probe)
        if self._probe is not None:
            self._probe.close()
        self._probe, self._frame_of, self._env_name, self._model_id = probe, frame, env, model_id
        self.error_maps.show(probe, model=model_id)
        self._result = None
        self.panel.set_env(env, horizon=scene.horizon, step=scene.control_dt)
        if env_changed:
            self.panel.set_interaction(push=frame.prefix == "/push", space=scene.action_space,
                                       control_dt=scene.control_dt)
        self._refresh_models()
        if env_changed or new_layout or reset or self._dragged is None or not np.any(self._dragged):
            self._dragged = default_drag(frame)
        self.drawing.build(frame, self._dragged, reset_camera=env_changed or new_layout or reset)
        self.drawing.set_dragged(self._dragged)
        self.request_plan("full", self._dragged, time.perf_counter())

    # -- planning ----------------------------------------------------------------------------------
    def _plan(self, kind: str, dragged: FloatArray, received: float) -> None:
        probe, frame = self._probe, self._frame_of
        if probe is None or frame is None:
            return
        env = probe.env
        if dragged.shape != (3,):
            return
        if not np.all(np.isfinite(dragged)):
            raise InputError(f"the dragged {self._drag_noun()} is not finite")
        world = frame.clamp(dragged)
        action = frame.action_of(world)
        self._dragged = world
        # The ascent's first iterate is the dragged action itself: drawn before the plan runs.
        self.drawing.set_dragged(world)
        self.drawing.show_iterates(frame.drawn(action[None]), np.full(1, np.nan))
        self.client.flush()
        first = time.perf_counter()
        if kind == "preview" and self._plan_s > PREVIEW_PLAN_S:
            return  # a slow plan (an arm's torque sequence) would hold up the release: the push's path shows alone
        config = self.panel.probe_config()
        plan = probe.plan(action, config)
        planned = time.perf_counter()
        self._plan_s = planned - first
        path, scores = animated_path(plan)
        drawn = frame.drawn(path)
        winner = winning_ascent(plan)
        if kind == "preview":
            self.drawing.show_iterates(drawn, scores)
            self.drawing.show_restarts(plan)
            self.panel.show_curiosity(scores, winner=winner)
            return
        # MuJoCo runs while the ascent animates: its time comes out of the animation's frame gaps. The animation
        # gets what the plan left of its budget, and shows fewer, larger steps when that is short.
        counts = animation_counts(len(drawn), max(MIN_ANIMATION_S, ANIMATION_BUDGET_S - (planned - first)))
        frame_s = min(0.03, ANIMATION_BUDGET_S / max(1, len(counts)))
        animation = time.perf_counter()
        chosen_action = plan.action.double().numpy()
        chosen = frame.drawn(chosen_action[None])[0]
        pre, post = probe.trials(np.stack([action, chosen_action]))
        last = 0.0
        for i, k in enumerate(counts, start=1):
            if self._inbox.superseded():
                return
            due = max(animation + i * frame_s, last + MIN_FRAME_GAP_S)
            time.sleep(max(0.0, due - time.perf_counter()))
            self.drawing.show_iterates(drawn[:k], scores[:k])
            self.client.flush()
            last = time.perf_counter()
        self.drawing.show_restarts(plan)
        self.drawing.show_chosen(chosen)
        self._result = (plan, pre, post)
        self._frame = 0
        self._next_frame_at = time.perf_counter() + env.control_dt
        with self.client.atomic():
            self.drawing.show_trials(pre, post, frame=0)
            self._apply_visibility()
        self.client.flush()
        done = time.perf_counter()
        timing = Timing(plan_s=planned - received, first_iterate_s=first - received, trajectories_s=done - received)
        self.panel.show_readout(plan=plan, config=config, pre=pre, post=post, timing=timing,
                                restart=plan.best_restart, space=env.action_space)
        self.panel.show_curiosity(scores, winner=winner)
        if frame.prefix == "/push":
            self.panel.show_torques(pre.action, post.action)
        self.panel.set_time(0.0)
        self.recorder.log(PlanRecord(
            env=env.name, model=self._model_id, planner=config.planner, origin=frame.origin.copy(),
            arrow_scale=frame.arrow_scale, dragged=world, iterates=drawn, iterate_scores=scores,
            chosen=chosen, pre=pre, post=post, space=env.action_space, shapes=scene_shapes(env),
            control_dt=env.control_dt))
        self.error_maps.show(probe, model=self._model_id, action=action, chosen=chosen_action)
        self.plans_done += 1  # last: a reader that sees the count also sees the plan's record

    # -- playback ----------------------------------------------------------------------------------
    def _advance(self) -> None:
        if self._result is None or self._probe is None:
            return
        n = self._result[1].true_states.shape[0]
        self._frame += 1
        env = self._probe.env
        if self._frame >= n:
            self._frame = 0
        # Hold the last frame a moment before looping, so the outcome can be seen.
        self._next_frame_at = time.perf_counter() + (0.8 if self._frame == n - 1 else env.control_dt)
        self._show_frame()

    def _show_frame(self) -> None:
        if self._result is None or self._probe is None:
            return
        _, pre, post = self._result
        with self.client.atomic():
            self.drawing.show_trials(pre, post, frame=self._frame)
        self.panel.set_time(self._frame * self._probe.env.control_dt)

    def _set_playing(self, playing: bool) -> None:
        self._playing = playing
        self._next_frame_at = time.perf_counter()

    def _scrub(self, t: float) -> None:
        if self._result is None or self._probe is None:
            return
        self._playing = False
        self.panel.set_playing(False)
        n = self._result[1].true_states.shape[0]
        self._frame = int(np.clip(round(t / self._probe.env.control_dt), 0, n - 1))
        self._show_frame()

    def _apply_visibility(self) -> None:
        self.drawing.set_visibility(**self.panel.visibility(), have_trials=self._result is not None)

    def _download(self) -> None:
        if not self.recorder.plans:
            self.panel.error("nothing to download yet: drag the force first")
            return
        self.client.send_file_download(f"mpcu-scene-{self.id}.rrd", self.recorder.export())

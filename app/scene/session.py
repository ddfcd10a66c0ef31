"""One browser tab's scene: its GUI, its dragged force, its plans, played back on its own worker thread.

Every client gets its own :class:`Session` (own scene nodes, GUI, layout, model and recording), so two
browsers never fight over one scene. Viser delivers events on its event loop; they only post work here.
Plan requests are latest-wins (a drag posts many, only the newest is computed); GUI changes queue in order, at
most :data:`MAX_PENDING_CHANGES` at once. Every value a client sends is checked before it costs anything
(:mod:`app.scene.panel` holds the bounds): one client cannot make the server do unbounded work.
"""

from __future__ import annotations

import collections
import dataclasses
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import viser

from app.scene.catalog import ModelCatalog, ModelLoadError
from app.scene.draw import ForceFrame, SceneDrawing, body_positions, scene_envs
from app.scene.panel import MAX_NAME_LENGTH, InputError, Panel, checked_scene, shown
from app.scene.record import PlanRecord, SceneRecorder, SessionArchive, release_streams
from app.trajectories import scene_shapes
from mpcu.envs import make_env
from mpcu.plan.planners import Plan
from mpcu.plan.probe import NonFiniteError, Probe, Trial
from mpcu.state import FloatArray

DEFAULT_PUSH = 0.4
"""The starting force, as a fraction of the largest: a push straight away from the focus bodies (a miss)."""
PREVIEW_INTERVAL_S = 0.08
"""Fewest seconds between two plans computed while the gizmo is being dragged."""
ANIMATION_BUDGET_S = 0.15
"""Longest time the iterates take to animate after a release, before the trajectories appear."""
MAX_PENDING_CHANGES = 32
"""GUI changes a session queues at most; past this a change is refused with a message (a person never gets here)."""


@dataclasses.dataclass
class Timing:
    """Server-side latencies of one release, seconds from the drag-end message (after the flush to the socket)."""

    plan_s: float
    first_iterate_s: float
    trajectories_s: float


class ClientGone(Exception):
    """The session closed while work was in flight."""


class Session:
    """The scene of one connected client."""

    def __init__(self, client: viser.ClientHandle, *, catalog: ModelCatalog, live_url: str | None,
                 archive: SessionArchive | None, on_retired: Callable[[], None] = release_streams,
                 env: str | None = None, seed: int | None = None) -> None:
        """Args:
            client: the browser's viser handle.
            catalog: the models offered.
            live_url: the lab's rerun gRPC proxy (``None``: no live stream).
            archive: where the session's ``.rrd`` is saved when it closes (``None``: nowhere).
            on_retired: called when a rerun stream of this session is done with (see :class:`SceneRecorder`).
            env: the scene shown first (default: the first of :func:`~app.scene.draw.scene_envs`).
            seed: the layouts' seed (default: the client id).
        """
        self.client = client
        self.catalog = catalog
        self.archive = archive
        self.id = f"{int(time.time())}-{client.client_id}"
        env = env if env is not None else scene_envs()[0]
        self.recorder = SceneRecorder(self.id, live_url=live_url, on_retired=on_retired)
        self.plans_done = 0
        self._rng = np.random.default_rng(seed if seed is not None else client.client_id)
        self._cond = threading.Condition()
        self._latest: tuple[str, FloatArray, float] | None = None  # (kind, action [H, A], t_received)
        self._control: collections.deque[tuple[str | None, Callable[[], None]]] = collections.deque()
        self._closed = False
        self._drag_refused = False
        self._full_reported = False
        self._last_preview = 0.0
        self._probe: Probe | None = None
        self._frame_of: ForceFrame | None = None
        self._env_name = env
        self._model_id = f"default-{env}"
        self._layout_seed = int(self._rng.integers(1 << 31))
        self._action: FloatArray | None = None
        """The dragged action ``[H, A]`` (``None`` until a scene is loaded)."""
        self._result: tuple[Plan, Trial, Trial] | None = None
        self._frame = 0
        self._playing = True
        self._next_frame_at = 0.0
        self.panel = Panel(client, envs=scene_envs(), on_event=self._on_panel)
        self.drawing = SceneDrawing(client, on_drag=self._on_drag)
        self._thread = threading.Thread(target=self._loop, name=f"scene-session-{client.client_id}", daemon=True)
        self._thread.start()
        self.post(lambda: self._load(env=env, model_id=self._model_id, new_layout=False))

    # -- called from viser's threads --------------------------------------------------------------
    def post(self, job: Callable[[], None], *, key: str | None = None, replace: bool = False) -> bool:
        """Queue a GUI-driven change (run in order on the session's thread); returns whether it was queued.

        While a change with the same ``key`` waits, a new one is dropped as a duplicate (a second download), or
        with ``replace`` takes the waiting one's place (the newest time of a scrub). Past
        :data:`MAX_PENDING_CHANGES` waiting, a change is refused with a message.
        """
        with self._cond:
            waiting = next((i for i, (k, _) in enumerate(self._control) if key is not None and k == key), None)
            if waiting is not None:
                if replace:
                    self._control[waiting] = (key, job)
                return replace
            full = len(self._control) >= MAX_PENDING_CHANGES
            report = full and not self._full_reported
            self._full_reported = full
            if not full:
                self._control.append((key, job))
                self._cond.notify()
        if report:
            self.panel.error(f"too many changes at once: {MAX_PENDING_CHANGES} are waiting; later ones are ignored")
        return not full

    def request_plan(self, kind: str, action: FloatArray, received: float) -> None:
        """Ask for a plan from ``action [H, A]``: ``preview`` (while dragging) or ``full`` (on release)."""
        with self._cond:
            self._latest = (kind, np.asarray(action, dtype=float), received)
            self._cond.notify()

    def _on_drag(self, phase: str, action: FloatArray) -> None:
        now = time.perf_counter()
        if not np.all(np.isfinite(action)):
            # Refused at the input: no plan runs, the gizmo goes back to the last force (said once per drag).
            if not self._drag_refused or phase == "start":
                self._drag_refused = True
                self.post(self._refuse_drag, key="refuse-drag")
            return
        self._drag_refused = False
        if phase == "end":
            self.request_plan("full", action, now)
        elif phase == "update" and now - self._last_preview >= PREVIEW_INTERVAL_S:
            self._last_preview = now
            self.request_plan("preview", action, now)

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

    def close(self) -> None:
        """Stop the worker and save the session's recording (called when the client disconnects)."""
        with self._cond:
            self._closed = True
            self._cond.notify()
        if threading.current_thread() is not self._thread:
            self._thread.join(timeout=10)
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
            with self._cond:
                while not self._closed and not self._control and self._latest is None:
                    due = self._next_timer()
                    wait = None if due is None else due - time.perf_counter()
                    if wait is not None and wait <= 0:
                        break
                    self._cond.wait(timeout=wait)
                if self._closed:
                    return
                control = self._control.popleft()[1] if self._control else None
                latest = None
                if control is None and self._latest is not None:
                    latest, self._latest = self._latest, None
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

    def _superseded(self) -> bool:
        with self._cond:
            if self._closed:
                raise ClientGone
            return self._latest is not None or bool(self._control)

    def _animating(self) -> bool:
        return self._playing and self._result is not None

    def _next_timer(self) -> float | None:
        """The next time (``perf_counter``) the thread has work without being asked: a frame, or the live layout."""
        times = [t for t in (self._next_frame_at if self._animating() else None, self.recorder.layout_due_at())
                 if t is not None]
        return min(times) if times else None

    def _replan(self) -> None:
        if self._action is not None:
            self.request_plan("full", self._action, time.perf_counter())

    def _refuse_drag(self) -> None:
        if self._action is not None:
            self.drawing.set_action(self._action)  # the gizmo goes back to the last force
        raise InputError("the dragged force is not finite: the gizmo went back to the last force")

    # -- scene, model and layout -----------------------------------------------------------------------
    def _refresh_models(self) -> None:
        options = [m for m, _ in self.catalog.models(self._env_name)]
        self.panel.set_models(options, self._model_id)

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
        frame = ForceFrame(scene)
        layout = scene.sample_layouts(1, generator=np.random.default_rng(self._layout_seed))
        probe = Probe(scene, models, layout)
        if self._probe is not None:
            self._probe.close()
        self._probe, self._frame_of, self._env_name, self._model_id = probe, frame, env, model_id
        self._result = None
        self.panel.set_env(env, horizon=scene.horizon, step=scene.control_dt)
        self._refresh_models()
        self.drawing.build(probe, frame, reset_camera=env_changed or new_layout or reset)
        if env_changed or new_layout or reset or self._action is None or not np.any(self._action):
            self._action = self._default_action(probe, frame)
        self.drawing.set_action(self._action)
        self.request_plan("full", self._action, time.perf_counter())

    @staticmethod
    def _default_action(probe: Probe, frame: ForceFrame) -> FloatArray:
        """A push of :data:`DEFAULT_PUSH` of the largest force along the floor, straight away from the view's focus
        bodies: a miss, for MPCu to improve on."""
        focus = body_positions(probe.env, probe.qpos[0], probe.env.view.focus).mean(axis=0)
        away = probe.actuated_position - focus
        away[2] = 0.0
        away /= max(float(np.linalg.norm(away)), 1e-9)
        return frame.clamp(frame.to_action(away * DEFAULT_PUSH * frame.space.limit[0]))

    # -- planning ----------------------------------------------------------------------------------
    def _plan(self, kind: str, dragged: FloatArray, received: float) -> None:
        probe, frame = self._probe, self._frame_of
        if probe is None or frame is None:
            return
        env = probe.env
        if dragged.shape != (frame.space.horizon, frame.space.dim):
            return  # dragged in the scene shown before this one
        if not np.all(np.isfinite(dragged)):
            raise InputError("the dragged force is not finite")
        action = frame.clamp(dragged)
        self._action = action
        world = frame.to_world(action)
        config = self.panel.probe_config()
        plan = probe.plan(action, config)
        planned = time.perf_counter()
        path, scores = animated_path(plan)
        world_path = frame.to_world(path)
        chosen = frame.to_world(plan.action.double().numpy())
        self.drawing.set_action(action)
        self.drawing.show_iterates(world_path[:1], scores[:1])
        self.client.flush()
        first = time.perf_counter()
        if kind == "preview":
            self.drawing.show_iterates(world_path, scores)
            self.drawing.show_restarts(plan)
            self.panel.show_curiosity(scores)
            return
        trials = probe.trials(np.stack([action, plan.action.double().numpy()]))
        pre, post = trials
        frame_s = min(0.03, ANIMATION_BUDGET_S / max(1, len(world_path) - 1))
        for k in range(2, len(world_path) + 1):
            if self._superseded():
                return
            time.sleep(frame_s)
            self.drawing.show_iterates(world_path[:k], scores[:k])
        self.drawing.show_restarts(plan)
        self.drawing.show_chosen(chosen)
        self._result = (plan, pre, post)
        self._frame = 0
        self._next_frame_at = time.perf_counter() + env.control_dt
        with self.client.atomic():
            self.drawing.show_trials(pre, post, frame=0)
            self._apply_visibility()
        self.client.flush()
        shown = time.perf_counter()
        timing = Timing(plan_s=planned - received, first_iterate_s=first - received, trajectories_s=shown - received)
        self.panel.show_readout(plan=plan, config=config, pre=pre, post=post, timing=timing,
                                restart=plan.best_restart, space=env.action_space)
        self.panel.show_curiosity(scores)
        self.panel.set_time(0.0)
        self.recorder.log(PlanRecord(
            env=env.name, model=self._model_id, planner=config.planner, origin=self.drawing.centre.copy(),
            arrow_scale=self.drawing.arrow_scale, dragged=world, iterates=world_path, iterate_scores=scores,
            chosen=chosen, pre=pre, post=post, space=env.action_space, shapes=scene_shapes(env),
            control_dt=env.control_dt))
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


def animated_path(plan: Plan) -> tuple[FloatArray, FloatArray]:
    """The search path the scene animates (``[K, H, A]`` actions, ``[K]`` scores).

    For ``gradient`` it is restart 0, the ascent that starts at the dragged action; the chosen action may
    come from another restart (:attr:`Plan.best_restart`), drawn faintly. Other planners animate their
    own best-so-far path.
    """
    if plan.all_iterates is not None and plan.all_scores is not None:
        return plan.all_iterates[:, 0].double().numpy(), plan.all_scores[:, 0].double().numpy()
    return plan.iterates.double().numpy(), plan.iterate_scores.double().numpy()

"""Rerun recordings of a scene session: every plan, streamed live and exportable as one ``.rrd``.

Every rerun stream made here is disconnected and released by the object that made it, through
:mod:`app.scene.streams` (which says why rerun needs that); a recorder owns at most its one live stream.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import logging
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
import rerun_bindings as bindings

from app.palette import CHOSEN_RGB, USER_RGB, curiosity_colours
from app.recording.trajectories import GHOST_STYLE, POST_STYLE, PRE_STYLE, SceneShapes, legend_markdown, send_trajectory
from app.scene.errormap import ErrorMapRecord, send_error_map
from app.scene.streams import new_stream, release_streams, with_blueprint
from app.viewer import accepts_connections
from mpcu.envs.actions import ActionSpace
from mpcu.plan.probe import Trial
from mpcu.state import FloatArray

ITERATE_TIMELINE = "iterate"
"""Sequence timeline of the planner's iterates within one plan."""
MAX_PLANS = 500
"""Plans a session keeps for its recording (the oldest are dropped past this)."""
MAX_ERROR_MAPS = 20
"""Error maps a session keeps for its recording (the oldest are dropped past this; an arm's holds its 576 torque
sequences, about 0.5 MB)."""
LAYOUT_INTERVAL_S = 2.0
"""Fewest seconds between two layouts (blueprints) sent to the live viewer by one session; a plan that arrives
sooner gets its tab with the next layout, which the session's thread sends when the interval is up."""

_log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True, kw_only=True)
class PlanRecord:
    """Everything one plan showed the user, in world coordinates."""

    env: str
    model: str
    planner: str
    origin: FloatArray
    """``[3]`` where the force acts: the actuated body's centre at t = 0."""
    arrow_scale: float
    """Metres of arrow per unit of force."""
    dragged: FloatArray
    """``[3]`` the dragged (pre-MPCu) world force, or an arm's end-effector push (newtons)."""
    iterates: FloatArray
    """``[K, 3]`` world forces of the animated search path, or for an arm ``[K, T + 1, 3]`` the end-effector path
    the dynamics model predicts for each iterate."""
    iterate_scores: FloatArray
    """``[K]`` predicted curiosity of each iterate."""
    chosen: FloatArray
    """``[3]`` the planner's (post-MPCu) world force, or for an arm ``[T + 1, 3]`` its predicted end-effector path."""
    pre: Trial
    """The dragged action's trial (``pre.action`` is the action ``[H, A]``)."""
    post: Trial
    space: ActionSpace
    """The scene's action space (names and unit of the actions in the readout)."""
    shapes: SceneShapes
    """How the scene's rows are drawn (:func:`app.recording.trajectories.scene_shapes`)."""
    control_dt: float


def _set_sink(sink: rr.GrpcSink | rr.FileSink, stream: rr.RecordingStream,
              layout: bindings.PyMemorySinkStorage) -> None:
    bindings.set_sinks([sink], default_blueprint=layout, recording=stream.to_native())


def _send_layout_to(stream: rr.RecordingStream, layout: bindings.PyMemorySinkStorage) -> None:
    bindings.send_blueprint(layout, True, True, recording=stream.to_native())


class SceneRecorder:
    """One browser session's plans: sent live to the lab's rerun viewer (when running) and kept for export.

    It owns at most one long-lived rerun stream (the live one, closed by :meth:`close`); an export and each
    layout sent live use a short-lived stream, disconnected and handed to ``on_retired`` (by default
    :func:`release_streams`, called at once) as soon as it is done.
    """

    def __init__(self, session_id: str, *, live_url: str | None, application_id: str = "mpcu-lab",
                 on_retired: Callable[[], None] = release_streams) -> None:
        self.session_id = session_id
        self.application_id = application_id
        self.plans: list[PlanRecord] = []
        self._count = 0
        self.error_maps: list[ErrorMapRecord] = []
        self._map_count = 0
        self._lock = threading.Lock()
        self._on_retired = on_retired
        self._layout_due = False
        self._layout_sent_at = -np.inf
        self._closed = False
        self._live: rr.RecordingStream | None = None
        if live_url is not None and accepts_connections(live_url):
            live = new_stream(application_id, self.recording_id)
            try:
                with_blueprint(application_id, _blueprint(0, 0),
                               functools.partial(_set_sink, rr.GrpcSink(live_url), live))
                self._live = live
            except Exception as exc:  # the session works without the live viewer; its export still has everything
                _log.warning("scene session %s: no live rerun stream: %s", session_id, exc)
                live.disconnect()
            del live
            if self._live is None:
                self._on_retired()

    @property
    def recording_id(self) -> str:
        return f"scene-{self.session_id}"

    @property
    def live(self) -> bool:
        """Whether plans stream to the live viewer."""
        return self._live is not None

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` has run (the session's last step when it ends)."""
        return self._closed

    def log(self, plan: PlanRecord) -> int:
        """Record a plan; returns its index in the session."""
        with self._lock:
            index = self._count
            self._count += 1
            self.plans.append(plan)
            del self.plans[:-MAX_PLANS]
            if self._live is not None:
                _send_plan(self._live, index, plan)
                self._layout_due = True
                self._send_layout(force=False)
            return index

    def log_error_map(self, record: ErrorMapRecord) -> int:
        """Record an error map as the scene shows it; returns its index. The same map again (``record.map`` is the
        newest record's, with new marks) replaces that record under its index."""
        with self._lock:
            again = bool(self.error_maps) and self.error_maps[-1].map is record.map
            if again:
                self.error_maps[-1] = record
            else:
                self._map_count += 1
                self.error_maps.append(record)
                del self.error_maps[:-MAX_ERROR_MAPS]
            index = self._map_count - 1
            if self._live is not None:
                send_error_map(self._live, index, record)
                self._layout_due = self._layout_due or not again
                self._send_layout(force=False)
            return index

    def layout_due_at(self) -> float | None:
        """When (``time.perf_counter()``) a layout waiting for :data:`LAYOUT_INTERVAL_S` should be sent, if any."""
        with self._lock:
            return self._layout_sent_at + LAYOUT_INTERVAL_S if self._layout_due and self._live is not None else None

    def send_due_layout(self) -> None:
        """Send the layout that waits for its interval once the interval is up (the session's thread calls this)."""
        with self._lock:
            self._send_layout(force=False)

    def _send_layout(self, *, force: bool) -> None:
        """The live viewer's layout: tabs for the latest plans, the newest one active (under ``_lock``)."""
        now = time.perf_counter()
        if self._live is None or not self._layout_due or (not force and now - self._layout_sent_at < LAYOUT_INTERVAL_S):
            return
        self._layout_due, self._layout_sent_at = False, now
        with_blueprint(self.application_id, _blueprint(max(0, self._count - 8), self._count,
                                                       error_map=self._map_count - 1 if self._map_count else None),
                       functools.partial(_send_layout_to, self._live))
        self._on_retired()

    def export(self) -> bytes:
        """The whole session as a complete ``.rrd`` (footer included), built from the kept plans."""
        with self._lock:
            plans, first = list(self.plans), self._count - len(self.plans)
            maps, first_map = list(self.error_maps), self._map_count - len(self.error_maps)
        with tempfile.TemporaryDirectory(prefix="mpcu-scene-") as tmp:
            path = Path(tmp) / "session.rrd"
            stream = new_stream(self.application_id, self.recording_id)
            try:
                layout = _blueprint(max(first, first + len(plans) - 8), first + len(plans),
                                    error_map=first_map + len(maps) - 1 if maps else None)
                with_blueprint(self.application_id, layout, functools.partial(_set_sink, rr.FileSink(path), stream))
                for k, plan in enumerate(plans):
                    _send_plan(stream, first + k, plan)
                for k, record in enumerate(maps):
                    send_error_map(stream, first_map + k, record)
            finally:
                stream.disconnect()  # the file sink writes its footer and closes the file
                del stream
                self._on_retired()
            return path.read_bytes()

    def close(self) -> None:
        """Send the last layout, flush and disconnect the live stream, and release it (idempotent)."""
        with self._lock:
            live = self._live
            if live is not None:
                with contextlib.suppress(Exception):  # a viewer gone away must not stop the close
                    self._send_layout(force=True)
                with contextlib.suppress(Exception):
                    live.flush(timeout_sec=1.0)
                self._live = None
        if live is not None:
            live.disconnect()
            del live
            self._on_retired()
        self._closed = True


def _send_plan(stream: rr.RecordingStream, index: int, plan: PlanRecord) -> None:
    root = f"plans/{index}"
    k = len(plan.iterates)
    stream.send_columns(f"{root}/curiosity", indexes=[rr.TimeColumn(ITERATE_TIMELINE, sequence=np.arange(k))],
                        columns=rr.Scalars.columns(scalars=np.asarray(plan.iterate_scores, dtype=float)))
    # Also as a static bar chart: the 3-D views play on the `time` timeline, where the scalars don't show.
    stream.log(f"{root}/curiosity_by_iterate", rr.BarChart(np.asarray(plan.iterate_scores, dtype=float)), static=True)
    colours = curiosity_colours(plan.iterate_scores)
    if plan.iterates.ndim == 3:  # an arm: the end-effector path of each iterate, and of the chosen action
        stream.log(f"{root}/push/iterates", rr.LineStrips3D(list(plan.iterates), colors=colours), static=True)
        stream.log(f"{root}/push/chosen", rr.LineStrips3D([plan.chosen], colors=[CHOSEN_RGB]), static=True)
        stream.log(f"{root}/push/dragged", rr.Arrows3D(origins=[plan.origin], vectors=[plan.dragged * plan.arrow_scale],
                                                       colors=[USER_RGB]), static=True)
    else:
        origins = np.tile(plan.origin, (k, 1))
        stream.log(f"{root}/force/iterates", rr.Arrows3D(origins=origins, vectors=plan.iterates * plan.arrow_scale,
                                                         colors=colours), static=True)
        for name, force, rgb in (("dragged", plan.dragged, USER_RGB), ("chosen", plan.chosen, CHOSEN_RGB)):
            stream.log(f"{root}/force/{name}", rr.Arrows3D(origins=[plan.origin], vectors=[force * plan.arrow_scale],
                                                           colors=[rgb]), static=True)
    for label, trial in (("pre", plan.pre), ("post", plan.post)):
        truth = PRE_STYLE if label == "pre" else POST_STYLE  # the viser scene's styles, from one palette
        for source, states, style in (("mujoco", trial.true_states, truth), ("model", trial.predicted_states,
                                                                              GHOST_STYLE)):
            send_trajectory(stream, f"{root}/{label}/{source}", states, shapes=plan.shapes, control_dt=plan.control_dt,
                            world=label == "post" and source == "mujoco", style=style)
    lines = [f"# Plan {index}: {plan.planner} on {plan.env} with model `{plan.model}`", "",
             "| | pre-MPCu (dragged) | post-MPCu (chosen) |", "|---|---|---|"]
    space = plan.space
    getters: list[tuple[str, Callable[[Trial], str]]] = [
        (f"action ({', '.join(space.names)}; {space.unit})",
         lambda t: np.array2string(np.asarray(t.action).reshape(-1) if space.horizon == 1 else t.action, precision=2)),
        ("predicted curiosity (log error)", lambda t: f"{t.predicted_log_error:.3f}"),
        ("dynamics model's actual log error", lambda t: f"{t.actual_log_error:.3f}"),
        ("interaction", lambda t: "yes" if t.interacted else "no"),
        ("objects moved", lambda t: moved_text(t)),
        *((event, functools.partial(_event_text, event)) for event in plan.pre.outcome.events),
    ]
    for name, get in getters:
        lines.append(f"| {name} | {get(plan.pre)} | {get(plan.post)} |")
    lines += ["", legend_markdown()]
    stream.log(f"{root}/summary", rr.TextDocument("\n".join(lines), media_type=rr.MediaType.MARKDOWN), static=True)


def moved_text(trial: Trial) -> str:
    """``"2 of 3 (box1, box2)"``: how many of the scene's targets moved, and which."""
    outcome = trial.outcome
    moved = [name for name, flag in zip(outcome.targets, outcome.moved[0], strict=True) if flag]
    return f"{len(moved)} of {len(outcome.targets)}" + (f" ({', '.join(moved)})" if moved else "")


def _event_text(event: str, trial: Trial) -> str:
    flag = trial.event(event)
    return "—" if flag is None else "yes" if flag else "no"


def _blueprint(first: int, end: int, *, error_map: int | None = None) -> rrb.Blueprint:
    """Curiosity per iterate beside a tab per recent plan (3-D: forces, MuJoCo bodies, model ghosts), after a tab for
    error map ``error_map`` (predicted beside actual, and its text) when there is one."""
    tabs = [rrb.Vertical(rrb.Spatial3DView(origin=f"plans/{n}", name=f"plan {n}"),
                         rrb.TextDocumentView(origin=f"plans/{n}/summary", name="readout"), row_shares=[3, 1],
                         name=f"plan {n}") for n in range(first, end)]
    if error_map is not None:  # the first tab: the newest plan stays the active one
        root = f"error_maps/{error_map}"
        tabs.insert(0, rrb.Vertical(rrb.Horizontal(rrb.Spatial2DView(origin=f"{root}/predicted", name="predicted"),
                                                   rrb.Spatial2DView(origin=f"{root}/actual", name="actual error")),
                                    rrb.TextDocumentView(origin=f"{root}/summary", name="error map"), row_shares=[2, 1],
                                    name=f"error map {error_map}"))
    scene: rrb.Container | rrb.Spatial3DView = rrb.Tabs(*tabs, active_tab=len(tabs) - 1) if tabs else \
        rrb.Spatial3DView(origin="plans", name="plans")
    plots: list[rrb.View] = [rrb.TimeSeriesView(origin="plans", name="curiosity per iterate (iterate timeline)")]
    if end > 0:
        plots.insert(0, rrb.BarChartView(origin=f"plans/{end - 1}/curiosity_by_iterate",
                                         name=f"plan {end - 1}: curiosity per iterate"))
    return rrb.Blueprint(
        rrb.Horizontal(rrb.Vertical(*plots), scene, column_shares=[1, 2]),
        rrb.TimePanel(timeline="time", state="expanded"),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
    )

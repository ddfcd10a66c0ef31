"""Rerun recordings of a scene session: every plan, streamed live and exportable as one ``.rrd``."""

from __future__ import annotations

import contextlib
import dataclasses
import tempfile
import threading
from collections.abc import Callable
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from app.recording import _accepts_connections, send_trajectory
from mpcu.probe import Trial
from mpcu.state import FloatArray

ITERATE_TIMELINE = "iterate"
"""Sequence timeline of the planner's iterates within one plan."""
MAX_PLANS = 500
"""Plans a session keeps for its recording (the oldest are dropped past this)."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class PlanRecord:
    """Everything one plan showed the user, in world coordinates."""

    env: str
    model: str
    planner: str
    ball_centre: FloatArray
    """``[3]`` where the force acts."""
    arrow_scale: float
    """Metres of arrow per newton."""
    dragged: FloatArray
    """``[3]`` the dragged (pre-MPCu) world force."""
    iterates: FloatArray
    """``[K, 3]`` world forces of the animated search path."""
    iterate_scores: FloatArray
    """``[K]`` predicted curiosity of each iterate."""
    chosen: FloatArray
    """``[3]`` the planner's (post-MPCu) world force."""
    pre: Trial
    post: Trial
    box_edge: float
    ball_radius: float
    control_dt: float
    categories: tuple[int, ...]


def curiosity_colours(scores: FloatArray) -> np.ndarray:
    """``[K, 3]`` uint8 colours from blue (least curious iterate) to red (most)."""
    s = np.asarray(scores, dtype=float)
    finite = np.isfinite(s)
    if not finite.any():
        return np.tile(np.array([128, 128, 128], np.uint8), (len(s), 1))
    lo, hi = float(s[finite].min()), float(s[finite].max())
    t = np.where(finite, (s - lo) / (hi - lo) if hi > lo else 1.0, 0.0)[:, None]
    cold, warm = np.array([40.0, 90.0, 230.0]), np.array([235.0, 50.0, 35.0])
    return np.asarray(np.round(cold * (1 - t) + warm * t), dtype=np.uint8)


class SceneRecorder:
    """One browser session's plans: sent live to the lab's rerun viewer (when running) and kept for export."""

    def __init__(self, session_id: str, *, live_url: str | None, application_id: str = "mpcu-lab") -> None:
        self.session_id = session_id
        self.application_id = application_id
        self.plans: list[PlanRecord] = []
        self._count = 0
        self._lock = threading.Lock()
        self._live: rr.RecordingStream | None = None
        if live_url is not None and _accepts_connections(live_url):
            self._live = rr.RecordingStream(application_id, recording_id=self.recording_id)
            self._live.set_sinks(rr.GrpcSink(live_url), default_blueprint=_blueprint(0, 0))

    @property
    def recording_id(self) -> str:
        return f"scene-{self.session_id}"

    def log(self, plan: PlanRecord) -> int:
        """Record a plan; returns its index in the session."""
        with self._lock:
            index = self._count
            self._count += 1
            self.plans.append(plan)
            del self.plans[:-MAX_PLANS]
            if self._live is not None:
                _send_plan(self._live, index, plan)
                self._live.send_blueprint(_blueprint(max(0, index - 7), index + 1))
            return index

    def export(self) -> bytes:
        """The whole session as a complete ``.rrd`` (footer included), built from the kept plans."""
        with self._lock:
            plans, first = list(self.plans), self._count - len(self.plans)
        with tempfile.TemporaryDirectory(prefix="mpcu-scene-") as tmp:
            path = Path(tmp) / "session.rrd"
            stream = rr.RecordingStream(self.application_id, recording_id=self.recording_id)
            stream.set_sinks(rr.FileSink(path), default_blueprint=_blueprint(max(first, first + len(plans) - 8),
                                                                             first + len(plans)))
            for k, plan in enumerate(plans):
                _send_plan(stream, first + k, plan)
            stream.disconnect()  # the file sink writes its footer and closes the file
            return path.read_bytes()

    def close(self) -> None:
        if self._live is not None:
            with contextlib.suppress(Exception):
                self._live.flush(timeout_sec=1.0)
            self._live.disconnect()
            self._live = None


def _send_plan(stream: rr.RecordingStream, index: int, plan: PlanRecord) -> None:
    root = f"plans/{index}"
    k = len(plan.iterates)
    stream.send_columns(f"{root}/curiosity", indexes=[rr.TimeColumn(ITERATE_TIMELINE, sequence=np.arange(k))],
                        columns=rr.Scalars.columns(scalars=np.asarray(plan.iterate_scores, dtype=float)))
    # Also as a static bar chart: the 3-D views play on the `time` timeline, where the scalars don't show.
    stream.log(f"{root}/curiosity_by_iterate", rr.BarChart(np.asarray(plan.iterate_scores, dtype=float)), static=True)
    origins = np.tile(plan.ball_centre, (k, 1))
    stream.log(f"{root}/force/iterates", rr.Arrows3D(origins=origins, vectors=plan.iterates * plan.arrow_scale,
                                                     colors=curiosity_colours(plan.iterate_scores)), static=True)
    for name, force, rgb in (("dragged", plan.dragged, (150, 150, 150)), ("chosen", plan.chosen, (30, 180, 60))):
        stream.log(f"{root}/force/{name}", rr.Arrows3D(origins=[plan.ball_centre], vectors=[force * plan.arrow_scale],
                                                       colors=[rgb]), static=True)
    for label, trial in (("pre", plan.pre), ("post", plan.post)):
        for source, states, alpha in (("mujoco", trial.true_states, 255), ("model", trial.predicted_states, 90)):
            send_trajectory(stream, f"{root}/{label}/{source}", states, box_edge=plan.box_edge,
                            ball_radius=plan.ball_radius, control_dt=plan.control_dt, categories=plan.categories,
                            floor=label == "post" and source == "mujoco", alpha=alpha)
    lines = [f"# Plan {index}: {plan.planner} on {plan.env} with model `{plan.model}`", "",
             "| | pre-MPCu (dragged) | post-MPCu (chosen) |", "|---|---|---|"]
    getters: list[tuple[str, Callable[[Trial], str]]] = [
        ("force (N)", lambda t: np.array2string(t.force, precision=2)),
        ("predicted curiosity (log error)", lambda t: f"{t.predicted_log_error:.3f}"),
        ("dynamics model's actual log error", lambda t: f"{t.actual_log_error:.3f}"),
        ("interaction", lambda t: "yes" if t.interacted else "no"),
        ("boxes moved", lambda t: str(t.boxes_moved)),
        ("toppled", lambda t: "yes" if t.toppled else "no"),
    ]
    for name, get in getters:
        lines.append(f"| {name} | {get(plan.pre)} | {get(plan.post)} |")
    stream.log(f"{root}/summary", rr.TextDocument("\n".join(lines), media_type=rr.MediaType.MARKDOWN), static=True)


def _blueprint(first: int, end: int) -> rrb.Blueprint:
    """Curiosity per iterate beside a tab per recent plan (3-D: forces, MuJoCo bodies, model ghosts)."""
    tabs = [rrb.Vertical(rrb.Spatial3DView(origin=f"plans/{n}", name=f"plan {n}"),
                         rrb.TextDocumentView(origin=f"plans/{n}/summary", name="readout"), row_shares=[3, 1],
                         name=f"plan {n}") for n in range(first, end)]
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

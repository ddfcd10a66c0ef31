"""The rerun recording of a train job (``.rrd`` file plus an optional live stream).

What a train job's recording holds, and on which timeline:

- ``step`` (sequence): **each model's own optimiser step**. The dynamics model's losses sit at its steps
  ``1..steps``, the curiosity model's at its steps ``1..curiosity_steps`` (one axis, two models: each has its own
  plot, so the axis never mixes them): the training loss every few steps (:func:`mpcu.learn.train.report_every`),
  the held-out losses at every evaluation (drawn with markers, so a single evaluation still shows). What comes
  after training (the evaluation, MPCu's chosen scenarios) sits at the axis' end, the larger of the two step
  counts, where the viewer opens (the blueprint follows the end of ``step``).
- ``time`` (duration, simulated seconds): MPCu's chosen scenarios playing in 3-D. On ``step`` the same bodies
  stand where MuJoCo left them, beside their paths, so the default view shows them with the plots.
- static: the legend (:mod:`app.palette`), the calibration scatter and its figures, each choice's readout.
"""

from __future__ import annotations

import contextlib
import logging
import math
import threading
import time
from collections.abc import Mapping
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any
from urllib.parse import urlsplit

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from app import palette
from app.recording.layout import (
    ARROW_METRES,
    STEP_TIMELINE,
    TRAIN_LEGEND,
    FloatArray,
    blueprint,
    choice_tab,
    entity_part,
    measured_at_evaluations,
    metric_entity_path,
    readout,
    scenario_tab,
)
from app.recording.trajectories import GHOST_STYLE, POST_STYLE, PRE_STYLE, log_legend, scene_shapes, send_trajectory
from app.viewer import accepts_connections

if TYPE_CHECKING:
    from mpcu.envs import Env, Layout
    from mpcu.learn.models import TrainedModels
    from mpcu.plan.probe import Trial

_log = logging.getLogger(__name__)


class TrainRecorder:
    """One training job's rerun recording: written to an ``.rrd`` file and, optionally, streamed live.

    Metric reports are buffered and sent as columns (``rr.send_columns``), one chunk per metric per flush,
    at most ``flush_interval_s`` after the previous flush when reports keep arriving, and on :meth:`close`.
    The recorder owns an explicit :class:`rerun.RecordingStream`; it never touches rerun's global recording.
    """

    def __init__(
        self,
        path: Path,
        *,
        application_id: str = "mpcu-lab",
        recording_id: str,
        live_url: str | None = None,
        flush_interval_s: float = 2.0,
        close_timeout_s: float = 2.0,
    ) -> None:
        """Open the recording.

        Args:
            path: the ``.rrd`` file to write (overwritten; its folder must exist).
            application_id: rerun's application id, shared by every job of the lab.
            recording_id: this recording's id (the job id); a resumed job's attempts share it (the lab
                re-logs the resumed history into the new attempt's file).
            live_url: a rerun gRPC proxy URL (``rerun+http://127.0.0.1:9876/proxy``) to stream to as well. An
                unreachable server is not an error: a server that refuses connections now is skipped (see
                :attr:`live`), and one that goes away later costs :meth:`close` at most about ``close_timeout_s`` + 5 s
                (rerun's gRPC client waits that long for a last connection attempt); the file is written regardless.
            flush_interval_s: the longest wall time buffered metric reports wait while reports keep arriving.
            close_timeout_s: how long :meth:`close` waits for the live stream to drain.

        Raises:
            ValueError: ``live_url`` is not a ``rerun://``, ``rerun+http://`` or ``rerun+https://`` URL
                ending in ``/proxy``.
        """
        if live_url is not None:
            parts = urlsplit(live_url)
            if parts.scheme not in ("rerun", "rerun+http", "rerun+https") or parts.path.rstrip("/") != "/proxy":
                raise ValueError(f"live_url must look like rerun+http://HOST:PORT/proxy, got {live_url!r}")
        self.path = Path(path)
        self.live_url = live_url
        self.flush_interval_s = flush_interval_s
        self.close_timeout_s = close_timeout_s
        self._lock = threading.Lock()
        self._closed = False
        self._steps: dict[str, list[int]] = {}
        self._values: dict[str, list[float]] = {}
        self._named: set[str] = set()
        self._end_step = 0
        self._tabs: dict[str, list[rrb.Container | rrb.View]] = {"choices": [], "scenarios": [], "calibration": []}
        """The 3-D tabs logged so far, by kind (shown in this order, the first one open)."""
        self._last_flush = time.monotonic()
        self._stream = rr.RecordingStream(application_id, recording_id=recording_id)
        sinks: list[rr.FileSink | rr.GrpcSink] = [rr.FileSink(self.path)]
        self._live = live_url is not None and accepts_connections(live_url)
        if live_url is not None and not self._live:
            _log.warning("rerun live server %s is unreachable; recording to %s only", live_url, self.path)
        if self._live and live_url is not None:
            sinks.append(rr.GrpcSink(live_url))
        self._stream.set_sinks(*sinks, default_blueprint=blueprint([]))
        log_legend(self._stream, "legend", TRAIN_LEGEND)

    @property
    def live(self) -> bool:
        """Whether the recording also streams to ``live_url`` (false when the server was unreachable at start)."""
        return self._live

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` has run."""
        return self._closed

    @property
    def end_step(self) -> int:
        """The largest optimiser step reported so far: where the evaluation and MPCu's choices are placed."""
        return self._end_step

    def log_metrics(self, step: int, metrics: Mapping[str, float], *, phase: str | None = None) -> None:
        """Buffer one progress report; flush the buffer if the last flush is ``flush_interval_s`` old.

        Args:
            step: the optimiser step of the model the report is about, counted in its own phase (timeline
                ``step``: the dynamics model's step for ``dynamics_*``, the curiosity model's for ``curiosity_*``).
            metrics: figures by name (``dynamics_loss``, ``heldout_curiosity_loss``, ``lr``, ...); see
                :func:`metric_entity_path` for where each lands.
            phase: the phase reporting (``dynamics``, ``curiosity``): whose learning rate ``lr`` is.
        """
        with self._lock:
            self._check_open()
            self._end_step = max(self._end_step, int(step))
            for key, value in metrics.items():
                path = metric_entity_path(key, phase=phase)
                self._steps.setdefault(path, []).append(int(step))
                self._values.setdefault(path, []).append(float(value))
                if path not in self._named:
                    self._named.add(path)
                    name = f"lr ({phase})" if path.startswith("lr/") else key
                    styles: list[Any] = [rr.SeriesLines(names=name)]
                    if measured_at_evaluations(key):
                        styles.append(rr.SeriesPoints(names=name, marker_sizes=3.0))
                    self._stream.log(path, *styles, static=True)
            due = time.monotonic() - self._last_flush >= self.flush_interval_s
        if due:
            self.flush()

    def flush(self) -> None:
        """Send every buffered metric report, one column chunk per metric (a no-op once closed)."""
        with self._lock:
            if not self._closed:
                self._flush_locked()

    def log_evaluation(self, summary: Mapping[str, float | int | str], *, step: int | None = None) -> None:
        """Record an evaluation summary.

        Numbers become scalars ``evaluation/<key>`` at ``step`` (default: :attr:`end_step`); the whole summary,
        strings included, also becomes the markdown table ``evaluation/summary``.
        """
        rows = ["| metric | value |", "|---|---|"]
        with self._lock:
            self._check_open()
            at = self._end_step if step is None else int(step)
            for key, value in summary.items():
                shown = f"{value:.6g}" if isinstance(value, float) else str(value)
                rows.append(f"| {key} | {shown} |")
                if isinstance(value, int | float):
                    name = entity_part(key)
                    self._stream.send_columns(
                        f"evaluation/{name}",
                        indexes=[rr.TimeColumn(STEP_TIMELINE, sequence=[at])],
                        columns=rr.Scalars.columns(scalars=[float(value)]),
                    )
            self._stream.log(
                "evaluation/summary", rr.TextDocument("\n".join(rows), media_type=rr.MediaType.MARKDOWN), static=True
            )

    def log_choices(self, env: Env, models: TrainedModels, layout: Layout, initial: FloatArray, chosen: FloatArray,
                    *, step: int | None = None) -> list[tuple[Trial, Trial]]:
        """Record MPCu's choices on held-out layouts in 3-D: each start action and MPCu's choice simulated in MuJoCo
        (:meth:`mpcu.plan.probe.Probe.trials`), with the dynamics model's prediction of the choice.

        Per layout ``k`` under ``choices/{k}``: ``post/`` MuJoCo with the choice (:data:`POST_STYLE`, the floor
        too), ``ghost/`` the model's free-running prediction of it (:data:`GHOST_STYLE`), ``pre/`` MuJoCo with the
        start action (:data:`PRE_STYLE`), ``force/start`` and ``force/chosen`` (scenes whose action is a force),
        ``readout`` (a markdown table). Poses play on ``time`` and stand at their last frame on ``step`` = ``step``
        (default :attr:`end_step`); colours from :mod:`app.palette`.

        Args:
            layout: ``K`` held-out layouts of ``env``.
            initial: ``[K, H, A]`` the start actions (pre-MPCu).
            chosen: ``[K, H, A]`` MPCu's choices from them.

        Returns:
            ``(pre, post)`` trials per layout.

        Raises:
            ValueError: the models are of another scene, or the shapes disagree.
        """
        from mpcu.evaluate import world_force
        from mpcu.plan.probe import Probe

        initial, chosen = np.asarray(initial, dtype=float), np.asarray(chosen, dtype=float)
        if initial.shape != chosen.shape or len(initial) != len(layout):
            raise ValueError(f"initial {initial.shape} and chosen {chosen.shape} must be [K, H, A] for the "
                             f"{len(layout)} layouts")
        shapes = scene_shapes(env)
        trials: list[tuple[Trial, Trial]] = []
        with self._lock:
            self._check_open()
            at = (STEP_TIMELINE, self._end_step if step is None else int(step))
            for k in range(len(layout)):
                with Probe(env, models, layout.take(k)) as probe:
                    pre, post = probe.trials(np.stack([initial[k], chosen[k]]))
                    origin = probe.actuated_position
                trials.append((pre, post))
                root = f"choices/{k}"
                for part, states, style in (("post", post.true_states, POST_STYLE),
                                            ("ghost", post.predicted_states, GHOST_STYLE),
                                            ("pre", pre.true_states, PRE_STYLE)):
                    send_trajectory(self._stream, f"{root}/{part}", states, shapes=shapes, control_dt=env.control_dt,
                                    world=part == "post", style=style, at=at)
                forces = world_force(env, np.stack([pre.action, post.action]))
                if forces is not None:
                    scale = ARROW_METRES / float(env.action_space.limit[0])
                    for name, force, rgb in (("start", forces[0], palette.USER_RGB),
                                             ("chosen", forces[1], palette.CHOSEN_RGB)):
                        self._stream.log(f"{root}/force/{name}", rr.Arrows3D(
                            origins=[origin], vectors=[force * scale], colors=[rgb], radii=[shapes.size / 12]),
                            static=True)
                self._stream.log(f"{root}/readout", rr.TextDocument(readout(pre, post, env),
                                                                    media_type=rr.MediaType.MARKDOWN), static=True)
                self._tabs["choices"].append(choice_tab(k, joints=bool(shapes.joints)))
            self._send_layout()
        return trials

    def log_calibration(self, predicted: FloatArray, actual: FloatArray, *, hit: FloatArray | None = None,
                        figures: Mapping[str, float] | None = None) -> None:
        """Record the curiosity model's held-out calibration: predicted against actual log error, and its figures.

        ``calibration/points``: one point per held-out scenario at ``(predicted, 0, actual)`` in a 3-D view that
        looks along ``+y`` (``x`` right: predicted, ``z`` up: actual; rerun's 2-D views point ``y`` down), a hit
        (an object moved) in the post-MPCu colour, a miss in the pre-MPCu grey; ``calibration/diagonal``: where
        prediction equals truth; ``calibration/summary``: the figures (Spearman, bias; :func:`mpcu.learn.targets.
        calibration`) as markdown. All static.

        Args:
            predicted: ``[S]`` the curiosity objective (predicted log error) per held-out scenario.
            actual: ``[S]`` the log of the dynamics model's actual mean one-step error on it.
            hit: ``[S]`` bool, an object moved; ``None``: unknown (every point a miss's colour).
            figures: e.g. the train summary; its ``*curiosity_spearman*`` and ``*curiosity_bias*`` entries are shown.

        Raises:
            ValueError: the arrays are not ``[S]`` of one length.
        """
        p, a = np.asarray(predicted, dtype=float).reshape(-1), np.asarray(actual, dtype=float).reshape(-1)
        hits = np.zeros(len(p), dtype=bool) if hit is None else np.asarray(hit, dtype=bool).reshape(-1)
        if len(p) != len(a) or len(p) != len(hits):
            raise ValueError(f"predicted ({len(p)}), actual ({len(a)}) and hit ({len(hits)}) must be one length")
        finite = np.isfinite(p) & np.isfinite(a)
        p, a, hits = p[finite], a[finite], hits[finite]
        shown = {k: float(v) for k, v in (figures or {}).items()
                 if ("curiosity_spearman" in k or "curiosity_bias" in k) and isinstance(v, int | float)}
        lines = ["### Calibration on held-out scenarios", "",
                 f"{len(p)} scenarios neither model trained on: x = predicted log error (what MPCu ascends), "
                 "z = the dynamics model's actual log error. Orange: an object moved; grey: nothing moved. "
                 "On the diagonal the prediction is exact.", "", "| figure | value |", "|---|---|"]
        lines += [f"| {k} | {'—' if math.isnan(v) else f'{v:.3f}'} |" for k, v in shown.items()]
        with self._lock:
            self._check_open()
            stream = self._stream
            stream.log("calibration", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
            if len(p):
                lo, hi = float(min(p.min(), a.min())), float(max(p.max(), a.max()))
                span = max(hi - lo, 1e-3)
                colours = np.where(hits[:, None], np.asarray(palette.POST_PATH_RGB), np.asarray(palette.PRE_RGB))
                stream.log("calibration/points", rr.Points3D(np.stack([p, np.zeros_like(p), a], axis=1),
                                                             colors=colours.astype(np.uint8), radii=[span / 80]),
                           static=True)
                stream.log("calibration/diagonal", rr.LineStrips3D([[[lo, 0, lo], [hi, 0, hi]]],
                                                                    colors=[palette.USER_RGB], radii=[span / 300]),
                           static=True)
                stream.log("calibration/axes", rr.Arrows3D(
                    origins=[[lo, 0, lo], [lo, 0, lo]], vectors=[[span, 0, 0], [0, 0, span]],
                    colors=[palette.USER_RGB, palette.USER_RGB], radii=[span / 300],
                    labels=["predicted log error", "actual log error"], show_labels=True), static=True)
                centre = (lo + hi) / 2
                eye = rrb.archetypes.EyeControls3D(kind=rrb.components.Eye3DKind.Orbital,
                                                   position=[centre, -1.6 * span, centre],
                                                   look_target=[centre, 0, centre], eye_up=[0, 0, 1])
            else:
                eye = None
            stream.log("calibration/summary", rr.TextDocument("\n".join(lines), media_type=rr.MediaType.MARKDOWN),
                       static=True)
            self._tabs["calibration"] = [rrb.Vertical(
                rrb.Spatial3DView(origin="calibration", name="predicted vs actual log error", eye_controls=eye,
                                  line_grid=rrb.archetypes.LineGrid3D(visible=False)),
                rrb.TextDocumentView(origin="calibration/summary", name="calibration"),
                row_shares=[3, 1], name="calibration")]
            self._send_layout()

    def log_trajectories(self, states: FloatArray, env: Env) -> None:
        """Record scenario trajectories of scene ``env`` in 3-D over the ``time`` timeline (simulated seconds).

        Per scenario ``k`` under ``scenarios/{k}`` as :func:`send_trajectory` draws them: every body row
        from the scene's MjModel geoms, the arm's links posed from its joint rows, the joint angles as
        plots, each body's path and the world's static geoms (the floor).

        Args:
            states: object states ``[K, T+1, N, 13]`` (layout of ``mpcu/state.py``; ``N`` the scene's rows).
            env: the scene the states are of.

        Raises:
            ValueError: the shapes disagree with each other or with the scene.
        """
        arr = np.asarray(states, dtype=np.float64)
        if arr.ndim != 4 or arr.shape[-1] != 13:
            raise ValueError(f"states must be [K, T+1, N, 13], got shape {arr.shape}")
        shapes = scene_shapes(env)
        with self._lock:
            self._check_open()
            for k in range(arr.shape[0]):
                send_trajectory(self._stream, f"scenarios/{k}", arr[k], shapes=shapes, control_dt=env.control_dt)
                self._tabs["scenarios"].append(scenario_tab(k, joints=bool(shapes.joints)))
            self._send_layout()

    def close(self) -> None:
        """Flush the buffer and close the sinks, leaving a complete ``.rrd`` (idempotent).

        A dead live server raises nothing here; the file is finished either way.
        """
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._flush_locked()
            finally:
                if self._live:
                    # A live server that went away makes this flush time out (it raises); the file is unaffected.
                    with contextlib.suppress(Exception):
                        self._stream.flush(timeout_sec=self.close_timeout_s)
                # Drops the sinks: the file sink writes its footer and closes the file before this returns.
                self._stream.disconnect()

    def __enter__(self) -> TrainRecorder:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def _send_layout(self) -> None:
        """The blueprint with every tab logged so far (under ``_lock``)."""
        self._stream.send_blueprint(blueprint([tab for tabs in self._tabs.values() for tab in tabs]))

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError(f"the recording {self.path} is closed")

    def _flush_locked(self) -> None:
        for path, steps in self._steps.items():
            if steps:
                self._stream.send_columns(
                    path,
                    indexes=[rr.TimeColumn(STEP_TIMELINE, sequence=steps)],
                    columns=rr.Scalars.columns(scalars=self._values[path]),
                )
        self._steps = {}
        self._values = {}
        self._last_flush = time.monotonic()

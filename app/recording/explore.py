"""The rerun recording of an explore run (``DIR/explore.rrd``): its learning curves and what each round collected.

Written from the run directory alone (``curves.json`` and ``data.npz``, :mod:`mpcu.explore.store`), so
``mpcu explore`` writes it when the loop ends (:func:`record_explore`), an explore job of the lab adds every round
as it finishes (:class:`ExploreRecorder`, which also streams it to the live viewer), and any finished or partial
run can be recorded again.
"""

from __future__ import annotations

import contextlib
import logging
import re
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from app.recording.trajectories import SceneShapes, scene_shapes, send_trajectory
from app.viewer import accepts_connections
from mpcu.envs import make_env
from mpcu.explore.store import read_curves
from mpcu.storage import atomic_path

SCENARIOS_TIMELINE = "scenarios"
"""Sequence timeline of the curves: scenarios collected when the round's models were scored."""
SHOWN_PER_ROUND = 4
"""Collected scenarios drawn in 3-D per round."""
HEADLINE = ("aimed_one_step_pose", "uniform_one_step_pose")
"""The curves the recording opens on (the exploration board's two panels)."""
_PART = re.compile(r"[^A-Za-z0-9_.\-]+")
_log = logging.getLogger(__name__)


def _blueprint() -> rrb.Blueprint:
    """The headline learning curves over the other metrics on the left, the collected scenarios in 3-D on the right;
    opens on the ``scenarios`` timeline."""
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.TimeSeriesView(origin="curves", contents=[f"+ /curves/{k}" for k in HEADLINE],
                                   name="one-step pose error (aimed, uniform)"),
                rrb.TimeSeriesView(origin="curves", name="every metric"),
            ),
            rrb.Vertical(rrb.Spatial3DView(origin="round", name="collected scenarios"),
                         rrb.TextDocumentView(origin="config", name="config"), row_shares=[3, 1]),
        ),
        rrb.TimePanel(timeline=SCENARIOS_TIMELINE, state="expanded"),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
    )


class _RunLog:
    """Logs rounds of one run directory into a stream: the config and series names once, then rounds on demand."""

    def __init__(self, run_dir: Path, stream: rr.RecordingStream) -> None:
        self.run_dir, self.stream = run_dir, stream
        self._named: set[str] = set()
        self._shapes: SceneShapes | None = None
        self._started = False

    def log(self, blob: dict[str, Any], rounds: range) -> None:
        """Log rounds ``rounds`` of ``blob`` (``curves.json``): every numeric metric at ``scenarios`` under
        ``curves/<metric>``, and up to :data:`SHOWN_PER_ROUND` collected scenarios per round under ``round/<r>/<k>``
        on the ``time`` timeline (simulated seconds)."""
        config, rows = blob["config"], blob["rows"][rounds.start:rounds.stop]
        if not self._started:
            self._started = True
            lines = [f"| {k} | {v} |" for k, v in config.items()]
            self.stream.log("config", rr.TextDocument("| setting | value |\n|---|---|\n" + "\n".join(lines),
                                                      media_type=rr.MediaType.MARKDOWN), static=True)
        numeric = sorted({k for row in rows for k, v in row.items() if _is_number(v)})
        for key in numeric:
            name = _PART.sub("_", key)
            if name not in self._named:
                self._named.add(name)
                self.stream.log(f"curves/{name}", rr.SeriesLines(names=key), static=True)
            xs = [int(r["scenarios"]) for r in rows if _is_number(r.get(key))]
            ys = [float(r[key]) for r in rows if _is_number(r.get(key))]
            self.stream.send_columns(f"curves/{name}", indexes=[rr.TimeColumn(SCENARIOS_TIMELINE, sequence=xs)],
                                     columns=rr.Scalars.columns(scalars=ys))
        data_path = self.run_dir / "data.npz"
        if not rows or not data_path.is_file():
            return
        env = make_env(str(config["env"]))
        if self._shapes is None:
            self._shapes = scene_shapes(env)
        with np.load(data_path) as data:
            origin = data["origin"]
            shown = {r: np.flatnonzero(origin == r)[:SHOWN_PER_ROUND] for r in rounds}
            if not any(len(i) for i in shown.values()):
                return
            states = data["states"]
            for r, picked in shown.items():
                for k, i in enumerate(picked):
                    send_trajectory(self.stream, f"round/{r}/{k}", np.asarray(states[i], dtype=np.float64),
                                    shapes=self._shapes, control_dt=env.control_dt)


def _is_number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def record_explore(run_dir: str | Path, path: str | Path | None = None, *, recording_id: str | None = None) -> Path:
    """Write the recording of the run in ``run_dir`` to ``path`` (default ``run_dir/explore.rrd``), atomically: a
    reader sees the previous complete file or this one.

    Curves: every numeric metric of every round at ``scenarios`` = the data count, under ``curves/<metric>``.
    3-D: up to :data:`SHOWN_PER_ROUND` of each round's collected scenarios under ``round/<r>/<k>`` on the
    ``time`` timeline (simulated seconds), the strategy's choices as MuJoCo played them.

    Args:
        recording_id: rerun's recording id (default ``explore-ENV-STRATEGY-sSEED``; a lab job uses its job id).

    Raises:
        ValueError: ``run_dir`` is not an explore run.
    """
    run_dir = Path(run_dir)
    blob = read_curves(run_dir)
    config = blob["config"]
    target = Path(path) if path is not None else run_dir / "explore.rrd"
    run_id = recording_id or f"explore-{config['env']}-{config['strategy']}-s{config['seed']}"
    with atomic_path(target) as tmp:
        stream = rr.RecordingStream("mpcu-lab", recording_id=run_id)
        stream.set_sinks(rr.FileSink(tmp), default_blueprint=_blueprint())
        try:
            _RunLog(run_dir, stream).log(blob, range(len(blob["rows"])))
            stream.flush()
        finally:
            stream.disconnect()  # drops the file sink: it writes its footer and closes the file
    return target


class ExploreRecorder:
    """An explore job's recording while its loop runs: ``run_dir/explore.rrd`` and, optionally, the live viewer get
    each round as it finishes (:meth:`round_finished`); :meth:`close` completes the file.

    Only the rounds not yet sent are logged, so a round costs the same however long the run. The file is written as
    it goes (a download mid-run holds the rounds so far) and finished by :meth:`close`; a resumed job's recorder
    starts a new file and logs the earlier attempt's rounds first. The recorder owns its
    :class:`rerun.RecordingStream`; a live server that refuses connections at start is skipped.
    """

    def __init__(self, run_dir: str | Path, *, recording_id: str, live_url: str | None = None,
                 close_timeout_s: float = 2.0) -> None:
        """Open the recording of the run in ``run_dir``.

        Args:
            recording_id: rerun's recording id of the file and the live stream (the job id).
            live_url: a rerun gRPC proxy URL (``rerun+http://127.0.0.1:9876/proxy``) to stream each round to.
            close_timeout_s: how long :meth:`close` waits for the live stream to drain.
        """
        self.run_dir = Path(run_dir)
        self.path = self.run_dir / "explore.rrd"
        self.close_timeout_s = close_timeout_s
        self._sent = 0
        self._closed = False
        self._stream = rr.RecordingStream("mpcu-lab", recording_id=recording_id)
        sinks: list[rr.FileSink | rr.GrpcSink] = [rr.FileSink(self.path)]
        self._live = False
        if live_url is not None:
            self._live = accepts_connections(live_url)
            if self._live:
                sinks.append(rr.GrpcSink(live_url))
            else:
                _log.warning("rerun live server %s is unreachable; recording to %s only", live_url, self.path)
        self._stream.set_sinks(*sinks, default_blueprint=_blueprint())
        self._log = _RunLog(self.run_dir, self._stream)

    @property
    def live(self) -> bool:
        """Whether rounds also stream to the live server."""
        return self._live

    def round_finished(self) -> None:
        """Record the rounds ``curves.json`` lists that are not recorded yet (a resumed run's earlier rounds too);
        a no-op before the first round is committed."""
        try:
            blob = read_curves(self.run_dir)
        except ValueError:
            return
        if self._closed or len(blob["rows"]) <= self._sent:
            return
        self._log.log(blob, range(self._sent, len(blob["rows"])))
        self._sent = len(blob["rows"])
        with contextlib.suppress(Exception):  # a live server that went away costs the live view only
            self._stream.flush(timeout_sec=self.close_timeout_s)

    def close(self) -> None:
        """Drain the live stream and finish the file (idempotent)."""
        if self._closed:
            return
        self._closed = True
        if self._live:
            with contextlib.suppress(Exception):
                self._stream.flush(timeout_sec=self.close_timeout_s)
        self._stream.disconnect()  # drops the sinks: the file sink writes its footer and closes the file

    def __enter__(self) -> ExploreRecorder:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

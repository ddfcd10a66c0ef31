"""The rerun recording of an explore run (``DIR/explore.rrd``): its learning curves and what each round collected.

Written from the run directory alone (``curves.json`` and ``data.npz``, :mod:`mpcu.explore.store`), so
``mpcu explore`` writes it when the loop ends and any finished or partial run can be recorded again.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import rerun as rr

from app.trajectories import scene_shapes, send_trajectory
from mpcu.envs import make_env
from mpcu.explore.store import read_curves

SCENARIOS_TIMELINE = "scenarios"
"""Sequence timeline of the curves: scenarios collected when the round's models were scored."""
SHOWN_PER_ROUND = 4
"""Collected scenarios drawn in 3-D per round."""
_PART = re.compile(r"[^A-Za-z0-9_.\-]+")


def record_explore(run_dir: str | Path, path: str | Path | None = None) -> Path:
    """Write the recording of the run in ``run_dir`` to ``path`` (default ``run_dir/explore.rrd``).

    Curves: every numeric metric of every round at ``scenarios`` = the data count, under ``curves/<metric>``.
    3-D: up to :data:`SHOWN_PER_ROUND` of each round's collected scenarios under ``round/<r>/<k>`` on the
    ``time`` timeline (simulated seconds), the strategy's choices as MuJoCo played them.

    Raises:
        ValueError: ``run_dir`` is not an explore run.
    """
    run_dir = Path(run_dir)
    blob = read_curves(run_dir)
    config, rows = blob["config"], blob["rows"]
    target = Path(path) if path is not None else run_dir / "explore.rrd"
    run_id = f"explore-{config['env']}-{config['strategy']}-s{config['seed']}"
    stream = rr.RecordingStream("mpcu-lab", recording_id=run_id)
    stream.set_sinks(rr.FileSink(target))
    lines = [f"| {k} | {v} |" for k, v in config.items()]
    stream.log("config", rr.TextDocument("| setting | value |\n|---|---|\n" + "\n".join(lines),
                                          media_type=rr.MediaType.MARKDOWN), static=True)
    numeric = sorted({k for row in rows for k, v in row.items() if isinstance(v, int | float) and v is not None})
    for key in numeric:
        name = _PART.sub("_", key)
        stream.log(f"curves/{name}", rr.SeriesLines(names=key), static=True)
        xs = [int(r["scenarios"]) for r in rows if isinstance(r.get(key), int | float)]
        ys = [float(r[key]) for r in rows if isinstance(r.get(key), int | float)]
        stream.send_columns(f"curves/{name}", indexes=[rr.TimeColumn(SCENARIOS_TIMELINE, sequence=xs)],
                            columns=rr.Scalars.columns(scalars=ys))
    data_path = run_dir / "data.npz"
    if data_path.is_file():
        env = make_env(str(config["env"]))
        shapes = scene_shapes(env)
        with np.load(data_path) as data:
            states, origin = data["states"], data["origin"]
            for r in range(len(rows)):
                for k, i in enumerate(np.flatnonzero(origin == r)[:SHOWN_PER_ROUND]):
                    send_trajectory(stream, f"round/{r}/{k}", np.asarray(states[i], dtype=np.float64), shapes=shapes,
                                    control_dt=env.control_dt)
    stream.flush()
    stream.disconnect()  # drops the file sink: it writes its footer and closes the file
    return target

"""A real train job's recording, read back with rerun's chunk reader: losses by optimiser step on each model's own
axis, MPCu's choices on held-out layouts in the palette's colours, the held-out calibration, the legend and the
timeline the viewer opens on (the recording's own format and the live viewer: tests/test_recording.py)."""

from __future__ import annotations

import dataclasses
import json
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import rerun.chunk as rrc
from fastapi.testclient import TestClient

from app import palette
from app.main import create_app
from app.recording import (
    ARROW_METRES,
    TRAIN_LEGEND,
    TrainRecorder,
    verify_rrd,
)
from app.recording.trajectories import legend_markdown, scene_shapes
from app.settings import Settings
from mpcu.envs import make_env
from mpcu.evaluate import held_out_cases, world_force
from mpcu.state import POS

JOB: dict[str, Any] = {"env": "tower2d", "n": 120, "steps": 40, "curiosity_steps": 20, "eval_every": 20,
                       "hidden": 32, "batch_size": 64}
"""A tiny train job: fewer optimiser steps than scenarios, so an axis offset by the scenario count shows."""


def rgba(rgb: tuple[int, int, int], alpha: int = 255) -> int:
    """A colour as rerun stores it (``0xRRGGBBAA``)."""
    return (rgb[0] << 24) | (rgb[1] << 16) | (rgb[2] << 8) | alpha


def read_rrd(path: Path) -> dict[str, list[dict[str, Any]]]:
    """Every row of the file's recording, by entity path: ``{"/loss/dynamics": [{"step": 1, "Scalars:scalars":
    [0.5]}, ...]}`` (static rows have no timeline column)."""
    rows: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for chunk in rrc.RrdReader(path).stream():
        table = chunk.to_record_batch().to_pydict()
        table.pop("rerun.controls.RowId", None)
        for i in range(chunk.num_rows):
            rows[chunk.entity_path].append({k: v[i] for k, v in table.items()})
    return rows


def blueprint_rows(path: Path) -> list[tuple[str, dict[str, Any]]]:
    """``(entity, row)`` of the last blueprint the file sends (the one the viewer opens with: each one sent is
    made active; row ids grow with the time they were made)."""
    reader = rrc.RrdReader(path)
    stores = []
    for store in reader.blueprints():
        rows, newest = [], b""
        for chunk in reader.stream(store=store):
            batch = chunk.to_record_batch()
            newest = max(newest, *batch.column("rerun.controls.RowId").to_pylist())
            names = [n for n in batch.schema.names
                     if "RowId" not in n and "timestamp" not in str(batch.schema.field(n).type)]
            rows += [(chunk.entity_path, {n: batch.column(n)[i].as_py() for n in names})
                     for i in range(chunk.num_rows)]
        stores.append((newest, rows))
    return max(stores, key=lambda s: s[0])[1]


def scalar_steps(rows: dict[str, list[dict[str, Any]]], entity: str) -> list[int]:
    return [r["step"] for r in rows[entity] if "step" in r and r.get("Scalars:scalars")]


@dataclasses.dataclass(frozen=True, kw_only=True)
class TrainJob:
    job: dict[str, Any]
    folder: Path
    rows: dict[str, list[dict[str, Any]]]


@pytest.fixture(scope="module")
def train_job(tmp_path_factory: pytest.TempPathFactory) -> TrainJob:
    """A tiny train job run by the lab (its real worker process), and its ``recording.rrd`` read back."""
    data_dir = tmp_path_factory.mktemp("lab")
    settings = Settings(data_dir=data_dir, rerun_enabled=False, scene_enabled=False)
    with TestClient(create_app(settings)) as client:
        job = client.post("/api/jobs", json={"kind": "train", "config": JOB}).json()
        deadline = time.monotonic() + 180
        while job["status"] not in ("succeeded", "failed") and time.monotonic() < deadline:
            time.sleep(0.2)
            job = client.get(f"/api/jobs/{job['id']}").json()
    assert job["status"] == "succeeded", job
    folder = data_dir / "jobs" / job["id"]
    verify_rrd(folder / "recording.rrd")
    return TrainJob(job=job, folder=folder, rows=read_rrd(folder / "recording.rrd"))


def test_losses_are_plotted_every_few_optimiser_steps_on_each_models_own_axis(train_job: TrainJob) -> None:
    rows = train_job.rows
    dynamics = scalar_steps(rows, "/loss/dynamics")
    assert len(set(dynamics)) > 10, dynamics  # every few steps, not only at the two evaluations
    assert min(dynamics) == 1 and max(dynamics) == JOB["steps"]  # the optimiser's steps, not offset by `n`
    curiosity = scalar_steps(rows, "/loss/curiosity")
    assert len(set(curiosity)) > 10 and min(curiosity) == 1 and max(curiosity) == JOB["curiosity_steps"]
    # Held-out losses at the evaluations, on the same axis.
    assert scalar_steps(rows, "/loss/heldout_dynamics") == [20, 40]
    assert scalar_steps(rows, "/loss/heldout_curiosity") == [20]
    assert len(set(scalar_steps(rows, "/lr/dynamics"))) > 10 and scalar_steps(rows, "/lr/curiosity")
    assert "/lr" not in rows  # one schedule per model
    # A figure measured only at evaluations is drawn with markers too (one evaluation is one point).
    for entity, markers in (("/loss/heldout_curiosity", True), ("/pose_error/dynamics", True),
                            ("/loss/dynamics", False)):
        styles = [r for r in rows[entity] if "step" not in r]
        assert any("SeriesPoints:marker_sizes" in r for r in styles) == markers, (entity, styles)


def test_the_recording_shows_mpcus_choices_on_held_out_layouts_in_palette_colours(train_job: TrainJob) -> None:
    rows = train_job.rows
    env = make_env("tower2d")
    cases = held_out_cases(env, 50, seed=1)  # the job's evaluation cases
    qpos, qvel = env.initial_qpos_qvel(cases.layout)
    first = env.object_states(qpos, qvel)  # [50, N, 13]
    scale = ARROW_METRES / env.action_space.limit[0]
    starts = world_force(env, cases.action)
    assert starts is not None  # a tower's action is a force
    end = max(JOB["steps"], JOB["curiosity_steps"])
    for k in range(3):
        root = f"/choices/{k}"
        for part in ("post", "ghost", "pre"):
            poses = [r for r in rows[f"{root}/{part}/ball"] if "Transform3D:translation" in r]
            assert len(poses) == env.action_space.steps + 1, part
            # Posed on `step` (at the end of training, where the blueprint opens) as well as on `time`.
            assert {r["step"] for r in poses} == {end}
            assert poses[0]["time"].total_seconds() == 0 and poses[-1]["time"].total_seconds() > 0
        mujoco_start = next(r for r in rows[f"{root}/post/ball"] if "Transform3D:translation" in r)
        np.testing.assert_allclose(mujoco_start["Transform3D:translation"][0], first[k, 0, POS], atol=1e-6)
        # The start arrow is the held-out case's random action; MPCu's arrow is where the ascent went.
        (start,) = rows[f"{root}/force/start"]
        (chosen,) = rows[f"{root}/force/chosen"]
        np.testing.assert_allclose(start["Arrows3D:vectors"][0], starts[k] * scale, atol=1e-5)
        assert not np.allclose(chosen["Arrows3D:vectors"][0], start["Arrows3D:vectors"][0], atol=1e-3)
        assert start["Arrows3D:colors"] == [rgba(palette.USER_RGB)]
        assert chosen["Arrows3D:colors"] == [rgba(palette.CHOSEN_RGB)]
        (readout,) = rows[f"{root}/readout"]
        assert "MPCu's choice" in readout["TextDocument:text"][0]
    # One palette: the ghost and pre-MPCu copies in their role's colour, the post paths in post-MPCu's, the
    # bodies of MuJoCo's post in the colours both viewers give them.
    box = "box0/box0"
    assert rows[f"/choices/0/ghost/{box}"][0]["Boxes3D:colors"] == [rgba(palette.GHOST_RGB, 140)]
    assert rows[f"/choices/0/pre/{box}"][0]["Boxes3D:colors"] == [rgba(palette.PRE_RGB, 90)]
    assert rows["/choices/0/post/box0_path"][0]["LineStrips3D:colors"] == [rgba(palette.POST_PATH_RGB)]
    own = palette.geom_rgba(env.model)[env.model.geom("box0").id]
    assert rows[f"/choices/0/post/{box}"][0]["Boxes3D:colors"] == [rgba((int(own[0]), int(own[1]), int(own[2])))]
    assert "/scenarios/0/ball" not in rows  # no random training pushes any more


def test_the_recording_holds_the_held_out_calibration(train_job: TrainJob) -> None:
    saved = json.loads((train_job.folder / "calibration.json").read_text())
    (points,) = train_job.rows["/calibration/points"]
    xyz = np.asarray(points["Points3D:positions"])
    assert len(xyz) == len(saved["predicted"]) > 0
    np.testing.assert_allclose(xyz[:, 0], saved["predicted"], atol=1e-4)
    np.testing.assert_allclose(xyz[:, 2], saved["actual"], atol=1e-4)
    colours = [rgba(palette.POST_PATH_RGB if hit else palette.PRE_RGB) for hit in saved["hit"]]
    assert points["Points3D:colors"] == colours
    (summary,) = train_job.rows["/calibration/summary"]
    text = summary["TextDocument:text"][0]
    result = train_job.job["result"]
    for key in ("heldout_curiosity_spearman", "heldout_curiosity_bias"):
        value = result[key]
        assert f"| {key} | {'—' if value is None else f'{value:.3f}'} |" in text, text


def test_the_recording_has_the_legend_and_opens_on_the_step_timeline(train_job: TrainJob) -> None:
    (legend,) = train_job.rows["/legend"]
    text = legend["TextDocument:text"][0]
    assert text == legend_markdown(TRAIN_LEGEND)
    for entry in TRAIN_LEGEND:
        assert entry.label in text and palette.hex_colour(entry.rgb) in text
    blueprint = blueprint_rows(train_job.folder / "recording.rrd")
    panel = {k: v for entity, row in blueprint if entity == "/time_panel" for k, v in row.items()}
    assert panel["TimePanelBlueprint:timeline"] == ["step"] and panel["TimePanelBlueprint:play_state"] == [3]
    views = {(row["ViewBlueprint:class_identifier"][0], row["ViewBlueprint:space_origin"][0])
             for _, row in blueprint if "ViewBlueprint:class_identifier" in row}
    for view in (("TextDocument", "legend"), ("3D", "choices/0"), ("3D", "choices/2"), ("3D", "calibration"),
                 ("TextDocument", "calibration/summary"), ("TimeSeries", "/")):
        assert view in views, views


def test_the_legend_lists_the_palette_and_the_scene_session_carries_it(tmp_path: Path) -> None:
    from app.scene.record import PlanRecord, SceneRecorder
    from mpcu.plan.probe import Probe, ProbeConfig
    from mpcu.storage import default_run_dir, load_run

    text = legend_markdown()
    for entry in palette.LEGEND:
        assert f"| **{entry.label}** | `{palette.hex_colour(entry.rgb)}` | {entry.meaning} |" in text
    env = make_env("tower2d")
    layout = env.sample_layouts(1, generator=np.random.default_rng(3))
    with Probe(env, load_run(default_run_dir("tower2d")), layout) as probe:
        start = np.array([[10.0, 5.0]])
        plan = probe.plan(start, ProbeConfig(restarts=2, iterations=3))
        pre, post = probe.trials(np.stack([start, plan.action.detach().double().numpy()]))
        origin = probe.actuated_position
    axes = np.asarray(env.view.action_axes)
    record = PlanRecord(env=env.name, model="shipped", planner="gradient", origin=origin, arrow_scale=0.01,
                        dragged=start[0] @ axes, iterates=np.asarray(plan.iterates)[:, 0] @ axes,
                        iterate_scores=np.asarray(plan.iterate_scores), chosen=post.action[0] @ axes, pre=pre,
                        post=post, space=env.action_space, shapes=scene_shapes(env), control_dt=env.control_dt)
    recorder = SceneRecorder("legend-test", live_url=None)
    recorder.log(record)
    path = tmp_path / "session.rrd"
    path.write_bytes(recorder.export())
    recorder.close()
    (summary,) = read_rrd(path)["/plans/0/summary"]
    assert summary["TextDocument:text"][0].endswith(text)


def test_bad_calibration_inputs_are_rejected(tmp_path: Path) -> None:
    with TrainRecorder(tmp_path / "c.rrd", recording_id="c") as recorder:
        with pytest.raises(ValueError, match="one length"):
            recorder.log_calibration(np.zeros(3), np.zeros(4))
        recorder.log_calibration(np.array([0.0, np.nan, 1.0]), np.array([0.5, 1.0, np.inf]))
    (points,) = read_rrd(tmp_path / "c.rrd")["/calibration/points"]
    assert points["Points3D:positions"] == [[0.0, 0.0, 0.5]]  # non-finite pairs are left out

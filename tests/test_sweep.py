"""``mpcu sweep``: grids of tiny explore, train and evaluate runs, locally and as Ray tasks on the two-node loopback
cluster, and the progress of the runs under way (what it refuses: test_sweep_refusals.py)."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from mpcu.cli import main
from mpcu.cluster.executors import LocalExecutor, RayExecutor
from mpcu.cluster.ray import connect
from mpcu.cluster.sweep import (
    MANIFEST,
    RunRecord,
    RunSpec,
    SweepResult,
    grid,
    run_grid,
    sweep,
)
from mpcu.cluster.tasks import progress_file, read_progress
from mpcu.envs import make_env
from mpcu.explore.config import ExploreConfig
from mpcu.explore.store import EXPLORE_FORMAT, load_state, read_curves
from mpcu.progress import Progress
from mpcu.storage import config_differences, config_json, write_json
from tests.support import REPO_ROOT

TINY: dict[str, Any] = {"rounds": 1, "per_round": 20, "initial": 40, "steps": 20, "curiosity_steps": 10, "test_n": 20,
                        "budget": 48}
"""What the CLI can set too (``--rounds`` ...), so the CLI's runs are these runs."""
FLAGS = ["--rounds", "1", "--per-round", "20", "--initial", "40", "--steps", "20", "--curiosity-steps", "10",
         "--test-n", "20", "--budget", "48"]
STRATEGIES = ("random", "mpcu")
TIMES = ("choose_s", "simulate_s", "train_s", "metrics_s", "elapsed_s")


def _science(path: Path) -> list[dict[str, Any]]:
    """A run's rows without their wall times (the only figures that may differ between identical runs)."""
    return [{k: v for k, v in r.items() if k not in TIMES} for r in read_curves(path)["rows"]]


def _manifest(root: Path) -> dict[str, Any]:
    blob: dict[str, Any] = json.loads((root / MANIFEST).read_text())
    return blob


def _foreign_run(spec: RunSpec) -> None:
    """Leave in ``spec``'s directory the start of a run of another config: explore refuses to resume it."""
    other = dataclasses.replace(spec.config, steps=spec.config.steps + 1)
    write_json(spec.out / "curves.json", {"format": EXPLORE_FORMAT, "config": dataclasses.asdict(other), "rows": []})


@pytest.fixture(scope="module")
def local(tmp_path_factory: pytest.TempPathFactory) -> SweepResult:
    """2 strategies x 2 seeds of tower2d, in this process."""
    root = tmp_path_factory.mktemp("local")
    return sweep(root, grid(root, ["tower2d"], STRATEGIES, 2, **TINY), LocalExecutor(1))


def test_a_local_sweep_writes_every_run_a_manifest_and_the_table_and_resumes(local: SweepResult) -> None:
    root = local.manifest.parent
    assert [r.status for r in local.records] == ["succeeded"] * 4
    assert sorted(p.name for p in (root / "tower2d").iterdir()) == ["mpcu-s0", "mpcu-s1", "random-s0", "random-s1"]
    manifest = _manifest(root)
    assert manifest["succeeded"] == 4 and manifest["failed"] == manifest["pending"] == 0
    for entry in manifest["runs"]:
        assert entry["attempts"] == 1 and entry["error"] is None and entry["wall_s"] > 0 and not entry["reused"]
        assert entry["config"] == dataclasses.asdict(ExploreConfig(env="tower2d", strategy=entry["strategy"],
                                                                   seed=entry["seed"], **TINY))
    assert "## explore on tower2d: random (2 seeds), mpcu (2 seeds)" in "\n".join(local.tables)
    assert set(local.figures["tower2d"]) == set(STRATEGIES)
    # Run again: every run is finished, none runs; the manifest keeps where and how long each ran.
    again = sweep(root, grid(root, ["tower2d"], STRATEGIES, 2, **TINY), LocalExecutor(1))
    assert all(r.reused and not r.attempts for r in again.records)
    assert [(e["node"], e["wall_s"], e["attempts"]) for e in _manifest(root)["runs"]] == \
        [(e["node"], e["wall_s"], e["attempts"]) for e in manifest["runs"]]
    assert again.tables == local.tables


def test_a_ray_sweep_spreads_over_both_nodes_and_gives_the_local_curves(ray_cluster: Any, local: SweepResult,
                                                                        tmp_path: Path) -> None:
    ray = connect(ray_cluster.address)
    node_ids = {name: n["NodeID"] for n in ray.nodes() if n["Alive"] for name in ("head", "worker")
                if name in n["Resources"]}
    reports: list[Progress] = []
    result = sweep(tmp_path, grid(tmp_path, ["tower2d"], STRATEGIES, 2, **TINY), RayExecutor(ray_cluster.address),
                   on_progress=reports.append, poll_s=0.2)
    manifest = _manifest(tmp_path)
    assert [e["status"] for e in manifest["runs"]] == ["succeeded"] * 4
    assert {e["node"] for e in manifest["runs"]} == {node_ids["head"], node_ids["worker"]}
    assert manifest["executor"]["backend"] == "ray" and manifest["executor"]["nodes_alive"] == 2
    assert [(p.step, p.total) for p in reports if not p.note] == [(1, 4), (2, 4), (3, 4), (4, 4)]
    keys = {r.spec.task.key for r in result.records}
    noted = [part.split()[0] for p in reports if p.note for part in p.note.split("; ") if not part.startswith("+")]
    assert noted and set(noted) <= keys, noted  # the runs under way, read from the nodes' progress.json
    local_root = local.manifest.parent
    for record in result.records:
        key = record.spec.key
        assert _science(tmp_path / key) == _science(local_root / key), key
    assert "## explore on tower2d: random (2 seeds), mpcu (2 seeds)" in "\n".join(result.tables)


def test_a_failing_run_is_retried_then_reported_and_the_others_succeed(ray_cluster: Any, tmp_path: Path) -> None:
    specs = grid(tmp_path, ["tower2d"], STRATEGIES, 1, **TINY)
    _foreign_run(specs[1])  # mpcu-s0
    result = sweep(tmp_path, specs, RayExecutor(ray_cluster.address))
    good, bad = result.records
    assert good.status == "succeeded" and len(good.attempts) == 1
    assert bad.status == "failed" and len(bad.attempts) == 3  # the default: 2 retries
    assert bad.error is not None and bad.error.startswith("ValueError: ") and "another config" in bad.error
    entry = _manifest(tmp_path)["runs"][1]
    assert (entry["status"], entry["attempts"], entry["error"]) == ("failed", 3, bad.error)
    assert all(a["kind"] == "exception" and a["node"] for a in entry["history"])
    assert "## explore on tower2d: random (1 seeds)" in "\n".join(result.tables)
    # Locally, the same: exceptions retried unless told not to.
    for retry, attempts in ((True, 3), (False, 1)):
        calls: list[tuple[Any, list[str]]] = []

        def heard(r: RunRecord | None, rs: list[RunRecord], calls: list[tuple[Any, list[str]]] = calls) -> None:
            calls.append((r, [x.status for x in rs]))

        (record,) = run_grid([specs[1]], LocalExecutor(1), retry_exceptions=retry, on_change=heard)
        assert (record.status, len(record.attempts)) == ("failed", attempts)
        # The manifest's writer hears of the grid before anything runs (a driver that dies leaves it on record).
        assert calls == [(None, ["pending"]), (record, ["failed"])]


def test_the_cli_sweeps_on_ray_and_prints_the_table(ray_cluster: Any, local: SweepResult, tmp_path: Path) -> None:
    root = tmp_path / "root"
    shutil.copytree(local.manifest.parent, root)  # seeds 0 and 1 finished: the CLI runs seed 2 as Ray tasks
    cmd = [sys.executable, "-m", "mpcu", "sweep", "--env", "tower2d", "--strategies", "random,mpcu", "--seeds", "3",
           "--out", str(root), *FLAGS, "--ray", ray_cluster.address, "--ray-resources", '{"worker": 1}']
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO_ROOT, env=ray_cluster.env, timeout=300,
                          check=False)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "## explore on tower2d: random (3 seeds), mpcu (3 seeds)" in proc.stdout
    assert "sweep of 6 explore runs (ray): 6 succeeded (4 already finished), 0 failed" in proc.stdout
    runs = _manifest(root)["runs"]
    assert [(e["seed"], e["reused"]) for e in runs] == [(0, True)] * 2 + [(1, True)] * 2 + [(2, False)] * 2
    nodes = connect(ray_cluster.address).nodes()
    worker = next(n["NodeID"] for n in nodes if n["Alive"] and "worker" in n["Resources"])
    assert [e["node"] for e in runs[4:]] == [worker] * 2  # pinned by --ray-resources


# ---------------------------------------------------------------- train and evaluate grids

TRAIN: dict[str, Any] = {"n": 120, "steps": 20, "curiosity_steps": 10, "batch_size": 32, "hidden": 32, "test_n": 12}
SCORED: dict[str, Any] = {**TRAIN, "score_envs": ["tower2d-boxes4"]}
"""TRAIN, each model also scored on a taller tower."""
TRAIN_FLAGS = ["--n", "120", "--steps", "20", "--curiosity-steps", "10", "--batch-size", "32", "--hidden", "32",
               "--test-n", "12"]


def _scores(path: Path) -> dict[str, Any]:
    """A train run's scores without its wall time."""
    blob: dict[str, Any] = json.loads((path / "scores.json").read_text())
    blob["train"].pop("train_seconds")
    return blob


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> SweepResult:
    """mlp and transformer x 1 seed of tower2d, trained in this process."""
    root = tmp_path_factory.mktemp("train")
    return sweep(root, grid(root, ["tower2d"], ["mlp", "transformer"], 1, kind="train", **SCORED), LocalExecutor(1))


def test_a_train_sweep_writes_run_directories_scored_on_the_test_sets(trained: SweepResult) -> None:
    from mpcu.envs import make_env
    from mpcu.learn.errors import model_errors
    from mpcu.learn.models import adapt_to_scene
    from mpcu.learn.testsets import fixed_cases
    from mpcu.storage import load_run

    root = trained.manifest.parent
    assert [r.status for r in trained.records] == ["succeeded"] * 2
    manifest = _manifest(root)
    assert manifest["kind"] == "train"
    assert [(e["kind"], e["model"], e["seed"], e["dir"]) for e in manifest["runs"]] == \
        [("train", "mlp", 0, "tower2d/mlp-s0"), ("train", "transformer", 0, "tower2d/transformer-s0")]
    env = make_env("tower2d")
    for name in ("mlp", "transformer"):
        run = root / "tower2d" / f"{name}-s0"
        models = load_run(run)  # a run directory `mpcu evaluate --run` takes
        assert models.config.kind == name and models.meta["dataset"]["n"] == 120
        scores = json.loads((run / "scores.json").read_text())
        assert scores["aimed"] == model_errors(models, env, fixed_cases(env, "aimed", 12)).summary()
        assert scores["train"]["heldout_dynamics_pose_error"] > 0
    # The taller tower: the transformer scored there, the MLP's refusal recorded (it takes 4 objects only).
    taller = make_env("tower2d-boxes4")
    transformer = load_run(root / "tower2d" / "transformer-s0")
    scenes = _scores(root / "tower2d" / "transformer-s0")["scenes"]
    assert scenes["tower2d-boxes4"]["uniform"] == model_errors(transformer, taller,
                                                               fixed_cases(taller, "uniform", 12)).summary()
    with pytest.raises(ValueError) as refusal:
        adapt_to_scene(load_run(root / "tower2d" / "mlp-s0"), taller)
    assert _scores(root / "tower2d" / "mlp-s0")["scenes"] == {"tower2d-boxes4": {"refused": str(refusal.value)}}
    table = "\n".join(trained.tables)
    assert "## train on tower2d: mlp (1 seeds), transformer (1 seeds)" in table and "aimed rollout pos" in table
    assert "### scored on tower2d-boxes4" in table and "aimed rollout pos x own" in table
    scored = table[table.index("### scored on tower2d-boxes4"):].splitlines()
    row = next(line.split() for line in scored if line.split()[:1] == ["transformer"])
    growth = scenes["tower2d-boxes4"]["aimed"]["rollout_position"] / _scores(root / "tower2d" / "transformer-s0")[
        "aimed"]["rollout_position"]
    assert f"{growth:.2f}" in row
    assert any(" ".join(line.split()) == f"mlp 1 {'- ' * 8}refused: {refusal.value}" for line in scored)
    # Again: nothing runs; another kind of sweep in the same root is refused before anything runs.
    again = sweep(root, grid(root, ["tower2d"], ["mlp", "transformer"], 1, kind="train", **SCORED), LocalExecutor(1))
    assert all(r.reused for r in again.records) and again.tables == trained.tables
    with pytest.raises(ValueError, match="holds a train sweep: give the explore sweep another --out"):
        sweep(root, grid(root, ["tower2d"], ["random"], 1, **TINY), LocalExecutor(1))
    # A run directory holding another config's run fails that run; the directory is left as it was.
    other = grid(root / "other", ["tower2d"], ["mlp"], 1, kind="train", **{**TRAIN, "steps": 21})
    shutil.copytree(root / "tower2d", root / "other" / "tower2d")
    (record,) = run_grid(other, LocalExecutor(1), retry_exceptions=False)
    assert record.status == "failed" and "holds a train run of another config" in (record.error or "")
    assert _scores(root / "other" / "tower2d" / "mlp-s0") == _scores(root / "tower2d" / "mlp-s0")


def test_an_evaluate_sweep_gives_what_evaluate_gives(trained: SweepResult, tmp_path: Path) -> None:
    from mpcu.evaluate import EvalConfig, evaluate
    from mpcu.storage import load_run

    run = trained.manifest.parent / "tower2d" / "transformer-s0"
    code = main(["sweep", "evaluate", "--env", "tower2d", "--planners", "gradient,random", "--seeds", "2",
                 "--episodes", "8", "--budget", "64", "--run", str(run), "--out", str(tmp_path), "--workers", "1"])
    assert code == 0
    assert _manifest(tmp_path)["succeeded"] == 4
    summary = json.loads((tmp_path / "tower2d" / "gradient-s1" / "summary.json").read_text())
    direct = evaluate(EvalConfig(env="tower2d", planner="gradient", episodes=8, budget=64, seed=1),
                      load_run(run)).summary
    times = {"decision_ms_median"}
    assert {k: v for k, v in summary.items() if k not in times | {"run"}} == \
        {k: v for k, v in direct.items() if k not in times}
    assert summary["run"] == str(run)


def test_a_train_sweep_on_ray_gives_the_local_scores(ray_cluster: Any, trained: SweepResult, tmp_path: Path) -> None:
    specs = grid(tmp_path, ["tower2d"], ["mlp", "transformer"], 1, kind="train", **SCORED)
    result = sweep(tmp_path, specs, RayExecutor(ray_cluster.address))
    assert [r.status for r in result.records] == ["succeeded"] * 2
    for record in result.records:
        assert _scores(record.spec.out) == _scores(trained.manifest.parent / record.spec.key), record.spec.key


def test_a_lost_worker_is_retried_on_ray(ray_cluster: Any, tmp_path: Path) -> None:
    """A system failure (the task's worker process dies) is retried by the driver and recorded as such."""
    from mpcu.cluster.tasks import EvaluateTask
    from mpcu.evaluate import EvalJobConfig

    sentinel = tmp_path / "crashed-once"

    @dataclasses.dataclass(frozen=True, kw_only=True)
    class CrashOnce(EvaluateTask):  # defined here: Ray ships it by value to the worker
        def run(self, out: Path) -> None:
            if not sentinel.exists():
                sentinel.write_text("x")
                os._exit(1)  # the worker process dies mid-task, as on a lost node
            super().run(out)

    task = CrashOnce(config=EvalJobConfig(env="tower2d", planner="random", episodes=4, seed=0))
    (record,) = run_grid([RunSpec(task=task, out=tmp_path / task.key)], RayExecutor(ray_cluster.address),
                         retry_exceptions=False)  # exceptions are not retried; a lost worker still is
    assert record.status == "succeeded", record.attempts
    assert [a.kind for a in record.attempts] == ["system", None]
    assert record.attempts[0].node is None and record.attempts[0].error


def _torch_threads() -> int:
    import torch

    return torch.get_num_threads()


def test_local_workers_run_torch_on_one_thread_each(monkeypatch: pytest.MonkeyPatch) -> None:
    """Forked from a process that had imported torch with its default threads, each worker still runs one."""
    import torch

    from mpcu.cluster.executors import worker_pool

    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        with worker_pool(2) as pool:
            assert [pool.submit(_torch_threads).result() for _ in range(4)] == [1, 1, 1, 1]
    finally:
        torch.set_num_threads(before)


def test_runs_written_before_a_config_field_existed_are_still_theirs(local: SweepResult, tmp_path: Path) -> None:
    """A field a config class gains later reads as its default in runs written before it (each new field's default
    keeps the old behaviour), so those runs count as finished and resume; a stored value that differs does not."""
    spec = grid(local.manifest.parent, ["tower2d"], ["random"], 1, **TINY)[0]
    old = tmp_path / "old"
    shutil.copytree(spec.out, old)
    curves = read_curves(old)
    assert curves["config"]["mix"] == ExploreConfig.mix  # a field with a default, at its default in this run
    del curves["config"]["mix"]
    write_json(old / "curves.json", curves)
    assert spec.task.finished(old)
    assert load_state(old, spec.config, make_env("tower2d")).rows == curves["rows"]
    assert config_differences(curves["config"], spec.config) == []
    # Another value of it, an unknown field, a field missing that this run does not have at its default: not this
    # run's.
    assert curves["config"]["rounds"] != ExploreConfig.rounds
    for changed in ({**curves["config"], "mix": 0.25}, {**curves["config"], "colour": "red"},
                    {k: v for k, v in curves["config"].items() if k != "rounds"}):
        write_json(old / "curves.json", {**curves, "config": changed})
        assert not spec.task.finished(old)
        with pytest.raises(ValueError, match=r"another config \((mix|colour|rounds) differ\)"):
            load_state(old, spec.config, make_env("tower2d"))
    assert config_differences(None, spec.config) == sorted(config_json(spec.config))
    # A train run's task.json alike (checked before anything is trained).
    train = grid(tmp_path, ["tower2d"], ["transformer"], 1, kind="train", n=40, steps=5, curiosity_steps=5)[0]
    task = json.loads(json.dumps({"kind": "train", "config": train.task.config_json()}))
    del task["config"]["inputs"]
    assert train.task._is_mine(task)
    assert not train.task._is_mine({**task, "config": {**task["config"], "inputs": "asinh"}})
    assert not train.task._is_mine({**task, "kind": "evaluate"})


def test_for_gives_one_names_runs_their_own_options(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``--for NAME:OPTION=VALUE,...``: the MLP and the transformer of one train sweep, each at its own width."""
    from mpcu.storage import load_run

    root = tmp_path / "root"
    code = main(["sweep", "train", "--env", "tower2d", "--models", "mlp,transformer", "--seeds", "1", "--workers", "1",
                 *TRAIN_FLAGS, "--for", "mlp:hidden=48,layers=2", "--for", "transformer:layers=1,attention=sigmoid",
                 "--out", str(root)])
    assert code == 0, capsys.readouterr().err
    configs = {e["model"]: e["config"] for e in _manifest(root)["runs"]}
    assert (configs["mlp"]["hidden"], configs["mlp"]["layers"]) == (48, 2)
    assert (configs["transformer"]["hidden"], configs["transformer"]["layers"]) == (32, 1)  # --hidden 32 for both
    assert (configs["mlp"]["attention"], configs["transformer"]["attention"]) == ("softmax", "sigmoid")
    mlp, transformer = (load_run(root / "tower2d" / f"{m}-s0").config for m in ("mlp", "transformer"))
    assert (mlp.hidden, mlp.layers, transformer.hidden, transformer.layers) == (48, 2, 32, 1)
    assert "## train on tower2d: mlp (1 seeds), transformer (1 seeds)" in capsys.readouterr().out


# ---------------------------------------------------------------- progress within a run


def test_a_run_writes_its_progress_at_most_once_a_second_but_every_phase_end(tmp_path: Path) -> None:
    report = progress_file(tmp_path, every_s=3600.0)
    since = time.time()
    report(Progress(step=0, total=10, phase="dynamics", unit="steps", metrics={"loss": np.float32(0.5)}))  # type: ignore[dict-item]
    report(Progress(step=5, total=10, phase="dynamics", unit="steps", metrics={}))  # within the second: skipped
    seen = read_progress(tmp_path, since=since)
    assert seen is not None and (seen.phase, seen.step, seen.total, seen.unit) == ("dynamics", 0, 10, "steps")
    assert json.loads((tmp_path / "progress.json").read_text())["metrics"] == {"loss": 0.5}  # a numpy scalar too
    report(Progress(step=10, total=10, phase="dynamics", unit="steps", metrics={}))  # the phase's end: written
    assert (seen := read_progress(tmp_path, since=since)) is not None and seen.step == 10
    report(Progress(step=0, total=4, phase="curiosity", unit="steps", metrics={}))  # a new phase: written
    assert (seen := read_progress(tmp_path, since=since)) is not None and seen.phase == "curiosity"
    assert read_progress(tmp_path, since=time.time() + 60) is None  # written before the sweep began: stale
    assert read_progress(tmp_path / "none", since=0) is None


def test_a_sweep_notes_how_far_its_runs_under_way_are(tmp_path: Path) -> None:
    specs = grid(tmp_path, ["tower2d"], ["mlp"], 1, kind="train", **{**TRAIN, "steps": 400})
    reports: list[Progress] = []
    records = run_grid(specs, LocalExecutor(1), on_progress=reports.append, poll_s=0.05)
    assert [r.status for r in records] == ["succeeded"]
    notes = [p.note for p in reports if p.note]
    dynamics = [n for n in notes if n.startswith("tower2d/mlp-s0 dynamics ")]
    assert dynamics, notes  # the poller saw the run training, in this process as on a pool or Ray
    step, total = dynamics[-1].split()[2].split("/")
    assert total == "400" and 0 <= int(step) <= 400 and dynamics[-1].endswith(" steps")
    assert all(p.step == 0 and p.total == 1 for p in reports if p.note)  # notes come before the run ends
    assert (reports[-1].step, reports[-1].total, reports[-1].note) == (1, 1, "")
    final = read_progress(specs[0].out)
    assert final is not None and (final.phase, final.step, final.total) == ("scoring", 1, 1)

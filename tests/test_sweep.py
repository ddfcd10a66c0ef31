"""``mpcu sweep``: a grid of tiny explore runs, locally and as Ray tasks on the two-node loopback cluster."""

from __future__ import annotations

import dataclasses
import json
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from mpcu.cli import main
from mpcu.cluster.ray import INSTALL_HINT, connect
from mpcu.cluster.sweep import MANIFEST, LocalExecutor, RayExecutor, RunSpec, SweepResult, grid, run_grid, sweep
from mpcu.explore.config import ExploreConfig
from mpcu.explore.store import EXPLORE_FORMAT, read_curves
from mpcu.progress import Progress
from mpcu.storage import write_json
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
                   on_progress=reports.append)
    manifest = _manifest(tmp_path)
    assert [e["status"] for e in manifest["runs"]] == ["succeeded"] * 4
    assert {e["node"] for e in manifest["runs"]} == {node_ids["head"], node_ids["worker"]}
    assert manifest["executor"]["backend"] == "ray" and manifest["executor"]["nodes_alive"] == 2
    assert [(p.step, p.total) for p in reports] == [(1, 4), (2, 4), (3, 4), (4, 4)]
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
        (record,) = run_grid([specs[1]], LocalExecutor(1), retry_exceptions=retry)
        assert (record.status, len(record.attempts)) == ("failed", attempts)


def test_the_cli_sweeps_on_ray_and_prints_the_table(ray_cluster: Any, local: SweepResult, tmp_path: Path) -> None:
    root = tmp_path / "root"
    shutil.copytree(local.manifest.parent, root)  # seeds 0 and 1 finished: the CLI runs seed 2 as Ray tasks
    cmd = [sys.executable, "-m", "mpcu", "sweep", "--env", "tower2d", "--strategies", "random,mpcu", "--seeds", "3",
           "--out", str(root), *FLAGS, "--ray", ray_cluster.address]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO_ROOT, env=ray_cluster.env, timeout=300,
                          check=False)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "## explore on tower2d: random (3 seeds), mpcu (3 seeds)" in proc.stdout
    assert "sweep of 6 runs (ray): 6 succeeded (4 already finished), 0 failed" in proc.stdout
    runs = _manifest(root)["runs"]
    assert [(e["seed"], e["reused"]) for e in runs] == [(0, True)] * 2 + [(1, True)] * 2 + [(2, False)] * 2


@pytest.mark.parametrize(("args", "flag"), [
    (["--strategies", "random,nope"], "--strategies"),
    (["--env", "nope"], "--env"),
    (["--seeds", "0"], "--seeds"),
    (["--retries", "-1"], "--retries"),
])
def test_bad_input_is_one_line_naming_the_flag_and_writes_nothing(args: list[str], flag: str, tmp_path: Path,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    base = {"--env": "tower2d", "--strategies": "random", "--seeds": "1", "--retries": "2"}
    argv = ["sweep", "--out", str(tmp_path / "root"), *[x for k, v in base.items() if k != flag for x in (k, v)], *args]
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and f"argument {flag}" in err
    assert not (tmp_path / "root").exists()


def test_ray_missing_is_the_install_hint_and_writes_nothing(monkeypatch: pytest.MonkeyPatch, tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray fails, as without the extra
    code = main(["sweep", "--env", "tower2d", "--strategies", "random", "--seeds", "1", "--out", str(tmp_path / "root"),
                 "--ray"])
    assert code == 2
    assert capsys.readouterr().err == f"mpcu: error: {INSTALL_HINT}\n"
    assert not (tmp_path / "root").exists()

"""The explore loop on tiny budgets: every strategy runs, curves are finite and reproducible, a killed run resumes."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from mpcu.bench.explore import bench_explore, efficiency, report, scenarios_to_reach, uniform_ratio
from mpcu.bench.explore import main as bench_main
from mpcu.bench.explore_runs import LONG, Runs, load_runs
from mpcu.bench.explore_wall import (
    at_seconds,
    equal_time,
    learning_seconds,
    other_steps_note,
    report_equal_time,
    time_scale,
)
from mpcu.explore.config import DEFAULT_STEPS, MODEL_SIZES, SCENE_STEPS, STRATEGY_NAMES, ExploreConfig
from mpcu.explore.loop import explore
from mpcu.explore.store import read_curves
from mpcu.learn.model_config import MODEL_KINDS
from mpcu.progress import Progress
from tests.support import run_cli

TINY = {"rounds": 2, "per_round": 8, "initial": 30, "steps": 20, "curiosity_steps": 10, "batch_size": 64,
        "hidden": 32, "test_n": 20, "budget": 48, "ensemble": 2}
TIMES = ("choose_s", "simulate_s", "train_s", "metrics_s", "elapsed_s")


def _tiny(**overrides: Any) -> ExploreConfig:
    return ExploreConfig(**{"env": "tower2d", **TINY, **overrides})


def _science(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The rows without their wall times (the only figures that may differ between identical runs)."""
    return [{k: v for k, v in r.items() if k not in TIMES} for r in rows]


@pytest.mark.parametrize("model", MODEL_KINDS)
@pytest.mark.parametrize("strategy", STRATEGY_NAMES)
def test_every_strategy_runs_two_rounds_with_finite_monotone_curves(strategy: str, model: str, tmp_path: Path) -> None:
    config = _tiny(strategy=strategy, model=model, budget=400 if strategy.startswith("disagreement") else 48)
    result = explore(config, tmp_path / "run")
    rows = result.rows
    assert [r["scenarios"] for r in rows] == [30, 38, 46]
    assert [r["round"] for r in rows] == [0, 1, 2]
    for row in rows:
        for key in ("aimed_one_step_pose", "uniform_one_step_pose", "aimed_rollout_position",
                    "uniform_rollout_rotation", "curiosity_spearman", "collected_interaction_rate"):
            assert math.isfinite(row[key]), (key, row[key])
        assert row["aimed_cases"] == row["uniform_cases"] == 20
    assert rows[0]["decision_evaluations"] == 0  # round 0 is random for every strategy
    searched = rows[1]["collected_curious"]
    assert searched == {"random": 0.0, "progress": 0.5, "privileged": 0.5}.get(strategy, 1.0)
    if strategy in ("random", "privileged"):  # neither asks a model anything
        assert rows[1]["decision_evaluations"] == 0
    else:
        assert config.budget is not None and 0 < rows[1]["decision_evaluations"] <= config.budget
    # The aimed test set is interaction-rich, the uniform one mostly free motion.
    assert rows[-1]["aimed_hits"] > rows[-1]["uniform_hits"]
    assert read_curves(tmp_path / "run")["rows"] == json.loads(json.dumps(rows))
    assert result.models.config.kind == model


def test_the_same_seed_gives_the_same_curves_and_another_seed_other_ones(tmp_path: Path) -> None:
    a = explore(_tiny(strategy="mpcu"), tmp_path / "a").rows
    b = explore(_tiny(strategy="mpcu"), tmp_path / "b").rows
    c = explore(_tiny(strategy="mpcu", seed=1), tmp_path / "c").rows
    assert _science(a) == _science(b)
    assert _science(a) != _science(c)


def test_every_strategy_of_a_seed_starts_from_the_same_random_round(tmp_path: Path) -> None:
    a = explore(_tiny(strategy="random", rounds=1), tmp_path / "a").rows
    b = explore(_tiny(strategy="haber", rounds=1), tmp_path / "b").rows
    assert _science(a)[0] == _science(b)[0]
    with np.load(tmp_path / "a" / "data.npz") as da, np.load(tmp_path / "b" / "data.npz") as db:
        np.testing.assert_array_equal(da["layout.tower"], db["layout.tower"])  # the same layouts every round
        assert not np.array_equal(da["action"][30:], db["action"][30:])  # chosen differently


def test_a_killed_run_resumes_from_its_last_round_and_gives_the_same_curves(tmp_path: Path) -> None:
    config = _tiny(strategy="progress", rounds=3)
    whole = explore(config, tmp_path / "whole").rows
    calls = {"n": 0}

    def stop_in_round_two() -> bool:
        calls["n"] += 1
        return calls["n"] > 2  # asked once per round: rounds 0 and 1 finish, round 2 is killed

    with pytest.raises(InterruptedError):
        explore(config, tmp_path / "part", should_stop=stop_in_round_two)
    assert len(read_curves(tmp_path / "part")["rows"]) == 2
    resumed = explore(config, tmp_path / "part").rows
    assert _science(resumed) == _science(whole)
    assert explore(config, tmp_path / "part").rows == resumed  # a finished run only reads back


def test_a_run_directory_of_another_config_is_refused(tmp_path: Path) -> None:
    explore(_tiny(strategy="random", rounds=1), tmp_path / "run")
    with pytest.raises(ValueError, match=r"another config.*strategy"):
        explore(_tiny(strategy="mpcu", rounds=1), tmp_path / "run")


def test_each_model_kind_has_its_own_size_unless_the_run_sets_it() -> None:
    assert (ExploreConfig().hidden, ExploreConfig().layers) == (128, 3)
    transformer = ExploreConfig(model="transformer")
    assert (transformer.dynamics_hidden, transformer.dynamics_layers) == tuple(MODEL_SIZES["transformer"].values()) \
        == (64, 2)
    assert ExploreConfig(model="transformer", hidden=32, layers=1).dynamics_layers == 1


@pytest.mark.parametrize(("model", "resumes"), [("mlp", True), ("transformer", False)])
def test_a_run_stored_before_layers_existed_resumes_only_as_it_ran(model: str, resumes: bool, tmp_path: Path) -> None:
    """Such a run trained 3 layers whatever its model: the MLP's default still, no longer the transformer's."""
    out = tmp_path / "run"
    explore(_tiny(strategy="random", rounds=1, model=model), out)
    blob = json.loads((out / "curves.json").read_text())
    del blob["config"]["layers"]
    (out / "curves.json").write_text(json.dumps(blob))
    if resumes:
        explore(_tiny(strategy="random", rounds=1, model=model), out)  # finished: nothing to run
    else:
        with pytest.raises(ValueError, match=r"another config \(layers differ\)"):
            explore(_tiny(strategy="random", rounds=1, model=model), out)
        explore(_tiny(strategy="random", rounds=1, model=model, layers=3), out)
    assert len(read_curves(out)["rows"]) == 2


def test_each_scene_trains_its_own_steps_a_round_unless_the_run_sets_them() -> None:
    assert ExploreConfig().steps == ExploreConfig(env="arm3d").round_steps == DEFAULT_STEPS == 3000
    assert ExploreConfig(env="arm2d").steps == SCENE_STEPS["arm2d"] == 6000  # undertrained at 3000
    assert ExploreConfig(env="arm2d", steps=100).round_steps == 100
    assert ExploreConfig(env="arm2d") == ExploreConfig(env="arm2d", steps=6000)  # one run, one group, one resume


@pytest.mark.parametrize(("field", "value"), [("strategy", "telepathy"), ("per_round", 0), ("model", "rnn"),
                                              ("mix", 1.5), ("env", "tower9d"), ("initial", 5)])
def test_bad_config_names_the_field(field: str, value: Any) -> None:
    with pytest.raises(ValueError, match=field if field != "env" else "unknown scene"):
        _tiny(**{field: value})


def test_cli_explores_resumes_and_refuses_bad_input(tmp_path: Path) -> None:
    out = tmp_path / "run"
    args: list[str | Path] = ["explore", "--env", "tower2d", "--strategy", "haber", "--out", out, "--rounds", "1",
                              "--per-round", "6", "--initial", "24", "--steps", "10", "--curiosity-steps", "5",
                              "--test-n", "10", "--budget", "32", "--hidden", "24", "--batch-size", "48",
                              "--layers", "2"]
    proc = run_cli(*args)
    assert proc.returncode == 0, proc.stderr
    assert "aimed   test set" in proc.stdout and f"wrote {out}/curves.json" in proc.stdout
    assert len(read_curves(out)["rows"]) == 2
    assert {k: read_curves(out)["config"][k] for k in ("hidden", "batch_size", "layers", "steps")} == {
        "hidden": 24, "batch_size": 48, "layers": 2, "steps": 10}
    for bad, message in ((["--strategy", "telepathy"], "invalid choice"), (["--per-round", "0"], "positive integer"),
                         (["--rounds", "2"], "another config")):
        changed: list[str | Path] = list(args)
        changed[changed.index(bad[0]) + 1] = bad[1]
        proc = run_cli(*changed)
        assert proc.returncode == 2
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("mpcu: error:") and message in lines[0], proc.stderr
    assert len(read_curves(out)["rows"]) == 2  # the finished run is untouched


def _rows(errors: list[float], scenarios: list[int]) -> list[dict[str, Any]]:
    return [{"scenarios": n, "aimed_one_step_pose": e, "uniform_one_step_pose": e, "round": i}
            for i, (n, e) in enumerate(zip(scenarios, errors, strict=True))]


def test_sample_efficiency_interpolates_the_curve_and_caps_a_curve_that_never_gets_there() -> None:
    xs = [100, 200, 300, 400]
    assert scenarios_to_reach(_rows([1.0, 0.6, 0.4, 0.3], xs), 0.5) == pytest.approx(250)
    assert scenarios_to_reach(_rows([0.2, 0.1, 0.1, 0.1], xs), 0.5) == 100
    assert math.isinf(scenarios_to_reach(_rows([1.0, 0.9, 0.8, 0.7], xs), 0.5))
    runs = Runs(env="tower2d", curves={"random": {0: _rows([1.0, 0.7, 0.5, 0.4], xs)},
                                       "mpcu": {0: _rows([1.0, 0.5, 0.4, 0.35], xs)},
                                       "haber": {0: _rows([1.0, 0.9, 0.8, 0.7], xs)}})
    assert efficiency(runs, "mpcu") == [pytest.approx(400 / 300)]
    assert efficiency(runs, "haber") == [pytest.approx(400 / 500)]  # never reached: below 1
    flat = Runs(env="tower2d", curves={"random": {0: _rows([1.0, 0.5, 0.5, 0.5], xs)},
                                       "mpcu": {0: _rows([1.0, 0.4, 0.3, 0.3], xs)}})
    # random got to its final error at 200 scenarios: that, not 400, is what it needed.
    assert efficiency(flat, "mpcu") == [pytest.approx(200 / (100 + 100 * 0.5 / 0.6))]
    final, worst = uniform_ratio(runs, "haber")
    assert final == [pytest.approx(0.7 / 0.4)] and worst == [pytest.approx(0.7 / 0.4)]


def _timed(errors: list[float], scenarios: list[int], seconds: list[float]) -> list[dict[str, Any]]:
    """Rows whose rounds took ``seconds`` each, split over choosing, simulating and training as a run splits them."""
    return [{**row, "choose_s": t / 2, "simulate_s": t / 4, "train_s": t / 4, "metrics_s": 99.0}
            for row, t in zip(_rows(errors, scenarios), seconds, strict=True)]


def test_equal_time_reads_the_long_baseline_after_as_many_seconds_of_learning() -> None:
    # The scoring of the test sets (metrics_s) is not learning: it does not count.
    slow = _timed([1.0, 0.5], [100, 200], [10.0, 30.0])
    assert learning_seconds(slow) == [10.0, 40.0]
    cheap = _timed([1.0, 0.8, 0.6, 0.55, 0.5], [100, 200, 300, 400, 500], [10.0, 10.0, 10.0, 10.0, 10.0])
    assert at_seconds(cheap, 40.0, "aimed_one_step_pose") == pytest.approx((0.55, 400))
    assert at_seconds(cheap, 35.0, "aimed_one_step_pose") == pytest.approx((0.575, 350))
    assert all(math.isnan(x) for x in at_seconds(cheap, 51.0, "aimed_one_step_pose"))  # past the long run's end
    runs = Runs(env="arm2d", curves={"mpcu": {0: slow, 1: _timed([1.0, 0.5], [100, 200], [10.0, 60.0])}})
    long = Runs(env="arm2d", curves={"random": {0: cheap, 1: cheap}})
    ratios, scenarios, scales = equal_time(runs, long, "mpcu", "random", "aimed_one_step_pose")
    assert ratios[0] == pytest.approx(0.5 / 0.55) and scenarios[0] == pytest.approx(400) and scales == [1.0, 1.0]
    assert math.isnan(ratios[1]) and math.isnan(scenarios[1])  # 70 s: more than the long run's 50
    lines: list[str] = []
    figures = report_equal_time(runs, long, lines.append)
    assert figures["mpcu"]["random"]["seeds_past_the_long_run"] == 1
    assert figures["mpcu"]["random"]["aimed_ratio"][0] == pytest.approx(0.5 / 0.55)  # the seed within its run
    assert any(line.lstrip().startswith("at equal wall time on arm2d") for line in lines)
    # A short run of the baseline beside the strategy took twice the long run's seconds for the same two rounds:
    # the long run's seconds count double, so by mpcu's 40 s the baseline had done two rounds, not four.
    short = _timed([1.0, 0.8], [100, 200], [20.0, 20.0])
    assert time_scale(short, cheap) == pytest.approx(2.0)
    runs.curves["random"] = {0: short}
    ratios, scenarios, scales = equal_time(runs, long, "mpcu", "random", "aimed_one_step_pose")
    assert ratios[0] == pytest.approx(0.5 / 0.8) and scenarios[0] == pytest.approx(200) and scales[0] == 2.0
    assert time_scale(_timed([1.0, 0.7], [100, 200], [20.0, 20.0]), cheap) == 1.0  # not the same rounds


def test_the_bench_runs_the_baselines_longer_and_rebuilds_the_equal_time_table(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    small: dict[str, Any] = {k: v for k, v in TINY.items() if k != "rounds"}
    lines: list[str] = []
    bench_explore(["tower2d"], lines.append, root=tmp_path, strategies=["random", "haber"], seeds=1, workers=1,
                  rounds=1, long_rounds=3, plot_path=str(tmp_path / "curves.png"), **small)
    short = read_curves(tmp_path / "tower2d" / "random-s0")["rows"]
    long = read_curves(tmp_path / LONG / "tower2d" / "random-s0")["rows"]
    assert [r["scenarios"] for r in long] == [30, 38, 46, 54]
    assert _science(long[:2]) == _science(short)  # the long run's first rounds are the short run's
    assert not (tmp_path / LONG / "tower2d" / "haber-s0").exists()  # only baselines run longer
    table = lines.index(next(line for line in lines if line.lstrip().startswith("at equal wall time on tower2d")))
    assert [line.split()[:2] for line in lines[table + 3:-2]] == [["haber", "random"]]  # not random against itself
    assert (tmp_path / "curves-wall.png").stat().st_size > 10_000
    # The kept JSON holds the long runs under their own key and rebuilds the same tables without the directories.
    kept = tmp_path / "kept.json"
    bench_main([str(tmp_path), "--json", str(kept)])
    printed = capsys.readouterr().out
    assert set(json.loads(kept.read_text())) == {"tower2d", LONG}
    empty = tmp_path / "empty"
    empty.mkdir()
    bench_main([str(empty), "--kept", str(kept)])
    assert capsys.readouterr().out == printed
    assert "at equal wall time on tower2d" in printed
    with pytest.raises(ValueError, match="long_rounds must be more than"):
        bench_explore(["tower2d"], lines.append, root=tmp_path, strategies=["random"], seeds=1, rounds=3,
                      long_rounds=3)
    with pytest.raises(ValueError, match="needs a baseline"):
        bench_explore(["tower2d"], lines.append, root=tmp_path, strategies=["haber"], seeds=1, long_rounds=9)
    with pytest.raises(ValueError, match="long_steps needs long_rounds"):
        bench_explore(["tower2d"], lines.append, root=tmp_path, strategies=["random"], seeds=1, long_steps=9)


def test_the_long_runs_may_train_more_steps_a_round(tmp_path: Path) -> None:
    small: dict[str, Any] = {k: v for k, v in TINY.items() if k != "rounds"}
    reports: list[Progress] = []
    bench_explore(["tower2d"], lambda _: None, root=tmp_path, strategies=["random"], seeds=1, workers=1, rounds=1,
                  long_rounds=2, long_steps=2 * small["steps"], plot_path=None, on_progress=reports.append, **small)
    # One bar over both grids: the short run, then the long one, out of 2.
    assert {p.total for p in reports} == {2} and [p.step for p in reports if not p.note][-1] == 2
    assert [p.step for p in reports] == sorted(p.step for p in reports)
    short = read_curves(tmp_path / "tower2d" / "random-s0")
    long = read_curves(tmp_path / LONG / "tower2d" / "random-s0")
    assert (short["config"]["steps"], long["config"]["steps"]) == (small["steps"], 2 * small["steps"])
    assert _science(long["rows"][:1]) != _science(short["rows"][:1])  # other training from round 0 on ...
    assert time_scale(short["rows"], long["rows"]) == 1.0  # ... so its seconds count as they ran
    runs, longs = load_runs(tmp_path, "tower2d"), load_runs(tmp_path / LONG, "tower2d")
    assert (runs.steps, longs.steps) == ({"random": {0: small["steps"]}}, {"random": {0: 2 * small["steps"]}})
    assert other_steps_note(runs, longs, "random") == f", {2 * small['steps']} steps a round"  # the plot's legend
    assert other_steps_note(runs, runs, "random") == ""


@pytest.mark.parametrize("env_name", ["tower2d", "arm2d"])
def test_the_privileged_strategy_aims_the_progress_strategys_curious_share(env_name: str) -> None:
    """The same layouts get random actions as under ``progress``; the others get the aimed test set's kind of
    action (:func:`varied_aims`), which hit far more often than random ones."""
    import torch

    from mpcu.envs import make_env
    from mpcu.evaluate import measure
    from mpcu.explore.strategies import Context, choose
    from mpcu.plan.privileged import aim_actions
    from mpcu.sim import Simulator

    env = make_env(env_name)
    layout = env.sample_layouts(40, generator=np.random.default_rng(3))
    ctx = Context(env=env, models=None, previous=None, ensemble=(), budget=None,  # type: ignore[arg-type]
                  temperature=0.5, mix=0.25)
    chosen = choose("privileged", ctx, layout, generator=torch.Generator().manual_seed(5))
    gen = torch.Generator().manual_seed(5)
    randoms = env.action_space.sample(40, generator=gen, dtype=torch.float64).numpy()
    random_share = torch.randperm(40, generator=gen)[:10].numpy()
    assert sorted(np.flatnonzero(~chosen.curious)) == sorted(random_share) and chosen.evaluations == 0.0
    np.testing.assert_array_equal(chosen.action[~chosen.curious], randoms[~chosen.curious])
    aimed = chosen.action[chosen.curious]
    assert not np.allclose(aimed, randoms[chosen.curious])
    np.testing.assert_allclose(env.action_space.project(torch.from_numpy(aimed)).numpy(), aimed, atol=1e-9)  # feasible
    if env_name == "tower2d":  # a push along the ball-to-tower line, 0.6-1 of the full force, blurred
        line = aim_actions(env, layout.take(np.flatnonzero(chosen.curious)))
        cosine = (aimed * line).sum(-1) / (np.linalg.norm(aimed, axis=-1) * np.linalg.norm(line, axis=-1))
        assert np.all(cosine > 0.9)
    with Simulator(env) as sim:
        hits = measure(env, sim, *env.initial_qpos_qvel(layout), chosen.action).interacted
    assert hits[chosen.curious].mean() > hits[~chosen.curious].mean() + 0.2


def test_bench_tables_are_rebuilt_from_run_directories(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    for strategy in ("random", "mpcu"):
        for seed in (0, 1):
            explore(_tiny(strategy=strategy, seed=seed, rounds=1), tmp_path / "tower2d" / f"{strategy}-s{seed}")
    runs = load_runs(tmp_path, "tower2d")
    assert {s: sorted(v) for s, v in runs.curves.items()} == {"random": [0, 1], "mpcu": [0, 1]}
    lines: list[str] = []
    figures = report(runs, lines.append)
    assert any(line.startswith("best curiosity strategy by sample efficiency: mpcu") for line in lines)
    assert figures["random"]["efficiency"][0] == pytest.approx(1.0)
    # The curves kept as JSON rebuild the same tables without the run directories; a run directory replaces the
    # kept run of its strategy and seed.
    kept = tmp_path / "kept.json"
    bench_main([str(tmp_path), "--json", str(kept)])
    capsys.readouterr()
    empty = tmp_path / "empty"
    empty.mkdir()
    bench_main([str(empty), "--kept", str(kept)])
    assert capsys.readouterr().out == "".join(f"{line}\n" for line in lines)
    assert load_runs(empty, "tower2d", json.loads(kept.read_text())["tower2d"]).curves == runs.curves
    with pytest.raises(SystemExit) as exit_info:
        bench_main([str(empty), "--kept", str(tmp_path / "missing.json")])
    assert exit_info.value.code == 2 and "--kept" in capsys.readouterr().err


def test_the_console_script_writes_a_rerun_recording_of_the_run(tmp_path: Path,
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    from app.cli import main
    from app.recording import verify_rrd

    out = tmp_path / "run"
    rc = main(["explore", "--env", "tower2d", "--strategy", "local", "--out", str(out), "--rounds", "1",
               "--per-round", "6", "--initial", "24", "--steps", "10", "--curiosity-steps", "5", "--test-n", "10"])
    assert rc == 0
    assert f"wrote {out / 'explore.rrd'} (rerun recording)" in capsys.readouterr().out
    verify_rrd(out / "explore.rrd")
    assert (out / "explore.rrd").stat().st_size > 10_000  # the curves and the collected scenarios in 3-D


@pytest.mark.parametrize("env_name", ["tower3d", "arm2d", "arm3d", "tower2d-noise"])
def test_the_loop_runs_in_every_kind_of_scene(env_name: str, tmp_path: Path) -> None:
    config = _tiny(env=env_name, strategy="mpcu", rounds=1, per_round=6, initial=24, test_n=10, budget=2000)
    rows = explore(config, tmp_path / "run").rows
    assert [r["scenarios"] for r in rows] == [24, 30]
    assert all(math.isfinite(rows[-1][k]) for k in ("aimed_one_step_pose", "uniform_rollout_position",
                                                    "curiosity_spearman"))
    # The trap scene reports where the chosen pushes went; the others have no distractor.
    assert ("collected_aimed_at_distractor" in rows[-1]) == (env_name == "tower2d-noise")
    assert ("collected_distractor_rate" in rows[-1]) == (env_name == "tower2d-noise")

"""Scenario generation (mpcu.data) and the dataset format (mpcu.storage)."""

from __future__ import annotations

import json
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from mpcu.data import GenerateConfig, generate, sample_actions
from mpcu.envs import ENV_NAMES, make_env
from mpcu.progress import Progress
from mpcu.state import CATEGORY, N_FEATURES
from mpcu.storage import DATASET_FORMAT, DatasetError, load_dataset
from tests.support import TinyRuns

SMALL = 40
CHUNK = 16  # three chunks for SMALL: the chunked writer is exercised, including a short last chunk


def _generate(tmp_path: Path, name: str, env: str, seed: int, *, nthread: int | None = None) -> Path:
    path = tmp_path / name
    generate(GenerateConfig(env=env, n=SMALL, seed=seed, chunk=CHUNK), path, nthread=nthread)
    return path


@pytest.mark.parametrize("env_name", ENV_NAMES)
def test_same_seed_same_bytes_different_seed_different(env_name: str, tmp_path: Path) -> None:
    a = _generate(tmp_path, "a.npz", env_name, seed=3)
    b = _generate(tmp_path, "b.npz", env_name, seed=3, nthread=1)  # thread count must not matter
    c = _generate(tmp_path, "c.npz", env_name, seed=4)
    assert a.read_bytes() == b.read_bytes()
    assert a.read_bytes() != c.read_bytes()
    assert not np.array_equal(load_dataset(a).states, load_dataset(c).states)


@pytest.mark.parametrize("env_name", ENV_NAMES)
def test_dataset_has_documented_shapes_and_meta(env_name: str, tiny: TinyRuns) -> None:
    env = make_env(env_name)
    path = tiny.dataset_path(env_name)
    data = load_dataset(path)
    space = env.action_space
    s = len(data)
    assert data.states.shape == (s, space.steps + 1, env.n_objects, N_FEATURES)
    assert data.states.dtype == np.float32
    assert data.action.shape == (s, space.horizon, space.dim)
    assert {k: v.shape for k, v in data.layout.items()} == {k: (s, w) for k, w in env.layout_fields.items()}
    assert data.meta["format"] == DATASET_FORMAT == 2
    assert data.meta["env"] == env_name and data.meta["n"] == s and data.meta["seed"] == 0
    assert data.meta["action_space"] == space.describe()
    assert data.meta["layout_fields"] == env.layout_fields
    assert [r["name"] for r in data.meta["rows"]] == [r.name for r in env.rows]
    assert np.isfinite(data.states).all()
    np.testing.assert_array_equal(data.states[..., CATEGORY], np.broadcast_to(env.categories, data.states.shape[:-1]))
    # Readable with plain numpy, as documented.
    with np.load(path, allow_pickle=False) as npz:
        assert {"states", "action", "meta", *(f"layout.{k}" for k in env.layout_fields)} <= set(npz.files)
        assert json.loads(str(npz["meta"]))["env"] == env_name


@pytest.mark.parametrize("env_name", ENV_NAMES)
def test_stored_layouts_reproduce_initial_states(env_name: str, tiny: TinyRuns) -> None:
    env = make_env(env_name)
    data = load_dataset(tiny.dataset_path(env_name))
    env.validate_layout(data.layout)
    qpos, qvel = env.initial_qpos_qvel(data.layout)
    np.testing.assert_allclose(data.states[:, 0], env.object_states(qpos, qvel), atol=1e-6)


@pytest.mark.parametrize("env_name", ENV_NAMES)
def test_actions_are_feasible_and_spread(env_name: str, tiny: TinyRuns) -> None:
    env = make_env(env_name)
    space = env.action_space
    data = load_dataset(tiny.dataset_path(env_name))
    action = data.action.astype(np.float64)
    space.check(action * (1 - 1e-6))  # float32 storage may round past a bound by an ulp
    assert space.fraction(action).max() > 0.4 and space.fraction(action).min() < 0.5
    assert (action > 0).any(axis=(0, 1)).all() and (action < 0).any(axis=(0, 1)).all()  # every direction


@pytest.mark.parametrize("env_name", [n for n in ENV_NAMES if make_env(n).action_space.shape == "ball"])
def test_sampled_forces_uniform_in_ball(env_name: str) -> None:
    env = make_env(env_name)
    forces = sample_actions(20000, env, generator=torch.Generator().manual_seed(0))[:, 0]
    max_force = env.action_space.limit[0]
    radius = np.linalg.norm(forces, axis=-1) / max_force
    assert radius.max() <= 1.0
    # Uniform in a d-ball: P(r <= 1/2) = 2^-d.
    assert np.mean(radius <= 0.5) == pytest.approx(0.5**env.action_space.dim, abs=0.01)
    np.testing.assert_allclose(forces.mean(0), 0.0, atol=0.02 * max_force)


def test_progress_reports_every_chunk(tmp_path: Path) -> None:
    reports: list[Progress] = []
    config = GenerateConfig(env="tower2d", n=SMALL, seed=0, chunk=CHUNK)
    generate(config, tmp_path / "d.npz", on_progress=reports.append)
    assert [p.step for p in reports] == [16, 32, 40]
    assert all(p.total == SMALL for p in reports)


@pytest.mark.parametrize("stop_after", [0, 1])
def test_aborted_generation_leaves_no_file(tmp_path: Path, stop_after: int) -> None:
    calls = [0]

    def should_stop() -> bool:
        calls[0] += 1
        return calls[0] > stop_after

    target = tmp_path / "out" / "d.npz"
    with pytest.raises(InterruptedError):
        generate(GenerateConfig(env="tower2d", n=SMALL, seed=0, chunk=CHUNK), target, should_stop=should_stop)
    assert not target.exists()
    assert list(target.parent.iterdir()) == []  # no scratch or temporary file either


def test_aborted_generation_keeps_previous_file(tmp_path: Path) -> None:
    target = _generate(tmp_path, "d.npz", "tower2d", seed=0)
    before = target.read_bytes()
    calls = [0]

    def should_stop() -> bool:
        calls[0] += 1
        return calls[0] > 1

    with pytest.raises(InterruptedError):
        generate(GenerateConfig(env="tower2d", n=SMALL, seed=9, chunk=CHUNK), target, should_stop=should_stop)
    assert target.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.npz"]


def test_config_rejects_non_positive_sizes() -> None:
    with pytest.raises(ValueError, match="n must be positive"):
        GenerateConfig(n=0)
    with pytest.raises(ValueError, match="chunk"):
        GenerateConfig(chunk=0)


def test_missing_dataset_raises(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="does not exist"):
        load_dataset(tmp_path / "nope.npz")


def test_garbage_dataset_raises(tmp_path: Path) -> None:
    path = tmp_path / "garbage.npz"
    path.write_bytes(b"not a zip file at all" * 10)
    with pytest.raises(DatasetError):
        load_dataset(path)


def test_truncated_dataset_raises(tmp_path: Path) -> None:
    good = _generate(tmp_path, "good.npz", "tower2d", seed=0)
    bad = tmp_path / "truncated.npz"
    bad.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(DatasetError):
        load_dataset(bad)


def test_dataset_missing_key_raises(tmp_path: Path) -> None:
    path = tmp_path / "partial.npz"
    np.savez(path, states=np.zeros((2, 21, 4, 13), np.float32), action=np.zeros((2, 1, 2), np.float32))
    with pytest.raises(DatasetError, match="lacks"):
        load_dataset(path)


def _layout_arrays(data: object) -> dict[str, Any]:
    layout = data.layout  # type: ignore[attr-defined]
    return {f"layout.{k}": v for k, v in layout.items()}


def test_first_release_dataset_is_refused_with_a_way_out(tmp_path: Path) -> None:
    path = tmp_path / "v1.npz"
    meta = {"format": 1, "env": "tower2d", "n": 2, "push_steps": 2}
    np.savez(path, states=np.zeros((2, 21, 4, 13), np.float32), action=np.zeros((2, 2), np.float32),
             ball=np.zeros((2, 1)), tower=np.zeros((2, 1)), meta=np.array(json.dumps(meta)))
    with pytest.raises(DatasetError, match=r"format 1.*regenerate"):
        load_dataset(path)


def test_dataset_wrong_format_version_raises(tmp_path: Path) -> None:
    good = load_dataset(_generate(tmp_path, "good.npz", "tower2d", seed=0))
    path = tmp_path / "future.npz"
    meta = {**good.meta, "format": DATASET_FORMAT + 1}
    np.savez(path, **{"states": good.states, "action": good.action, **_layout_arrays(good),
                      "meta": np.array(json.dumps(meta))})
    with pytest.raises(DatasetError, match="format"):
        load_dataset(path)


def test_dataset_inconsistent_shapes_raise(tmp_path: Path) -> None:
    good = load_dataset(_generate(tmp_path, "good.npz", "tower2d", seed=0))
    path = tmp_path / "short.npz"
    np.savez(path, **{"states": good.states, "action": good.action[:-1], **_layout_arrays(good),
                      "meta": np.array(json.dumps(good.meta))})
    with pytest.raises(DatasetError, match="inconsistent"):
        load_dataset(path)


def test_dataset_members_have_fixed_timestamps(tmp_path: Path) -> None:
    path = _generate(tmp_path, "d.npz", "tower2d", seed=0)
    with zipfile.ZipFile(path) as zf:
        assert {info.date_time for info in zf.infolist()} == {(1980, 1, 1, 0, 0, 0)}

"""Scenario generation (mpcu.data) and the dataset format (mpcu.storage)."""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np
import pytest

from mpcu.data import GenerateConfig, generate, sample_forces
from mpcu.envs import ENV_NAMES, Layout, make_env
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
    s, d = len(data), 1 if env.action_dim == 2 else 2
    assert data.states.shape == (s, env.n_control_steps + 1, env.n_objects, N_FEATURES)
    assert data.states.dtype == np.float32
    assert data.action.shape == (s, env.action_dim)
    assert data.ball.shape == data.tower.shape == (s, d)
    assert data.meta["format"] == DATASET_FORMAT
    assert data.meta["env"] == env_name and data.meta["n"] == s and data.meta["seed"] == 0
    assert data.meta["push_steps"] == env.push_control_steps
    assert data.meta["max_force"] == env.max_force
    assert np.isfinite(data.states).all()
    np.testing.assert_array_equal(data.states[..., CATEGORY], np.broadcast_to(env.categories, data.states.shape[:-1]))
    # Readable with plain numpy, as documented.
    with np.load(path, allow_pickle=False) as npz:
        assert {"states", "action", "ball", "tower", "meta"} <= set(npz.files)
        assert json.loads(str(npz["meta"]))["env"] == env_name


@pytest.mark.parametrize("env_name", ENV_NAMES)
def test_stored_layouts_reproduce_initial_states(env_name: str, tiny: TinyRuns) -> None:
    env = make_env(env_name)
    data = load_dataset(tiny.dataset_path(env_name))
    env.validate_layout(Layout(ball=data.ball, tower=data.tower))
    qpos, qvel = env.initial_qpos_qvel(Layout(ball=data.ball, tower=data.tower))
    np.testing.assert_allclose(data.states[:, 0], env.object_states(qpos, qvel), atol=1e-6)


@pytest.mark.parametrize("env_name", ENV_NAMES)
def test_forces_within_max_force_and_spread(env_name: str, tiny: TinyRuns) -> None:
    env = make_env(env_name)
    data = load_dataset(tiny.dataset_path(env_name))
    norms = np.linalg.norm(data.action.astype(np.float64), axis=-1)
    assert norms.max() <= env.max_force * (1 + 1e-6)
    assert norms.max() > 0.9 * env.max_force and norms.min() < 0.5 * env.max_force
    assert (data.action > 0).any(axis=0).all() and (data.action < 0).any(axis=0).all()  # every direction


@pytest.mark.parametrize("env_name", ENV_NAMES)
def test_sample_forces_uniform_in_ball(env_name: str) -> None:
    env = make_env(env_name)
    forces = sample_forces(20000, env, generator=np.random.default_rng(0))
    radius = np.linalg.norm(forces, axis=-1) / env.max_force
    assert radius.max() <= 1.0
    # Uniform in a d-ball: P(r <= 1/2) = 2^-d.
    assert np.mean(radius <= 0.5) == pytest.approx(0.5**env.action_dim, abs=0.01)
    np.testing.assert_allclose(forces.mean(0), 0.0, atol=0.02 * env.max_force)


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
    np.savez(path, states=np.zeros((2, 21, 4, 13), np.float32), action=np.zeros((2, 2), np.float32))
    with pytest.raises(DatasetError, match="lacks"):
        load_dataset(path)


def test_dataset_wrong_format_version_raises(tmp_path: Path) -> None:
    good = load_dataset(_generate(tmp_path, "good.npz", "tower2d", seed=0))
    path = tmp_path / "future.npz"
    meta = {**good.meta, "format": DATASET_FORMAT + 1}
    np.savez(path, states=good.states, action=good.action, ball=good.ball, tower=good.tower,
             meta=np.array(json.dumps(meta)))
    with pytest.raises(DatasetError, match="format"):
        load_dataset(path)


def test_dataset_inconsistent_shapes_raise(tmp_path: Path) -> None:
    good = load_dataset(_generate(tmp_path, "good.npz", "tower2d", seed=0))
    path = tmp_path / "short.npz"
    np.savez(path, states=good.states, action=good.action[:-1], ball=good.ball, tower=good.tower,
             meta=np.array(json.dumps(good.meta)))
    with pytest.raises(DatasetError, match="inconsistent"):
        load_dataset(path)


def test_dataset_members_have_fixed_timestamps(tmp_path: Path) -> None:
    path = _generate(tmp_path, "d.npz", "tower2d", seed=0)
    with zipfile.ZipFile(path) as zf:
        assert {info.date_time for info in zf.infolist()} == {(1980, 1, 1, 0, 0, 0)}

"""``mpcu generate --ray``: chunks simulated as Ray tasks on the two-node loopback cluster, the bytes of a local run."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any, cast

import pytest

from mpcu.cluster.generate import RayExecutor, RayGenerationError, node_names
from mpcu.cluster.local import free_port
from mpcu.cluster.ray import INSTALL_HINT, connect
from mpcu.data import ChunkJob, ChunkResult, ChunkStats, GenerateConfig, generate
from mpcu.envs.base import Env

CONFIG = GenerateConfig(env="tower2d", n=300, seed=5, chunk=40)  # 8 chunks


def _mpcu(args: list[str], env: dict[str, str] | None = None, *, prelude: str = "") -> subprocess.CompletedProcess[str]:
    """``mpcu ARGS`` in a fresh interpreter (``prelude`` runs first)."""
    code = f"{prelude}\nimport sys\nfrom mpcu.cli import main\nsys.exit(main(sys.argv[1:]))"
    return subprocess.run([sys.executable, "-c", code, *args], env=env, capture_output=True, text=True, timeout=120)


def test_ray_file_is_byte_identical_to_local_and_chunks_ran_on_both_nodes(ray_cluster: Any, tmp_path: Path) -> None:
    local, remote = tmp_path / "local.npz", tmp_path / "ray.npz"
    generate(CONFIG, local)
    ray = connect(ray_cluster.address)
    chunks: list[ChunkStats] = []
    steps: list[int] = []
    generate(CONFIG, remote, executor=RayExecutor(ray), on_chunk=chunks.append,
             on_progress=lambda p: steps.append(p.step))
    assert remote.read_bytes() == local.read_bytes()
    assert [c.index for c in chunks] == list(range(8)) and sum(c.scenarios for c in chunks) == CONFIG.n
    assert steps == [min(40 * (i + 1), CONFIG.n) for i in range(8)]
    names = node_names(ray)
    assert {names[c.node] for c in chunks} == {"head", "worker"}


def test_stop_mid_way_cancels_and_leaves_no_file(ray_cluster: Any, tmp_path: Path) -> None:
    ray = connect(ray_cluster.address)
    target = tmp_path / "out" / "d.npz"
    chunks: list[ChunkStats] = []
    with pytest.raises(InterruptedError):
        generate(CONFIG, target, executor=RayExecutor(ray, window=3), on_chunk=chunks.append,
                 should_stop=lambda: len(chunks) >= 2)
    assert len(chunks) == 2
    assert list(target.parent.iterdir()) == []  # no file, no scratch


def test_a_failing_task_aborts_the_writer(ray_cluster: Any, tmp_path: Path) -> None:
    class Unknown:
        name = "no-such-scene"  # the tasks cannot build it

    class Broken(RayExecutor):
        def map(self, env: Env, jobs: Iterable[ChunkJob]) -> Iterator[ChunkResult]:
            return super().map(cast(Env, Unknown()), jobs)

    target = tmp_path / "d.npz"
    with pytest.raises(RayGenerationError, match="chunk 0 failed on the Ray cluster"):
        generate(CONFIG, target, executor=Broken(connect(ray_cluster.address)))
    assert list(tmp_path.iterdir()) == []


def test_without_ray_the_cli_prints_the_install_hint(tmp_path: Path) -> None:
    out = tmp_path / "d.npz"
    result = _mpcu(["generate", "--env", "tower2d", "--n", "10", "--out", str(out), "--ray"],
                   prelude="import sys; sys.modules['ray'] = None")  # `import ray` raises ImportError
    assert result.returncode == 2
    assert result.stderr == f"mpcu: error: {INSTALL_HINT}\n"
    assert not out.exists()


def test_an_unreachable_address_is_a_one_line_error(ray_cluster: Any, tmp_path: Path) -> None:
    out = tmp_path / "d.npz"
    address = f"127.0.0.1:{free_port()}"
    result = _mpcu(["generate", "--env", "tower2d", "--n", "10", "--out", str(out), "--ray", address],
                   env=ray_cluster.env)
    assert result.returncode == 2
    assert result.stderr.startswith(f"mpcu: error: cannot connect to the Ray cluster at {address}")
    assert result.stderr.count("\n") == 1
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_the_cli_generates_on_the_cluster(ray_cluster: Any, tmp_path: Path) -> None:
    local, remote = tmp_path / "local.npz", tmp_path / "ray.npz"
    args = ["generate", "--env", "tower2d", "--n", "120", "--seed", "2", "--chunk", "40"]
    generate(GenerateConfig(env="tower2d", n=120, seed=2, chunk=40), local)
    result = _mpcu([*args, "--out", str(remote), "--ray", ray_cluster.address], env=ray_cluster.env)
    assert result.returncode == 0, result.stderr
    assert result.stdout == f"wrote 120 tower2d scenarios to {remote}\n"
    assert remote.read_bytes() == local.read_bytes()

"""Layering, checked in a fresh interpreter: the science core never loads the web layer, and the CLI's parser and
the scenes never load torch."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from tests.support import REPO_ROOT, cli_env

CORE_MODULES = ("mpcu", "mpcu.cli", "mpcu.learn.train", "mpcu.evaluate", "mpcu.plan.planners", "mpcu.bench")
BANNED = ("fastapi", "starlette", "pydantic", "uvicorn", "viser", "rerun", "app")


def _loaded_banned(imports: str, banned: tuple[str, ...] = BANNED) -> list[str]:
    """``banned`` top-level packages (or their submodules) in ``sys.modules`` after running ``imports``."""
    code = f"{imports}\nimport json, sys\nprint(json.dumps(sorted(sys.modules)))"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO_ROOT,
                          env=cli_env(), timeout=120, check=True)
    loaded: list[str] = json.loads(proc.stdout.splitlines()[-1])
    return [m for m in loaded if any(m == b or m.startswith(b + ".") for b in banned)]


def test_core_imports_no_web_layer() -> None:
    assert _loaded_banned("import " + ", ".join(CORE_MODULES)) == []


@pytest.mark.parametrize("package", ["pydantic", "starlette"])
def test_checker_detects_a_web_import(package: str) -> None:
    # The detector itself works: a web package imported beside the core is reported.
    assert package in _loaded_banned(f"import mpcu\nimport {package}")


def test_the_parser_and_the_scenes_load_no_torch() -> None:
    # Importing torch takes about two seconds here: `mpcu --help`, a mistyped option's error and `mpcu env` answer
    # without it, and a scene builds, samples its layouts and simulates in MuJoCo with numpy alone.
    code = """
import numpy as np
import app.cli
from mpcu.envs import SCENE_NAMES, make_env
from mpcu.sim import simulate
app.cli.build_parser()
for name in SCENE_NAMES:
    env = make_env(name)
    qpos, qvel = env.initial_qpos_qvel(env.sample_layouts(2, generator=np.random.default_rng(0)))
    simulate(env, qpos, qvel, np.zeros((2, env.action_space.horizon, env.action_space.dim)), nthread=1)
"""
    loaded = _loaded_banned(code, ("torch",))
    assert loaded == []
    assert "torch" in _loaded_banned(code + "import mpcu.learn.train\nmpcu.learn.train.train", ("torch",))

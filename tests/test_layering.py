"""Layering: the science core never loads the web layer (checked in a fresh interpreter)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from tests.support import REPO_ROOT, cli_env

CORE_MODULES = ("mpcu", "mpcu.cli", "mpcu.learn.train", "mpcu.evaluate", "mpcu.plan.planners", "mpcu.bench")
BANNED = ("fastapi", "starlette", "pydantic", "uvicorn", "viser", "rerun", "app")


def _loaded_banned(imports: str) -> list[str]:
    """Banned top-level packages (or their submodules) in ``sys.modules`` after running ``imports``."""
    code = f"{imports}\nimport json, sys\nprint(json.dumps(sorted(sys.modules)))"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO_ROOT,
                          env=cli_env(), timeout=120, check=True)
    loaded: list[str] = json.loads(proc.stdout.splitlines()[-1])
    return [m for m in loaded if any(m == b or m.startswith(b + ".") for b in BANNED)]


def test_core_imports_no_web_layer() -> None:
    assert _loaded_banned("import " + ", ".join(CORE_MODULES)) == []


@pytest.mark.parametrize("package", ["pydantic", "starlette"])
def test_checker_detects_a_web_import(package: str) -> None:
    # The detector itself works: a web package imported beside the core is reported.
    assert package in _loaded_banned(f"import mpcu\nimport {package}")

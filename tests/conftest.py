"""Shared fixtures: per-scene tiny datasets and trained runs, built once per session; the lab in-process behind a
TestClient; a hermetic Chromium; and how the suite spreads over pytest-xdist's workers (``make test`` runs two)."""

from __future__ import annotations

import os
from collections import defaultdict
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pytest
import torch

from tests.browsers import SCENE_VIEWPORT, Browser, chromium_missing, hermetic_browser
from tests.support import TinyRuns

if TYPE_CHECKING:
    from fastapi.testclient import TestClient

# Starlette's TestClient sends ``Host: testserver``; the lab answers only to its own host names
# (app/security.py), so let it answer to that one too, as Django's test runner adds it to ALLOWED_HOSTS.
os.environ.setdefault("MPCU_ALLOWED_HOSTS", "testserver")

# The suite's nets are tiny: one intra-op thread is as fast as two, and it does not stall
# ~25x when another process keeps the cores busy (measured: OpenMP spin-waits oversubscribe).
torch.set_num_threads(1)

SHARED: tuple[tuple[str, Callable[[pytest.Item], bool]], ...] = (
    ("ray", lambda item: "ray_cluster" in getattr(item, "fixturenames", ())),
    ("chromium", lambda item: item.get_closest_marker("chromium") is not None),
)
"""Groups of test files that must share one xdist worker, and what puts a file in one: a test of it on the
session's Ray cluster (one cluster, not one per worker), or one that drives Chromium (software WebGL takes a core
per page, so two at once only slow each other past their timeouts)."""


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Each test file runs on one xdist worker (``--dist loadgroup``), so its module-scoped servers start once; the
    files of a :data:`SHARED` group run on one worker together. Chromium tests skip where Chromium is missing."""
    files: dict[str, list[pytest.Item]] = defaultdict(list)
    for item in items:
        files[item.nodeid.split("::")[0]].append(item)
    for name, tests in files.items():
        group = next((shared for shared, uses in SHARED if any(uses(item) for item in tests)), name)
        for item in tests:
            item.add_marker(pytest.mark.xdist_group(group))
    if (missing := chromium_missing()) is not None:
        for item in items:
            if item.get_closest_marker("chromium") is not None:
                item.add_marker(pytest.mark.skip(reason=missing))


@pytest.fixture(scope="session")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> TinyRuns:
    """Each scene's tiny dataset (``tiny.dataset_path(env)``) and run (``tiny.run(env)``), lazily."""
    return TinyRuns(tmp_path_factory.mktemp("tiny"))


@pytest.fixture
def client(tmp_path: Path) -> Iterator[TestClient]:
    """A TestClient of the real ASGI app (real SQLite, real worker processes) on ``tmp_path``, with
    tests/servers.py's ``make_settings``."""
    from fastapi.testclient import TestClient

    from app.main import create_app
    from tests.servers import make_settings

    with TestClient(create_app(make_settings(tmp_path))) as c:
        yield c


@pytest.fixture
def browser(tmp_path: Path) -> Iterator[Browser]:
    """Debian's Chromium at 1440 × 900 with a fresh profile; every request off loopback is aborted and kept in
    ``browser.blocked`` (tests/browsers.py)."""
    with hermetic_browser(tmp_path / "profile", viewport=(1440, 900)) as browser:
        yield browser


@pytest.fixture
def scene_browser(tmp_path: Path) -> Iterator[Browser]:
    """As :func:`browser`, at the smaller page of a 3-D view's test (``SCENE_VIEWPORT``, tests/browsers.py)."""
    with hermetic_browser(tmp_path / "profile", viewport=SCENE_VIEWPORT) as browser:
        yield browser


@pytest.fixture(scope="session")
def ray_cluster() -> Iterator[Any]:
    """A real two-node Ray cluster on loopback (mpcu/cluster/local.py), this process set up as its driver; stopped
    by PID at the end of the session. In-process drivers connect with ``mpcu.cluster.ray.connect(address)``."""
    from mpcu.cluster.local import driver_env
    from mpcu.cluster.local import ray_cluster as start_cluster

    with start_cluster() as cluster:
        saved = {k: os.environ.get(k) for k in driver_env(cluster.token)}
        os.environ.update(driver_env(cluster.token))
        try:
            yield cluster
        finally:
            import sys

            if "ray" in sys.modules and sys.modules["ray"].is_initialized():
                sys.modules["ray"].shutdown()
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    """One scene server per test module of the 3-D scene (tests/scenes.py's ``scene_server``: the shipped models
    plus a broken, a NaN and a replaceable one), stopped after the module."""
    from tests.scenes import scene_server as start_scene_server

    yield from start_scene_server(tmp_path_factory)


@pytest.fixture
def scene_server(tmp_path: Path) -> Iterator[Any]:
    """The 3-D scene's viser server in-process (so a test sees what it received), serving the shipped models."""
    from app.scene import ModelCatalog, SceneServer
    from mpcu.storage import default_run_dir

    catalog = ModelCatalog(lambda env: [(f"default-{env}", "shipped")], lambda model_id, env: default_run_dir(env))
    server = SceneServer(catalog, port=0, sessions_dir=tmp_path / "sessions").start()
    try:
        yield server
    finally:
        server.stop()

"""Shared fixtures: per-scene tiny datasets and trained runs, built once per session."""

from __future__ import annotations

import os

import pytest
import torch

from tests.support import TinyRuns

# Starlette's TestClient sends ``Host: testserver``; the lab answers only to its own host names
# (app/security.py), so let it answer to that one too, as Django's test runner adds it to ALLOWED_HOSTS.
os.environ.setdefault("MPCU_ALLOWED_HOSTS", "testserver")

# The suite's nets are tiny: one intra-op thread is as fast as two, and it does not stall
# ~25x when another process keeps the cores busy (measured: OpenMP spin-waits oversubscribe).
torch.set_num_threads(1)


@pytest.fixture(scope="session")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> TinyRuns:
    """Each scene's tiny dataset (``tiny.dataset_path(env)``) and run (``tiny.run(env)``), lazily."""
    return TinyRuns(tmp_path_factory.mktemp("tiny"))

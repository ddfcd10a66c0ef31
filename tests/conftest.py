"""Shared fixtures: per-scene tiny datasets and trained runs, built once per session."""

from __future__ import annotations

import pytest
import torch

from tests.support import TinyRuns

# The suite's nets are tiny: one intra-op thread is as fast as two, and it does not stall
# ~25x when another process keeps the cores busy (measured: OpenMP spin-waits oversubscribe).
torch.set_num_threads(1)


@pytest.fixture(scope="session")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> TinyRuns:
    """Each scene's tiny dataset (``tiny.dataset_path(env)``) and run (``tiny.run(env)``), lazily."""
    return TinyRuns(tmp_path_factory.mktemp("tiny"))

"""Which trained models the scene offers, and a small cache of loaded ones."""

from __future__ import annotations

import collections
import threading
from collections.abc import Callable
from pathlib import Path

from mpcu.models import TrainedModels
from mpcu.storage import load_run

ModelLister = Callable[[str], list[tuple[str, str]]]
"""``env -> [(model id, label)]``: the shipped model first, then every succeeded train job."""
ModelResolver = Callable[[str, str], Path]
"""``(model id, env) -> run directory``; raises ``ValueError`` for an unknown id."""


class ModelLoadError(RuntimeError):
    """A model could not be loaded; the message says which and why."""


class ModelCatalog:
    """Lists the lab's models and loads them once (shared read-only by every session)."""

    def __init__(self, lister: ModelLister, resolver: ModelResolver, *, capacity: int = 6) -> None:
        self._lister, self._resolver, self._capacity = lister, resolver, capacity
        self._cache: collections.OrderedDict[tuple[str, str], TrainedModels] = collections.OrderedDict()
        self._lock = threading.Lock()

    def models(self, env: str) -> list[tuple[str, str]]:
        return self._lister(env)

    def load(self, model_id: str, env: str) -> TrainedModels:
        """The trained pair ``model_id`` for ``env``.

        Raises:
            ModelLoadError: unknown id, another scene's model, or an unreadable checkpoint.
        """
        key = (model_id, env)
        with self._lock:
            if key in self._cache:
                self._cache.move_to_end(key)
                return self._cache[key]
        try:
            models = load_run(self._resolver(model_id, env))
        except Exception as exc:  # any failure to load reaches the user as one message
            raise ModelLoadError(f"model {model_id!r} could not be loaded: {exc}") from exc
        if models.env != env:
            raise ModelLoadError(f"model {model_id!r} was trained on {models.env}, not {env}")
        # Planning differentiates into the action only; frozen weights skip their gradients.
        for net in (models.dynamics, models.curiosity):
            net.eval()
            for p in net.parameters():
                p.requires_grad_(False)
        with self._lock:
            self._cache[key] = models
            while len(self._cache) > self._capacity:
                self._cache.popitem(last=False)
        return models

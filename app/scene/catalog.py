"""Which trained models the scene offers, and a small cache of loaded ones (reloaded when their files change)."""

from __future__ import annotations

import collections
import os
import threading
from collections.abc import Callable
from pathlib import Path

from mpcu.learn.models import TrainedModels
from mpcu.storage import load_run

ModelLister = Callable[[str], list[tuple[str, str]]]
"""``env -> [(model id, label)]``: the shipped model first, then every succeeded train job."""
ModelResolver = Callable[[str, str], Path]
"""``(model id, env) -> run directory``; raises ``ValueError`` for an unknown id."""


class ModelLoadError(RuntimeError):
    """A model could not be loaded; the message says which and why."""


FileSignature = tuple[tuple[str, int, int, int], ...]
"""``(name, inode, size, mtime_ns)`` of every file of a run directory: a file rewritten or replaced changes it."""


def file_signature(run_dir: Path) -> FileSignature:
    """The signature of ``run_dir``'s files (empty when it cannot be read; loading then says why)."""
    try:
        with os.scandir(run_dir) as entries:
            stats = [(e.name, e.stat()) for e in entries if e.is_file()]
    except OSError:
        return ()
    return tuple(sorted((name, st.st_ino, st.st_size, st.st_mtime_ns) for name, st in stats))


class ModelCatalog:
    """Lists the lab's models and loads them once (shared read-only by every session)."""

    def __init__(self, lister: ModelLister, resolver: ModelResolver, *, capacity: int = 6) -> None:
        self._lister, self._resolver, self._capacity = lister, resolver, capacity
        self._cache: collections.OrderedDict[tuple[str, str], tuple[Path, FileSignature, TrainedModels]] = \
            collections.OrderedDict()
        self._lock = threading.Lock()

    def models(self, env: str) -> list[tuple[str, str]]:
        return self._lister(env)

    def load(self, model_id: str, env: str) -> TrainedModels:
        """The trained pair ``model_id`` for ``env``: the cached one while its files are as they were when it
        was loaded (same path, inodes, sizes and mtimes), else loaded again.

        Raises:
            ModelLoadError: unknown id, another scene's model, or an unreadable checkpoint (a checkpoint
                corrupted since it was cached too: it is then dropped from the cache).
        """
        key = (model_id, env)
        try:
            run_dir = self._resolver(model_id, env)
        except Exception as exc:
            raise ModelLoadError(f"model {model_id!r} could not be loaded: {exc}") from exc
        signature = file_signature(run_dir)
        with self._lock:
            cached = self._cache.get(key)
            if cached is not None and cached[:2] == (run_dir, signature):
                self._cache.move_to_end(key)
                return cached[2]
            self._cache.pop(key, None)  # changed on disk (or never loaded): never serve the old one again
        try:
            models = load_run(run_dir)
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
            self._cache[key] = (run_dir, signature, models)
            while len(self._cache) > self._capacity:
                self._cache.popitem(last=False)
        return models

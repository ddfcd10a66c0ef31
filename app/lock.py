"""One lab server per data directory: an exclusive ``flock`` on ``DATA_DIR/lab.lock`` naming its holder.

A second server on the same directory would mark the first one's running jobs interrupted and start its own
workers beside them; the lock makes it stop at start-up instead, before it touches anything.
"""

from __future__ import annotations

import fcntl
import json
import os
import threading
import time
from pathlib import Path
from typing import Any

LOCK_NAME = "lab.lock"


class DataDirBusyError(RuntimeError):
    """Another process holds the data directory; the message names it."""


_held: dict[Path, tuple[int, int]] = {}  # resolved dir -> (fd, holds in this process)
_guard = threading.Lock()


def acquire(data_dir: Path, *, holder: dict[str, Any] | None = None) -> Path:
    """Hold ``data_dir`` for this process (re-entrant within it); released by :func:`release` or at exit.

    Args:
        data_dir: the lab's data directory (created if missing).
        holder: facts written into the lock file for whoever finds it taken (the URL the server serves).

    Returns:
        The resolved directory, the key for :func:`release`.

    Raises:
        DataDirBusyError: another process holds it; the message says which.
    """
    data_dir.mkdir(parents=True, exist_ok=True)
    key = data_dir.resolve()
    with _guard:
        if key in _held:
            fd, count = _held[key]
            _held[key] = (fd, count + 1)
            return key
        fd = os.open(key / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            info = _read(fd)
            os.close(fd)
            raise DataDirBusyError(f"data directory {data_dir} is in use by {describe(info)}") from None
        facts = {"pid": os.getpid(), "since": time.strftime("%Y-%m-%d %H:%M:%S"), **(holder or {})}
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(facts) + "\n").encode(), 0)
        _held[key] = (fd, 1)
        return key


def release(key: Path) -> None:
    """Drop one hold taken by :func:`acquire`; the lock goes with the last."""
    with _guard:
        if key not in _held:
            return
        fd, count = _held[key]
        if count > 1:
            _held[key] = (fd, count - 1)
            return
        del _held[key]
        os.close(fd)  # closing the descriptor releases the flock


def describe(info: dict[str, Any]) -> str:
    """The holder as one phrase: ``the lab server pid 123 (http://127.0.0.1:8000, since ...)``."""
    if not info:
        return "another process"
    extra = ", ".join(str(info[k]) for k in ("url", "since") if info.get(k))
    return f"the lab server pid {info.get('pid', '?')}" + (f" ({extra})" if extra else "")


def _read(fd: int) -> dict[str, Any]:
    try:
        raw = os.pread(fd, 4096, 0).decode(errors="replace").strip()
        info = json.loads(raw) if raw else {}
        return info if isinstance(info, dict) else {}
    except (OSError, ValueError):
        return {}

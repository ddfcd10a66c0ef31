"""The folder of saved scene sessions: each closed session's ``.rrd``, written atomically, the oldest pruned.

A session that planned something is saved when its client leaves (:meth:`~app.scene.session.Session.close`);
the folder is bounded both by file count and by bytes, so browsers coming and going never fill the disk.
"""

from __future__ import annotations

import contextlib
import os
import threading
from pathlib import Path

from mpcu.storage import atomic_path


class SessionArchive:
    """The folder of saved session recordings, pruned on every save to the newest ``keep`` files and at most
    ``max_bytes`` in all (the newest file always stays)."""

    def __init__(self, folder: Path, *, keep: int, max_bytes: int) -> None:
        self.folder, self.keep, self.max_bytes = folder, keep, max_bytes
        self._lock = threading.Lock()

    @property
    def enabled(self) -> bool:
        return self.keep > 0

    def save(self, name: str, data: bytes) -> Path | None:
        """Write ``<name>.rrd`` atomically, then prune; ``None`` when saving is off (``keep`` 0)."""
        if not self.enabled:
            return None
        path = self.folder / f"{name}.rrd"
        with self._lock:
            with atomic_path(path) as tmp:
                tmp.write_bytes(data)
            self.prune()
        return path

    def prune(self) -> list[Path]:
        """Delete the oldest recordings past ``keep`` files or ``max_bytes``; returns the deleted paths."""
        files: list[tuple[int, str, int, Path]] = []
        for entry in os.scandir(self.folder) if self.folder.is_dir() else ():
            if entry.name.endswith(".rrd") and not entry.name.startswith(".") and entry.is_file():
                with contextlib.suppress(FileNotFoundError):
                    st = entry.stat()
                    files.append((st.st_mtime_ns, entry.name, st.st_size, Path(entry.path)))
        files.sort()  # oldest first
        total = sum(size for _, _, size, _ in files)
        deleted: list[Path] = []
        while len(files) > 1 and (len(files) > self.keep or total > self.max_bytes):
            _, _, size, path = files.pop(0)
            path.unlink(missing_ok=True)
            total -= size
            deleted.append(path)
        return deleted

"""The rerun streams a scene session makes: each made, disconnected and released by the object that made it.

rerun-sdk 0.41 keeps each :class:`rerun.RecordingStream` (two native threads, ``ChunkBatcher`` and
``RecordingStream``, plus its buffers) in a process-wide list after Python drops it, until
``flush_and_cleanup_orphaned_recordings`` runs, which only ``rr.init`` and interpreter exit call; and the blueprint
stream behind ``send_blueprint`` and ``set_sinks(default_blueprint=...)`` is held by its own memory sink, so without
a disconnect even that never frees it. :func:`release_streams` and :func:`with_blueprint` are the two halves of the
cure; :class:`StreamReaper` runs the release off the thread that retired a stream.

Making a stream and releasing streams never overlap (:data:`_registry_lock`): rerun makes a stream holding
the GIL and waits for its registry, while the release holds the registry and, dropping a stream's data, waits
for the GIL, a deadlock that froze the whole server when a session opened while another's streams were freed.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

import rerun as rr
import rerun.blueprint as rrb
import rerun_bindings as bindings

_log = logging.getLogger(__name__)
_registry_lock = threading.Lock()
"""Held to make a rerun stream and to release streams: never both at once (see the module's docstring)."""


def release_streams() -> None:
    """Free every rerun stream of this process that nothing refers to any more (their threads and buffers).

    This is rerun's own ``flush_and_cleanup_orphaned_recordings`` (what ``rr.init`` calls for the same reason):
    it flushes every live stream first (a few ms on loopback) and clears the global data recording, which the
    lab never uses. When a live stream's viewer has gone away its flush fails and nothing is freed this time;
    the next call tries again.
    """
    with _registry_lock:
        try:
            bindings.flush_and_cleanup_orphaned_recordings()
        except Exception as exc:  # a severed gRPC sink fails its flush; the streams stay until the next call
            _log.warning("rerun streams not released yet: %s", exc)


class StreamReaper:
    """Runs :func:`release_streams` on its own thread whenever a stream is retired, so a session that closes
    never waits on the flush of every other session's live stream; then, once retiring has been quiet for
    ``settle_s``, runs ``after`` (the scene server frees a closed session's memory there)."""

    def __init__(self, *, after: Callable[[], None] | None = None, settle_s: float = 0.5) -> None:
        self._after, self._settle_s = after, settle_s
        self._cond = threading.Condition()
        self._pending = False
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="scene-stream-reaper", daemon=True)
        self._thread.start()

    def retired(self) -> None:
        """A stream was disconnected and dropped: release it soon."""
        with self._cond:
            self._pending = True
            self._cond.notify()

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._pending and not self._closed:
                    self._cond.wait()
                closed, self._pending = self._closed, False
            release_streams()
            if self._after is not None:
                with self._cond:  # a burst of closes gets one ``after``, once the last one's references are gone
                    if not self._closed and not self._pending:
                        self._cond.wait(self._settle_s)
                    if self._pending and not self._closed:
                        continue
                self._after()
            if closed:
                return

    def close(self, *, timeout_s: float = 10.0) -> None:
        """Release what is retired, then stop the thread."""
        with self._cond:
            self._closed = True
            self._cond.notify()
        self._thread.join(timeout=timeout_s)


def new_stream(application_id: str, recording_id: str) -> rr.RecordingStream:
    """A data stream (neither global nor thread default), made under :data:`_registry_lock`."""
    with _registry_lock:
        return rr.RecordingStream(application_id, recording_id=recording_id)


def with_blueprint(application_id: str, blueprint: rrb.Blueprint,
                   use: Callable[[bindings.PyMemorySinkStorage], None]) -> None:
    """Call ``use`` with ``blueprint`` as the in-memory stream ``send_blueprint`` and ``set_sinks`` take.

    The same steps as rerun's ``create_in_memory_blueprint`` (rerun-sdk 0.41, pinned), plus a disconnect after
    use: that stream's memory sink refers back to the stream, so dropping it alone never frees its two native
    threads. Nothing refers to the stream once this returns, so a release right after frees it.
    """
    with _registry_lock:
        stream = rr.RecordingStream._from_native(bindings.new_blueprint(
            application_id=application_id, make_default=False, make_thread_default=False, default_enabled=True))
    try:
        stream.set_time("blueprint", sequence=0)
        blueprint._log_to_stream(stream)
        use(stream.memory_recording().storage)
    finally:
        stream.disconnect()


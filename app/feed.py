"""One shared change feed of the job store for every server-sent-events stream.

Each SSE connection used to poll SQLite four times a second through a thread of its own; 300 of them pushed
``GET /api/jobs`` from 38 ms to a second. Now one task in the web process watches the store's
``data_version`` and reads the watched jobs once per change; every stream waits on that.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
from collections.abc import AsyncIterator, Iterator, MutableMapping
from typing import Any

from starlette.responses import Response

from app.db import JobStore

POLL_S = 0.25
"""How often the feed asks the store whether anything changed (one tiny query for the whole lab)."""


class JobFeed:
    """The latest row of every job some stream watches, refreshed whenever any process writes the store."""

    def __init__(self, store: JobStore, *, poll_s: float = POLL_S) -> None:
        self.store, self.poll_s = store, poll_s
        self.seq = 0
        """Bumped once per refresh that changed anything."""
        self._jobs: dict[str, dict[str, Any] | None] = {}
        self._watchers: collections.Counter[str] = collections.Counter()
        self._changed: asyncio.Condition | None = None
        self._wanted: asyncio.Event | None = None
        self._task: asyncio.Task[None] | None = None

    async def start(self) -> None:
        self._changed, self._wanted = asyncio.Condition(), asyncio.Event()
        self._task = asyncio.create_task(self._run(), name="mpcu-job-feed")

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None

    @contextlib.contextmanager
    def watching(self, job_id: str) -> Iterator[None]:
        """Keep ``job_id`` fresh in the feed while the block runs."""
        self._watchers[job_id] += 1
        if self._wanted is not None:
            self._wanted.set()
        try:
            yield
        finally:
            self._watchers[job_id] -= 1
            if self._watchers[job_id] <= 0:
                del self._watchers[job_id]
                self._jobs.pop(job_id, None)

    async def next(self, job_id: str, seen: int, *, timeout_s: float) -> tuple[dict[str, Any] | None, int, bool]:
        """Wait until the feed is past ``seen`` (or ``timeout_s``).

        Returns:
            ``(job or None when it is gone, the feed's seq, whether it is known yet)``.
        """
        assert self._changed is not None, "start() the feed first"
        async with self._changed:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._changed.wait_for(lambda: self.seq > seen and job_id in self._jobs),
                                       timeout_s)
        return self._jobs.get(job_id), self.seq, job_id in self._jobs

    async def _run(self) -> None:
        assert self._changed is not None and self._wanted is not None
        version = None
        while True:
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(self._wanted.wait(), self.poll_s)
            wanted_new = self._wanted.is_set()
            self._wanted.clear()
            watched = list(self._watchers)
            if not watched:
                continue
            try:
                now = await asyncio.to_thread(self.store.version)
                if now == version and not (wanted_new and any(j not in self._jobs for j in watched)):
                    continue
                rows = await asyncio.to_thread(self.store.get_many, watched)
            except Exception:  # a full or locked store: keep the last rows, try again next tick
                await asyncio.sleep(self.poll_s)
                continue
            version = now
            for job_id in watched:
                self._jobs[job_id] = rows.get(job_id)
            async with self._changed:
                self.seq += 1
                self._changed.notify_all()


class EventStream(Response):
    """An ASGI response that sends server-sent events and drops a client that stops reading.

    A client whose socket does not drain within ``send_timeout_s`` (it stopped reading, or its link stalled)
    is disconnected, so slow clients never pile up; ``max_s`` ends every stream (EventSource reconnects).
    """

    def __init__(self, events: AsyncIterator[str], *, send_timeout_s: float = 10.0,
                 headers: dict[str, str] | None = None) -> None:
        super().__init__(media_type="text/event-stream")
        self.events, self.send_timeout_s = events, send_timeout_s
        self.stream_headers = {"content-type": "text/event-stream; charset=utf-8", "cache-control": "no-cache",
                               "x-accel-buffering": "no", **(headers or {})}

    async def __call__(self, scope: MutableMapping[str, Any], receive: Any, send: Any) -> None:
        gone = asyncio.Event()

        async def watch() -> None:
            while (await receive())["type"] != "http.disconnect":
                pass
            gone.set()

        watcher = asyncio.create_task(watch())
        try:
            await send({"type": "http.response.start", "status": 200,
                        "headers": [(k.encode(), v.encode()) for k, v in self.stream_headers.items()]})
            async for chunk in self.events:
                if gone.is_set():
                    return
                await asyncio.wait_for(send({"type": "http.response.body", "body": chunk.encode(),
                                             "more_body": True}), self.send_timeout_s)
            await asyncio.wait_for(send({"type": "http.response.body", "body": b"", "more_body": False}),
                                   self.send_timeout_s)
        except (TimeoutError, OSError):
            return  # a slow or vanished client: let it go
        finally:
            watcher.cancel()
            await self.events.aclose()  # type: ignore[attr-defined]

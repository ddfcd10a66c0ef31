"""A session's pending work: the GUI changes it runs in order and the plan request it computes next, bounded.

Viser delivers events on its event loop; they only post work here, and the session's one thread takes it out.
Plan requests are latest-wins (a drag posts many, only the newest is computed); GUI changes queue in order, at
most :data:`MAX_PENDING_CHANGES` at once, so one client cannot make the server queue unbounded work.
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Callable

import numpy as np

from mpcu.state import FloatArray

MAX_PENDING_CHANGES = 32
"""GUI changes a session queues at most; past this a change is refused with a message (a person never gets here)."""

Change = Callable[[], None]
"""A GUI-driven change, run on the session's thread."""
PlanRequest = tuple[str, FloatArray, float]
"""``(kind, dragged world [3], t_received)``: ``preview`` (while dragging) or ``full`` (on release)."""


class ClientGone(Exception):
    """The session closed while work was in flight."""


class Inbox:
    """The work waiting for one session's thread, under one condition shared by every poster and the taker."""

    def __init__(self, *, on_full: Callable[[str], None]) -> None:
        """Args:
            on_full: shown the message when changes are first refused for :data:`MAX_PENDING_CHANGES` waiting
                (called outside the lock; once until the queue has room again).
        """
        self._on_full = on_full
        self._cond = threading.Condition()
        self._latest: PlanRequest | None = None
        self._control: collections.deque[tuple[str | None, Change]] = collections.deque()
        self._closed = False
        self._full_reported = False

    def post(self, job: Change, *, key: str | None = None, replace: bool = False) -> bool:
        """Queue a GUI-driven change (run in order on the session's thread); returns whether it was queued.

        While a change with the same ``key`` waits, a new one is dropped as a duplicate (a second download), or
        with ``replace`` takes the waiting one's place (the newest time of a scrub). Past
        :data:`MAX_PENDING_CHANGES` waiting, a change is refused with a message.
        """
        with self._cond:
            waiting = next((i for i, (k, _) in enumerate(self._control) if key is not None and k == key), None)
            if waiting is not None:
                if replace:
                    self._control[waiting] = (key, job)
                return replace
            full = len(self._control) >= MAX_PENDING_CHANGES
            report = full and not self._full_reported
            self._full_reported = full
            if not full:
                self._control.append((key, job))
                self._cond.notify()
        if report:
            self._on_full(f"too many changes at once: {MAX_PENDING_CHANGES} are waiting; later ones are ignored")
        return not full

    def request_plan(self, kind: str, world: FloatArray, received: float) -> None:
        """Ask for a plan from the dragged ``world [3]`` vector, replacing any request not yet taken."""
        with self._cond:
            self._latest = (kind, np.asarray(world, dtype=float), received)
            self._cond.notify()

    def take(self, next_due: Callable[[], float | None]) -> tuple[Change | None, PlanRequest | None]:
        """Wait for work: the oldest change, else the newest plan request, else ``(None, None)`` once the time
        ``next_due()`` returns has come (a ``time.perf_counter()``, asked under the lock; ``None``: no timer).

        Raises:
            ClientGone: the inbox was closed.
        """
        with self._cond:
            while not self._closed and not self._control and self._latest is None:
                due = next_due()
                wait = None if due is None else due - time.perf_counter()
                if wait is not None and wait <= 0:
                    break
                self._cond.wait(timeout=wait)
            if self._closed:
                raise ClientGone
            control = self._control.popleft()[1] if self._control else None
            latest = None
            if control is None and self._latest is not None:
                latest, self._latest = self._latest, None
            return control, latest

    def superseded(self) -> bool:
        """Whether newer work waits (the running plan's animation gives way to it).

        Raises:
            ClientGone: the inbox was closed.
        """
        with self._cond:
            if self._closed:
                raise ClientGone
            return self._latest is not None or bool(self._control)

    def close(self) -> None:
        """Wake the taker, which finds the inbox closed; nothing is taken after this."""
        with self._cond:
            self._closed = True
            self._cond.notify()

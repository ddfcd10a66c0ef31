"""A minimal viser protocol client: what a browser sends and receives, without a browser.

The tests and ``scripts/bench_scene.py`` use it to drive the gizmo (a tower's force, ``/force/gizmo``; an arm's
end-effector push, ``/push/gizmo``) as a person would (drag start, pose updates, drag end) and to watch which scene
nodes the server creates or moves. A scene link's ``?env=&model=`` goes on the websocket URL
(``ws://host:port/?env=arm2d``), as viser's page sends it when opened with ``?websocket=``.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from collections.abc import Callable, Mapping
from typing import Any

import msgspec
import numpy as np
import viser
import zstandard
from viser import _messages
from websockets.sync.client import ClientConnection, connect


@dataclasses.dataclass(frozen=True)
class Received:
    """One message from the server, with the monotonic time its frame arrived."""

    at: float
    type: str
    body: dict[str, Any]

    @property
    def name(self) -> str | None:
        value = self.body.get("name")
        return value if isinstance(value, str) else None


def _resolve(obj: Any, buffers: list[bytes]) -> Any:
    """Replace viser's binary placeholders (``{"__binary_index": i, "dtype": ...}``) by flat numpy arrays."""
    if isinstance(obj, dict):
        if "__binary_index" in obj and "dtype" in obj:
            return np.frombuffer(buffers[obj["__binary_index"]], dtype=np.dtype(obj["dtype"]))
        return {k: _resolve(v, buffers) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_resolve(v, buffers) for v in obj]
    return obj


def decode_frame(frame: bytes, decompressor: zstandard.ZstdDecompressor | None = None) -> list[dict[str, Any]]:
    """The messages of one viser websocket frame (a browser's too): a little-endian header of the decompressed and
    compressed sizes, zstd-compressed msgpack, then the binary buffers its arrays refer to, 8-byte aligned."""
    size = int.from_bytes(frame[0:8], "little")
    compressed = int.from_bytes(frame[8:16], "little")
    inner = (decompressor or zstandard.ZstdDecompressor()).decompress(frame[16 : 16 + compressed],
                                                                       max_output_size=size)
    payload = msgspec.msgpack.decode(inner)
    buffers, offset = [], 16 + compressed
    for length in payload.get("binaryBufferLengths", ()):
        offset += (8 - offset % 8) % 8
        buffers.append(frame[offset : offset + length])
        offset += length
    messages: list[dict[str, Any]] = _resolve(payload["messages"], buffers)
    return messages


class SceneClient:
    """A websocket client speaking viser's wire format (zstd-compressed msgpack frames)."""

    def __init__(self, url: str, *, timeout_s: float = 30.0,
                 additional_headers: Mapping[str, str] | None = None) -> None:
        """Args:
            url: the scene's websocket URL (``ws://host:port/``).
            timeout_s: how long the opening handshake may take.
            additional_headers: sent with the handshake, e.g. the lab's ``Cookie`` when it has a token.
        """
        self._ws: ClientConnection = connect(url, subprotocols=[f"viser-v{viser.__version__}"],  # type: ignore[list-item]
                                             max_size=64 * 1024 * 1024, open_timeout=timeout_s,
                                             additional_headers=dict(additional_headers or {}))
        self.messages: list[Received] = []
        self._cond = threading.Condition()
        self._closed = False
        self._decompress = zstandard.ZstdDecompressor()
        self._reader = threading.Thread(target=self._read, name="scene-client", daemon=True)
        self._reader.start()
        # Viser counts a client as connected once it reports its camera, as the browser does first.
        self.send(_messages.ViewerCameraMessage(
            wxyz=(1.0, 0.0, 0.0, 0.0), position=(0.0, -3.0, 0.5), fov=1.0, near=0.01, far=100.0,
            image_height=720, image_width=1280, look_at=(0.0, 0.0, 0.2), up_direction=(0.0, 0.0, 1.0)))

    def _read(self) -> None:
        try:
            for frame in self._ws:
                at = time.monotonic()
                assert isinstance(frame, bytes)
                messages = decode_frame(frame, self._decompress)
                with self._cond:
                    for message in messages:
                        self.messages.append(Received(at=at, type=str(message.get("type")), body=message))
                    self._cond.notify_all()
        except Exception:
            pass
        finally:
            with self._cond:
                self._closed = True
                self._cond.notify_all()

    def send(self, message: _messages.Message) -> float:
        """Send a client-to-server message; returns the monotonic time it left."""
        data = msgspec.msgpack.encode(message.as_serializable_dict([]))
        at = time.monotonic()
        self._ws.send(data)
        return at

    def wait_for(self, predicate: Callable[[Received], bool], *, after: int = 0, timeout_s: float = 30.0) -> Received:
        """The first message from index ``after`` on that matches ``predicate``.

        Raises:
            TimeoutError: none arrived in time (or the connection closed).
        """
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                for message in self.messages[after:]:
                    if predicate(message):
                        return message
                remaining = deadline - time.monotonic()
                if remaining <= 0 or self._closed:
                    raise TimeoutError(f"no matching message within {timeout_s} s (closed: {self._closed})")
                self._cond.wait(timeout=remaining)

    def count(self) -> int:
        with self._cond:
            return len(self.messages)

    def created(self, name: str, *, after: int = 0, timeout_s: float = 30.0) -> Received:
        """The next message that creates (or re-creates) the scene node ``name``."""
        return self.wait_for(lambda m: m.name == name and "props" in m.body,
                             after=after, timeout_s=timeout_s)

    def gizmo_owner(self, name: str | None = None, *, timeout_s: float = 30.0) -> str:
        """The owner tag the server gave the transform controls ``name`` (any gizmo: ``None``), echoed back on every
        drag message."""
        message = self.wait_for(lambda m: m.type == "TransformControlsMessage" and name in (None, m.name),
                                timeout_s=timeout_s)
        return str(message.body.get("owner", ""))

    def drag(self, position: tuple[float, float, float], *, path: list[tuple[float, float, float]] | None = None,
             name: str = "/force/gizmo", owner: str = "") -> float:
        """Drag the gizmo through ``path`` to ``position`` and release; returns the time the release left."""
        self.send(_messages.TransformControlsDragStartMessage(name=name, owner=owner))
        for p in [*(path or []), position]:
            self.send(_messages.TransformControlsUpdateMessage(name=name, wxyz=(1.0, 0.0, 0.0, 0.0), position=p,
                                                               owner=owner))
        return self.send(_messages.TransformControlsDragEndMessage(name=name, owner=owner))

    def close(self) -> None:
        self._ws.close()
        self._reader.join(timeout=5)

    def __enter__(self) -> SceneClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

"""What the interactive scene's tests share: a real viser server with the shipped models and three more (a broken
checkpoint, a NaN net, a replaceable copy), and a client that drags the gizmo as a browser would."""

from __future__ import annotations

import copy
import math
import shutil
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch
from viser import _messages

from app.scene import ModelCatalog, SceneServer
from app.scene.client import Received, SceneClient
from app.scene.session import Session
from mpcu.storage import default_run_dir, load_run, save_run

TIMEOUT_S = 60.0


def scene_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[SceneServer]:
    """The ``scene`` fixture of the scene's test modules: a real viser server on a free loopback port; besides the
    shipped models it offers a model whose checkpoint is garbage, one whose curiosity net returns NaN, and a copy of
    the shipped tower2d model that a test may replace on disk."""
    root = tmp_path_factory.mktemp("scene")
    (root / "broken").mkdir()
    (root / "broken" / "config.json").write_text("{not json")
    nan_models = copy.deepcopy(load_run(default_run_dir("tower2d")))
    with torch.no_grad():
        next(nan_models.curiosity.net.parameters()).fill_(math.nan)
    save_run(root / "nan", nan_models)
    shutil.copytree(default_run_dir("tower2d"), root / "replaced")
    runs = {"broken-model": root / "broken", "nan-model": root / "nan", "replaced-model": root / "replaced"}

    def models(env: str) -> list[tuple[str, str]]:
        return [(f"default-{env}", "shipped"), *((k, k) for k in runs if env == "tower2d")]

    def resolve(model_id: str, env: str) -> Path:
        if model_id == f"default-{env}":
            return default_run_dir(env)
        if model_id in runs:
            return runs[model_id]
        raise ValueError(f"no model {model_id!r}")

    server = SceneServer(ModelCatalog(models, resolve), port=0, sessions_dir=root / "sessions").start()
    try:
        yield server
    finally:
        server.stop()


def connect(scene: SceneServer, query: str = "", *, cookie: str | None = None) -> tuple[SceneClient, Session]:
    """A client whose first plan (from the starting action) has been drawn, and its server-side session.

    ``query``: a scene link's (``env=arm2d&model=...``) on the websocket URL; ``cookie``: a ``Cookie`` header.
    """
    client = SceneClient(f"ws://127.0.0.1:{scene.port}/" + (f"?{query}" if query else ""),
                         additional_headers={"Cookie": cookie} if cookie else None)
    client.created("/post/path", timeout_s=TIMEOUT_S)
    deadline = time.monotonic() + TIMEOUT_S
    while not scene.sessions or not any(s.plans_done for s in scene.sessions.values()):
        assert time.monotonic() < deadline
        time.sleep(0.02)
    owner = client.gizmo_owner()
    session = next(s for s in scene.sessions.values() if str(s.client.client_id) == owner)
    wait_until(lambda: session.plans_done >= 1)
    return client, session


def wait_until(condition: object, timeout_s: float = TIMEOUT_S) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():  # type: ignore[operator]
        assert time.monotonic() < deadline, "condition not reached in time"
        time.sleep(0.02)


def gui_uuid(client: SceneClient, kind: str, label: str) -> str:
    message = client.wait_for(lambda m: m.type == kind and m.body.get("props", {}).get("label") == label)
    return str(message.body["uuid"])


def choose_model(client: SceneClient, model_id: str, *, expect_error: str) -> None:
    """Pick ``model_id`` in the Model dropdown and wait for the error notification that names ``expect_error``."""
    before = client.count()
    client.send(_messages.GuiUpdateMessage(gui_uuid(client, "GuiDropdownMessage", "Model"), {"value": model_id}))
    client.wait_for(lambda m: m.type == "NotificationShowMessage" and expect_error in str(m.body), after=before,
                    timeout_s=TIMEOUT_S)


def drag_to(client: SceneClient, session: Session, world_force: np.ndarray) -> tuple[int, float]:
    """Drag the gizmo so the arrow shows ``world_force``; returns (message index before, release time)."""
    tip = session.drawing.centre + np.asarray(world_force) * session.drawing.arrow_scale
    before = client.count()
    path = [tuple(session.drawing.centre + f * (tip - session.drawing.centre)) for f in (0.3, 0.6)]
    released = client.drag(tuple(float(v) for v in tip), path=path, owner=str(session.client.client_id))  # type: ignore[arg-type]
    return before, released


def drag_and_plan(client: SceneClient, session: Session, world_force: np.ndarray) -> None:
    """Drag to ``world_force`` and wait until the session has finished planning from it."""
    plans = session.plans_done
    drag_to(client, session, world_force)
    wait_until(lambda: session.plans_done > plans)


def arrow_tips(message: Received) -> np.ndarray:
    return np.asarray(message.body["props"]["points"], dtype=float).reshape(-1, 2, 3)[:, 1]


def send_value(client: SceneClient, kind: str, label: str, updates: dict[str, object]) -> int:
    before = client.count()
    client.send(_messages.GuiUpdateMessage(gui_uuid(client, kind, label), updates))
    return before


def notification(client: SceneClient, text: str, *, after: int) -> str:
    message = client.wait_for(lambda m: m.type == "NotificationShowMessage" and text in str(m.body), after=after,
                              timeout_s=TIMEOUT_S)
    return str(message.body)

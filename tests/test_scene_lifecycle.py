"""The interactive scene's long-lived resources (threads, saved sessions), what a hostile client sends, and the
model cache, over viser's real websocket protocol."""

from __future__ import annotations

import collections
import contextlib
import gc
import math
import os
import shutil
import time
import weakref
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
from viser import _messages

from app.scene import ModelCatalog, SceneServer
from app.scene.archive import SessionArchive
from app.scene.catalog import ModelLoadError
from app.scene.inputs import ITERATIONS, RESTARTS
from app.scene.session import Session
from app.settings import Settings
from app.viewer import LiveViewer
from mpcu.plan.planners import gradient_budget
from mpcu.storage import default_run_dir
from tests.scenes import (
    TIMEOUT_S,
    choose_model,
    connect,
    drag_and_plan,
    drag_to,
    gui_uuid,
    notification,
    send_value,
    wait_until,
)
from tests.servers import free_port

# -- long-lived resources: threads, files --------------------------------------------------------------------
RERUN_THREADS = ("ChunkBatcher", "RecordingStream", "message_proxy")
"""Name prefixes (``/proc/self/task/*/comm``) of the native threads each rerun stream runs."""


def thread_names() -> collections.Counter[str]:
    """This process's threads by name, Python and native alike."""
    names: collections.Counter[str] = collections.Counter()
    for task in os.listdir("/proc/self/task"):
        with contextlib.suppress(OSError):  # ended meanwhile
            names[Path(f"/proc/self/task/{task}/comm").read_text().strip()] += 1
    return names


def rerun_threads() -> int:
    return sum(n for name, n in thread_names().items() if name.startswith(RERUN_THREADS))


def visit(scene: SceneServer, drags: int) -> Session:
    """One browser's visit: connect, drag ``drags`` times (each plan finished), disconnect; returns its session."""
    client, session = connect(scene)
    with client:
        assert session.recorder.live == (scene.live_url is not None)
        for k in range(drags):
            plans = session.plans_done
            drag_to(client, session, np.array([-20.0 + 8 * k, 0.0, 6.0]))
            wait_until(lambda: session.plans_done > plans)  # noqa: B023 - called before the loop moves on
    wait_until(lambda: session.recorder.closed)
    return session


def steady(count: Callable[[], int], quiet_s: float = 0.5, timeout_s: float = 10.0) -> int:
    """``count()`` once it has not changed for ``quiet_s`` (what closed before is released by then)."""
    deadline, value, since = time.monotonic() + timeout_s, count(), time.monotonic()
    while time.monotonic() - since < quiet_s and time.monotonic() < deadline:
        time.sleep(0.05)
        if (now := count()) != value:
            value, since = now, time.monotonic()
    return value


def settled(count: Callable[[], int], target: int, timeout_s: float = 20.0) -> int:
    """``count()`` once it is at most ``target`` (sessions close and streams are released in the background),
    or its value when ``timeout_s`` is up."""
    deadline = time.monotonic() + timeout_s
    while (value := count()) > target and time.monotonic() < deadline:
        time.sleep(0.05)
    return value


@pytest.fixture
def live_scene(tmp_path: Path) -> Iterator[SceneServer]:
    """A scene streaming every session to a real live rerun viewer, as the lab runs by default."""
    with LiveViewer(grpc_port=free_port(), web_port=free_port()) as viewer, \
            SceneServer(ModelCatalog(lambda env: [(f"default-{env}", "shipped")], lambda m, env: default_run_dir(env)),
                        port=0, live_url=viewer.grpc_url, sessions_dir=tmp_path / "sessions", sessions_keep=3) as scene:
        yield scene


def test_sessions_with_the_live_viewer_leave_no_threads_behind(live_scene: SceneServer) -> None:
    first = visit(live_scene, 1)  # streamed live while connected
    assert first.recorder.plans and not first.recorder.live  # and closed its stream
    baseline, total = steady(rerun_threads), steady(lambda: len(os.listdir("/proc/self/task")))
    for _ in range(3):  # plans and connect/disconnect cycles: ~2 threads a plan and ~9 a session leaked before
        visit(live_scene, 3)
    assert settled(rerun_threads, baseline) <= baseline, thread_names()
    assert settled(lambda: len(os.listdir("/proc/self/task")), total + 2) <= total + 2, thread_names()
    assert len(list((live_scene.sessions_dir or Path()).glob("*.rrd"))) == 3  # sessions_keep


def test_sessions_without_the_live_viewer_leave_no_threads_behind(scene: SceneServer) -> None:
    wait_until(lambda: not scene.sessions)
    visit(scene, 1)
    baseline = steady(rerun_threads)
    for _ in range(3):  # each session's export made a stream (4 threads) that was never freed before
        session = visit(scene, 1)
        session.recorder.export()
    assert settled(rerun_threads, baseline) <= baseline, thread_names()


def test_a_closed_session_is_freed_at_once(scene: SceneServer) -> None:
    # A session's objects hold reference cycles (viser handles and their callbacks); left to Python's rare
    # generation-2 pass they kept ~0.4 MB a session resident (scripts/soak_scene.py). With automatic
    # collection off, only the server's own collection after a close can free it.
    wait_until(lambda: not scene.sessions)
    gc.disable()
    try:
        ref = weakref.ref(visit(scene, 1))
        wait_until(lambda: ref() is None, timeout_s=10)
    finally:
        gc.enable()


def test_saved_sessions_are_pruned_oldest_first(tmp_path: Path) -> None:
    archive = SessionArchive(tmp_path / "sessions", keep=3, max_bytes=10_000)
    for k in range(5):
        path = archive.save(f"session-{k}", b"x" * 1000)
        assert path is not None and path.exists()
        os.utime(path, ns=(k * 10**9, k * 10**9))  # saved k seconds after the epoch: a strict order
    assert sorted(p.name for p in archive.folder.glob("*.rrd")) == ["session-2.rrd", "session-3.rrd", "session-4.rrd"]
    # The byte cap: three files of 4 kB do not fit in 10 kB; the oldest goes first, the newest always stays.
    for k in range(5, 8):
        path = archive.save(f"session-{k}", b"x" * 4000)
        assert path is not None
        os.utime(path, ns=(k * 10**9, k * 10**9))
    assert sorted(p.name for p in archive.folder.glob("*.rrd")) == ["session-6.rrd", "session-7.rrd"]
    huge = SessionArchive(tmp_path / "huge", keep=3, max_bytes=10)
    assert huge.save("big", b"x" * 100) is not None and len(list(huge.folder.glob("*.rrd"))) == 1
    off = SessionArchive(tmp_path / "off", keep=0, max_bytes=10_000)
    assert off.save("nothing", b"x") is None and not off.folder.exists()


def test_session_retention_comes_from_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MPCU_SCENE_SESSIONS_KEEP", "7")
    monkeypatch.setenv("MPCU_SCENE_SESSIONS_MAX_BYTES", "12345")
    settings = Settings()
    assert (settings.scene_sessions_keep, settings.scene_sessions_max_bytes) == (7, 12345)
    assert Settings.model_fields["scene_sessions_keep"].default == 20


# -- what a hostile client sends -----------------------------------------------------------------------------
def test_out_of_range_gui_values_are_clamped_or_refused(scene: SceneServer) -> None:
    client, session = connect(scene)
    with client:
        # 512 x 512 (the GUI's sliders stop at 64, the server did not): clamped to 64 x 64.
        restarts = gui_uuid(client, "GuiSliderMessage", "Restarts")
        before = send_value(client, "GuiSliderMessage", "Restarts", {"value": 512})
        assert "outside [1, 64]" in notification(client, "restarts 512", after=before)
        client.wait_for(lambda m: m.type == "GuiUpdateMessage" and m.body.get("uuid") == restarts
                        and m.body["updates"].get("value") == RESTARTS.high, after=before)
        plans = session.plans_done
        before = send_value(client, "GuiSliderMessage", "Iterations", {"value": 512})
        notification(client, "iterations 512", after=before)
        wait_until(lambda: session.plans_done > plans and session.panel.probe_config().iterations == 64)
        assert session.panel.probe_config().restarts == 64
        assert len(session.recorder.plans[-1].iterates) <= ITERATIONS.high  # the plan ran 64 iterations, not 512
        assert f"{gradient_budget(64, 64)} model transitions" in session.panel.status.content
        # Not finite, or not one of the choices: refused, and the input shows its last accepted value again.
        before = send_value(client, "GuiSliderMessage", "Step size", {"value": math.nan})
        notification(client, "step size is not finite", after=before)
        assert session.panel.probe_config().step_size == pytest.approx(0.2)
        before = send_value(client, "GuiDropdownMessage", "Planner", {"value": "fork-bomb"})
        notification(client, "unknown planner 'fork-bomb'", after=before)
        assert session.panel.planner.value == "gradient"
        before = send_value(client, "GuiDropdownMessage", "Scene", {"value": "mars"})
        notification(client, "unknown scene 'mars'", after=before)
        before = send_value(client, "GuiDropdownMessage", "Model", {"value": "m" * 100_000})
        notification(client, "unknown model 'mmmm", after=before)
        before = send_value(client, "GuiDropdownMessage", "Model", {"value": "../../etc"})
        notification(client, "unknown model '../../etc'", after=before)
        before = send_value(client, "GuiSliderMessage", "Time (s)", {"value": math.inf})
        notification(client, "time is not finite", after=before)
        assert session._env_name == "tower2d" and session._model_id == "default-tower2d"
        # A flood of clicks queues each change at most once while it waits.
        download = gui_uuid(client, "GuiButtonMessage", "Download session (.rrd)")
        before = client.count()
        for _ in range(200):
            client.send(_messages.GuiUpdateMessage(download, {"value": True}))
        client.wait_for(lambda m: m.type == "FileTransferStartDownload", after=before, timeout_s=TIMEOUT_S)
        time.sleep(1.0)
        assert sum(m.type == "FileTransferStartDownload" for m in client.messages[before:]) < 20
        # The session still plans as asked.
        drag_and_plan(client, session, np.array([10.0, 0.0, 10.0]))


def test_a_non_finite_gizmo_position_is_refused_at_the_input(scene: SceneServer) -> None:
    client, session = connect(scene)
    with client:
        plans, before = session.plans_done, client.count()
        client.drag((math.nan, 0.0, 0.2), owner=str(session.client.client_id))
        text = notification(client, "the dragged force is not finite", after=before)
        assert "curiosity" not in text
        time.sleep(0.3)
        assert session.plans_done == plans and "curiosity model" not in session.panel.status.content
        # Huge but finite: clamped to max_force in the dragged direction.
        client.drag((1e300, 0.0, 1e300), owner=str(session.client.client_id))
        wait_until(lambda: session.plans_done > plans)
        dragged = session.recorder.plans[-1].dragged
        assert np.linalg.norm(dragged) == pytest.approx(30.0)
        np.testing.assert_allclose(dragged / 30.0, np.array([1.0, 0.0, 1.0]) / math.sqrt(2), atol=1e-9)


# -- the model cache -----------------------------------------------------------------------------------------
def test_the_model_cache_reloads_a_checkpoint_changed_on_disk(tmp_path: Path) -> None:
    run = tmp_path / "run"
    shutil.copytree(default_run_dir("tower2d"), run)
    catalog = ModelCatalog(lambda env: [("m", "m")], lambda model_id, env: run)
    first = catalog.load("m", "tower2d")
    assert catalog.load("m", "tower2d") is first  # unchanged: served from the cache
    (run / "model.pt").write_bytes(b"corrupted")
    with pytest.raises(ModelLoadError, match="could not be loaded"):
        catalog.load("m", "tower2d")
    with pytest.raises(ModelLoadError):  # not the stale one either, the second time
        catalog.load("m", "tower2d")
    shutil.copy(default_run_dir("tower2d") / "model.pt", run / "model.pt")
    again = catalog.load("m", "tower2d")
    assert again is not first
    assert again.env == "tower2d"


def test_a_model_corrupted_after_loading_is_reported(scene: SceneServer) -> None:
    client, session = connect(scene)
    with client:
        send_value(client, "GuiDropdownMessage", "Model", {"value": "replaced-model"})
        wait_until(lambda: session.recorder.plans[-1].model == "replaced-model")  # loaded and planned with
        path = scene.catalog._resolver("replaced-model", "tower2d") / "model.pt"
        path.write_bytes(b"not a checkpoint any more")
        send_value(client, "GuiDropdownMessage", "Model", {"value": "default-tower2d"})
        wait_until(lambda: session._model_id == "default-tower2d")
        choose_model(client, "replaced-model", expect_error="could not be loaded")  # not the stale cached one
        assert session._model_id == "default-tower2d"

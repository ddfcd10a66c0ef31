"""Tests of app.recording against the real rerun SDK and CLI: valid .rrd files, columnar metrics, the live viewer
(a real train job's recording, read back: tests/test_recording_job.py)."""

from __future__ import annotations

import contextlib
import os
import re
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import mujoco
import numpy as np
import numpy.typing as npt
import pytest
import torch

from app.recording import (
    RecordingError,
    TrainRecorder,
    metric_entity_path,
    rpy_to_quaternion,
    verify_rrd,
)
from app.recording.trajectories import _link_poses, scene_shapes
from app.viewer import LiveViewer, rerun_cli
from mpcu.envs import make_env
from mpcu.sim import Simulator
from mpcu.state import quat_to_matrix, quat_to_rpy
from tests.servers import free_port, stop

Array = npt.NDArray[np.floating[Any]]

BOX_EDGE = 0.1
BALL_RADIUS = 0.08
CONTROL_DT = 0.05
CATEGORIES = (0, 1, 1, 1)
METRIC_KEYS = (
    "dynamics_loss", "heldout_dynamics_loss", "dynamics_pose_error", "heldout_dynamics_pose_error",
    "curiosity_loss", "heldout_curiosity_loss", "lr",
)  # fmt: skip


def port_open(port: int) -> bool:
    with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", port), timeout=0.5):
        return True
    return False


def listening_addresses(port: int) -> set[str]:
    """Local addresses of the TCP sockets listening on ``port`` (Linux /proc), e.g. ``{"127.0.0.1"}``."""
    found: set[str] = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        with contextlib.suppress(FileNotFoundError), open(table) as lines:
            next(lines)
            for line in lines:
                local, state = line.split()[1], line.split()[3]
                address, hex_port = local.split(":")
                if state == "0A" and int(hex_port, 16) == port:  # 0A: LISTEN
                    if len(address) == 8:
                        found.add(socket.inet_ntoa(bytes.fromhex(address)[::-1]))
                    else:
                        words = bytes.fromhex(address)
                        raw = b"".join(words[i : i + 4][::-1] for i in range(0, 16, 4))
                        found.add(socket.inet_ntop(socket.AF_INET6, raw))
    return found


def tower_states(n_times: int = 21) -> Array:
    """Two scenarios ``[2, T+1, 4, 13]``: a ball rolling along x into a stack of three boxes; the top box tilts."""
    t = np.arange(n_times) * CONTROL_DT
    states = np.zeros((2, n_times, 4, 13))
    for k, speed in enumerate((0.5, 1.5)):
        states[k, :, 0, 0] = -0.5 + speed * t
        states[k, :, 0, 2] = BALL_RADIUS
        states[k, :, 0, 3] = speed
        states[k, :, 0, 7] = speed * t / BALL_RADIUS  # rolling: pitch grows
        for i in range(3):
            states[k, :, 1 + i, 2] = BOX_EDGE / 2 + i * BOX_EDGE
        states[k, :, 3, 6] = 0.3 * t  # roll of the top box
        states[k, :, 3, 8] = 0.2 * k  # yaw
        states[k, :, :, 12] = CATEGORIES
    return states


def write_recording(path: Path, *, live_url: str | None = None, reports: int = 50, steps: int = 5000) -> None:
    with TrainRecorder(path, recording_id=f"test-{path.stem}", live_url=live_url) as recorder:
        for i in range(1, reports + 1):
            step = i * steps // reports
            metrics = {key: 1.0 / (1 + 0.01 * step) for key in METRIC_KEYS}
            metrics["lr"] = 1e-3 * (1 - step / (steps + 1))
            metrics["grad_norm"] = 0.5
            recorder.log_metrics(step, metrics)
        recorder.log_evaluation({"env": "tower3d", "cases": 20, "interaction_rate": 0.95, "topple_rate": 0.4})
        recorder.log_trajectories(tower_states(), make_env("tower3d"))


def rrd_print(path: Path, *extra: str) -> str:
    done = subprocess.run(
        [str(rerun_cli()), "rrd", "print", *extra, str(path)], capture_output=True, text=True, timeout=60, check=True
    )
    return done.stdout + done.stderr


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("rrd") / "recording.rrd"
    write_recording(path)
    return path


def test_metric_entity_paths() -> None:
    assert metric_entity_path("dynamics_loss") == "loss/dynamics"
    assert metric_entity_path("heldout_dynamics_loss") == "loss/heldout_dynamics"
    assert metric_entity_path("heldout_curiosity_loss") == "loss/heldout_curiosity"
    assert metric_entity_path("heldout_dynamics_pose_error") == "pose_error/heldout_dynamics"
    assert metric_entity_path("lr") == "lr"
    assert metric_entity_path("lr", phase="curiosity") == "lr/curiosity"  # each model's own schedule
    assert metric_entity_path("dynamics_loss", phase="dynamics") == "loss/dynamics"
    assert metric_entity_path("grad norm/x") == "metrics/grad_norm_x"


def test_rpy_to_quaternion_matches_the_state_layout() -> None:
    rng = np.random.default_rng(0)
    rpy = rng.uniform([-np.pi, -1.4, -np.pi], [np.pi, 1.4, np.pi], size=(64, 3))
    xyzw = rpy_to_quaternion(rpy)
    wxyz = xyzw[:, [3, 0, 1, 2]]
    np.testing.assert_allclose(quat_to_rpy(wxyz), rpy, atol=1e-9)
    roll, pitch, yaw = rpy[5]
    rx = np.array([[1, 0, 0], [0, np.cos(roll), -np.sin(roll)], [0, np.sin(roll), np.cos(roll)]])
    ry = np.array([[np.cos(pitch), 0, np.sin(pitch)], [0, 1, 0], [-np.sin(pitch), 0, np.cos(pitch)]])
    rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    np.testing.assert_allclose(quat_to_matrix(wxyz[5]), rz @ ry @ rx, atol=1e-9)


def test_recording_passes_verify_and_lists_every_entity(recording: Path) -> None:
    assert recording.stat().st_size > 0
    verify_rrd(recording)
    listing = rrd_print(recording)
    for entity in (
        "/loss/dynamics", "/loss/heldout_dynamics", "/loss/curiosity", "/loss/heldout_curiosity",
        "/pose_error/dynamics", "/pose_error/heldout_dynamics", "/lr", "/metrics/grad_norm",
        "/evaluation/interaction_rate", "/evaluation/summary",
        "/scenarios/0/ball", "/scenarios/0/ball/ball", "/scenarios/0/ball_path", "/scenarios/0/box0/box0",
        "/scenarios/1/box2", "/scenarios/1/world/floor",
    ):  # fmt: skip
        assert entity + " " in listing, f"{entity} missing from rrd print:\n{listing}"
    assert "/scenarios/0/joints" not in listing and "/scenarios/0/links" not in listing  # a tower has no arm


def test_bodies_are_drawn_from_the_scenes_rows_and_mjmodel() -> None:
    shapes = scene_shapes(make_env("tower3d"))
    assert shapes.row_names == ("ball", "box0", "box1", "box2") and shapes.joints == () and shapes.links == ()
    ball, box = shapes.bodies[0][1][0], shapes.bodies[1][1][0]
    assert ball.kind == "sphere" and ball.size[0] == pytest.approx(BALL_RADIUS)
    assert box.kind == "box" and box.size == pytest.approx((BOX_EDGE / 2,) * 3)
    assert [g.kind for g in shapes.world] == ["plane"]
    arm = scene_shapes(make_env("arm2d"))
    assert [shapes_of[0] for shapes_of in arm.bodies] == [2]  # the sphere row; the joints are not bodies
    assert [r for r, _ in arm.joints] == [0, 1]
    assert {name: [g.kind for g in geoms] for name, geoms in arm.links} == {"link1": ["capsule"], "link2": ["capsule"]}
    assert sorted(g.kind for g in arm.world) == ["cylinder", "plane"]


def test_an_arm_trajectory_draws_its_links_where_mujoco_had_them(tmp_path: Path) -> None:
    env = make_env("arm2d")
    layout = env.sample_layouts(2, generator=np.random.default_rng(0))
    qpos, qvel = env.initial_qpos_qvel(layout)
    action = env.action_space.sample(2, generator=torch.Generator().manual_seed(0), dtype=torch.float64).numpy()
    with Simulator(env, nthread=1) as sim:
        rollouts = sim.run(qpos, qvel, action)
    shapes = scene_shapes(env)
    pos, quat = _link_poses(shapes, rollouts.states[1])
    model = env.model
    data = mujoco.MjData(model)
    link2 = model.body("link2").id
    for t in (0, 10, rollouts.states.shape[1] - 1):
        data.qpos[:] = rollouts.qpos[1, t]
        mujoco.mj_kinematics(model, data)
        np.testing.assert_allclose(pos[1, t], data.xpos[link2], atol=1e-9)
        np.testing.assert_allclose(np.abs(quat[1, t] @ data.xquat[link2]), 1.0, atol=1e-9)
    path = tmp_path / "arm.rrd"
    with TrainRecorder(path, recording_id="arm") as recorder:
        recorder.log_trajectories(rollouts.states, env)
    verify_rrd(path)
    listing = rrd_print(path)
    for entity in ("/scenarios/0/sphere", "/scenarios/0/sphere/sphere", "/scenarios/1/links/link1",
                   "/scenarios/1/links/link2/link2", "/scenarios/0/joints/shoulder", "/scenarios/0/joints/elbow",
                   "/scenarios/0/world/table", "/scenarios/0/world/base"):
        assert entity + " " in listing, f"{entity} missing from rrd print:\n{listing}"
    assert "/scenarios/0/shoulder " not in listing  # a joint row is not drawn as a body


def chunk_rows(listing: str, entity: str) -> list[int]:
    """Rows of each data chunk of ``entity`` in ``rerun rrd print`` output (``Chunk(..) with N rows (..) - /e``)."""
    pattern = re.compile(rf"^Chunk\(\S+\) with (\d+) rows? \(.*?\) - {re.escape(entity)} - data columns: \[(.*)\]$")
    return [int(m[1]) for line in listing.splitlines() if (m := pattern.match(line)) and "Scalars:scalars" in m[2]]


def test_losses_are_written_as_columns(recording: Path) -> None:
    """Each loss history of 50 reports is one chunk of 50 rows (one chunk per flush), not 50 one-row chunks."""
    listing = rrd_print(recording)
    for entity in ("/loss/dynamics", "/loss/heldout_curiosity", "/lr"):
        assert chunk_rows(listing, entity) == [50], listing


def test_reports_are_flushed_when_the_interval_has_passed(tmp_path: Path) -> None:
    path = tmp_path / "flushy.rrd"
    with TrainRecorder(path, recording_id="flushy", flush_interval_s=0.0) as recorder:
        for step in range(10):
            recorder.log_metrics(step, {"dynamics_loss": 1.0 / (step + 1)})
    verify_rrd(path)
    assert chunk_rows(rrd_print(path), "/loss/dynamics") == [1] * 10


def test_unreachable_live_server_still_writes_the_file(tmp_path: Path) -> None:
    path = tmp_path / "offline.rrd"
    url = f"rerun+http://127.0.0.1:{free_port()}/proxy"
    start = time.monotonic()
    with TrainRecorder(path, recording_id="offline", live_url=url) as recorder:
        assert not recorder.live
        recorder.log_metrics(100, {"dynamics_loss": 0.5})
    assert time.monotonic() - start < 5
    verify_rrd(path)
    assert chunk_rows(rrd_print(path), "/loss/dynamics") == [1]


def test_bad_inputs_are_rejected(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="live_url"):
        TrainRecorder(tmp_path / "x.rrd", recording_id="x", live_url="http://127.0.0.1:1/")
    recorder = TrainRecorder(tmp_path / "y.rrd", recording_id="y")
    with pytest.raises(ValueError, match=r"\[K, T\+1, N, 13\]"):
        recorder.log_trajectories(np.zeros((2, 3, 13)), make_env("tower3d"))
    with pytest.raises(ValueError, match="the scene has 3 rows"):
        recorder.log_trajectories(tower_states(), make_env("arm2d"))
    recorder.close()
    recorder.close()
    with pytest.raises(RuntimeError, match="closed"):
        recorder.log_metrics(1, {"dynamics_loss": 1.0})
    verify_rrd(tmp_path / "y.rrd")


def test_verify_rrd_rejects_a_broken_file(tmp_path: Path) -> None:
    broken = tmp_path / "broken.rrd"
    broken.write_bytes(b"not a recording at all")
    with pytest.raises(RecordingError, match="verify"):
        verify_rrd(broken)
    with pytest.raises(RecordingError, match="no recording"):
        verify_rrd(tmp_path / "missing.rrd")


def received_by_proxy(grpc_url: str, entity: str, folder: Path, *, timeout_s: float = 15.0) -> list[int]:
    """Rows of ``entity``'s scalar chunks that the proxy at ``grpc_url`` serves to a late reader (``rerun download``).

    The download streams until stopped, so it is stopped by its PID once the chunks show up (or at the timeout).
    """
    reader = subprocess.Popen(
        [str(rerun_cli()), "download", "--output-dir", str(folder), grpc_url],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env={**os.environ, "CI": "1"},
    )
    rows: list[int] = []
    try:
        deadline = time.monotonic() + timeout_s
        while not rows and time.monotonic() < deadline:
            time.sleep(0.2)
            for part in folder.glob("*.rrd"):
                rows = chunk_rows(rrd_print(part, "--continue-on-error=true"), entity)
    finally:
        stop(reader)
    return rows


@pytest.fixture
def viewer() -> Iterator[LiveViewer]:
    live = LiveViewer(grpc_port=free_port(), web_port=free_port())
    live.start()
    try:
        yield live
    finally:
        live.stop()


def test_live_viewer_serves_the_web_viewer_on_loopback_only(viewer: LiveViewer, tmp_path: Path) -> None:
    pid = viewer.pid
    assert pid is not None and viewer.running
    assert viewer.grpc_url == f"rerun+http://127.0.0.1:{viewer.grpc_port}/proxy"
    assert viewer.web_url.startswith(f"http://127.0.0.1:{viewer.web_port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1")
    for port in (viewer.grpc_port, viewer.web_port):
        assert listening_addresses(port) == {"127.0.0.1"}
    with httpx.Client(timeout=10, trust_env=False) as client:
        for url in (viewer.web_url, f"http://127.0.0.1:{viewer.web_port}/"):
            response = client.get(url)
            assert response.status_code == 200, url
            assert "<html" in response.text.lower()

    path = tmp_path / "live.rrd"
    write_recording(path, live_url=viewer.grpc_url, reports=20)
    verify_rrd(path)
    assert chunk_rows(rrd_print(path), "/loss/dynamics") == [20]
    downloads = tmp_path / "downloaded"
    downloads.mkdir()
    assert received_by_proxy(viewer.grpc_url, "/loss/dynamics", downloads) == [20]
    assert viewer.running, viewer.output()

    viewer.stop()
    assert not viewer.running and viewer.pid is None
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)
    assert not port_open(viewer.grpc_port) and not port_open(viewer.web_port)
    viewer.stop()


def test_live_server_that_dies_mid_run_costs_the_file_nothing(viewer: LiveViewer, tmp_path: Path) -> None:
    path = tmp_path / "orphan.rrd"
    with TrainRecorder(path, recording_id="orphan", live_url=viewer.grpc_url, close_timeout_s=1.0) as recorder:
        assert recorder.live
        recorder.log_metrics(100, {"dynamics_loss": 0.5})
        recorder.flush()
        viewer.stop()
        recorder.log_metrics(200, {"dynamics_loss": 0.4})
        start = time.monotonic()
    assert time.monotonic() - start < 12  # close_timeout_s + rerun's own 5 s last connection attempt
    verify_rrd(path)
    assert sum(chunk_rows(rrd_print(path), "/loss/dynamics")) == 2


def test_live_viewer_refuses_a_taken_port() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        live = LiveViewer(grpc_port=taken.getsockname()[1], web_port=free_port())
        with pytest.raises(RecordingError, match="already in use"):
            live.start()
        assert live.pid is None


VIEWER_OWNER = """
import sys, time
from app.viewer import LiveViewer
viewer = LiveViewer(grpc_port=int(sys.argv[1]), web_port=int(sys.argv[2]), die_with_parent=True).start()
print(viewer.pid, flush=True)
time.sleep(60)
"""


def alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie, dead but not yet reaped by its new parent, does not)."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except FileNotFoundError:
        return False
    return "\nState:\tZ" not in status


@pytest.mark.skipif(sys.platform != "linux", reason="PR_SET_PDEATHSIG is Linux-only")
def test_die_with_parent_stops_the_viewer_when_its_owner_is_killed() -> None:
    grpc_port, web_port = free_port(), free_port()
    owner = subprocess.Popen(
        [sys.executable, "-c", VIEWER_OWNER, str(grpc_port), str(web_port)],
        stdout=subprocess.PIPE,
        text=True,
        cwd=Path(__file__).parent.parent,
    )
    pid: int | None = None
    try:
        assert owner.stdout is not None
        pid = int(owner.stdout.readline())
        assert alive(pid) and port_open(grpc_port)
        os.kill(owner.pid, signal.SIGKILL)
        owner.wait()
        deadline = time.monotonic() + 10
        while alive(pid) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not alive(pid)
        # The kernel may finish tearing the listeners down a moment after the process is gone.
        while (port_open(grpc_port) or port_open(web_port)) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not port_open(grpc_port) and not port_open(web_port)
    finally:
        if owner.poll() is None:
            os.kill(owner.pid, signal.SIGKILL)
            owner.wait()
        if pid is not None and alive(pid):
            os.kill(pid, signal.SIGKILL)

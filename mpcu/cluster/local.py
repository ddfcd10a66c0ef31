"""A real Ray cluster on this machine's loopback: a head and worker nodes joined by ``ray start --address``.

What the tests and ``mpcu bench --section ray`` run on (``ray.cluster_utils`` starts its nodes in the driver's
process; these are separate ``ray start`` nodes, as on a real cluster). Each node is one ``ray start --block``
process group (:mod:`mpcu.cluster._ray_node`), started in its own session and
stopped by its PID (SIGTERM to the group, then SIGKILL): nothing else on the machine is touched. Each node has
``num_cpus`` CPUs and a custom resource named after it (``head``, ``worker``), so a test sees where a task ran.
Usage statistics are off, token authentication is on with a fresh token, every port is picked free, and nothing
binds beyond 127.0.0.1 (:func:`listening_beyond_loopback` checks it).
"""

from __future__ import annotations

import contextlib
import os
import re
import secrets
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

NODE = "mpcu.cluster._ray_node"
"""The ``ray start`` wrapper every node runs (``python -m``)."""


def free_port() -> int:
    with contextlib.closing(socket.socket()) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _ports(n: int) -> list[int]:
    """``n`` distinct free ports (a range of workers' ports is taken from a free port upwards)."""
    out: list[int] = []
    while len(out) < n:
        p = free_port()
        if p not in out:
            out.append(p)
    return out


class RayCluster:
    """A head and ``workers`` worker nodes of ``num_cpus`` CPUs each (see the module docstring)."""

    def __init__(self, *, workers: int = 1, num_cpus: int = 1, start_timeout_s: float = 90.0) -> None:
        """``workers`` worker nodes beside the head; ``num_cpus`` CPUs each (the nodes share this machine's cores)."""
        self.token = secrets.token_hex(16)
        self.temp_dir = Path(tempfile.mkdtemp(prefix="mpcu-ray-", dir="/tmp"))  # short: unix socket paths
        self.num_cpus, self.workers, self.start_timeout_s = num_cpus, workers, start_timeout_s
        self.port = free_port()
        self.address = f"127.0.0.1:{self.port}"
        self.nodes: dict[str, subprocess.Popen[bytes]] = {}

    @property
    def env(self) -> dict[str, str]:
        """The environment a driver process of this cluster needs (:func:`driver_env` over this one's)."""
        return {**os.environ, **driver_env(self.token)}

    def _start_node(self, name: str, args: list[str]) -> None:
        ports = _ports(2)
        # As a module, not a path: a path would put this folder first on sys.path, where ray.py is not Ray.
        cmd = [sys.executable, "-m", NODE, "start", "--block", "--disable-usage-stats", "--node-ip-address=127.0.0.1",
               f"--num-cpus={self.num_cpus}", f'--resources={{"{name}": 1}}',
               f"--dashboard-agent-listen-port={ports[0]}", f"--metrics-export-port={ports[1]}", *args]
        log = open(self.temp_dir / f"{name}.log", "wb")  # noqa: SIM115 - the node's lifetime
        # A node joins (driver_env's flag is a driver's); on SIGTERM it stops at once: Ray would first drain the node
        # for up to 30 s (for Serve's in-flight requests, which a loopback cluster has none of), and stop() waits.
        env = {**self.env, "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "1", "RAY_GRACEFUL_SHUTDOWN_DRAIN_TIMEOUT_S": "0"}
        self.nodes[name] = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env,
                                            start_new_session=True)

    def start(self) -> RayCluster:
        head_ports = _ports(2)
        # No --ray-client-server-port: the minimal `ray` (the extra) has no client server and refuses the flag.
        self._start_node("head", ["--head", f"--port={self.port}", f"--temp-dir={self.temp_dir}",
                                  "--include-dashboard=false",
                                  f"--node-manager-port={head_ports[0]}", f"--object-manager-port={head_ports[1]}"])
        self.wait_for_nodes(1)
        # One at a time: worker nodes starting together in the head's session folder pick the same names for
        # their object store socket and logs (Ray numbers them by what is there), and the second one dies.
        for i in range(self.workers):
            name = "worker" if i == 0 else f"worker{i}"
            self._start_node(name, [f"--address={self.address}"])
            self.wait_for_nodes(2 + i)
        return self

    def alive_nodes(self) -> int:
        """How many nodes the cluster's GCS says are alive (asked in a fresh interpreter, as a driver would)."""
        probe = ("import ray, sys; ray.init(address=sys.argv[1], logging_level='ERROR', log_to_driver=False); "
                 "print('alive nodes:', sum(n['Alive'] for n in ray.nodes()), flush=True)")
        try:
            out = subprocess.run([sys.executable, "-c", probe, self.address], env=self.env, capture_output=True,
                                 text=True, timeout=60)
        except subprocess.TimeoutExpired:
            return 0
        # Ray's driver may print cluster events (a node marked dead) on the same stdout: read only the answer.
        found = re.search(r"^alive nodes: (\d+)$", out.stdout, re.MULTILINE)
        return int(found.group(1)) if out.returncode == 0 and found else 0

    def wait_for_nodes(self, n: int, *, exact: bool = False) -> None:
        """Until the GCS counts ``n`` alive nodes (at least ``n``; ``exact``: a killed node counted dead too)."""
        deadline = time.monotonic() + self.start_timeout_s
        while time.monotonic() < deadline:
            dead = [name for name, p in self.nodes.items() if p.poll() is not None]
            if dead:
                raise RuntimeError(f"ray node {dead[0]} exited: see {self.temp_dir / (dead[0] + '.log')}")
            alive = self.alive_nodes()
            if alive == n or (alive > n and not exact):
                return
            time.sleep(1.0)
        raise TimeoutError(f"the Ray cluster did not reach {n} nodes in {self.start_timeout_s:.0f} s")

    def kill_node(self, name: str) -> None:
        """SIGKILL one node's whole process group (its raylet and workers), as a lost machine would."""
        proc = self.nodes.pop(name)
        tree = group_pids([proc.pid])
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        _kill(tree)
        proc.wait(timeout=10)

    def add_worker(self, name: str) -> None:
        """Start (or, after :meth:`kill_node`, restart) worker node ``name`` and wait until it has joined."""
        if name in self.nodes:
            raise ValueError(f"node {name} is running")
        self.wait_for_nodes(len(self.nodes), exact=True)  # a node killed before counted dead first
        self._start_node(name, [f"--address={self.address}"])
        self.wait_for_nodes(len(self.nodes), exact=True)

    def stop(self) -> None:
        """SIGTERM each node's process group, then SIGKILL what is left after a few seconds; workers first."""
        for name in sorted(self.nodes, key=lambda n: n == "head"):
            proc = self.nodes.pop(name)
            tree = group_pids([proc.pid])
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGTERM)
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(timeout=10)
            # The group, and the task workers a raylet starts in groups of their own, may outlive the leader by a
            # moment: make sure none of this node's processes is left.
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(proc.pid, signal.SIGKILL)
            _kill(tree)


def driver_env(token: str) -> dict[str, str]:
    """What a driver process of a loopback cluster needs: the token, usage stats off, loopback addresses kept."""
    # RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 makes a driver keep 127.0.0.1 as its own address instead of the machine's
    # outward one (a driver starts no node, so the flag's other effect, refusing to join as a node, is moot).
    return {"RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": token, "RAY_USAGE_STATS_ENABLED": "0",
            "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}


def listening_beyond_loopback(pids: set[int] | None = None) -> list[str]:
    """Listening TCP sockets bound to anything but 127.0.0.1 (``ss -ltnp`` lines), of ``pids`` if given."""
    out = subprocess.run(["ss", "-ltnpH"], capture_output=True, text=True, check=True).stdout
    bad = []
    for line in out.splitlines():
        local = line.split()[3]
        if local.startswith(("127.0.0.1:", "[::ffff:127.0.0.1]:")):
            continue
        if pids is not None and not any(f"pid={p}," in line for p in pids):
            continue
        bad.append(line)
    return bad


def group_pids(leaders: list[int]) -> set[int]:
    """The ``leaders`` and every live descendant of theirs (a node's GCS, raylet, agents and its task workers)."""
    out = subprocess.run(["ps", "-e", "-o", "pid=,ppid="], capture_output=True, text=True, check=True).stdout
    children: dict[int, list[int]] = {}
    for line in out.splitlines():
        pid, ppid = (int(v) for v in line.split())
        children.setdefault(ppid, []).append(pid)
    found, todo = set(), list(leaders)
    while todo:
        pid = todo.pop()
        if pid not in found:
            found.add(pid)
            todo.extend(children.get(pid, []))
    return found


def _kill(pids: set[int]) -> None:
    for pid in pids:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.kill(pid, signal.SIGKILL)


@contextlib.contextmanager
def ray_cluster(*, workers: int = 1, num_cpus: int = 1) -> Iterator[RayCluster]:
    """A started :class:`RayCluster`, stopped on exit."""
    cluster = RayCluster(workers=workers, num_cpus=num_cpus)
    try:
        yield cluster.start()
    finally:
        cluster.stop()

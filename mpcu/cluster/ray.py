"""Connecting to a Ray cluster: the one place that imports Ray, lazily, with a one-line install hint.

``address`` is a running cluster's GCS address (``HOST:PORT``, what ``ray start --head`` prints), ``"auto"``
(the cluster this machine's ``ray start`` joined), or ``None``: a private local Ray on this machine's cores,
started for this process and stopped with it. A cluster with token authentication (Ray's default since 2.61)
needs its token in ``RAY_AUTH_TOKEN`` (or ``RAY_AUTH_TOKEN_PATH``) on every node and on this driver.
"""

from __future__ import annotations

import importlib
import os
import socket
from types import ModuleType
from typing import Any

INSTALL_HINT = "Ray is not installed: pip install 'mpcu-lab[ray]'"
"""What every ``--ray`` path says when ``import ray`` fails."""


class RayUnavailable(RuntimeError):
    """Ray is not installed, or the cluster cannot be reached (one line saying which and what to do)."""


def require_ray() -> ModuleType:
    """The ``ray`` module, or :class:`RayUnavailable` with :data:`INSTALL_HINT`."""
    try:
        return importlib.import_module("ray")
    except ImportError as exc:
        raise RayUnavailable(INSTALL_HINT) from exc


def connect(address: str | None) -> ModuleType:
    """``ray``, initialised on ``address`` (the module docstring) unless this process already is.

    Usage statistics stay off and workers' output stays in their logs, not on this driver's terminal.

    Raises:
        RayUnavailable: Ray is missing, or nothing answers at ``address``.
    """
    ray = require_ray()
    if ray.is_initialized():
        return ray
    _check_reachable(address)
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    options: dict[str, Any] = {"logging_level": "ERROR", "log_to_driver": False}
    try:
        ray.init(address=address, **options)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        where = address or "a local Ray"
        raise RayUnavailable(f"cannot connect to the Ray cluster at {where}: {str(exc).splitlines()[0]}") from exc
    return ray


def _check_reachable(address: str | None, timeout_s: float = 5.0) -> None:
    """:class:`RayUnavailable` at once when nothing listens at a ``HOST:PORT`` address (``ray.init`` would retry
    such an address for ever); ``None`` and ``auto`` are left to Ray."""
    if (why := unreachable(address, timeout_s)) is not None:
        raise RayUnavailable(f"cannot connect to the Ray cluster at {address}: nothing answers there ({why})")


def unreachable(address: str | None, timeout_s: float = 5.0) -> str | None:
    """Why nothing listens at a ``HOST:PORT`` address (a TCP connect, within ``timeout_s``), or ``None`` when
    something does or the address is not ``HOST:PORT`` (``None``, ``auto``)."""
    if not address or address == "auto" or "://" in address:
        return None
    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit():
        return None
    try:
        socket.create_connection((host.strip("[]") or "127.0.0.1", int(port)), timeout=timeout_s).close()
    except OSError as exc:
        return exc.strerror or type(exc).__name__
    return None


def head_address(ray: ModuleType) -> str:
    """The ``HOST:PORT`` of the head (its GCS) of the cluster this process is connected to."""
    return str(ray.get_runtime_context().gcs_address)


class NoNodeFits(ValueError):
    """No alive node of the cluster has what a task asks for: it would wait for ever (one line naming the ask)."""


def check_fits(ray: ModuleType, *, num_cpus: float = 1, num_gpus: float = 0,
               resources: dict[str, float] | None = None) -> None:
    """:class:`NoNodeFits` unless some alive node has ``num_cpus`` CPUs, ``num_gpus`` GPUs and every custom resource
    in ``resources`` (Ray would leave such a task pending, silently, until a node that fits joins). On an autoscaling
    cluster, keep one node that fits up (``min_workers >= 1``)."""
    need = {k: float(v) for k, v in {"CPU": num_cpus, "GPU": num_gpus, **(resources or {})}.items() if v}
    nodes = [n.get("Resources", {}) for n in ray.nodes() if n.get("Alive")]
    if any(all(float(have.get(k, 0)) >= v for k, v in need.items()) for have in nodes):
        return
    ask = ", ".join(f"{k} {v:g}" for k, v in need.items())
    largest = {k: max((float(h.get(k, 0)) for h in nodes), default=0.0) for k in need}
    told = ", ".join(f"{k} {v:g}" for k, v in largest.items())
    raise NoNodeFits(f"no node of the Ray cluster has {ask} (its {len(nodes)} alive nodes have at most {told}): "
                     "its tasks would never start")

"""Lab settings from the environment (prefix ``MPCU_``), with a cached getter tests can override."""

from __future__ import annotations

import functools
import ipaddress
import json
from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict


class Settings(BaseSettings):
    """Every knob of the lab server; ``MPCU_<NAME>`` sets ``<name>``."""

    model_config = SettingsConfigDict(env_prefix="MPCU_", extra="ignore")

    data_dir: Path = Path("lab-data")
    """SQLite database and one artifact folder per job."""
    host: str = "127.0.0.1"
    """Bind address of the API, the 3-D scene and the rerun viewer; anything but loopback requires ``token``
    (or ``allow_open``)."""
    public_host: str | None = None
    """Host name browsers use in links to the scene and viewer ports (default: the bind address, or 127.0.0.1
    when binding every interface, as in a container with published ports)."""
    allow_open: bool = False
    """Serve beyond loopback without a token: anyone who reaches the port can start jobs. For a local demo only."""
    port: Annotated[int, Field(ge=1, le=65535)] = 8000
    viser_port: Annotated[int, Field(ge=0, le=65535)] = 8080
    """The 3-D scene (viser) port; when taken, the next free one is used (0: any free port)."""
    scene_enabled: bool = True
    """Serve the interactive 3-D scene (viser)."""
    rerun_port: Annotated[int, Field(ge=0, le=65535)] = 0
    """The rerun gRPC proxy's port, on 127.0.0.1 only: the lab's own writers (train jobs, the scene) stream here;
    browsers read the stream through ``rerun_web_port``. 0 (the default): a free port, so no web page can aim a
    DNS-rebinding attack at a known one (the proxy checks no ``Host``)."""
    rerun_web_port: Annotated[int, Field(ge=1, le=65535)] = 9090
    """The rerun web viewer's port, and its live stream's (read-only), behind the lab's access checks."""
    rerun_enabled: bool = True
    """Serve the live rerun viewer (recordings are written to .rrd either way)."""
    # -- access --
    token: str | None = None
    """The lab's secret, required by every port (API, 3-D scene, rerun viewer; not ``/healthz``) as
    ``Authorization: Bearer <token>``, or as the cookie a visit to ``/?token=<token>`` sets; required when not
    bound to loopback (see ``app/security.py``)."""
    allowed_hosts: Annotated[list[str], NoDecode] = []
    """Host names the lab answers to (the ``Host`` header, port ignored) besides the bind address, ``public_host``,
    localhost, 127.0.0.1 and [::1]; ``.example.com`` allows its subdomains, ``*`` any host. Comma-separated or a
    JSON list. Binding every interface with a token and neither this nor ``public_host`` accepts any host name."""

    @field_validator("allowed_hosts", mode="before")
    @classmethod
    def _split_hosts(cls, value: object) -> object:
        if isinstance(value, str):
            text = value.strip()
            return json.loads(text) if text.startswith("[") else [h.strip() for h in text.split(",") if h.strip()]
        return value
    # -- end access --
    paused: bool = False
    """Accept and queue jobs but start none (maintenance; API fuzzing)."""
    max_concurrent_jobs: Annotated[int, Field(ge=1, le=64)] = 1
    """Jobs running at once; the rest queue."""
    # -- executor --
    executor: Literal["local", "ray"] = "local"
    """Where job attempts run (:mod:`app.jobs.executors`): ``local``, a worker process by the server, or ``ray``, one
    Ray task per attempt on the cluster at ``ray_address`` (needs ``pip install 'mpcu-lab[ray]'``). With ``ray``,
    ``data_dir`` must be shared storage that every node sees at the same path (NFS or the like, with working file
    locks): workers read their job from its SQLite store and write progress, end states and artifacts there; every
    node needs the lab installed (same version); live rerun streaming reaches only tasks on the lab's own machine."""
    ray_address: str | None = None
    """The Ray cluster with ``executor=ray``: its GCS address (``HOST:PORT``), ``auto`` (the cluster this machine's
    ``ray start`` joined), or unset for a private local Ray started with the lab. A token-authenticated cluster needs
    ``RAY_AUTH_TOKEN`` in the lab's environment too."""
    ray_resources: Annotated[dict[str, Annotated[float, Field(ge=0)]], NoDecode] = {}
    """What each job's Ray task asks for, a JSON object: ``CPU`` (default 1) and ``GPU`` are Ray's ``num_cpus`` and
    ``num_gpus``, any other key a custom resource (``{"worker": 1}`` runs jobs only on nodes that offer it)."""

    @field_validator("ray_resources", mode="before")
    @classmethod
    def _parse_resources(cls, value: object) -> object:
        if isinstance(value, str):
            try:
                return json.loads(value) if value.strip() else {}
            except ValueError:
                raise ValueError(f"expected a JSON object such as {{\"worker\": 1}}, got {value[:80]!r}") from None
        return value
    max_scenarios: Annotated[int, Field(ge=1)] = 200_000
    """Largest ``n`` a generate or train job may ask for."""
    max_steps: Annotated[int, Field(ge=1)] = 200_000
    """Largest ``steps``/``curiosity_steps`` of a train job."""
    max_episodes: Annotated[int, Field(ge=1)] = 5_000
    """Largest ``episodes`` of an evaluate job."""
    max_body_bytes: Annotated[int, Field(ge=1024)] = 64 * 1024
    """Request bodies past this are refused (413)."""
    cors_origins: list[str] = []
    """Origins allowed by CORS; empty (the default) means CORS closed."""
    # -- robustness --
    max_queued_jobs: Annotated[int, Field(ge=1)] = 100
    """Jobs that may wait in the queue; past this ``POST /api/jobs`` answers 429."""
    max_event_streams: Annotated[int, Field(ge=1)] = 1000
    """Server-sent-event streams open at once; past this a new one answers 503."""
    event_stream_max_s: Annotated[float, Field(gt=0)] = 3600.0
    """An event stream ends after this long (browsers' EventSource reconnects by itself)."""
    event_send_timeout_s: Annotated[float, Field(gt=0)] = 10.0
    """A client whose event stream does not drain within this is disconnected."""
    body_timeout_s: Annotated[float, Field(gt=0)] = 30.0
    """A request body must arrive within this (408 otherwise)."""
    header_timeout_s: Annotated[float, Field(gt=0)] = 10.0
    """A request's headers must arrive within this of its first byte or of the connection (408 and close)."""
    min_free_bytes: Annotated[int, Field(ge=0)] = 1 << 20
    """Below this much free space under ``data_dir``, new work is refused (507) and ``/healthz`` is degraded."""
    # -- scene --
    scene_sessions_keep: Annotated[int, Field(ge=0)] = 20
    """Session recordings (``.rrd``) kept in ``data_dir/scene-sessions``: saving one deletes the oldest past
    this (0 saves none)."""
    scene_sessions_max_bytes: Annotated[int, Field(ge=0)] = 256 * 1024 * 1024
    """Total size of the kept session recordings: saving one deletes the oldest past this (the newest stays)."""

    @property
    def link_host(self) -> str:
        """The host part of links the lab hands to browsers."""
        if self.public_host:
            return self.public_host
        return "127.0.0.1" if self.host in ("0.0.0.0", "::", "") else self.host

    @property
    def open_without_token(self) -> bool:
        """True when the bind address is not loopback, no token is set and ``allow_open`` does not allow it."""
        return not is_loopback(self.host) and not self.token and not self.allow_open

    @property
    def db_path(self) -> Path:
        return self.data_dir / "lab.sqlite3"

    @property
    def jobs_dir(self) -> Path:
        return self.data_dir / "jobs"


def is_loopback(host: str) -> bool:
    """Whether ``host`` (a name or an address) is this machine's loopback."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


@functools.cache
def get_settings() -> Settings:
    """The process's settings (tests override via ``app.dependency_overrides`` or env + cache_clear)."""
    return Settings()

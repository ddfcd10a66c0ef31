"""Lab settings from the environment (prefix ``MPCU_``), with a cached getter tests can override."""

from __future__ import annotations

import functools
import ipaddress
from pathlib import Path
from typing import Annotated

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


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
    rerun_port: Annotated[int, Field(ge=1, le=65535)] = 9876
    """The rerun gRPC server port (recordings stream here)."""
    rerun_web_port: Annotated[int, Field(ge=1, le=65535)] = 9090
    """The rerun web viewer port."""
    rerun_enabled: bool = True
    """Serve the live rerun viewer (recordings are written to .rrd either way)."""
    token: str | None = None
    """Bearer token required on mutating requests (required when not bound to loopback)."""
    paused: bool = False
    """Accept and queue jobs but start none (maintenance; API fuzzing)."""
    max_concurrent_jobs: Annotated[int, Field(ge=1, le=64)] = 1
    """Jobs running at once; the rest queue."""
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

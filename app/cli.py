"""The ``mpcu`` console script: the core's commands, ``mpcu serve`` (the lab server), ``explore``'s rerun recording.

The core's CLI (``python -m mpcu``) never imports the web layer; this wrapper adds ``serve``.
"""

from __future__ import annotations

import argparse
import contextlib
import socket
import sys
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING
from urllib.parse import quote

from mpcu import cli as core_cli

if TYPE_CHECKING:
    import uvicorn

    from app.lab import Lab

STARTUP_FAILURE = 3
"""Exit status when the server did not start (uvicorn's)."""


def build_parser() -> argparse.ArgumentParser:
    """The console script's parser: the core's commands (:func:`mpcu.cli.build_parser`) plus ``serve``."""
    parser = core_cli.build_parser()
    # argparse has no public handle on a parser's subcommands, nor a second add_subparsers: take its own.
    commands = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    s = commands.add_parser("serve", help="start the lab: dashboard, 3-D scene, rerun, API",
                            description="Start the lab server (FastAPI + uvicorn): the dashboard and its API, the 3-D "
                            "scene and the live rerun viewer, each on its port; settings from MPCU_* (README). It "
                            "prints every page's URL once it is up.")
    s.add_argument("--host", help="bind address (default MPCU_HOST, else 127.0.0.1)")
    s.add_argument("--port", type=_port, help="the dashboard's and the API's port (default MPCU_PORT, else 8000)")
    return parser


def _port(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a port number, got {text!r}") from None
    if not 1 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"expected a port from 1 to 65535, got {value}")
    return value


def serve(args: argparse.Namespace) -> int:
    """``mpcu serve [--host H] [--port P]``: run the lab with uvicorn (settings from ``MPCU_*``); once it is up,
    print the URL of every page (:func:`ready_lines`)."""
    import os

    import uvicorn
    from pydantic import ValidationError

    from app.settings import get_settings, is_loopback

    try:
        settings = get_settings()
    except ValidationError as exc:
        first = exc.errors()[0]
        name, *within = (str(part) for part in first["loc"])  # a list's index, a JSON object's key
        where = f" (at {'.'.join(within)})" if within else ""
        sys.stderr.write(f"mpcu: error: MPCU_{name.upper()}{where}: {first['msg']}\n")
        return core_cli.EXIT_USAGE
    args.host = settings.host if args.host is None else args.host
    args.port = settings.port if args.port is None else args.port
    if not is_loopback(args.host) and not settings.token and not settings.allow_open:
        sys.stderr.write("mpcu: error: binding beyond loopback needs MPCU_TOKEN (mutating requests require it)"
                         " or MPCU_ALLOW_OPEN=1 for a local demo\n")
        return core_cli.EXIT_USAGE
    os.environ["MPCU_HOST"], os.environ["MPCU_PORT"] = args.host, str(args.port)
    get_settings.cache_clear()
    from app import lock

    try:
        # Held for the life of the process; the app's start-up takes the same hold again (re-entrant).
        lock.acquire(settings.data_dir, holder={"url": f"http://{get_settings().link_host}:{args.port}/"})
    except lock.DataDirBusyError as exc:
        sys.stderr.write(f"mpcu: error: {exc}; stop it first, or set MPCU_DATA_DIR to another directory\n")
        return core_cli.EXIT_USAGE
    if settings.executor == "ray":  # Ray installed and the cluster reachable, before anything starts
        from app.jobs.executors import ray_task_options
        from mpcu.cluster.ray import NoNodeFits, RayUnavailable, check_fits, connect, require_ray

        try:
            require_ray()
        except RayUnavailable as exc:
            sys.stderr.write(f"mpcu: error: MPCU_EXECUTOR=ray: {exc}\n")
            return core_cli.EXIT_USAGE
        try:
            ray = connect(settings.ray_address)  # the lab's executor uses this connection
        except RayUnavailable as exc:
            sys.stderr.write(f"mpcu: error: MPCU_RAY_ADDRESS: {exc}\n")
            return STARTUP_FAILURE
        options = ray_task_options(settings.ray_resources or {})
        try:
            check_fits(ray, num_cpus=options["num_cpus"], num_gpus=options["num_gpus"], resources=options["resources"])
        except NoNodeFits as exc:
            sys.stderr.write(f"mpcu: error: MPCU_RAY_RESOURCES: {exc}\n")
            return core_cli.EXIT_USAGE
    _tune_allocators()
    from app.main import app  # after the environment above: the module builds its app from the settings

    server = _ready_server(uvicorn.Config(app, host=args.host, port=args.port, log_level="info",
                                          http="app.http:Protocol"),
                           on_ready=lambda: print("\n".join(ready_lines(app.state.lab)), flush=True))
    with contextlib.suppress(KeyboardInterrupt):  # Ctrl+C: uvicorn has shut the lab down already
        server.run()
    return 0 if server.started else STARTUP_FAILURE


def _ready_server(config: uvicorn.Config, *, on_ready: Callable[[], None]) -> uvicorn.Server:
    """uvicorn's server, calling ``on_ready`` once the lifespan is up (the lab started) and the port listens."""
    import uvicorn

    class ReadyServer(uvicorn.Server):
        async def startup(self, sockets: list[socket.socket] | None = None) -> None:
            await super().startup(sockets)
            if self.started and not self.should_exit:
                on_ready()

    return ReadyServer(config)


def ready_lines(lab: Lab) -> list[str]:
    """What ``mpcu serve`` prints when the lab is up: one line per page (dashboard, 3-D scene, rerun viewer, API
    docs), each URL carrying ``?token=`` when the lab has a token (the first visit trades it for a cookie)."""
    from app.security import TOKEN_PARAM

    s = lab.settings
    host = f"[{s.link_host}]" if ":" in s.link_host else s.link_host
    pages: dict[str, str | None] = {
        "dashboard": f"http://{host}:{s.port}/",
        "3-D scene": lab.scene_url or ("off (MPCU_SCENE_ENABLED=false)" if not s.scene_enabled else None),
        "rerun viewer": lab.rerun_web_url or ("off (MPCU_RERUN_ENABLED=false)" if not s.rerun_enabled else None),
        "API docs": f"http://{host}:{s.port}/docs",
    }
    lines = ["MPCu Lab is ready:"]
    for name, url in pages.items():
        if url is None:
            url = "unavailable (the reason is above)"
        elif url.startswith("http") and s.token:
            url += f"{'&' if '?' in url else '?'}{TOKEN_PARAM}={quote(s.token, safe='')}"
        lines.append(f"  {name + ':':<14}{url}")
    return lines


def _tune_allocators() -> None:
    """Keep a long-lived, many-threaded server's memory near what it uses (measured by ``scripts/soak_scene.py``).

    glibc gives each thread that allocates its own arena, up to 8 per core, and keeps their free pages: ten scene
    sessions at once leave ten arenas' high-water marks behind. Two arenas serve this server's few busy threads.
    rerun's mimalloc returns freed pages after a delay; with 0 it returns them at once. The environment still wins.
    """
    import ctypes
    import os

    os.environ.setdefault("MIMALLOC_PURGE_DELAY", "0")  # read when rerun's native library first allocates
    if "MALLOC_ARENA_MAX" not in os.environ:
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL("libc.so.6").mallopt(-8, 2)  # M_ARENA_MAX


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``mpcu`` console script."""
    args = list(sys.argv[1:] if argv is None else argv)
    parsed = build_parser().parse_args(args)  # --help and usage errors: every command, serve included
    if parsed.command == "serve":
        return serve(parsed)
    rc = core_cli.main(args)
    if rc == 0 and parsed.command == "explore":
        from app.recording.explore import record_explore

        print(f"wrote {record_explore(parsed.out)} (rerun recording)")
    return rc


if __name__ == "__main__":
    sys.exit(main())

"""The ``mpcu`` console script: the core's commands, ``mpcu serve`` (the lab server), ``explore``'s rerun recording.

The core's CLI (``python -m mpcu``) never imports the web layer; this wrapper adds ``serve``.
"""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Sequence

from mpcu import cli as core_cli


def serve(argv: Sequence[str]) -> int:
    """``mpcu serve [--host H] [--port P]``: run the lab with uvicorn (settings from ``MPCU_*``)."""
    import os

    import uvicorn

    from app.settings import get_settings, is_loopback

    settings = get_settings()
    parser = core_cli._Parser(prog="mpcu serve", description="Start the lab server (FastAPI + uvicorn).")
    parser.add_argument("--host", default=settings.host, help="bind address (default MPCU_HOST or 127.0.0.1)")
    parser.add_argument("--port", type=int, default=settings.port, help="port (default MPCU_PORT or 8000)")
    args = parser.parse_args(list(argv))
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
    _tune_allocators()
    uvicorn.run("app.main:app", host=args.host, port=args.port, log_level="info", http="app.http:Protocol")
    return 0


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
    if args[:1] == ["serve"]:
        return serve(args[1:])
    rc = core_cli.main(args)
    if rc == 0 and args[:1] == ["explore"] and not {"-h", "--help"} & set(args):
        from app.explore_record import record_explore

        print(f"wrote {record_explore(core_cli.build_parser().parse_args(args).out)} (rerun recording)")
    return rc


if __name__ == "__main__":
    sys.exit(main())

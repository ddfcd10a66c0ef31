"""Event-stream soak of the lab server (loopback only, bounded in count and time).

Starts a real uvicorn server with a training job that reports progress, opens ``--streams`` server-sent-event
streams on it (as that many open dashboards would), and for ``--seconds`` measures ``GET /api/jobs`` latency
from one more client polling every 0.1 s; prints p50/p95/max beside the same figures with no stream open, the
server's thread count, and PASS/FAIL against the target (p95 under 100 ms with 300 streams).

    .venv/bin/python scripts/soak_sse.py [--streams 300] [--seconds 30]
"""

from __future__ import annotations

import argparse
import asyncio
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from tests.servers import server

TARGET_P95_MS = 100.0
TRAIN = {"kind": "train", "config": {"env": "tower2d", "n": 2000, "steps": 200000, "curiosity_steps": 10,
                                     "eval_every": 100, "hidden": 64, "batch_size": 256}}


async def stream(host: str, port: int, path: str, stop: asyncio.Event, events: list[int], k: int) -> None:
    """One event-stream client: raw HTTP/1.1 (cheap, so the load generator doesn't starve the server)."""
    reader, writer = await asyncio.open_connection(host, port)
    writer.write(f"GET {path} HTTP/1.1\r\nHost: {host}:{port}\r\nAccept: text/event-stream\r\n\r\n".encode())
    try:
        while not stop.is_set():
            try:
                line = await asyncio.wait_for(reader.readline(), 0.5)
            except TimeoutError:
                continue
            if not line:
                return
            if line.startswith(b"event: progress"):
                events[k] += 1
    finally:
        writer.close()


async def poll(host: str, port: int, seconds: float, progress: tqdm | None) -> list[float]:
    """``GET /api/jobs`` every 0.1 s on one keep-alive connection; returns each latency in ms."""
    reader, writer = await asyncio.open_connection(host, port)
    request = f"GET /api/jobs HTTP/1.1\r\nHost: {host}:{port}\r\nAccept: application/json\r\n\r\n".encode()
    latencies: list[float] = []
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        start = time.perf_counter()
        writer.write(request)
        length = 0
        while (line := await reader.readline()) not in (b"\r\n", b""):
            if line.lower().startswith(b"content-length:"):
                length = int(line.split(b":")[1])
        await reader.readexactly(length)
        latencies.append((time.perf_counter() - start) * 1e3)
        if progress is not None:
            progress.update(1)
        await asyncio.sleep(0.1)
    writer.close()
    return latencies


async def soak(host: str, port: int, job_id: str, streams: int, seconds: float, pid: int) -> dict[str, object]:
    quiet = await poll(host, port, min(10.0, seconds), None)
    stop = asyncio.Event()
    events = [0] * streams
    tasks = [asyncio.create_task(stream(host, port, f"/api/jobs/{job_id}/events", stop, events, k))
             for k in range(streams)]
    await asyncio.sleep(2.0)  # let every stream connect and get its first event
    threads_before = len(os.listdir(f"/proc/{pid}/task"))
    with tqdm(total=int(seconds / 0.1), desc=f"GET /api/jobs beside {streams} streams", unit="req",
              mininterval=2.0) as bar:
        loaded = await poll(host, port, seconds, bar)
    threads_after = len(os.listdir(f"/proc/{pid}/task"))
    stop.set()
    await asyncio.gather(*tasks, return_exceptions=True)
    return {"quiet": quiet, "loaded": loaded, "events": events, "threads": (threads_before, threads_after)}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--streams", type=int, default=300, help="open event streams (default 300)")
    parser.add_argument("--seconds", type=float, default=30.0, help="measuring window (default 30 s)")
    args = parser.parse_args()
    if not 1 <= args.streams <= 2000 or not 1 <= args.seconds <= 600:
        parser.error("--streams must be in [1, 2000] and --seconds in [1, 600]")
    with tempfile.TemporaryDirectory(prefix="mpcu-soak-sse-") as tmp, server(Path(tmp)) as (proc, c):
        job = c.post("/api/jobs", json=TRAIN).json()
        deadline = time.monotonic() + 120
        while c.get(f"/api/jobs/{job['id']}").json()["progress"].get("phase") not in ("dynamics", "curiosity"):
            if time.monotonic() > deadline:
                print("the training job did not start", file=sys.stderr)
                return 1
            time.sleep(0.2)
        host, port = c.base_url.host, c.base_url.port
        assert port is not None
        result = asyncio.run(soak(host, port, job["id"], args.streams, args.seconds, proc.pid))
        c.post(f"/api/jobs/{job['id']}/cancel")
    quiet, loaded = np.asarray(result["quiet"]), np.asarray(result["loaded"])
    events = np.asarray(result["events"])
    threads = result["threads"]
    p95 = float(np.percentile(loaded, 95))
    print(f"GET /api/jobs, no stream:        p50 {np.percentile(quiet, 50):6.1f}  p95 {np.percentile(quiet, 95):6.1f}"
          f"  max {quiet.max():6.1f} ms  ({len(quiet)} requests)")
    print(f"GET /api/jobs, {args.streams} streams open: p50 {np.percentile(loaded, 50):6.1f}  p95 {p95:6.1f}"
          f"  max {loaded.max():6.1f} ms  ({len(loaded)} requests)")
    print(f"progress events per stream: min {events.min()}, median {int(np.median(events))}; "
          f"server threads {threads[0]} -> {threads[1]}")  # type: ignore[index]
    ok = p95 < TARGET_P95_MS and events.min() > 0
    print(f"{'PASS' if ok else 'FAIL'}: p95 {p95:.1f} ms (target < {TARGET_P95_MS:g} ms), every stream got events")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())

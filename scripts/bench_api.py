"""Load benchmark of the lab server (loopback only, bounded in count and time).

Starts a real uvicorn server, starts a training job, measures its steps/s alone, then again
while ``--clients`` concurrent clients poll ``GET /api/jobs`` (each waiting ``--interval`` s
between its requests, like open dashboards), and prints p50/p99 latency and the slowdown.

    .venv/bin/python scripts/bench_api.py [--clients 50] [--interval 0.1] [--seconds 20]
"""

from __future__ import annotations

import argparse
import asyncio
import statistics
import sys
import tempfile
import time
from pathlib import Path

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from tests.servers import server

TRAIN = {"kind": "train", "config": {"env": "tower2d", "n": 2000, "steps": 200000, "curiosity_steps": 10,
                                     "eval_every": 100, "hidden": 256, "batch_size": 1024}}


def steps_per_second(client: httpx.Client, job_id: str, seconds: float) -> float:
    """Training steps/s over a window, from the job's own progress reports."""
    def read() -> tuple[float, int]:
        job = client.get(f"/api/jobs/{job_id}").json()
        return time.monotonic(), int(job["progress"].get("step", 0))

    t0, s0 = read()
    while True:
        time.sleep(0.5)
        t1, s1 = read()
        if t1 - t0 >= seconds and s1 > s0:
            return (s1 - s0) / (t1 - t0)


async def load(base_url: str, clients: int, interval: float, seconds: float) -> list[float]:
    """``clients`` keep-alive connections polling ``GET /api/jobs``; returns every latency (s).

    Raw HTTP/1.1 over asyncio streams: a client costs tens of microseconds per request, so on a
    2-core machine the load generator doesn't starve the server it measures.
    """
    url = httpx.URL(base_url)
    host, port = url.host, url.port or 80
    request = f"GET /api/jobs HTTP/1.1\r\nHost: {host}:{port}\r\nAccept: application/json\r\n\r\n".encode()
    latencies: list[float] = []
    deadline = time.monotonic() + seconds

    async def one() -> None:
        reader, writer = await asyncio.open_connection(host, port)
        try:
            while time.monotonic() < deadline:
                start = time.perf_counter()
                writer.write(request)
                await writer.drain()
                head = await reader.readuntil(b"\r\n\r\n")
                status = head.split(b" ", 2)[1]
                length = next(int(line.split(b":", 1)[1]) for line in head.split(b"\r\n")
                              if line.lower().startswith(b"content-length:"))
                await reader.readexactly(length)
                latencies.append(time.perf_counter() - start)
                assert status == b"200", head
                await asyncio.sleep(interval)
        finally:
            writer.close()

    await asyncio.gather(*(one() for _ in range(clients)))
    return latencies


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--clients", type=int, default=50)
    p.add_argument("--interval", type=float, default=0.1, help="seconds each client waits between requests")
    p.add_argument("--seconds", type=float, default=20.0)
    args = p.parse_args()
    if not (1 <= args.clients <= 200 and 1 <= args.seconds <= 120):
        raise SystemExit("bench_api: --clients must be 1..200 and --seconds 1..120 (bounded load)")
    with tempfile.TemporaryDirectory() as tmp, server(Path(tmp), MPCU_RERUN_ENABLED="false",
                                                      OMP_NUM_THREADS="") as (_, c):
        for _ in range(20):  # a realistic list: some finished jobs in the table
            c.post("/api/jobs", json={"kind": "evaluate", "config": {"env": "tower2d", "episodes": 1}})
        job = c.post("/api/jobs", json=TRAIN).json()
        while c.get(f"/api/jobs/{job['id']}").json()["progress"].get("phase") != "dynamics":
            time.sleep(0.5)
        time.sleep(3)
        alone = steps_per_second(c, job["id"], args.seconds)
        loop = asyncio.new_event_loop()
        task = loop.run_in_executor(None, steps_per_second, c, job["id"], args.seconds)
        latencies = loop.run_until_complete(load(str(c.base_url), args.clients, args.interval, args.seconds + 2))
        loaded = loop.run_until_complete(task)
        c.post(f"/api/jobs/{job['id']}/cancel")
    lat = sorted(latencies)
    p50, p99 = statistics.median(lat) * 1e3, lat[int(0.99 * (len(lat) - 1))] * 1e3
    drop = 1 - loaded / alone
    print(f"clients {args.clients}, interval {args.interval} s, {len(lat)} requests in {args.seconds + 2:.0f} s "
          f"({len(lat) / (args.seconds + 2):.0f} req/s)")
    print(f"GET /api/jobs latency p50 {p50:.1f} ms, p99 {p99:.1f} ms (target p99 < 50 ms): "
          f"{'PASS' if p99 < 50 else 'FAIL'}")
    print(f"training steps/s alone {alone:.1f}, under load {loaded:.1f}, drop {100 * drop:.1f}% "
          f"(target <= 15%): {'PASS' if drop <= 0.15 else 'FAIL'}")


if __name__ == "__main__":
    main()

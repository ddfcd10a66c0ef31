"""How long a lab job takes from submit to done when its work is nothing: the cost of starting a worker.

Starts ``mpcu serve`` on a free loopback port with a fresh data directory (the tests' helper,
:func:`tests.servers.server`), waits ``--settle`` seconds (the local executor's fork server warms meanwhile, as in a
lab left open), then submits ``--jobs`` 10-scenario generate jobs one after another and prints each one's time
from ``POST /api/jobs`` to ``succeeded``, and their median. The server is stopped by PID at the end.

    OMP_NUM_THREADS=1 .venv/bin/python scripts/job_start_latency.py
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests.servers import server, wait  # after the repository root is on the path


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--jobs", type=int, default=6, help="jobs to time, one after another")
    p.add_argument("--settle", type=float, default=5.0, help="seconds between the server's start and the first job")
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp, server(Path(tmp)) as (_, client):
        time.sleep(args.settle)
        took = []
        for seed in range(args.jobs):
            t0 = time.perf_counter()
            job = client.post("/api/jobs", json={"kind": "generate",
                                                 "config": {"env": "tower2d", "n": 10, "seed": seed}}).json()
            wait(client, job["id"], lambda j: j["status"] == "succeeded", timeout=120)
            took.append(time.perf_counter() - t0)
    print("submit to succeeded, a 10-scenario generate job, seconds: " + " ".join(f"{t:.2f}" for t in took)
          + f"; median {statistics.median(took):.2f}")


if __name__ == "__main__":
    main()

"""Black-box reliability and security probes of the lab server, as a demanding user and a hostile client would.

Starts real lab servers (``mpcu serve`` from ``--repo``, default this checkout) on free loopback ports with fresh
data directories, runs each probe against them over HTTP, sockets and signals only, and prints one table: what
each probe saw, the target, PASS/FAIL. Nothing here imports the lab, so it can probe an older checkout too
(``git worktree add /tmp/old <commit>``, then ``--repo /tmp/old``): that is how the before/after figures of the
reliability issue were taken. Bounded: about three minutes; the full-disk probe needs root (a 24 MiB tmpfs).

    .venv/bin/python scripts/probe_lab.py [--repo DIR] [--only NAME ...]
"""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
from tqdm import tqdm

ROOT = Path(__file__).resolve().parent.parent
TRAIN_SLOW = {"env": "tower2d", "n": 40, "steps": 8000, "curiosity_steps": 20, "eval_every": 100, "hidden": 32,
              "batch_size": 32}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Lab:
    """One ``mpcu serve`` of ``repo`` on free loopback ports, with its own data directory."""

    def __init__(self, repo: Path, data: Path, **env: str) -> None:
        self.repo, self.data = repo, data
        self.port = free_port()
        self.env = {**os.environ, "PYTHONPATH": str(repo), "MPCU_DATA_DIR": str(data), "MPCU_PORT": str(self.port),
                    "MPCU_RERUN_ENABLED": "false", "MPCU_SCENE_ENABLED": "false", "OMP_NUM_THREADS": "1", **env}
        self.log_path = data.parent / f"{data.name}-server.log"
        self.proc: subprocess.Popen[bytes] | None = None
        self.url = f"http://127.0.0.1:{self.port}"

    def serve_command(self) -> list[str]:
        return [sys.executable, "-c", "import sys; from app.cli import main; sys.exit(main())", "serve",
                "--port", str(self.port)]

    def start(self) -> Lab:
        self.data.mkdir(parents=True, exist_ok=True)
        log = open(self.log_path, "ab")  # noqa: SIM115 - closed with the process
        self.proc = subprocess.Popen(self.serve_command(), cwd=self.repo, env=self.env, stdout=log,
                                     stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            with contextlib.suppress(httpx.TransportError):
                if httpx.get(f"{self.url}/healthz", timeout=2).status_code in (200, 401, 503):
                    return self
            if self.proc.poll() is not None:
                raise RuntimeError(f"the lab exited: {self.log_path.read_text()[-2000:]}")
            time.sleep(0.2)
        raise RuntimeError("the lab did not come up within 90 s")

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()

    def client(self, **kw: Any) -> httpx.Client:
        return httpx.Client(base_url=self.url, timeout=30, **kw)

    def wait(self, c: httpx.Client, job_id: str, ok: Callable[[dict[str, Any]], bool],
             timeout: float = 120) -> dict[str, Any]:
        deadline = time.monotonic() + timeout
        job: dict[str, Any] = {}
        while time.monotonic() < deadline:
            job = c.get(f"/api/jobs/{job_id}").json()
            if ok(job):
                return job
            time.sleep(0.1)
        return job

    def worker_pid(self, job_id: str) -> int | None:
        """The job's worker: the server's child whose command line is multiprocessing's spawn."""
        assert self.proc is not None
        for task in Path(f"/proc/{self.proc.pid}/task").iterdir():
            for kid in (task / "children").read_text().split():
                with contextlib.suppress(OSError):
                    if b"spawn_main" in Path(f"/proc/{kid}/cmdline").read_bytes():
                        return int(kid)
        return None


@contextlib.contextmanager
def lab(repo: Path, tmp: Path, name: str, **env: str) -> Iterator[Lab]:
    running = Lab(repo, tmp / name, **env).start()
    try:
        yield running
    finally:
        running.stop()


Row = tuple[str, str, str, bool]
"""(probe, what it saw, target, met)."""


def probe_non_finite(repo: Path, tmp: Path) -> list[Row]:
    rows: list[Row] = []
    with lab(repo, tmp, "nan") as it, it.client() as c:
        r = c.post("/api/jobs", json={"kind": "train", "config": {**TRAIN_SLOW, "steps": 40, "lr": 1e30}})
        rows.append(("train job with lr = 1e30", f"HTTP {r.status_code}", "422 naming lr", r.status_code == 422))
        if r.status_code == 201:
            job = it.wait(c, r.json()["id"], lambda j: j["status"] in ("succeeded", "failed"), timeout=180)
            text = c.get("/api/jobs").text
            bare = "NaN" in text.replace('"NaN"', "")
            rows.append(("... then GET /api/jobs", f"{job['status']}; bare NaN in JSON: {bare}",
                         "never a bare NaN", not bare))
        gen = c.post("/api/jobs", json={"kind": "generate", "config": {"env": "tower2d", "n": 10}}).json()
        it.wait(c, gen["id"], lambda j: j["status"] == "succeeded")
        (it.data / "jobs" / gen["id"] / "dataset.npz").unlink()  # the data under a train job vanishes
        job = c.post("/api/jobs", json={"kind": "train", "config": {**TRAIN_SLOW, "data": gen["id"]}}).json()
        error = it.wait(c, job["id"], lambda j: j["status"] in ("succeeded", "failed"))["error"] or ""
        leak = str(it.data) in error or str(it.data.resolve()) in error
        rows.append(("a failed job's error names absolute server paths", f"{leak}: {error[:70]}", "no", not leak))
        for seed in (-1, 2**64 + 1):
            r = c.post("/api/jobs", json={"kind": "generate", "config": {"env": "tower2d", "n": 10, "seed": seed}})
            rows.append((f"generate with seed {seed}", f"HTTP {r.status_code}", "422", r.status_code == 422))
    return rows


def probe_second_server(repo: Path, tmp: Path) -> list[Row]:
    with lab(repo, tmp, "lock") as it, it.client() as c:
        job = c.post("/api/jobs", json={"kind": "train", "config": {**TRAIN_SLOW, "steps": 100000}}).json()
        it.wait(c, job["id"], lambda j: j["status"] == "running" and j["progress"].get("step", 0) > 0)
        second = Lab(repo, it.data)
        other = subprocess.Popen(second.serve_command(), cwd=repo, env=second.env, stdout=subprocess.DEVNULL,
                                 stderr=subprocess.PIPE, text=True)
        try:
            _, err = other.communicate(timeout=30)
            outcome = f"exit {other.returncode}, {len(err.strip().splitlines())} stderr line(s)"
            ok = other.returncode != 0 and len(err.strip().splitlines()) == 1
        except subprocess.TimeoutExpired:
            outcome, ok = "it kept running beside the first", False
            time.sleep(3.0)  # let the first server's worker write its next progress
            other.terminate()
            other.communicate(timeout=15)
        after = c.get(f"/api/jobs/{job['id']}").json()
        c.post(f"/api/jobs/{job['id']}/cancel")
        return [("second mpcu serve on the same data dir", f"{outcome}; first server's job: {after['status']}"
                 + (f" ({after['error']})" if after.get("error") else ""), "one-line error, job untouched",
                 ok and after["status"] == "running")]


def probe_killed_work(repo: Path, tmp: Path) -> list[Row]:
    rows: list[Row] = []
    with lab(repo, tmp, "kill") as it, it.client() as c:
        job = c.post("/api/jobs", json={"kind": "train", "config": TRAIN_SLOW}).json()
        state = it.data / "jobs" / job["id"] / "train_state.pt"
        it.wait(c, job["id"], lambda j: j["progress"].get("step", 0) >= 300 and state.exists())
        pid = it.worker_pid(job["id"])
        if pid is not None:
            os.kill(pid, signal.SIGKILL)
        failed = it.wait(c, job["id"], lambda j: j["status"] not in ("queued", "running"))
        r = c.post(f"/api/jobs/{job['id']}/resume")
        end = it.wait(c, job["id"], lambda j: j["status"] in ("succeeded", "failed", "cancelled"), timeout=180) \
            if r.status_code == 200 else failed
        rows.append(("train worker SIGKILLed, then resume", f"{failed['status']} ({failed['error']}); resume "
                     f"HTTP {r.status_code} -> {end['status']}", "resumes from its checkpoint to succeeded",
                     r.status_code == 200 and end["status"] == "succeeded"))
        gen = c.post("/api/jobs", json={"kind": "generate", "config": {"env": "tower2d", "n": 20000,
                                                                         "chunk": 256}}).json()
        it.wait(c, gen["id"], lambda j: j["progress"].get("step", 0) >= 256)
        pid = it.worker_pid(gen["id"])
        if pid is not None:
            os.kill(pid, signal.SIGKILL)
        it.wait(c, gen["id"], lambda j: j["status"] not in ("queued", "running"))
        time.sleep(0.5)
        scratch = [p.name for p in (it.data / "jobs" / gen["id"]).iterdir() if p.name.startswith(".")]
        rows.append(("generate worker SIGKILLed: scratch left", f"{len(scratch)} scratch entries", "none",
                     not scratch))
        r = c.delete(f"/api/jobs/{gen['id']}")
        gone = not (it.data / "jobs" / gen["id"]).exists()
        rows.append(("DELETE a finished job", f"HTTP {r.status_code}; folder gone: {gone}", "200, files gone",
                     r.status_code == 200 and gone))
        paused = c.post("/api/jobs", json={"kind": "evaluate", "config": {"env": "tower2d", "episodes": 3}}).json()
    # As if the server died while it ran: mark it running in SQLite itself, then restart.
    import sqlite3

    with sqlite3.connect(it.data / "lab.sqlite3") as db:
        db.execute("UPDATE jobs SET status = 'running', attempt = attempt + 1 WHERE id = ?", (paused["id"],))
    with lab(repo, tmp, "kill") as it2, it2.client() as c:
        status = c.get(f"/api/jobs/{paused['id']}").json()["status"]
        r = c.post(f"/api/jobs/{paused['id']}/resume")
        end = it2.wait(c, paused["id"], lambda j: j["status"] in ("succeeded", "failed"), timeout=120) \
            if r.status_code == 200 else {"status": status}
        rows.append(("interrupted evaluate job, resume", f"{status}; HTTP {r.status_code} -> {end['status']}",
                     "200, succeeded", r.status_code == 200 and end["status"] == "succeeded"))
    return rows


def probe_full_disk(repo: Path, tmp: Path) -> list[Row]:
    if os.geteuid() != 0:
        return [("full disk", "skipped: needs root for a tmpfs", "507, /healthz degraded", False)]
    mount = tmp / "small"
    mount.mkdir()
    subprocess.run(["mount", "-t", "tmpfs", "-o", "size=24m", "tmpfs", str(mount)], check=True)
    try:
        with lab(repo, mount, "data", MPCU_MIN_FREE_BYTES="0") as it, it.client() as c:
            it.log_path = tmp / "full-server.log"
            done = c.post("/api/jobs", json={"kind": "generate", "config": {"env": "tower2d", "n": 30}}).json()
            it.wait(c, done["id"], lambda j: j["status"] == "succeeded")
            big = c.post("/api/jobs", json={"kind": "generate", "config": {"env": "tower2d", "n": 20000}}).json()
            failed = it.wait(c, big["id"], lambda j: j["status"] not in ("queued", "running"), timeout=180)
            filler = mount / "filler.bin"
            with open(filler, "ab") as f, contextlib.suppress(OSError):
                while True:
                    f.write(b"\0" * (1 << 16))
                    f.flush()
            post = answer(lambda: c.post("/api/jobs", json={"kind": "generate",
                                                            "config": {"env": "tower2d", "n": 30}}))
            listing = answer(lambda: c.get("/api/jobs"))
            cancel = answer(lambda: c.post(f"/api/jobs/{done['id']}/cancel"))
            health = answer(lambda: c.get("/healthz"))
            filler.unlink()
            error = (failed.get("error") or "")[:90]
        with sqlite3_connect(mount / "data" / "lab.sqlite3") as db:
            integrity = db.execute("PRAGMA integrity_check").fetchone()[0]
    finally:
        subprocess.run(["umount", "-l", str(mount)], check=False)
    return [
        ("full disk: POST / list / cancel", f"HTTP {post.status_code} / {listing.status_code} / {cancel.status_code}",
         "507 / 200 / 409 (no 500)", post.status_code == 507 and listing.status_code == 200
         and cancel.status_code != 500),
        ("full disk: GET /healthz", f"HTTP {health.status_code} {health.text[:40]}", "503 degraded",
         health.status_code == 503),
        ("full disk: the running job's error", error or "(none)", "names the full disk", "disk is full" in error),
        ("full disk: SQLite integrity_check", integrity, "ok", integrity == "ok"),
    ]


class NoAnswer:
    """What a request that got no HTTP answer shows in the table."""

    def __init__(self, exc: Exception) -> None:
        self.status_code, self.text = f"none ({type(exc).__name__})", ""


def answer(request: Callable[[], httpx.Response]) -> httpx.Response | NoAnswer:
    try:
        return request()
    except httpx.TransportError as exc:
        return NoAnswer(exc)


def sqlite3_connect(path: Path) -> Any:
    import sqlite3

    return contextlib.closing(sqlite3.connect(path))


def probe_lists_and_limits(repo: Path, tmp: Path) -> list[Row]:
    rows: list[Row] = []
    with lab(repo, tmp, "lists", MPCU_PAUSED="true", MPCU_HEADER_TIMEOUT_S="2", MPCU_BODY_TIMEOUT_S="2",
             MPCU_MAX_QUEUED_JOBS="500") as it, it.client() as c:
        codes = [c.post("/api/jobs", json={"kind": "generate", "config": {"env": "tower2d", "n": 10, "seed": i}})
                 .status_code for i in range(520)]
        accepted = codes.count(201)
        rows.append(("520 jobs submitted to a paused lab (queue cap 500 set)",
                     f"{accepted} accepted, {codes.count(429)} answered 429", "a bounded queue (429 past it)",
                     429 in codes))
        page = c.get("/api/jobs").json()
        listed, cursor, pages = len(page["jobs"]), page.get("next"), 1
        while cursor:
            page = c.get("/api/jobs", params={"before": cursor}).json()
            listed += len(page["jobs"])
            cursor, pages = page.get("next"), pages + 1
        rows.append(("walk GET /api/jobs", f"{listed} of {accepted} jobs in {pages} page(s)", "every job, paged",
                     listed == accepted and pages > 1))
        head = c.head("/healthz").status_code
        rows.append(("HEAD /healthz", f"HTTP {head}", "200", head == 200))
        held = []
        for payload in (b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n",
                        b"POST /api/jobs HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
                        b"Content-Length: 100\r\n\r\n{\"kind\":"):
            s = socket.create_connection(("127.0.0.1", it.port))
            s.sendall(payload)
            s.settimeout(15)
            start = time.monotonic()
            try:
                answer = s.recv(64).split(b"\r\n")[0].decode(errors="replace") or "closed"
            except TimeoutError:
                answer = "still held"
            held.append((time.monotonic() - start, answer))
            s.close()
        rows.append(("slow headers (2 s limit set)", f"{held[0][1]} after {held[0][0]:.1f} s",
                     "408 within the limit", held[0][1].startswith("HTTP/1.1 408")))
        rows.append(("body shorter than Content-Length (2 s)", f"{held[1][1]} after {held[1][0]:.1f} s",
                     "408 within the limit", held[1][1].startswith("HTTP/1.1 408")))
    return rows


def probe_access(repo: Path, tmp: Path) -> list[Row]:
    ports = {"MPCU_VISER_PORT": str(free_port()), "MPCU_RERUN_WEB_PORT": str(free_port()),
             "MPCU_RERUN_PORT": str(free_port())}
    rows: list[Row] = []
    with lab(repo, tmp, "token", MPCU_TOKEN="s3cret-probe", MPCU_SCENE_ENABLED="true", MPCU_RERUN_ENABLED="true",
             **ports) as it, it.client() as c:
        time.sleep(2.0)
        for name, url in (("API GET /api/jobs", f"{it.url}/api/jobs"),
                          ("3-D scene page", f"http://127.0.0.1:{ports['MPCU_VISER_PORT']}/"),
                          ("rerun viewer page", f"http://127.0.0.1:{ports['MPCU_RERUN_WEB_PORT']}/")):
            try:
                code = str(httpx.get(url, timeout=10).status_code)
            except httpx.TransportError as exc:
                code = f"no answer ({type(exc).__name__})"
            rows.append((f"token set, no credentials: {name}", code, "401", code == "401"))
        write = f"http://127.0.0.1:{ports['MPCU_RERUN_WEB_PORT']}/rerun.sdk_comms.v1alpha1.MessageProxyService/" \
                "WriteMessages"
        try:
            code = str(httpx.post(write, content=b"\0\0\0\0\0", timeout=10, headers={
                "Content-Type": "application/grpc-web+proto", "Authorization": "Bearer s3cret-probe"}).status_code)
        except httpx.TransportError as exc:
            code = f"no answer ({type(exc).__name__})"
        rows.append(("gRPC-web WriteMessages on the viewer's public port, with the token", code,
                     "403 (read-only to the outside)", code == "403"))
    with lab(repo, tmp, "host") as it, it.client() as c:
        r = c.post("/api/jobs", headers={"Host": "evil.example"},
                   json={"kind": "generate", "config": {"env": "tower2d", "n": 10}})
        rows.append(("tokenless loopback lab, Host: evil.example POST", f"HTTP {r.status_code}", "403",
                     r.status_code == 403))
    return rows


PROBES: dict[str, Callable[[Path, Path], list[Row]]] = {
    "non_finite": probe_non_finite, "second_server": probe_second_server, "killed_work": probe_killed_work,
    "full_disk": probe_full_disk, "lists": probe_lists_and_limits, "access": probe_access,
}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repo", type=Path, default=ROOT, help="the checkout to probe (default: this one)")
    parser.add_argument("--only", nargs="+", choices=sorted(PROBES), help="run only these probes")
    args = parser.parse_args()
    repo = args.repo.resolve()
    if not (repo / "app" / "cli.py").is_file():
        parser.error(f"{repo} is not a checkout of the lab (no app/cli.py)")
    rows: list[Row] = []
    names = args.only or list(PROBES)
    with tempfile.TemporaryDirectory(prefix="mpcu-probe-") as tmp:
        for name in tqdm(names, desc="probes", unit="probe"):
            try:
                rows += PROBES[name](repo, Path(tmp))
            except Exception as exc:  # a probe that breaks the old lab is a finding, not a crash of the script
                rows.append((name, f"probe failed: {type(exc).__name__}: {str(exc)[:120]}", "-", False))
    print(f"\nprobes of {repo} (commit {git_head(repo)})\n")
    print("| probe | saw | target | |\n|---|---|---|---|")
    for probe, saw, target, met in rows:
        print(f"| {probe} | {saw.replace('|', '/')} | {target} | {'PASS' if met else 'FAIL'} |")
    return 0 if all(met for *_, met in rows) else 1


def git_head(repo: Path) -> str:
    done = subprocess.run(["git", "-C", str(repo), "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
    return done.stdout.strip() or "?"


if __name__ == "__main__":
    sys.exit(main())

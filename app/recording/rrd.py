"""Checking a recording: the installed rerun must load an ``.rrd`` completely (:func:`verify_rrd`)."""

from __future__ import annotations

import subprocess
from pathlib import Path

from app.viewer import RecordingError, rerun_cli


def verify_rrd(path: Path, *, timeout_s: float = 120.0) -> None:
    """Check that the installed rerun loads ``path`` completely (``rerun rrd verify``, footers included).

    Raises:
        RecordingError: the file is missing or fails verification; the message carries the CLI's output.
    """
    if not Path(path).is_file():
        raise RecordingError(f"no recording at {path}")
    done = subprocess.run(
        [str(rerun_cli()), "rrd", "verify", str(path)],
        capture_output=True,
        text=True,
        timeout=timeout_s,
        stdin=subprocess.DEVNULL,
        check=False,
    )
    if done.returncode != 0:
        output = (done.stdout + done.stderr).strip()
        raise RecordingError(f"rerun rrd verify {path} failed (exit {done.returncode}): {output}")

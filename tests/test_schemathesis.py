"""Property-based API fuzzing: schemathesis against the app's own OpenAPI spec, zero server errors."""

from __future__ import annotations

import atexit
import shutil
import tempfile
from pathlib import Path
from typing import Any

import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis.checks import not_a_server_error

from app.main import Lab, create_app
from app.settings import Settings

# The real app and a real store; paused, so generated jobs are validated and stored but not run.
_DATA = Path(tempfile.mkdtemp(prefix="mpcu-fuzz-"))
_SETTINGS = Settings(data_dir=_DATA, rerun_enabled=False, scene_enabled=False, paused=True)
app = create_app(_SETTINGS)
app.state.lab = Lab(_SETTINGS)


@atexit.register
def _cleanup() -> None:
    app.state.lab.close()
    shutil.rmtree(_DATA, ignore_errors=True)



schema = schemathesis.openapi.from_asgi("/openapi.json", app)
CASES_PER_OPERATION = 40  # 11 operations: > 300 generated cases in all
CALLS: list[str] = []
SUPPRESS = [HealthCheck.too_slow, HealthCheck.filter_too_much]


@schema.parametrize()
@settings(max_examples=CASES_PER_OPERATION, deadline=None, suppress_health_check=SUPPRESS)
def test_no_server_errors(case: Any) -> None:
    case.call_and_validate(checks=[not_a_server_error])
    CALLS.append(f"{case.method} {case.path}")


def test_at_least_300_cases_ran() -> None:
    # Runs after the parametrised test (file order): every generated case was one real call.
    print(f"schemathesis: {len(CALLS)} generated cases, zero server errors")
    assert len(CALLS) >= 300, f"{len(CALLS)} cases: {sorted(set(CALLS))}"


def test_spec_covers_every_route() -> None:
    paths = schema.raw_schema["paths"]
    assert {"/api/jobs", "/api/jobs/{job_id}", "/api/jobs/{job_id}/artifacts/{name}", "/api/models"} <= set(paths)
    assert sum(len(ops) for ops in paths.values()) * CASES_PER_OPERATION >= 300

# The two entry points of the README: `make lab` (set up + start the lab server) and `make test`.
.PHONY: setup lab demo test lint docker-smoke

setup:
	bash scripts/setup.sh

lab: setup
	.venv/bin/mpcu serve

demo: setup
	.venv/bin/mpcu demo

lint:
	.venv/bin/ruff check mpcu app tests scripts
	.venv/bin/mypy
	.venv/bin/hadolint Dockerfile

# Two pytest-xdist workers, each test file on one of them (tests/conftest.py groups them): 2 cores here.
TEST_WORKERS ?= 2

test: setup lint
	.venv/bin/python -m pytest -q -n $(TEST_WORKERS) --dist loadgroup --durations=15

# The Docker demo built and run with podman (no Docker engine or registry needed; as root).
docker-smoke:
	bash scripts/docker-smoke.sh

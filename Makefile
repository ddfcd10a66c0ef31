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

test: setup lint
	.venv/bin/python -m pytest -q --durations=15

# The Docker demo built and run with podman (no Docker engine or registry needed; as root).
docker-smoke:
	bash scripts/docker-smoke.sh

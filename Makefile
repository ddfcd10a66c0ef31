# The two entry points of the README: `make lab` (set up + run the lab) and `make test`.
.PHONY: setup lab test lint

setup:
	bash scripts/setup.sh

lab: setup
	.venv/bin/mpcu demo

lint:
	.venv/bin/ruff check mpcu app tests
	.venv/bin/mypy

test: setup lint
	.venv/bin/python -m pytest -q

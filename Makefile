# The two entry points of the README: `make lab` (set up + start the lab server) and `make test`.
.PHONY: setup lab demo test lint

setup:
	bash scripts/setup.sh

lab: setup
	.venv/bin/mpcu serve

demo: setup
	.venv/bin/mpcu demo

lint:
	.venv/bin/ruff check mpcu app tests scripts
	.venv/bin/mypy

test: setup lint
	.venv/bin/python -m pytest -q

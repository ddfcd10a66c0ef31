#!/usr/bin/env bash
# Set up (or refresh) .venv with the CPU build of torch, then the project and its dev tools; says each step.
#
# Where torch's CPU build comes from (the Dockerfile's TORCH_INDEX_URL and torch-wheels, as environment variables):
#   MPCU_TORCH_INDEX_URL  a pip index serving torch's CPU-only build (PyTorch's CPU wheel index), or
#   MPCU_TORCH_WHEELS     a folder holding the CPU wheel (torch-2.13.0+cpu-cp311-...whl);
#   neither: pip's configured index, unless it would serve the CUDA build (gigabytes): then it stops and says so.
# A .venv that already has torch keeps it (a CUDA build installed on purpose included). A second run with
# nothing changed takes a second or two: the project is reinstalled only when pyproject.toml changed.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON="${PYTHON:-python3}"
TORCH_SPEC="torch==2.13.0"  # scripts/docker-smoke.sh reads the version from this line
PIP=(.venv/bin/python -m pip)
# pip's errors stay; its warnings (-qq) and root-user and upgrade notices do not: the step lines say what happens.
export PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_ROOT_USER_ACTION=ignore
STAMP=.venv/.mpcu-setup

step() { printf 'setup: %s\n' "$*"; }

if [ ! -x .venv/bin/python ]; then
    step "creating .venv with $("$PYTHON" --version 2>&1)"
    "$PYTHON" -m venv .venv
fi

# torch first, pinned to the CPU build: the project's range (<2.14) is then already met and pip never reaches
# for a CUDA build. Its own dependencies (sympy, networkx, ...) come with the project's below.
has() {  # whether .venv can import these modules (found, not imported: importing torch alone takes seconds)
    .venv/bin/python -c "import importlib.util as u, sys; sys.exit(not all(u.find_spec(m) for m in sys.argv[1:]))" "$@"
}

if ! has torch; then
    if [ -n "${MPCU_TORCH_WHEELS:-}" ]; then
        source_args=(--no-index --find-links "$MPCU_TORCH_WHEELS") source_name="the wheels in $MPCU_TORCH_WHEELS"
    elif [ -n "${MPCU_TORCH_INDEX_URL:-}" ]; then
        source_args=(--index-url "$MPCU_TORCH_INDEX_URL") source_name="$MPCU_TORCH_INDEX_URL"
    else
        source_args=() source_name="pip's configured index"
        step "asking pip's configured index which build of $TORCH_SPEC it serves"
        # Nothing installed (the wheel's metadata, or the wheel into pip's cache): a build that pulls nvidia-*
        # packages, or names CUDA in its version, is the CUDA one.
        report="$(mktemp)"
        trap 'rm -f "$report"' EXIT
        "${PIP[@]}" install -qq --dry-run --no-deps --only-binary=:all: --report "$report" "$TORCH_SPEC"
        build="$(.venv/bin/python -c "import json, sys; m = json.load(open(sys.argv[1]))['install'][0]['metadata']
print('cuda' if any(d.startswith('nvidia-') for d in m.get('requires_dist') or []) or '+cu' in m['version']
      else 'cpu')" "$report")"
        if [ "$build" != cpu ]; then
            echo "setup: error: pip's configured index serves torch's CUDA build (gigabytes of GPU libraries);" \
                 "name a CPU build: MPCU_TORCH_INDEX_URL=<PyTorch's CPU wheel index> or" \
                 "MPCU_TORCH_WHEELS=<folder with the wheel> (README, Quick start)" >&2
            exit 1
        fi
    fi
    step "installing $TORCH_SPEC (CPU build) from $source_name"
    "${PIP[@]}" install -qq --no-deps --only-binary=:all: "${source_args[@]}" "$TORCH_SPEC"
    # Its metadata, not an import: torch's own dependencies arrive with the project's below.
    .venv/bin/python -c "import importlib.metadata as m, sys; cuda = '+cu' in m.version('torch') or any(
    d.startswith('nvidia-') for d in m.requires('torch') or []); sys.exit('setup: error: that torch is a CUDA build' if cuda else 0)"
fi

want="$(.venv/bin/python -c "import hashlib; print(hashlib.sha256(open('pyproject.toml', 'rb').read()).hexdigest())")"
if [ "$(cat "$STAMP" 2>/dev/null)" != "$want" ] || ! has mpcu app pytest playwright mypy; then
    step "installing the lab and its test tools (pip install -e '.[dev]': MuJoCo, FastAPI, viser, rerun, the" \
         "peer planners, pytest, Playwright, ruff, mypy, hadolint; a few minutes the first time)"
    "${PIP[@]}" install -qq -e ".[dev]"
    echo "$want" > "$STAMP"
fi

# The browser tests drive Debian's Chromium by path (never a downloaded browser). As root on a machine without it
# (CI), install it; elsewhere those tests skip and say why.
if [ ! -x /usr/bin/chromium ] && [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    step "installing Debian's chromium for the browser tests (apt-get)"
    export DEBIAN_FRONTEND=noninteractive
    apt-get install -y -qq --no-install-recommends chromium >/dev/null \
        || { apt-get update -qq && apt-get install -y -qq --no-install-recommends chromium >/dev/null; }
fi
step "ready: .venv/bin/mpcu serve (or make lab) starts the lab"

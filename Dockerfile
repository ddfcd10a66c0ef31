# MPCu Lab: the lab server (API + dashboard, viser 3-D scene, rerun live viewer) with the shipped default models,
# CPU-only torch. See docs/docker.md (README "Docker") for build and run commands.
#
# Build arguments:
#   BASE_IMAGE          Debian base (default debian:bookworm-slim; scripts/docker-base.sh makes one locally).
#   TORCH_VERSION       the torch release, CPU build (default 2.13.0, the version scripts/setup.sh installs).
#   TORCH_INDEX_URL     a pip index serving torch's CPU-only build (PyTorch's own CPU wheel index); or
#   torch-wheels        a folder holding the CPU wheel, as a named context (BuildKit:
#                       --build-context torch-wheels=DIR), or TORCH_WHEELS_IMAGE: an image with the wheel(s) at /.
# Without either source the build stops with a message instead of falling back to the multi-GB CUDA build.

ARG BASE_IMAGE=debian:bookworm-slim
ARG TORCH_WHEELS_IMAGE=scratch

# The torch wheelhouse: empty unless replaced (named context or TORCH_WHEELS_IMAGE); bind-mounted, never copied.
FROM ${TORCH_WHEELS_IMAGE} AS torch-wheels

# ---- python: Debian's Python 3.11 with an empty venv, and binutils (strip); never part of the lab image -------
FROM ${BASE_IMAGE} AS python
ENV DEBIAN_FRONTEND=noninteractive PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_CACHE_DIR=1 PATH=/opt/venv/bin:$PATH
SHELL ["/bin/bash", "-o", "pipefail", "-c"]
# Debian's packages are not pinned: the release (the base image) fixes their versions, and a pin would break the
# build at Debian's next security update.
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends python3 python3-venv binutils \
    && rm -rf /var/lib/apt/lists/* \
    && python3 -m venv /opt/venv

# ---- venv: torch (CPU build) and the project's dependencies --------------------------------------------------
FROM python AS venv
ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX_URL=
SHELL ["/bin/bash", "-o", "pipefail", "-c"]
# torch first, CPU build only, without its dependencies (they come with the project's own below).
RUN --mount=type=bind,from=torch-wheels,target=/wheels \
    if [ -n "$TORCH_INDEX_URL" ]; then export PIP_INDEX_URL="$TORCH_INDEX_URL"; \
    elif compgen -G "/wheels/torch-${TORCH_VERSION}*.whl" >/dev/null; then export PIP_NO_INDEX=1 PIP_FIND_LINKS=/wheels; \
    else echo "error: no CPU build of torch ${TORCH_VERSION}: pass --build-arg TORCH_INDEX_URL=<PyTorch's CPU wheel index>" \
              "or a wheelhouse (--build-context torch-wheels=DIR, or --build-arg TORCH_WHEELS_IMAGE=IMAGE); see docs/docker.md" >&2; \
         exit 1; fi \
    && pip install --no-deps --only-binary=:all: "torch==${TORCH_VERSION}"
# The dependencies as pyproject.toml lists them, with the peer planners' extra (MPPI, iCEM: the dashboard offers
# them), so this layer changes only with it. Then: refuse a CUDA build or CUDA packages, and strip the symbol
# tables of the three largest native files (about 160 MB).
COPY pyproject.toml /tmp/pyproject.toml
RUN python -c "import tomllib; p = tomllib.load(open('/tmp/pyproject.toml', 'rb'))['project']; print(*p['dependencies'], *p['optional-dependencies']['peers'], sep='\n')" > /tmp/requirements.txt \
    && pip install -r /tmp/requirements.txt \
    && python -c "import torch, sys; sys.exit('torch is a CUDA build' if torch.version.cuda else 0)" \
    && if pip list --format=freeze | grep -i '^nvidia-'; then echo "error: CUDA packages installed" >&2; exit 1; fi \
    && find /opt/venv -type f \( -path '*/torch/lib/libtorch_cpu.so' -o -path '*/rerun_bindings/*.so' \
         -o -path '*/rerun_cli/rerun' \) -exec strip --strip-unneeded {} + \
    && rm /tmp/pyproject.toml /tmp/requirements.txt

# ---- dist: the project's wheel (the shipped default models, mpcu/presets/*, are its package data) and static/ --
FROM python AS dist
# .dockerignore lets only pyproject.toml, README.md, mpcu/, app/ and static/ into the context.
COPY . /src/
WORKDIR /src
RUN pip wheel --no-deps --wheel-dir /dist . \
    && python -c "import sys, zipfile; names = zipfile.ZipFile(sys.argv[1]).namelist(); sys.exit(not any(n.startswith('mpcu/presets/') and n.endswith('/model.pt') for n in names))" /dist/*.whl \
    && cp -r static /dist/static

# ---- the lab --------------------------------------------------------------------------------------------------
FROM ${BASE_IMAGE}
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_NO_CACHE_DIR=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PATH=/opt/venv/bin:$PATH
SHELL ["/bin/bash", "-o", "pipefail", "-c"]
# Python (the venv's interpreter), libudev1 for the rerun CLI, tini as PID 1 (forwards signals, reaps orphans).
# hadolint ignore=DL3008
RUN apt-get update \
    && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends python3 libudev1 tini \
    && rm -rf /var/lib/apt/lists/*
COPY --from=venv /opt/venv /opt/venv
COPY --from=dist /dist/ /opt/mpcu/
# The dashboard (static/) is not package data: app/routes/meta.py serves it from the folder beside the `app` package.
RUN pip install --no-deps /opt/mpcu/*.whl \
    && rm /opt/mpcu/*.whl \
    && ln -s /opt/mpcu/static "$(python -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')/static" \
    && python -c "from mpcu.storage import default_run_dir; from mpcu.envs import ENV_NAMES; assert all((default_run_dir(e) / 'model.pt').is_file() for e in ENV_NAMES)" \
    && useradd --uid 10001 --user-group --create-home --home-dir /home/mpcu --shell /usr/sbin/nologin mpcu \
    && install -d -o mpcu -g mpcu -m 750 /data

# Inside the container the lab binds every interface, so it refuses to start without MPCU_TOKEN (or MPCU_ALLOW_OPEN=1
# for a local demo). Links it hands to browsers use MPCU_PUBLIC_HOST (default 127.0.0.1).
ENV MPCU_HOST=0.0.0.0 \
    MPCU_DATA_DIR=/data \
    MPCU_PORT=8000 \
    MPCU_VISER_PORT=8080 \
    MPCU_RERUN_WEB_PORT=9090
VOLUME ["/data"]
# API + dashboard, viser 3-D scene, rerun web viewer (which also serves its read-only live stream). The rerun gRPC
# proxy that jobs write to stays on the container's loopback.
EXPOSE 8000 8080 9090
USER 10001:10001
WORKDIR /home/mpcu
HEALTHCHECK --interval=30s --timeout=5s --start-period=90s --retries=3 \
    CMD ["python", "-c", "import os, urllib.request as u; u.urlopen('http://127.0.0.1:%s/healthz' % os.environ.get('MPCU_PORT', '8000'), timeout=4)"]
ENTRYPOINT ["tini", "--", "mpcu"]
CMD ["serve"]

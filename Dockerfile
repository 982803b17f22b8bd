# GANPlan serving image: the HTTP service with the shipped generator, no torch, non-root.
#
#   docker build -t ganplan .                       # base: the official slim Python image
#   docker run -p 8000:8000 ganplan                 # then: curl localhost:8000/readyz
#
# The installed camera (the cell's calibration, used for requests without `camera`):
#   docker run -p 8000:8000 -v "$PWD/deploy/camera.json:/etc/ganplan/camera.json:ro" \
#       -e GANPLAN_CAMERA=/etc/ganplan/camera.json ganplan
# Without GANPLAN_CAMERA such requests are answered 422 (README: "The installed camera").
#
# Without a registry (podman + a debootstrap base): scripts/container_build.sh all
# The base must provide python3 with venv (python:3.11-slim, or Debian's python3 + python3-venv).
# pip settings (index URLs, find-links, CA bundle) can be passed as build args; they stay
# in the build stage and never reach the final image.
ARG BASE_IMAGE=python:3.11-slim

# ---------------------------------------------------------------- build: venv with deps
FROM ${BASE_IMAGE} AS build
ARG PIP_INDEX_URL=""
ARG PIP_EXTRA_INDEX_URL=""
ARG PIP_FIND_LINKS=""
ARG PIP_TRUSTED_HOST=""
ARG PIP_CERT=""
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DEFAULT_TIMEOUT=180
# pip reads unset and empty variables differently: drop the empty ones before each install.
RUN printf '%s\n' '#!/bin/sh' \
      'for v in PIP_INDEX_URL PIP_EXTRA_INDEX_URL PIP_FIND_LINKS PIP_TRUSTED_HOST PIP_CERT; do' \
      '  eval "[ -n \"\${$v}\" ]" || unset "$v"; done' \
      'exec /opt/ganplan/bin/pip install "$@"' > /usr/local/bin/venv-pip \
 && chmod +x /usr/local/bin/venv-pip \
 && python3 -m venv /opt/ganplan
WORKDIR /src
# The client first: its pinned deps form a layer that survives service edits.
COPY clients/python/ clients/python/
RUN venv-pip ./clients/python
# The service without extras (no torch, no trainer package copied in). Then drop what
# serving never imports: build tools (Cython comes in through python-fcl), test suites.
COPY pyproject.toml README.m[d] ./
COPY service/ service/
RUN venv-pip . \
 && rm -f /opt/ganplan/bin/ganplan-train \
 && /opt/ganplan/bin/pip uninstall -q -y Cython pip setuptools wheel 2>/dev/null; \
    SP=$(echo /opt/ganplan/lib/python3*/site-packages) \
 && find "$SP/scipy" "$SP/numpy" -type d -name tests -prune -exec rm -rf {} + \
 && find /opt/ganplan -name '__pycache__' -prune -exec rm -rf {} + \
 && /opt/ganplan/bin/python -m compileall -q /opt/ganplan/lib \
 && cd / && /opt/ganplan/bin/python -c "import service, ganplan_client.models; import importlib.util as u; assert u.find_spec('torch') is None"
# Compile the numba kernels once, here, by loading the pipeline as a worker does (model,
# collision, perception, self-filter and re-projection kernels); the entrypoint seeds the
# runtime cache with them. Best effort: without it the workers compile at start-up.
# (From /, so the installed package is imported, not the sources in /src.)
WORKDIR /
RUN NUMBA_CACHE_DIR=/opt/ganplan/numba-cache /opt/ganplan/bin/python -c "\
from service.pipeline import Pipeline; Pipeline.load()" \
 || { echo "numba cache not pre-built; workers will compile at start-up"; rm -rf /opt/ganplan/numba-cache; }

# ---------------------------------------------------------------- runtime
FROM ${BASE_IMAGE}
LABEL org.opencontainers.image.title="ganplan" \
      org.opencontainers.image.description="GANPlan learned motion-planning service (WGAN-GP sampler + OMPL RRT)" \
      org.opencontainers.image.licenses="BSD-3-Clause"
RUN (groupadd --system --gid 10001 ganplan && useradd --system --uid 10001 --gid 10001 \
        --home-dir /nonexistent --no-create-home --shell /usr/sbin/nologin ganplan) \
    || (echo 'ganplan:x:10001:' >> /etc/group \
        && echo 'ganplan:x:10001:10001::/nonexistent:/usr/sbin/nologin' >> /etc/passwd)
COPY --from=build /opt/ganplan /opt/ganplan
COPY deploy/docker-entrypoint.sh /usr/local/bin/ganplan-entrypoint
COPY deploy/probe.py /usr/local/bin/ganplan-probe
ENV PATH=/opt/ganplan/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    GANPLAN_HOST=0.0.0.0 \
    GANPLAN_PORT=8000 \
    GANPLAN_LOG_LEVEL=info \
    OMP_NUM_THREADS=1 \
    NUMBA_CACHE_DIR=/tmp/numba-cache
USER 10001:10001
WORKDIR /tmp
EXPOSE 8000
# Liveness: the process answers /healthz (deploy/probe.py; compose and k8s probe with it too).
HEALTHCHECK --interval=10s --timeout=3s --start-period=60s --retries=3 \
    CMD ["ganplan-probe", "/healthz"]
ENTRYPOINT ["/usr/local/bin/ganplan-entrypoint"]
CMD ["ganplan", "serve"]

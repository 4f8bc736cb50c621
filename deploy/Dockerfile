# syntax=docker/dockerfile:1
# One image for every SACPlanner Edge process: the costmap, waypoint and inference services
# (`sacplanner serve --only ...`), the simulated robot agent (`sacplanner agent --driver sim`)
# and the CLI tools (`sacplanner health`, `sacplanner goal`, ...).
#
# Build from the repository root (deploy/docker-compose.yml does this):
#   docker build -f deploy/Dockerfile -t sacplanner-edge:0.1.0 .
# deploy/Dockerfile.dockerignore keeps the virtual environment, training runs and git out of
# the build context.

# Pinned to a release (the Python the test suite runs on, on Debian 12). No digest: none
# could be read from the registry where this was written; pin one where you build with
#   docker buildx imagetools inspect python:3.11.7-slim-bookworm   (then PYTHON_IMAGE=...@sha256:...)
ARG PYTHON_IMAGE=python:3.11.7-slim-bookworm

FROM ${PYTHON_IMAGE} AS build
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_ROOT_USER_ACTION=ignore
RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
# CPU-only torch first, from PyTorch's CPU index: the PyPI wheel would pull in ~3 GB of CUDA
# libraries. Same version as pyproject.toml pins (2.13.0+cpu satisfies torch==2.13.0), so the
# project install below keeps it. Its own layer, cached while only the project changes.
ARG TORCH_VERSION=2.13.0
RUN pip install "torch==${TORCH_VERSION}" --index-url https://download.pytorch.org/whl/cpu
COPY . /src
RUN pip install "/src[sim,edge,train]" \
    && python -c "import torch; assert not torch.version.cuda, torch.version.cuda" \
    && sacplanner --help >/dev/null

FROM ${PYTHON_IMAGE}
LABEL org.opencontainers.image.title="sacplanner-edge" \
      org.opencontainers.image.description="SACPlanner Edge services and simulated robot agent" \
      org.opencontainers.image.licenses="Apache-2.0"
COPY --from=build /opt/venv /opt/venv
# The shipped policy weights (and their evaluation report): the inference service's default
# SAC planner loads SACP_POLICY_PATH. An image built without them can still serve dwa and sp
# (SACP_PLANNER=dwa).
COPY models/ /opt/sacplanner/models/
# Client configs for the insecure router and for mutual TLS (no secret in either: the
# certificates are mounted); the user/password ones carry credentials and are mounted.
COPY deploy/zenoh/client.json5 /etc/sacplanner/zenoh/client.json5
COPY deploy/zenoh/client-mtls.json5 /etc/sacplanner/zenoh/client-mtls.json5
RUN useradd --system --uid 10001 --no-create-home --home-dir /nonexistent \
        --shell /usr/sbin/nologin sacp
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    MPLCONFIGDIR=/tmp/matplotlib \
    SACP_POLICY_PATH=/opt/sacplanner/models/sacplanner-drq.pt
USER 10001:10001
WORKDIR /tmp
# Exit 0 only while every asked service answers its health query saying it serves; compose
# narrows it per container (--service costmap, ...). Zenoh settings come from SACP_ZENOH__*.
HEALTHCHECK --interval=15s --timeout=10s --start-period=30s --retries=3 \
    CMD ["sacplanner", "health", "--timeout", "5"]
ENTRYPOINT ["sacplanner"]
CMD ["serve"]

# syntax=docker/dockerfile:1
# The fleettrack image: one image for the simulator (python -m sim), the
# companions (python -m companion) and the tools (fleettrack score/report/...).
#
#   docker build -f docker/Dockerfile -t fleettrack .      # from the repository root
#   docker compose -f docker/compose.yaml up --build       # or let compose build it
#
# Needs BuildKit (the default builder of Docker Engine >= 23 and of compose v2;
# with older tools set DOCKER_BUILDKIT=1): the final stage mounts the wheels
# from the builder instead of copying them, so they never become a layer.

ARG PYTHON_IMAGE=python:3.11-slim

# --- builder: wheels of the project and of every dependency -------------------
FROM ${PYTHON_IMAGE} AS builder
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_NO_CACHE_DIR=1
# A compiler only for a dependency that ships no wheel for this platform;
# none of it reaches the final image.
RUN apt-get update \
    && apt-get install -y --no-install-recommends build-essential \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /src
# Dependencies first, from pyproject.toml alone, so that editing the source
# does not rebuild them.
COPY pyproject.toml ./
RUN python -c "import tomllib; d = tomllib.load(open('pyproject.toml', 'rb')); \
print('\n'.join(d['project']['dependencies']))" > requirements.txt \
    && pip wheel --wheel-dir /wheels -r requirements.txt
COPY README.md ./
COPY fleettrack ./fleettrack
COPY companion ./companion
COPY sim ./sim
COPY tools ./tools
RUN pip wheel --no-deps --wheel-dir /wheels .

# --- final: the installed wheels, a non-root user, the scenarios ------------------
FROM ${PYTHON_IMAGE}
LABEL org.opencontainers.image.title="fleettrack" \
      org.opencontainers.image.description="Decentralized, fault-tolerant UAV target tracking over MAVLink: simulator, companions and tools"
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_NO_CACHE_DIR=1 \
    MPLBACKEND=Agg \
    MPLCONFIGDIR=/tmp/matplotlib
RUN groupadd --system --gid 10001 fleet \
    && useradd --system --uid 10001 --gid fleet --create-home --home-dir /home/fleet \
       --shell /usr/sbin/nologin fleet
RUN --mount=type=bind,from=builder,source=/wheels,target=/wheels \
    pip install --no-index --find-links=/wheels fleettrack \
    && python -c "import fleettrack, companion, sim, fleettrack_tools, numpy, scipy, pymavlink, uvloop"
WORKDIR /app
COPY scenarios ./scenarios
COPY docker/entrypoint.sh /usr/local/bin/fleettrack-entrypoint
RUN chmod 0755 /usr/local/bin/fleettrack-entrypoint \
    && mkdir -p /runs \
    && chown fleet:fleet /runs
USER fleet
# Outputs: each run directory (run.tlog, score.json, stats) goes under /runs.
VOLUME ["/runs"]
# No HEALTHCHECK here: what "healthy" means depends on the process; the compose
# file gives each service its own.
ENTRYPOINT ["fleettrack-entrypoint"]
CMD ["fleettrack", "--help"]

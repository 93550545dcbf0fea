# The fleettrack image: one image for the simulator (python -m sim), the
# companions (python -m companion) and the tools (fleettrack score/report/...).
#
#   docker build -f docker/Dockerfile -t fleettrack .      # from the repository root
#   docker compose -f docker/compose.yaml up --build       # or let compose build it
#
# Needs BuildKit (the default builder of Docker Engine >= 23 and of compose v2;
# with older tools set DOCKER_BUILDKIT=1): the final stage mounts the wheels
# from the builder instead of copying them, so they never become a layer. The
# Dockerfile syntax built into the engine is enough: no frontend is pulled.
#
# PYTHON_IMAGE is the base of both stages: any Debian-like image with Python
# >= 3.11 and its venv module (python3 -m venv), groupadd and useradd. CI builds
# one locally where the upstream image cannot be pulled (see docker/README.md).
# A CA bundle for pip (a TLS-intercepting proxy) can be passed to the builder as
# the build secret `pip-cert` (docker build --secret id=pip-cert,src=FILE): it is
# mounted for the `pip wheel` steps only and never becomes part of a layer.

ARG PYTHON_IMAGE=python:3.11-slim

# --- requirements: the image's lock, split ----------------------------------------
# requirements/image.txt (make lock) pins, with their hashes, the runtime
# dependencies and the build backend at the versions of the venv's lock. It is
# split here (docker/split_lock.py) into the build backend, the runtime wheels
# with their hashes, and the same pins without them for the final install from
# the wheels already checked. The deps stage copies these files alone, so a code
# change keeps its cache.
FROM ${PYTHON_IMAGE} AS requirements
WORKDIR /src
COPY pyproject.toml requirements/image.txt docker/split_lock.py ./
RUN python3 split_lock.py pyproject.toml image.txt /req

# --- deps: wheels of every dependency ------------------------------------------------
# Editing the source rebuilds neither this stage nor the final image's dependency
# layer: a code change costs the two short project steps only. Every download is
# checked against the lock's hashes.
FROM ${PYTHON_IMAGE} AS deps
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_NO_CACHE_DIR=1
RUN python3 -m venv /build
# A compiler is installed only if a dependency ships no wheel for this platform;
# none of it reaches the final image.
COPY --from=requirements /req/ /wheels/
RUN --mount=type=secret,id=pip-cert \
    set -e; \
    if [ -s /run/secrets/pip-cert ]; then export PIP_CERT=/run/secrets/pip-cert; fi; \
    /build/bin/pip install --require-hashes --no-deps -r /wheels/build.txt; \
    if ! /build/bin/pip wheel --require-hashes --no-deps --prefer-binary --wheel-dir /wheels \
            -r /wheels/runtime.txt; then \
        echo "a dependency needs compiling: installing build-essential in the builder" >&2; \
        apt-get update; \
        apt-get install -y --no-install-recommends build-essential python3-dev; \
        rm -rf /var/lib/apt/lists/*; \
        /build/bin/pip wheel --require-hashes --no-deps --prefer-binary --wheel-dir /wheels \
            -r /wheels/runtime.txt; \
    fi

# --- project: the wheel of fleettrack itself ---------------------------------------
# The build backend was installed in the deps stage and is called directly (PEP 517
# build_wheel): nothing is fetched, and the metadata is not prepared twice as a
# `pip wheel` would.
FROM deps AS project
WORKDIR /src
COPY pyproject.toml setup.py README.md LICENSE ./
COPY fleettrack ./fleettrack
COPY companion ./companion
COPY sim ./sim
COPY tools ./tools
RUN mkdir /pkg && /build/bin/python -c "from setuptools import build_meta as b; \
print(b.build_wheel('/pkg'))" > /dev/null

# --- final: the installed wheels, a non-root user, the scenarios ------------------
FROM ${PYTHON_IMAGE}
LABEL org.opencontainers.image.title="fleettrack" \
      org.opencontainers.image.description="Decentralized, fault-tolerant UAV target tracking over MAVLink: simulator, companions and tools"
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_NO_CACHE_DIR=1 \
    MPLBACKEND=Agg \
    MPLCONFIGDIR=/tmp/matplotlib \
    VIRTUAL_ENV=/opt/fleettrack \
    PATH=/opt/fleettrack/bin:$PATH
RUN groupadd --system --gid 10001 fleet \
    && useradd --system --uid 10001 --gid fleet --create-home --home-dir /home/fleet \
       --shell /usr/sbin/nologin fleet
# The dependencies in a virtual environment of their own (a distribution's Python
# may refuse system-wide pip installs); `python` and `fleettrack` are on PATH. The
# builder's pip installs into it, so the image has no pip. The dependencies' test
# suites (~60 MB) are left out, and bytecode is compiled on both cores for
# everything but pymavlink's generated dialects, which the fleet never imports
# (the tools' default, v20/ardupilotmega, is compiled).
RUN --mount=type=bind,from=deps,source=/build,target=/build \
    --mount=type=bind,from=deps,source=/wheels,target=/wheels \
    python3 -m venv --without-pip /opt/fleettrack \
    && /build/bin/pip --python /opt/fleettrack/bin/python install --no-compile --no-index \
       --no-deps --find-links=/wheels -r /wheels/pins.txt \
    && find /opt/fleettrack/lib -depth -type d -name tests -path '*/site-packages/*/tests' \
       -exec rm -rf {} + \
    && python -m compileall -q -j 0 -x '/pymavlink/dialects/' /opt/fleettrack/lib \
    && python -m compileall -q /opt/fleettrack/lib/python3*/site-packages/pymavlink/dialects/__init__.py \
       /opt/fleettrack/lib/python3*/site-packages/pymavlink/dialects/v20/__init__.py \
       /opt/fleettrack/lib/python3*/site-packages/pymavlink/dialects/v20/ardupilotmega.py
# What rarely changes before the project, so that a code change rebuilds one layer.
COPY docker/entrypoint.sh /usr/local/bin/fleettrack-entrypoint
RUN chmod 0755 /usr/local/bin/fleettrack-entrypoint \
    && mkdir -p /runs \
    && chown fleet:fleet /runs
WORKDIR /app
COPY scenarios ./scenarios
# The project on top: the only layer a code change rebuilds.
RUN --mount=type=bind,from=deps,source=/build,target=/build \
    --mount=type=bind,from=project,source=/pkg,target=/pkg \
    /build/bin/pip --python /opt/fleettrack/bin/python install --no-compile --no-index \
       --no-deps /pkg/*.whl \
    && site=$(python -c "import sysconfig; print(sysconfig.get_paths()['purelib'])") \
    && python -m compileall -q -j 0 "$site/fleettrack" "$site/companion" "$site/sim" \
       "$site/fleettrack_tools" \
    && python -c "import fleettrack, companion, sim, fleettrack_tools, numpy, scipy, pymavlink, uvloop"
USER fleet
# Outputs: each run directory (run.tlog, score.json, stats) goes under /runs.
VOLUME ["/runs"]
# No HEALTHCHECK here: what "healthy" means depends on the process; the compose
# file gives each service its own.
ENTRYPOINT ["fleettrack-entrypoint"]
CMD ["fleettrack", "--help"]

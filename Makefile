# The two commands: `make demo` (the main job) and `make test` (the tests).
# Each creates .venv from pyproject.toml when it is missing or out of date.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

# Some machines set PYTHONDONTWRITEBYTECODE=1 for everything. Under make, Python
# caches bytecode as usual: otherwise every process (nine per fleet flight, and
# every pytest worker) compiles the 1.8 MB generated dialect and pytest rewrites
# every test module again on each run.
unexport PYTHONDONTWRITEBYTECODE

.PHONY: demo test test-fast docker-test lint bench venv clean

venv: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'
	$(PY) -m compileall -q fleettrack companion sim tools >/dev/null
	touch $(STAMP)

demo: $(STAMP)
	$(PY) -m fleettrack demo

test: $(STAMP)
	$(PY) -m pytest --durations=15

# The inner loop: everything but the fleet flights and the slow integration tests,
# on every core.
test-fast: $(STAMP)
	$(PY) -m pytest -q -m "not fleet and not slow" -n auto

# The fleet under a real Docker engine (docker/ci.py): installs the engine if it
# is missing, starts and stops its own daemon, builds the images, flies two
# short compose runs and checks their scores, and leaves no container behind.
docker-test: $(STAMP)
	$(PY) docker/ci.py

lint: $(STAMP)
	$(PY) -m ruff check .
	$(PY) -m mypy fleettrack companion sim tools

bench: $(STAMP)
	$(PY) benchmarks/bench_montecarlo.py

clean:
	rm -rf $(VENV) runs .pytest_cache
dialect: $(STAMP)
	$(PY) -m fleettrack.mavlink.regenerate

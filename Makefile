# The two commands: `make demo` (the main job) and `make test` (the tests).
# Each creates .venv from the lock (requirements/lock.txt: exact versions and
# hashes of every dependency, dev and sweep included) when it is missing or out
# of date; `make lock` renews the lock from pyproject.toml's ranges.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
LOCK   := requirements/lock.txt
IMAGE_LOCK := requirements/image.txt

# Some machines set PYTHONDONTWRITEBYTECODE=1 for everything. Under make, Python
# caches bytecode as usual: otherwise every process (nine per fleet flight, and
# every pytest worker) compiles the 1.8 MB generated dialect and pytest rewrites
# every test module again on each run.
unexport PYTHONDONTWRITEBYTECODE

.PHONY: demo test test-fast docker-test lint lock bench venv clean dialect

venv: $(STAMP)

# Every package, pip, setuptools and wheel included, comes from the lock with its
# hash checked; the project itself is installed on top with no resolving and the
# locked setuptools (no build isolation, so nothing unpinned is fetched).
$(STAMP): $(LOCK) pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --require-hashes -r $(LOCK)
	$(PY) -m pip install --quiet --no-deps --no-build-isolation -e .
	$(PY) -m compileall -q fleettrack companion sim tools >/dev/null
	touch $(STAMP)

demo: $(STAMP)
	$(PY) -m fleettrack demo

# Everything, in two passes: the in-process tests, slow ones too (no fleet, process or
# socket; the guard in tests/conftest.py holds them to it) on two workers, then the rest
# serially, as their flights keep real time. The second pass runs even when the first fails.
IN_PROCESS := not fleet and not io
test: $(STAMP)
	$(PY) -m pytest --durations=15 -n 2 -m "$(IN_PROCESS)"; first=$$?; \
	$(PY) -m pytest --durations=15 -m "not ($(IN_PROCESS))" && exit $$first

# The inner loop: the pure and in-process tests, on two workers. Not the fleet flights,
# the slow integration tests, the tests that start processes or open sockets (`io`;
# tests/conftest.py fails one that does so unmarked) or the in-process ones that take
# seconds (`heavy`); `make test` runs everything.
test-fast: $(STAMP)
	$(PY) -m pytest -q -m "not fleet and not slow and not io and not heavy" -n 2

# The fleet under a real Docker engine (docker/ci.py): installs the engine if it
# is missing, starts and stops its own daemon, builds the images, flies two
# short compose runs and checks their scores, and leaves no container behind.
docker-test: $(STAMP)
	$(PY) docker/ci.py

lint: $(STAMP)
	$(PY) -m ruff check .
	$(PY) -m mypy fleettrack companion sim tools examples benchmarks docker

# Renews both locks from pyproject.toml (pip-tools; needs the package index, and
# takes minutes): the venv's (every extra) and the image's (runtime only, held
# to the venv's versions). Pins that still fit the ranges are kept; `make lock
# UPGRADE=1` takes the newest releases. tests/test_lock.py fails while
# pyproject.toml, the two locks and the venv disagree.
PIP_COMPILE = $(VENV)/bin/pip-compile --quiet --generate-hashes --allow-unsafe --strip-extras \
	--no-emit-index-url --no-emit-find-links --all-build-deps
lock: $(STAMP)
	CUSTOM_COMPILE_COMMAND="make lock" $(PIP_COMPILE) --all-extras $(if $(UPGRADE),--upgrade) -o $(LOCK) pyproject.toml
	CUSTOM_COMPILE_COMMAND="make lock" $(PIP_COMPILE) -c $(LOCK) -o $(IMAGE_LOCK) pyproject.toml

bench: $(STAMP)
	$(PY) benchmarks/bench_montecarlo.py

clean:
	rm -rf $(VENV) runs .pytest_cache

dialect: $(STAMP)
	$(PY) -m fleettrack.mavlink.regenerate

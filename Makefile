# isomarch: the two commands of the README are `make run` and `make test`.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
HOST   ?= 127.0.0.1
PORT   ?= 8000

.PHONY: opencl profile openapi run test test-slow test-all test-browser bench bench-jobs bench-cache \
        bench-interactive bench-auto report report-smoke mutants lint lock clean venv

venv: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[server,client,dev]'
	$(MAKE) --no-print-directory opencl
	touch $(STAMP)

# An OpenCL device that compiles a kernel. The wheel's PoCL (3.0, on LLVM 14) does not know
# CPUs newer than its LLVM (an AMD EPYC of family 26, Zen 5: "unknown target CPU 'generic'");
# there Debian's PoCL is installed beside it (as root, or with password-less sudo), and the
# renderer takes the first PoCL that compiles (isomarch-server devices lists them).
SUDO := $(shell [ "$$(id -u)" = 0 ] || ! command -v sudo >/dev/null || echo "sudo -n")
opencl:
	@$(VENV)/bin/isomarch-server devices || { \
	    echo "installing Debian's pocl-opencl-icd, a PoCL that compiles for this CPU"; \
	    $(SUDO) apt-get update -qq && \
	    $(SUDO) apt-get install -y -qq --no-install-recommends pocl-opencl-icd && \
	    $(VENV)/bin/isomarch-server devices; }

run: $(STAMP)
	$(VENV)/bin/isomarch-server serve --host $(HOST) --port $(PORT)

# the layers (import-linter contracts in pyproject.toml), the types, then the tests
test: $(STAMP)
	$(VENV)/bin/lint-imports --no-cache
	$(VENV)/bin/mypy
	$(PY) -m pytest -m "not slow and not gpu" -q

test-slow: $(STAMP)
	$(PY) -m pytest -m "slow" -q

test-all: $(STAMP)
	$(PY) -m pytest -q

bench: $(STAMP)
	$(PY) bench/bench_grid.py

# an interactive render's wait behind a 100-frame job, against the job's frame time (issue 10)
bench-interactive: $(STAMP)
	$(PY) bench/bench_interactive.py

test-browser: $(STAMP)
	$(PY) -m pytest -m browser -q

# a 100-frame job through the embedded queue, 1 and 2 workers, against a plain loop (issue 5)
bench-jobs: $(STAMP)
	$(PY) bench/bench_jobs.py

# where a frame's time goes, by stage and kernel: make profile SCENE=scene.json [ARGS=--no-miss]
profile: $(STAMP)
	$(PY) bench/profile.py $(SCENE) $(ARGS)

# a camera-only job with the prepared-field cache against re-preparing every frame (issue 11)
bench-cache: $(STAMP)
	$(PY) bench/bench_cache.py

# method 'auto' against the grid and segment tracing per case and image size, and its refit (issue 11)
bench-auto: $(STAMP)
	$(PY) bench/bench_auto.py --fit

# the work-precision report of every scene in bench/scenes/ (issue 3): plots, table, JSON
report: $(STAMP)
	$(PY) bench/report.py --out bench/results/report

report-smoke: $(STAMP)
	$(PY) bench/report.py --smoke --out bench/results/tmp/report-smoke

# mutation check of the grid's completeness tests (bench/mutants.py); not part of `make test`
mutants: $(STAMP)
	$(PY) bench/mutants.py

# the HTTP contract, exported from the app's models and routes (tests/contract fails on drift)
openapi: $(STAMP)
	$(VENV)/bin/isomarch-server openapi -o openapi.yaml

# docker/requirements.lock, the one lock of every image, from pyproject.toml (docs/farm.md, "Upgrades")
lock:
	sh docker/lock.sh

lint: $(STAMP)
	$(VENV)/bin/ruff check server client tests bench

clean:
	rm -rf $(VENV) .pytest_cache build *.egg-info

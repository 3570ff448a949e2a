# Fresh machine: `make demo` (set up, fly the demo) and `make test` (set up, run the tests).
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python

.PHONY: setup demo test bench clean

setup: $(VENV)/.installed
	@$(PY) -m tools.build_kernels ensure || echo "(the kernels run under numba's JIT instead)"
	@# Bytecode for the checkout, as pip writes it for installed packages: every test spawns processes, and
	@# under PYTHONDONTWRITEBYTECODE each of them would compile every module again (0.1-0.15 s of CPU each).
	@$(PY) -m compileall -q companion sitl_mock tools tests examples >/dev/null

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test,plot]'
	touch $@

demo: setup
	$(PY) -m sitl_mock.runs.demo --out demo_output

# Two sessions. The lockstep tests on three workers for two cores: a lockstep flight leaves its core idle while
# its two processes wait for each other's datagrams, and a third worker fills those gaps (tests/conftest.py
# keeps shared fixtures on one worker). Then the real-PX4 tests (marker px4) on two workers, each module once
# per PX4 build: PX4 flies in real time (or at its speed factor), within a machine-wide budget of PX4 instances
# (tools/px4_sitl.LoadSlots). A third worker kept the budget fuller (318 s against 368 s) but its own load made
# PX4 lose Zenoh setpoints for a second. ruff checks the code first. All run; any failing fails. Each session
# has a deadline (several times its usual length): past it, pytest is interrupted and prints what failed.
test: setup
	status=0; \
	$(PY) -m ruff check --quiet . || status=1; \
	timeout -s INT -k 60 1200 $(PY) -m pytest -q -n 3 --dist loadgroup -m "not px4" || status=1; \
	timeout -s INT -k 60 1800 $(PY) -m pytest -q -n 2 --dist loadgroup -m px4 || status=1; \
	exit $$status

bench: setup
	$(PY) -m tools.bench

clean:
	rm -rf $(VENV) demo_output logs companion/_kernels*.so companion/_kernels_tables.py

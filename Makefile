# Fresh machine: `make demo` (set up, fly the demo) and `make test` (set up, run the tests).
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python

.PHONY: setup demo test bench clean

setup: $(VENV)/.installed
	@$(PY) -m companion.jit ensure || echo "(the kernels run under numba's JIT instead)"

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test,plot]'
	touch $@

demo: setup
	$(PY) tools/demo.py --out demo_output

test: setup
	$(PY) -m pytest -q -n 2 --dist loadgroup

bench: setup
	$(PY) tools/bench.py

clean:
	rm -rf $(VENV) demo_output logs companion/_kernels*.so companion/_kernels_tables.py

# Two entry points for a newcomer: `make demo` (set up, then run the main job) and
# `make test` (set up, then run the test suite). Both are idempotent.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
# The constraints file pins the CPU build of torch that this machine kind keeps on disk, and
# the numpy, ruff and mypy that the checks last passed with; elsewhere `make CONSTRAINTS=`
# (empty) lets pip choose the torch that suits the machine.
CONSTRAINTS ?= constraints/cpu.txt
PIP_C := $(if $(CONSTRAINTS),-c $(CONSTRAINTS),)
STAMP := $(VENV)/.installed
# `make test` runs the suite in this many pytest-xdist workers, one test file per worker at a
# time (--dist loadfile: a module's shared fixtures are built once); 0 runs it in one process.
TEST_WORKERS ?= 2

.PHONY: setup demo test lint typecheck bench clean

$(STAMP): pyproject.toml $(CONSTRAINTS)
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q $(PIP_C) -e '.[test,ray,export,storm]'
	touch $(STAMP)

setup: $(STAMP)

demo: setup
	$(BIN)/shieldkit demo

lint: setup
	$(BIN)/ruff check shieldkit envs verify experiments tests benchmarks examples
	$(BIN)/ruff format --check shieldkit envs verify experiments tests benchmarks examples

typecheck: setup
	$(BIN)/python tools/typecheck.py

test: setup lint typecheck
	$(BIN)/python -m pytest -q -p no:cacheprovider -n $(TEST_WORKERS) --dist loadfile

bench: setup
	$(BIN)/python benchmarks/run_all.py

clean:
	rm -rf $(VENV) build *.egg-info .typecheck

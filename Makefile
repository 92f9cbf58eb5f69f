# Two commands do everything on a fresh machine: `make run` and `make test`.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: run test test-fast lint bench bytecode clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/pip install -q -e '.[test]'
	touch $(STAMP)

# An editable install leaves the package's bytecode to be written on first import; where
# PYTHONDONTWRITEBYTECODE is set it never is, and every command compiles ilcbench's modules
# again (80 ms of each start, measured). Compiled here, as a regular install does.
bytecode: $(STAMP)
	$(BIN)/python -m compileall -q ilcbench >/dev/null

run: bytecode
	$(BIN)/ilcbench run configs/wang_anticipatory.yaml

# then a smoke part with numba stock (ilcbench/numba_start.py's start-up patches off): what
# a user who turns them off gets still works (15-30 s with the cache the first run filled)
test: bytecode
	$(BIN)/ruff check ilcbench tests benchmarks examples
	$(BIN)/python -m pytest
	ILCBENCH_NUMBA_PATCHES=0 $(BIN)/python -m pytest -n 0 -m "not slow" \
		tests/test_numba_start.py tests/test_engine.py

# everything but the long fault-injection and fuzz tests (marker `slow`)
test-fast: bytecode
	$(BIN)/python -m pytest -m "not slow"

lint: $(STAMP)
	$(BIN)/ruff check ilcbench tests benchmarks examples

bench: bytecode
	$(BIN)/python benchmarks/run.py

clean:
	rm -rf $(VENV) build *.egg-info

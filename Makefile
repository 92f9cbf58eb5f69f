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

test: bytecode
	$(BIN)/ruff check ilcbench tests benchmarks examples
	$(BIN)/python -m pytest

# everything but the long fault-injection and fuzz tests (marker `slow`)
test-fast: bytecode
	$(BIN)/python -m pytest -m "not slow"

lint: $(STAMP)
	$(BIN)/ruff check ilcbench tests benchmarks examples

bench: bytecode
	$(BIN)/python benchmarks/run.py

clean:
	rm -rf $(VENV) build *.egg-info

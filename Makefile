# Two entry points: `make demo` (the main job) and `make test` (the whole suite).
# Both create .venv with the interpreter named by PYTHON and install from constraints.txt.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo test lint bench clean venv bytecode

$(BIN)/python:
	$(PYTHON) -c 'import sys; assert sys.version_info >= (3, 11), "Python 3.11+ required"'
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

$(STAMP): $(BIN)/python pyproject.toml constraints.txt
	$(BIN)/python -m pip install --quiet -c constraints.txt -e '.[test]'
	touch $(STAMP)

venv: $(STAMP)

# The project's own modules compiled ahead (the editable install imports them from the
# tree): where PYTHONDONTWRITEBYTECODE is set, every process would otherwise compile them
# at start, the 1.7 MB generated MAVLink dialect among them (the demo's rig process:
# ~40 ms of a lockstep run's ~0.7 s). Up-to-date files are skipped; a stale .pyc is
# never used (Python checks the source's mtime).
bytecode: $(STAMP)
	$(BIN)/python -m compileall -q firmware_iface sim trms_hil

demo: bytecode
	$(BIN)/trms-hil demo

lint: $(STAMP)
	$(BIN)/ruff check firmware_iface sim trms_hil tests tools
	$(BIN)/mypy firmware_iface sim trms_hil
	$(BIN)/lint-imports

test: lint bytecode
	OPENBLAS_NUM_THREADS=1 $(BIN)/python -m pytest -q

bench: bytecode
	$(BIN)/python tools/bench.py sim --json

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .mypy_cache .ruff_cache

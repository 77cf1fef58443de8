# The two commands of the README: `make demo` and `make test`. Each creates .venv when missing.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin

.PHONY: test demo install clean

$(BIN)/torchtrack: pyproject.toml
	test -d $(VENV) || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	# torch first, pinned: the CPU build of 2.13.0 (a plain `torch` would pull a CUDA build).
	$(BIN)/pip install -q "torch==2.13.0"
	$(BIN)/pip install -q -e ".[test,plot]"
	touch $(BIN)/torchtrack

install: $(BIN)/torchtrack

test: install
	$(BIN)/python -m pytest

demo: install
	$(BIN)/torchtrack demo --out demo_out

clean:
	rm -rf $(VENV) demo_out .pytest_cache

# The two commands of the README: `make demo` and `make test`. Each creates .venv when missing.
PYTHON ?= python3
# Where the CPU build of torch comes from. Empty: pip's configured indexes (this project's
# machines serve 2.13.0+cpu from a local wheel). Elsewhere on Linux, PyPI's torch is a CUDA
# build: `make test TORCH_INDEX=https://download.pytorch.org/whl/cpu` keeps it CPU-sized.
TORCH_INDEX ?=
VENV := .venv
BIN := $(VENV)/bin

.PHONY: test demo install clean mutation

$(BIN)/torchtrack: pyproject.toml
	test -d $(VENV) || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	# torch first, pinned to the tested release, so the project install adds nothing to it
	$(BIN)/pip install -q "torch==2.13.0" $(if $(TORCH_INDEX),--index-url $(TORCH_INDEX))
	$(BIN)/pip install -q -e ".[test,plot,c3d,ray,rerun]"
	touch $(BIN)/torchtrack

install: $(BIN)/torchtrack

test: install
	$(BIN)/ruff check torchtrack tests scripts experiments
	$(BIN)/python -m pytest

# Mutation testing, not part of `make test` (hours on 2 shared cores: narrow it with
# MUTANTS="torchtrack.fit.solver* torchtrack.fit.edges*"): mutmut over the tracking core ([tool.mutmut] in
# pyproject.toml), then the joint-table mutants that mutmut's forked workers cannot see
# (scripts/mutation_import_time.py). Survivors: `.venv/bin/mutmut results`, `mutmut show NAME`.
MUTANTS ?=
mutation: install
	$(BIN)/pip install -q -e ".[mutation]"
	$(BIN)/mutmut run --max-children 2 $(MUTANTS)
	$(BIN)/python scripts/mutation_import_time.py
	$(BIN)/mutmut results

demo: install
	$(BIN)/torchtrack demo --out demo_out

clean:
	rm -rf $(VENV) demo_out .pytest_cache mutants build

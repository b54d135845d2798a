# Two commands from a fresh machine with Python 3.11: `make run` (the main job) and `make test` (the tests).
# Each makes .venv and installs the project into it first, with the pins of constraints.txt.
PY ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
STAMP := $(VENV)/.installed-stamp

.PHONY: run test test-all lint bench docs clean

$(STAMP): pyproject.toml constraints.txt
	$(PY) -m venv $(VENV)
	$(VENV)/bin/python -m pip install --quiet --upgrade pip
	$(VENV)/bin/python -m pip install --quiet -c constraints.txt -e ".[agents,ray,test,fast,docs,dataset]"
	touch $(STAMP)

run: $(STAMP)
	$(VENV)/bin/wmr-bench --out results
	$(VENV)/bin/wmr-benchmark --out results/agents
	$(VENV)/bin/python -m agents.report --models results/agents --readme ''

# Lint and type check first, then the tests (.pre-commit-config.yaml runs the same checks on a commit). Every extra
# is installed here, so WMRTRACK_REQUIRE_EXTRAS=1 fails a test of an extra (the strict docs build, the Minari
# export) that would otherwise skip for want of it.
test: $(STAMP) lint
	WMRTRACK_REQUIRE_EXTRAS=1 $(VENV)/bin/python -m pytest -n 2

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/mypy

# The Speed page's table (docs/tables/speed.md): every workload as a ratio to Pendulum-v1 timed in the same run.
bench: $(STAMP)
	$(VENV)/bin/python benchmarks/speed_table.py --out docs/tables/speed.md

# The documentation site: fill the pages' generated blocks, then build strictly into build/site/.
docs: $(STAMP)
	$(VENV)/bin/python docs/_scripts/blocks.py
	$(VENV)/bin/mkdocs build --strict

clean:
	rm -rf $(VENV) results

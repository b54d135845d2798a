# Two commands from a fresh machine with Python 3.11: `make run` (the main job) and `make test` (the tests).
# Each makes .venv and installs the project into it first, with the pins of constraints.txt.
PY ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
STAMP := $(VENV)/.installed-stamp

.PHONY: run test test-all bench clean

$(STAMP): pyproject.toml constraints.txt
	$(PY) -m venv $(VENV)
	$(VENV)/bin/python -m pip install --quiet --upgrade pip
	$(VENV)/bin/python -m pip install --quiet -c constraints.txt -e ".[agents,ray,test,fast]"
	touch $(STAMP)

run: $(STAMP)
	$(VENV)/bin/wmr-bench --out results
	$(VENV)/bin/wmr-benchmark --out results/agents

test: $(STAMP)
	$(VENV)/bin/python -m pytest -n 2

bench: $(STAMP)
	$(VENV)/bin/python benchmarks/env_throughput.py

clean:
	rm -rf $(VENV) results
